"""The hub's scene fusion: every camera's boxes + supplementary boxes in, ``revisor/scene/obstacles`` out.

Why the fusion runs in the hub (the cloud), not in the worker: it is the MCCT layout (roadside cameras ->
cloud -> per-vehicle revision), and it is the one place that sees every camera. Fused once here, the scene
is one small array that any number of workers (``revisor worker --shard i/n``), the dashboard and outside
planners read alike; fusing in each worker would repeat the work per shard and could give two shards two
different worlds. The router's forwarding runs on zenoh's Rust threads, so the Python fusion in the same
process does not slow the routing down.

Consumes (``revisor.contract``): ``revisor/perception/*/boxes`` (N, 8) with meta ``labels``, ``stamp_ns``,
``seq``; ``revisor/perception/*/supplementary`` (K, 5) with the same ``stamp_ns``/``seq`` (and
``resolution_m``). A camera frame is complete when its boxes and supplementary boxes of one ``seq`` are in.
Produces ``revisor/scene/obstacles``: (M, 8) float64 ``BOX_COLUMNS`` with meta ``labels``, ``stamp_ns`` =
the oldest camera frame used (a consumer judging staleness by it is never optimistic), ``camera_stamps``
{camera: stamp_ns}, ``dropped`` (stale cameras), ``seq``, ``fused_ns`` (when the fusion published),
``resolution_m`` (the coarsest camera grid: consumers size their margins by it).

Timing: event-driven, not on a timer, because a timer would add up to a whole period of latency between a
camera frame and the revised command. A fusion runs as soon as every recently active camera has a new
complete frame, or half a period (``0.5 / rate_hz``) after the first new frame if some camera is late (a
dead camera does not hold the others up). Cameras are whoever publishes (active = a frame within
``max_age_ms``); the ``cameras`` argument is informational. Stale frames (``FusionParams.max_age_ms``,
200 ms) are dropped by the pure fusion (:mod:`hub.fusion`); with no fresh camera nothing is published, so
the scene goes stale downstream instead of looking empty.

Subscriber callbacks only store the newest payload per camera; decoding and fusing happen on the service's
thread. Malformed payloads are logged (once per camera and reason) and skipped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import zenoh

from hub.fusion import CameraObservation, FusionParams, fuse
from revisor import contract

log = logging.getLogger("revisor.fusion")

__all__ = ["FusionService", "start_fusion"]


class FusionService:
    """Running fusion; ``close()`` stops the thread and undeclares everything."""

    def __init__(self, session: zenoh.Session, cameras: Sequence[str] | None = None, rate_hz: float = 20.0,
                 params: FusionParams | None = None) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.params = params or FusionParams()
        self.period_s = 1.0 / rate_hz
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._raw_boxes: dict[str, bytes] = {}
        self._raw_sup: dict[str, bytes] = {}
        self.cameras = list(cameras or ())
        self._last_seen_ns: dict[str, int] = {}
        self._fused_seq: dict[str, int] = {}
        self._frames: dict[str, CameraObservation] = {}
        self._warned: set[tuple[str, str]] = set()
        self._resolution_m = 0.0  # the coarsest grid cell seen (m)
        self.seq = 0
        self.fused_count = 0
        self._pub = session.declare_publisher(contract.key_scene(),
                                              congestion_control=zenoh.CongestionControl.DROP,
                                              priority=zenoh.Priority.DATA_HIGH)
        self._subs = [session.declare_subscriber(contract.ALL_BOXES, self._on_boxes),
                      session.declare_subscriber(contract.ALL_SUPPLEMENTARY, self._on_sup)]
        self._thread = threading.Thread(target=self._run, name="revisor-fusion", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ callbacks: store and wake only
    def _store(self, table: dict[str, bytes], sample: zenoh.Sample) -> None:
        try:
            cam = contract.camera_of(str(sample.key_expr))
        except ValueError:
            return
        payload = sample.payload.to_bytes()
        with self._lock:
            table[cam] = payload
        self._wake.set()

    def _on_boxes(self, sample: zenoh.Sample) -> None:
        self._store(self._raw_boxes, sample)

    def _on_sup(self, sample: zenoh.Sample) -> None:
        self._store(self._raw_sup, sample)

    # ------------------------------------------------------------------ the fusion thread
    def _warn(self, cam: str, reason: str) -> None:
        if (cam, reason) not in self._warned:
            self._warned.add((cam, reason))
            log.warning("camera %s: rejected frame: %s", cam, reason)

    def _decode(self) -> list[str]:
        """Turn newly stored payloads into observations; the cameras with a new complete frame."""
        with self._lock:
            boxes, sups = dict(self._raw_boxes), dict(self._raw_sup)
        new = []
        for cam, raw in boxes.items():
            raw_sup = sups.get(cam)
            if raw_sup is None:
                continue
            try:
                b, hb = contract.decode_array(raw)
                s, hs = contract.decode_array(raw_sup)
                seq, stamp = hb.get("seq"), hb.get("stamp_ns")
                if seq != hs.get("seq"):
                    continue  # the other half of this frame is on its way
                if not isinstance(seq, int) or not isinstance(stamp, int) or isinstance(stamp, bool):
                    raise contract.MessageError("stamp_ns and seq must be integers")
                if seq == self._fused_seq.get(cam):
                    continue  # already fused
                labels = hb.get("labels", [""] * len(b))
                if not isinstance(labels, list) or not all(isinstance(x, str) for x in labels):
                    raise contract.MessageError("labels must be a list of strings")
                obs = CameraObservation(cam, stamp, np.asarray(b, dtype=np.float64), labels,
                                        np.asarray(s, dtype=np.float64).reshape(-1, 5) if s.size else
                                        np.empty((0, 5)))
                res = hs.get("resolution_m")
                if isinstance(res, int | float) and not isinstance(res, bool):
                    self._resolution_m = max(self._resolution_m, float(res))
            except (contract.MessageError, ValueError, TypeError) as exc:
                self._warn(cam, str(exc))
                with self._lock:  # do not decode the same bad payload again
                    if self._raw_boxes.get(cam) is raw:
                        del self._raw_boxes[cam]
                continue
            self._fused_seq[cam] = seq
            self._frames[cam] = obs
            self._last_seen_ns[cam] = time.time_ns()
            new.append(cam)
        return new

    def _active(self, now_ns: int) -> set[str]:
        horizon_ns = int(self.params.max_age_ms * 1e6)
        return {c for c, t in self._last_seen_ns.items() if now_ns - t <= horizon_ns}

    def _params_now(self) -> FusionParams:
        # The absorption margin must cover a grid cell or two whatever the scale (0.02 m sandbox cells,
        # 0.2 m full-size cells): take at least two cells of the coarsest grid seen.
        res = self._resolution_m
        if 2.0 * res > self.params.absorb_margin_m:
            return dataclasses.replace(self.params, absorb_margin_m=2.0 * res)
        return self.params

    def fuse_and_publish(self) -> bool:
        now_ns = time.time_ns()
        scene = fuse(list(self._frames.values()), now_ns, self._params_now())
        if scene.stamp_ns is None:
            return False
        self.seq += 1
        payload = contract.encode_array(
            scene.obstacles, stamp_ns=scene.stamp_ns, seq=self.seq, labels=scene.labels,
            camera_stamps=scene.camera_stamps, dropped=scene.dropped, fused_ns=time.time_ns(),
            resolution_m=self._resolution_m or None)
        self._pub.put(payload)
        self.fused_count += 1
        return True

    def _run(self) -> None:
        pending: set[str] = set()
        first_new = 0.0
        while not self._stop.is_set():
            self._wake.wait(self.period_s if not pending else max(0.0, first_new + 0.5 * self.period_s
                                                                   - time.monotonic()))
            self._wake.clear()
            if self._stop.is_set():
                break
            try:
                new = self._decode()
                if new and not pending:
                    first_new = time.monotonic()
                pending.update(new)
                if not pending:
                    continue
                waiting_for = self._active(time.time_ns()) - pending
                if waiting_for and time.monotonic() - first_new < 0.5 * self.period_s:
                    continue
                self.fuse_and_publish()
                pending.clear()
            except Exception:  # never let one bad frame stop the scene
                log.exception("fusion cycle failed")
                pending.clear()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2.0)
        for entity in (*self._subs, self._pub):
            with contextlib.suppress(Exception):
                entity.undeclare()


def start_fusion(session: zenoh.Session, cameras: Sequence[str] | None = None, rate_hz: float = 20.0,
                 params: FusionParams | None = None, **_: Any) -> FusionService:
    """Start the fusion on ``session`` (the hub's router session); returns a handle with ``.close()``."""
    if isinstance(cameras, int | float) and not isinstance(cameras, bool):  # start_fusion(session, 20.0)
        cameras, rate_hz = None, float(cameras)
    return FusionService(session, cameras, rate_hz, params)
