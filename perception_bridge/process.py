"""`revisor perception`: the simulated BEV cameras as one Zenoh process.

Consumes ``revisor/vehicle/*/state`` and the vehicle processes' batches ``revisor/fleet/*/state`` (the true
poses; newest per vehicle) and the road map (from the hub,
for the cameras' fields of view and the static objects such as debris). Produces, per camera and frame
(default 20 Hz), in this order:

* ``revisor/perception/{camera}/boxes``         (N, 8) float64 ``BOX_COLUMNS``, meta ``labels`` (all ""),
  ``pos_sigma_m`` (the detector's position noise, for the hub's tracker): poses and sizes as a BEV camera
  measures them, ``vx_mps = vy_mps = 0`` (a camera measures no velocity; the hub's tracker estimates it)
* ``revisor/perception/{camera}/supplementary`` (K, 5) float64, ``perception_bridge.supplement`` of this
  frame's boxes and grid (run once per frame, not per vehicle; covered cells are deleted with the boxes
  grown by the detector's noise, :func:`perception_bridge.camera.cover_boxes`)
* ``revisor/perception/{camera}/grid``          (H, W) uint8 occupancy, meta ``resolution_m``,
  ``origin_xy_m``

all with meta ``camera``, ``stamp_ns`` (when the frame was taken: the states it shows were sampled then),
``seq`` (per camera) and ``published_ns``. Boxes and supplementary first: the fusion needs those, the grid
is for the dashboard. Perception data is latest-value: ``CongestionControl.DROP``, ``Priority.DATA``.
Liveliness token ``revisor/alive/perception/{name}``.

Frames are taken on the shared clock's grid (UNIX time multiples of ``1 / rate_hz``), so several bridges
(``--cameras`` subsets, on one machine or several) take each frame at the same instant.

Cameras: the map's (``cameras`` in the map file) or, if it has none, four derived from its bounds with
overlapping fields of view (:func:`perception_bridge.camera.default_cameras`). ``--cameras`` picks a
subset (a count or names). Grid resolution: ``--resolution-m``, default ``0.2 m x map scale`` (2 cm in the
1:10 sandbox). A vehicle that stops publishing is dropped after ``--state-timeout-s``. A malformed state is
logged (once per vehicle and reason) and skipped.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import logging
import math
import sys
import threading
import time
from typing import Any

import numpy as np
import zenoh

from perception_bridge.camera import (
    CameraSpec,
    DetectorNoise,
    ObjectTruth,
    default_cameras,
    render_frame,
    supplement_frame,
    vehicle_truth_from_state,
)
from revisor import batch, contract
from revisor.contract import parse_polygons
from revisor.errors import InputError
from revisor.map_client import fetch_map
from revisor.maps import RoadMap
from revisor.messages import State, decode
from revisor.reject_log import RejectLog
from revisor.transport import (
    add_config_flag,
    add_connect_flag,
    connect_endpoints,
    open_role_session,
    setup_logging,
    stop_on_signals,
)

log = logging.getLogger("revisor.perception")


def cameras_for_map(road_map: RoadMap, resolution_m: float | None = None) -> list[CameraSpec]:
    """The map's cameras, or four derived from its bounds; all at ``resolution_m`` (default 0.2 x scale)."""
    res = resolution_m if resolution_m else 0.2 * road_map.scale
    if road_map.cameras:
        return [CameraSpec(str(c["id"]), float(c["x_min_m"]), float(c["y_min_m"]), float(c["x_max_m"]),
                           float(c["y_max_m"]), res) for c in road_map.cameras]
    return default_cameras(road_map.bounds_m, resolution_m=res)


def select_cameras(cameras: list[CameraSpec], choice: str | None) -> list[CameraSpec]:
    """``None``/"" = all; ``"2"`` = the first two; ``"cam0,cam3"`` = those (``ValueError`` if unknown)."""
    if not choice:
        return cameras
    if choice.isdigit():
        n = int(choice)
        if not 1 <= n <= len(cameras):
            raise ValueError(f"--cameras {n}: the map has {len(cameras)} cameras")
        return cameras[:n]
    names = [c for c in choice.split(",") if c]
    by_name = {c.name: c for c in cameras}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise ValueError(f"unknown camera(s) {unknown}; the map has {sorted(by_name)}")
    return [by_name[n] for n in names]


class StateTable:
    """Newest state per vehicle, parsed lazily; malformed states are logged (rate-limited) and dropped.

    Also watches where states come from, and reports (``reports``, the log) what is suspicious:

    * a state whose ``seq`` goes back: a second publisher of that vehicle's state (a vehicle process
      counts its messages up), or its process restarted;
    * a state for a vehicle that no vehicle process declares (its ``revisor/alive/vehicle/{id}`` token),
      once some vehicle process declares any (``known`` is fed from the liveliness tokens).

    Bounded: at most :data:`MAX_VEHICLES` vehicles; a rejected payload is forgotten (not parsed again every
    frame until it times out).
    """

    MAX_VEHICLES = 4096

    def __init__(self, timeout_s: float) -> None:
        self.timeout_ns = int(timeout_s * 1e9)
        self._raw: dict[str, tuple[bytes, int]] = {}
        self._lock = threading.Lock()  # store() runs on zenoh's callback thread, truths() on the frame thread
        self._parsed: dict[str, tuple[bytes, ObjectTruth]] = {}
        self._last_seq: dict[str, int] = {}
        self.known: set[str] | None = None  # vehicle ids with a liveliness token (None: nobody declares)
        self.rejects = RejectLog(log)
        self.timeouts = RejectLog(log, level=logging.INFO, verb="timed out:")  # made-up ids come and go
        self.rejected = 0
        self.reports: collections.Counter[str] = collections.Counter()  # "seq_back", "unknown_vehicle"

    def store(self, key: str, payload: bytes, now_ns: int) -> None:
        with self._lock:
            if key not in self._raw and len(self._raw) >= self.MAX_VEHICLES:
                self.rejected += 1
                self.rejects.reject(f"state on {key}", f"more than {self.MAX_VEHICLES} vehicles")
                return
            self._raw[key] = (payload, now_ns)

    def _check_origin(self, key: str, vid: str, state: State) -> None:
        if state.seq is not None:
            last = self._last_seq.get(key)
            self._last_seq[key] = state.seq
            if last is not None and state.seq < last:
                self.reports["seq_back"] += 1
                self.rejects.reject(f"state of {vid}", "seq went back: a second publisher of this vehicle's "
                                    "state (or its process restarted)")
        known = self.known
        if known is not None and vid not in known:
            self.reports["unknown_vehicle"] += 1
            self.rejects.reject(f"state of {vid}", "no vehicle process declares this vehicle")

    def truths(self, now_ns: int) -> list[ObjectTruth]:
        out = []
        with self._lock:
            raw = list(self._raw.items())
        for key, (payload, seen_ns) in raw:
            if now_ns - seen_ns > self.timeout_ns:
                with self._lock:
                    if self._raw.get(key, (None, 0))[1] == seen_ns:
                        del self._raw[key]
                self._parsed.pop(key, None)
                self._last_seq.pop(key, None)
                self.timeouts.reject(key, "no state for a while: dropped from the cameras")
                continue
            hit = self._parsed.get(key)
            if hit is not None and hit[0] is payload:
                out.append(hit[1])
                continue
            try:
                vid = contract.vehicle_id_of(key)
                state = decode(payload, State)
                truth = vehicle_truth_from_state(state, vid)
            except (InputError, ValueError) as exc:
                self.rejected += 1
                self.rejects.reject(f"state on {key}", str(exc))
                self._parsed.pop(key, None)
                with self._lock:  # do not parse the same bad payload again next frame
                    if self._raw.get(key, (None, 0))[0] is payload:
                        del self._raw[key]
                continue
            self._check_origin(key, vid, state)
            self._parsed[key] = (payload, truth)
            out.append(truth)
        with self._lock:  # forget the vehicles whose raw state went away
            gone = [k for k in self._parsed if k not in self._raw]
        for k in gone:
            self._parsed.pop(k, None)
            self._last_seq.pop(k, None)
        return out


class PerceptionBridge:
    """The cameras' frame loop on a Zenoh session."""

    def __init__(self, session: zenoh.Session, cameras: list[CameraSpec], road_map: RoadMap, *,
                 rate_hz: float = 20.0, noise: DetectorNoise | None = None, seed: int | None = None,
                 state_timeout_s: float = 1.0, name: str = "bridge") -> None:
        self.session = session
        self.cameras = cameras
        self.period_s = 1.0 / rate_hz
        self.noise = noise or DetectorNoise()
        self.rngs = [np.random.default_rng(None if seed is None else [seed, k]) for k in range(len(cameras))]
        self.static_polygons: list[np.ndarray] = []
        for obj in road_map.static_objects:
            try:
                self.static_polygons += list(parse_polygons([obj["polygon"]], f"static_objects.{obj['id']}"))
            except (ValueError, KeyError) as exc:
                log.warning("static object skipped: %s", exc)
        self.states = StateTable(state_timeout_s)
        self.seq = 0
        qos: dict[str, Any] = {"congestion_control": zenoh.CongestionControl.DROP,
                               "priority": zenoh.Priority.DATA}
        self._pubs = {c.name: (session.declare_publisher(contract.key_boxes(c.name), **qos),
                               session.declare_publisher(contract.key_supplementary(c.name), **qos),
                               session.declare_publisher(contract.key_grid(c.name), **qos))
                      for c in cameras}
        self._sub = session.declare_subscriber(contract.ALL_STATES, self._on_state)
        # The vehicle processes' batches (revisor.batch): each item stored as its vehicle's own state.
        self._batch_sub = session.declare_subscriber(contract.ALL_BATCH_STATES, self._on_batch)
        self._token = session.liveliness().declare_token(contract.key_alive("perception", name))
        self._vehicles: set[str] = set()
        self._alive_sub = session.liveliness().declare_subscriber(contract.ALL_VEHICLES_ALIVE, self._on_alive,
                                                                  history=True)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        # A vehicle process declares one token per vehicle: who exists, for spotting invented ids.
        vid = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            self._vehicles.add(vid)
        else:
            self._vehicles.discard(vid)
        self.states.known = set(self._vehicles)

    def _on_state(self, sample: zenoh.Sample) -> None:
        # Short: store the bytes; parsing happens on the frame thread, only for the newest state.
        self.states.store(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

    def _on_batch(self, sample: zenoh.Sample) -> None:
        now_ns = time.time_ns()
        try:
            items, bad = batch.split(sample.payload.to_bytes())
        except InputError as exc:
            self.states.rejected += 1
            self.states.rejects.reject(f"batch on {sample.key_expr}", str(exc))
            return
        for vid, reason in bad:
            self.states.rejected += 1
            self.states.rejects.reject(f"batch item {vid!r}", reason)
        for vid, payload in items:
            self.states.store(contract.key_state(vid), payload, now_ns)

    def frame(self) -> None:
        """Take one frame with every camera and publish it."""
        truths = self.states.truths(time.time_ns())
        # Stamped after parsing the states: the frame shows the newest states received up to this instant
        # (the parsing is bookkeeping of the simulation, not latency of a camera).
        stamp_ns = time.time_ns()
        self.seq += 1
        for cam, rng in zip(self.cameras, self.rngs, strict=True):
            f = render_frame(cam, truths, self.static_polygons, noise=self.noise, rng=rng)
            try:
                sup = supplement_frame(f, self.noise)
            except ValueError as exc:
                # Skip the whole camera frame: a frame without its supplementary boxes would hide what
                # the grid shows; a missing frame makes the camera visibly stale instead.
                log.error("camera %s: supplement failed, frame skipped: %s", cam.name, exc)
                continue
            meta = {"camera": cam.name, "stamp_ns": stamp_ns, "seq": self.seq}
            boxes_pub, sup_pub, grid_pub = self._pubs[cam.name]
            boxes_pub.put(contract.encode_array(f.boxes, labels=f.labels, pos_sigma_m=self.noise.pos_sigma_m,
                                                published_ns=time.time_ns(), **meta))
            sup_pub.put(contract.encode_array(sup, resolution_m=f.resolution_m, published_ns=time.time_ns(),
                                              **meta))
            grid_pub.put(contract.encode_array(f.grid, resolution_m=f.resolution_m,
                                               origin_xy_m=list(f.origin_xy_m), published_ns=time.time_ns(),
                                               **meta))

    def run(self, stop: threading.Event) -> None:
        """Frames on the shared clock's grid (UNIX time multiples of the period): every bridge, on any
        machine, takes its frames at the same instants, so the hub's fusion gets all cameras of a frame
        together instead of waiting for a bridge that runs out of phase. A late frame skips ahead."""
        while not stop.is_set():
            now = time.time()
            stop.wait(self.period_s - (now % self.period_s))
            if stop.is_set():
                break
            try:
                self.frame()
            except Exception:  # a bug in one frame must not stop the cameras
                log.exception("frame failed")

    def close(self) -> None:
        pubs = [p for trio in self._pubs.values() for p in trio]
        for entity in (self._sub, self._batch_sub, self._alive_sub, self._token, *pubs):
            with contextlib.suppress(Exception):
                entity.undeclare()


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="revisor perception", description=__doc__.split("\n\n")[0])
    add_connect_flag(p)
    add_config_flag(p)
    p.add_argument("--cameras", default="",
                   help="a count (the first N) or comma-separated camera ids (default: all)")
    p.add_argument("--rate-hz", type=float, default=20.0, help="frame rate per camera (default 20)")
    p.add_argument("--noise", type=float, default=None, metavar="POS_SIGMA_M",
                   help="detector position noise sigma in m (default 0.05 m x map scale)")
    p.add_argument("--yaw-noise", type=float, default=0.01, metavar="RAD",
                   help="detector yaw noise sigma (rad, default 0.01)")
    p.add_argument("--miss-prob", type=float, default=0.02, help="probability of a missed detection")
    p.add_argument("--seed", type=int, default=None, help="seed of the detector noise (default: random)")
    p.add_argument("--resolution-m", type=float, default=None, help="grid cell side (default 0.2 m x scale)")
    p.add_argument("--map", default=None, help="use this local map instead of asking the hub")
    p.add_argument("--state-timeout-s", type=float, default=1.0,
                   help="drop a vehicle whose state has not arrived for this long (default 1 s)")
    p.add_argument("--name", default="bridge", help="process name for the liveliness token")
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    setup_logging(args.log_level)
    if not (args.rate_hz > 0 and math.isfinite(args.rate_hz)):
        print("revisor perception: --rate-hz must be > 0", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    endpoints = connect_endpoints(args)
    session = open_role_session("perception", args)
    if session is None:
        return 1
    bridge = None
    try:
        road_map = fetch_map(session, args.map)
        cams = select_cameras(cameras_for_map(road_map, args.resolution_m), args.cameras)
        pos_sigma = 0.05 * road_map.scale if args.noise is None else args.noise
        noise = DetectorNoise(pos_sigma, args.yaw_noise, args.miss_prob)
        bridge = PerceptionBridge(session, cams, road_map, rate_hz=args.rate_hz, noise=noise, seed=args.seed,
                                  state_timeout_s=args.state_timeout_s, name=args.name)
        print(f"perception: cameras {','.join(c.name for c in cams)} at {args.rate_hz:g} Hz, "
              f"map={road_map.name}, connected to {' '.join(endpoints)}", flush=True)
        bridge.run(stop)
    except ValueError as exc:
        print(f"revisor perception: {exc}", file=sys.stderr)
        return 2
    finally:
        if bridge is not None:
            bridge.close()
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
