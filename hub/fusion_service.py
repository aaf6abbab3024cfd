"""The hub's scene fusion node: the cameras' boxes + supplementary boxes in, ``revisor/scene/obstacles`` out.

Why the fusion runs in the hub (the cloud), not in the worker: it is the MCCT layout (roadside cameras ->
cloud -> per-vehicle revision), and it is the one place that sees every camera. Fused once here, the scene
is one small array that any number of workers (``revisor worker --shard i/n``), the dashboard and outside
planners read alike; fusing in each worker would repeat the work per shard and could give two shards two
different worlds. The router's forwarding runs on zenoh's Rust threads, so the Python fusion in the same
process does not slow the routing down.

Consumes (``revisor.contract``): ``revisor/perception/*/boxes`` (N, 8) with meta ``labels``, ``stamp_ns``,
``seq`` (and ``pos_sigma_m``); ``revisor/perception/*/supplementary`` (K, 5) with the same
``stamp_ns``/``seq`` (and ``resolution_m``). Produces ``revisor/scene/obstacles``: (M, 12) float64
``SCENE_COLUMNS`` (boxes with the tracker's velocity, acceleration and their 1-sigma uncertainty; the
service holds the :class:`hub.tracking.Tracker` across scenes) with meta ``labels`` (track ids, ``"t17"``),
``stamp_ns`` = the oldest camera frame used, ``camera_stamps`` {camera: stamp_ns}, ``dropped``
(stale cameras), ``seq``, ``fused_ns`` (when the fusion published), ``resolution_m`` (the coarsest camera
grid: consumers size their margins by it).

This module is only the wiring: subscriber callbacks store the newest payload per camera and wake the
service's thread; the thread hands the payloads to the policy (:mod:`hub.fusion_policy`: which frames
pair into one scene, when to fuse — as soon as every active camera has a new frame, or half a period after
the first one if some camera is late —, staleness, the scene's header), runs the fusion math
(:func:`hub.fusion.fuse`) on what it decides and publishes. Event-driven, not on a timer, because a timer
would add up to a whole period of latency between a camera frame and the revised command. The ``cameras``
argument is informational: cameras are whoever publishes. Rejected frames are logged (once per camera and
reason) and skipped.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Sequence
from typing import Any

import zenoh

from hub.fusion import FusionParams, fuse
from hub.fusion_policy import FuseNow, FusionPolicy
from hub.tracking import Tracker
from revisor import contract
from revisor.reject_log import RejectLog

log = logging.getLogger("revisor.fusion")

__all__ = ["FusionService", "start_fusion"]


class FusionService:
    """Running fusion; ``close()`` stops the thread and undeclares everything."""

    def __init__(self, session: zenoh.Session, cameras: Sequence[str] | None = None, rate_hz: float = 20.0,
                 params: FusionParams | None = None) -> None:
        self.cameras = list(cameras or ())
        # The map's cameras only (when known): a frame on an invented camera name is rejected, and is not
        # kept (a fuzzer inventing names would otherwise grow the tables without bound).
        self.policy = FusionPolicy(params, rate_hz, cameras=self.cameras or None)  # raises on a bad rate
        self.params = self.policy.params
        self.period_s = self.policy.period_s
        self._known = frozenset(self.cameras)
        self.rejects = RejectLog(log)
        self.tracker = Tracker()  # the tracks live across scenes (parameters from the policy, per scene)
        self._lock = threading.Lock()
        self._fuse_lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._raw_boxes: dict[str, bytes] = {}
        self._raw_sup: dict[str, bytes] = {}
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
        if self._known and cam not in self._known:
            self.rejects.reject(f"frame of camera {cam!r}", "unknown camera")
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
    def _offer_stored(self) -> None:
        """Hand every camera's stored payloads to the policy; log and forget the rejected ones."""
        with self._lock:
            boxes, sups = dict(self._raw_boxes), dict(self._raw_sup)
        for cam, raw in boxes.items():
            raw_sup = sups.get(cam)
            if raw_sup is None:
                continue
            verdict = self.policy.offer_payloads(cam, raw, raw_sup, time.time_ns())
            if verdict.rejected:
                self.rejects.reject(f"frame of camera {cam}", verdict.reason)
                with self._lock:  # do not decode the same bad payload again
                    if self._raw_boxes.get(cam) is raw:
                        del self._raw_boxes[cam]

    def publish(self, decision: FuseNow) -> None:
        """Fuse what the policy decided, track it and publish the scene."""
        with self._fuse_lock:  # the tracker's state: one frame at a time (the thread, fuse_and_publish)
            self.tracker.params = self.policy.tracker_params()
            scene = fuse(decision.observations, decision.now_ns, decision.params, self.tracker)
            self.seq += 1
            meta = decision.header.meta(self.seq, scene.labels, time.time_ns())
            self._pub.put(contract.encode_array(scene.obstacles, **meta))
            self.fused_count += 1

    def fuse_and_publish(self) -> bool:
        """Fuse the cameras' latest frames now, whatever is pending; False when no frame is fresh."""
        decision = self.policy.decide(time.time_ns())
        if decision is None:
            return False
        self.publish(decision)
        return True

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.policy.wait_s(time.time_ns()))
            self._wake.clear()
            if self._stop.is_set():
                break
            try:
                self._offer_stored()
                decision = self.policy.poll(time.time_ns())
                if decision is not None:
                    self.publish(decision)
            except Exception:  # never let one bad frame stop the scene
                log.exception("fusion cycle failed")
                self.policy.clear_pending()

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
