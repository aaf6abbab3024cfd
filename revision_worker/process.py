"""`revisor worker`: the revision worker as a Zenoh process (the paper's QP for every vehicle).

Consumes ``revisor/vehicle/*/state`` (the ego states), ``revisor/vehicle/*/cmd/nominal`` (the planners'
commands), ``revisor/scene/obstacles`` (the hub's fused scene), ``revisor/control/worker/mode``
(``{"mode": "off"|"obstacles"|"full"}``, switchable at run time) and the road map (from the hub).
Produces ``revisor/vehicle/{id}/cmd/revised`` (JSON: the core's response ``accel_mps2, steer_rad, status,
barriers, road_barriers, reason, min_h, active`` + envelope ``id, stamp_ns, seq, schema`` + ``mode,
solve_us, perception_stamp_ns, scene_seq, nominal_seq, nominal_stamp_ns, nominal {accel_mps2, steer_rad},
worker``), ``revisor/status/worker/mode`` (its mode, on change and every second) and the liveliness token
``revisor/alive/worker/{shard}``.

Cycle: once per fused scene frame (the scene triggers it, so no timer adds latency), or after 1.5 periods
(``1.5 / --rate-hz``, 75 ms) without a scene. States and nominals are parsed as they arrive (every 5 ms),
not at the start of the cycle, so the scene-to-command path does only the revision. Every vehicle of this
shard with a fresh nominal command gets one revised command per cycle. Commands go out with
``Priority.REAL_TIME``, ``express=True`` and, by default, ``CongestionControl.DROP`` (``--command-cc block``
for BLOCK). Why not BLOCK: a revised command is a latest-value message (the next cycle's supersedes it,
and the vehicle's watchdog covers a lost one), while with BLOCK any slow subscriber of
``revisor/vehicle/*/cmd/revised`` (the dashboard, a logger, one loaded vehicle process) pushes back through
the router into the worker's ``put()`` and stalls the commands of the whole fleet. Measured with 200
vehicles and one slow Python subscriber: BLOCK stretched a 57 ms cycle to 1 s; DROP kept the rate. DROP only
drops when a queue is full, which a healthy consumer never sees.

Staleness (``--stale-ms``, default **200 ms**, the vehicles' watchdog time): in modes ``obstacles``/``full``
an ego state or a scene older than that gives the core's fallback command (maximum braking, steering along
the road) with reason ``stale ...``: a revision on old data would be a guess. A nominal command older than
that gets no command at all: the planner is gone and the vehicle's own watchdog brakes. Mode ``off`` is
the unrevised baseline: the nominal passes whatever the perception.

Bad input never stops the worker: a malformed or NaN message on any key is rejected with a logged reason
(once per vehicle and reason); a rejected nominal answers with a fallback command whose reason says why,
while every other vehicle is served as usual. A nominal from a vehicle without any state is logged once and
skipped. Subscriber callbacks only store the newest bytes; all parsing happens on the cycle thread.

Sharding: ``--shard i/n`` serves the vehicles whose crc32(id) % n == i, so n workers on n cores split the
fleet; they all read the same fused scene and the same mode switch.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from revision_worker import fallback_command, revise_many
from revision_worker.core import revise_parsed
from revision_worker.request import parse_request
from revision_worker.requests import (
    EgoState,
    Nominal,
    RoadWindows,
    SceneArrays,
    build_request,
    obstacles_for_all,
    parse_nominal,
    parse_scene,
    parse_state,
    shard_of,
)
from revisor import contract
from revisor.contract import MODES
from revisor.map_client import fetch_map
from revisor.maps import RoadMap
from revisor.transport import (
    add_connect_flag,
    connect_endpoints,
    open_client_or_report,
    setup_logging,
    stop_on_signals,
)

log = logging.getLogger("revisor.worker")

STALE_MS = 200.0
_NO_OBSTACLES = np.empty((0, 7))
_INTAKE_S = 0.005  # between scenes, parse incoming states and nominals this often


@dataclass
class Slot:
    """What the worker knows about one vehicle."""

    vehicle_id: str
    state: EgoState | None = None
    state_rx_ns: int = 0
    nominal: Nominal | None = None
    nominal_rx_ns: int = 0
    nominal_error: str | None = None  # the newest nominal was rejected (why)
    seq: int = 0
    publisher: Any = None
    warned: set[str] = field(default_factory=set)


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` -> (i, n) with 0 <= i < n."""
    try:
        i_s, n_s = text.split("/")
        i, n = int(i_s), int(n_s)
    except ValueError:
        raise ValueError(f"--shard must be i/n, got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"--shard i/n needs 0 <= i < n, got {text!r}")
    return i, n


class Worker:
    """The revision worker on a Zenoh session; ``run(stop)`` is the cycle loop, ``close()`` undeclares."""

    def __init__(self, session: zenoh.Session, road_map: RoadMap, *, mode: str = "full",
                 stale_ms: float = STALE_MS, shard: tuple[int, int] = (0, 1), rate_hz: float = 20.0,
                 command_cc: str = "drop") -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.session = session
        self.mode = mode
        if command_cc not in ("drop", "block"):
            raise ValueError(f"command_cc must be 'drop' or 'block', got {command_cc!r}")
        self.command_cc = (zenoh.CongestionControl.BLOCK if command_cc == "block"
                           else zenoh.CongestionControl.DROP)
        self.stale_ns = int(stale_ms * 1e6)
        self.shard = shard
        self.shard_name = f"{shard[0]}of{shard[1]}"
        self.period_s = 1.0 / rate_hz
        self.roads = RoadWindows(road_map)
        v = road_map.vehicle
        self.default_size = (v.length_m, v.width_m, v.wheelbase_m)
        self.slots: dict[str, Slot] = {}
        self.scene: SceneArrays | None = None
        self.stats = {"cycles": 0, "commands": 0, "rejected": 0, "fallback": 0, "last_cycle_us": 0}
        self._warned: set[str] = set()
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._new_states: dict[str, tuple[bytes, int]] = {}
        self._new_nominals: dict[str, tuple[bytes, int]] = {}
        self._new_scene: tuple[bytes, int] | None = None
        self._new_mode: bytes | None = None
        self._status_pub = session.declare_publisher(contract.key_worker_status(),
                                                     congestion_control=zenoh.CongestionControl.DROP,
                                                     priority=zenoh.Priority.DATA_LOW)
        self._subs = [
            session.declare_subscriber(contract.ALL_STATES, self._on_state),
            session.declare_subscriber(contract.ALL_NOMINAL, self._on_nominal),
            session.declare_subscriber(contract.key_scene(), self._on_scene),
            session.declare_subscriber(contract.key_worker_mode(), self._on_mode),
        ]
        self._token = session.liveliness().declare_token(contract.key_alive("worker", self.shard_name))
        self._last_status = 0.0

    # ------------------------------------------------------------------ callbacks: store the newest bytes
    def _mine(self, key: str) -> str | None:
        try:
            vid = contract.vehicle_id_of(key)
        except ValueError:
            return None
        return vid if shard_of(vid, self.shard[1]) == self.shard[0] else None

    def _on_state(self, sample: zenoh.Sample) -> None:
        vid = self._mine(str(sample.key_expr))
        if vid is not None:
            payload = sample.payload.to_bytes()
            with self._lock:
                self._new_states[vid] = (payload, time.time_ns())

    def _on_nominal(self, sample: zenoh.Sample) -> None:
        vid = self._mine(str(sample.key_expr))
        if vid is not None:
            payload = sample.payload.to_bytes()
            with self._lock:
                self._new_nominals[vid] = (payload, time.time_ns())

    def _on_scene(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with self._lock:
            self._new_scene = (payload, time.time_ns())
        self._wake.set()

    def _on_mode(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with self._lock:
            self._new_mode = payload
        self._wake.set()

    # ------------------------------------------------------------------ intake (cycle thread)
    def _warn_once(self, key: str, message: str, slot: Slot | None = None) -> None:
        seen = slot.warned if slot is not None else self._warned
        if key not in seen:
            seen.add(key)
            log.warning("%s", message)

    def _slot(self, vid: str) -> Slot:
        slot = self.slots.get(vid)
        if slot is None:
            slot = self.slots[vid] = Slot(vid)
        return slot

    def _intake(self) -> bool:
        """Parse what arrived since the last intake; True if a new good scene came in."""
        new_scene = False
        with self._lock:
            states, self._new_states = self._new_states, {}
            nominals, self._new_nominals = self._new_nominals, {}
            scene, self._new_scene = self._new_scene, None
            mode, self._new_mode = self._new_mode, None
        if mode is not None:
            self._apply_mode(mode)
        if scene is not None:
            try:
                arr, header = contract.decode_array(scene[0])
                self.scene = parse_scene(arr, header)
                new_scene = True
            except (contract.MessageError, ValueError) as exc:
                self.stats["rejected"] += 1
                self._warn_once(f"scene:{exc}", f"rejected scene: {exc}")
        for vid, (payload, rx_ns) in states.items():
            slot = self._slot(vid)
            try:
                slot.state = parse_state(contract.decode_json(payload), vid, self.default_size)
                slot.state_rx_ns = rx_ns
            except (contract.MessageError, ValueError) as exc:
                # Keep the previous good state: it ages into "stale" if no good one follows.
                self.stats["rejected"] += 1
                self._warn_once(f"state:{exc}", f"rejected state of {vid}: {exc}", slot)
        for vid, (payload, rx_ns) in nominals.items():
            slot = self._slot(vid)
            slot.nominal_rx_ns = rx_ns
            try:
                slot.nominal = parse_nominal(contract.decode_json(payload), vid)
                slot.nominal_error = None
            except (contract.MessageError, ValueError) as exc:
                slot.nominal = None
                slot.nominal_error = str(exc)
                self.stats["rejected"] += 1
                self._warn_once(f"nominal:{exc}", f"rejected nominal of {vid}: {exc}", slot)
        return new_scene

    def _apply_mode(self, payload: bytes) -> None:
        try:
            msg = contract.decode_json(payload)
            mode = msg.get("mode")
            if mode not in MODES:
                raise contract.MessageError(f"mode must be one of {MODES}, got {mode!r}")
        except contract.MessageError as exc:
            self.stats["rejected"] += 1
            log.warning("rejected mode switch: %s", exc)
            return
        if mode != self.mode:
            log.info("mode %s -> %s", self.mode, mode)
            self.mode = mode
        self._publish_status()

    # ------------------------------------------------------------------ the revision cycle
    def _publisher(self, slot: Slot) -> Any:
        if slot.publisher is None:
            slot.publisher = self.session.declare_publisher(
                contract.key_revised(slot.vehicle_id), congestion_control=self.command_cc,
                priority=zenoh.Priority.REAL_TIME, express=True)
        return slot.publisher

    def _age_ns(self, stamp_ns: int | None, rx_ns: int, now_ns: int) -> int:
        return now_ns - (stamp_ns if stamp_ns is not None else rx_ns)

    def plan(self, slot: Slot, now_ns: int) -> tuple[Nominal, str | None] | None:
        """Whether and how to answer one vehicle: (nominal, fallback reason or None) or None = no command."""
        if slot.nominal is None and slot.nominal_error is None:
            return None
        if now_ns - slot.nominal_rx_ns > self.stale_ns and (
                slot.nominal is None or self._age_ns(slot.nominal.stamp_ns, slot.nominal_rx_ns, now_ns)
                > self.stale_ns):
            return None  # the planner is silent: the vehicle's watchdog brakes
        ego = slot.state
        if ego is None:
            self._warn_once("unknown", f"nominal for unknown vehicle {slot.vehicle_id} (no state yet): "
                            "skipped", slot)
            return None
        if slot.nominal is None:
            return Nominal(0.0, 0.0, None, None), f"rejected nominal: {slot.nominal_error}"
        if self.mode == "off":
            return slot.nominal, None
        state_age = self._age_ns(ego.stamp_ns, slot.state_rx_ns, now_ns)
        if state_age > self.stale_ns:
            return slot.nominal, f"stale ego state ({state_age / 1e6:.0f} ms > {self.stale_ns / 1e6:.0f} ms)"
        scene = self.scene
        if scene is None:
            return slot.nominal, "stale perception (no scene received)"
        if now_ns - scene.stamp_ns > self.stale_ns:
            return slot.nominal, (f"stale perception ({(now_ns - scene.stamp_ns) / 1e6:.0f} ms > "
                                  f"{self.stale_ns / 1e6:.0f} ms)")
        return slot.nominal, None

    def _request(self, slot: Slot, nominal: Nominal, obstacles: np.ndarray) -> dict[str, Any]:
        ego = slot.state
        assert ego is not None
        try:
            road = self.roads.road_for(ego.x_m, ego.y_m)
        except Exception as exc:  # a map problem must not cost the vehicle its command
            self._warn_once(f"road:{exc}", f"no road for {slot.vehicle_id}: {exc}", slot)
            road = None
        return build_request(ego, nominal, obstacles, road, self.mode)

    def _fallback(self, slot: Slot, request: dict[str, Any], reason: str) -> dict[str, Any]:
        try:
            return fallback_command(request, reason)
        except ValueError as exc:
            # The request the worker built from validated messages was refused: say so, and brake.
            self._warn_once(f"revise:{exc}", f"revise refused the request of {slot.vehicle_id}: {exc}", slot)
            request.pop("limits", None)
            return fallback_command(request, f"invalid request: {exc}")

    def _message(self, slot: Slot, nominal: Nominal, resp: dict[str, Any], solve_us: float) -> dict[str, Any]:
        """The revised command message: the core's response + telemetry + envelope."""
        if resp.get("status") == "fallback":
            self.stats["fallback"] += 1
        scene = self.scene
        slot.seq += 1
        resp.update(mode=self.mode, solve_us=round(solve_us, 1),
                    perception_stamp_ns=scene.stamp_ns if scene is not None else None,
                    scene_seq=scene.seq if scene is not None else None,
                    nominal_seq=slot.nominal.seq if slot.nominal else None,
                    nominal_stamp_ns=slot.nominal.stamp_ns if slot.nominal else None,
                    nominal={"accel_mps2": nominal.accel_mps2, "steer_rad": nominal.steer_rad},
                    worker=self.shard_name)
        return contract.stamp(resp, slot.seq, slot.vehicle_id)

    def cycle(self) -> int:
        """One revision cycle over every vehicle of this shard; returns how many commands went out.

        All vehicles to revise go through one ``revise_many`` call (the core's vectorised batch): at fleet
        sizes the per-call overhead of ``revise`` dominates. ``solve_us`` is then each vehicle's share of
        the batch; fallbacks are timed one by one.
        """
        self._intake()
        t0 = time.perf_counter_ns()
        now_ns = time.time_ns()
        todo: list[tuple[Slot, Nominal, str | None]] = []
        for slot in list(self.slots.values()):
            try:
                planned = self.plan(slot, now_ns)
            except Exception as exc:
                self._warn_once(f"plan:{type(exc).__name__}", f"vehicle {slot.vehicle_id}: {exc!r}", slot)
                continue
            if planned is not None:
                todo.append((slot, *planned))
        # The scene minus each ego, for all egos at once (one distance pass).
        # Also in mode "off": the unrevised baseline still reports its barriers (min_h) for the dashboard.
        revising = [i for i, (_, _, reason) in enumerate(todo) if reason is None]
        obstacles: list[np.ndarray] = [_NO_OBSTACLES] * len(todo)
        fresh = self.scene is not None and now_ns - self.scene.stamp_ns <= self.stale_ns
        if revising and fresh:
            egos = [todo[i][0].state for i in revising]
            for i, obs in zip(revising, obstacles_for_all(egos, self.scene, now_ns=now_ns), strict=True):
                obstacles[i] = obs
        out: list[tuple[Slot, dict[str, Any]]] = []
        batch: list[tuple[Slot, Nominal, Any]] = []
        for (slot, nominal, reason), obs in zip(todo, obstacles, strict=True):
            try:
                request = self._request(slot, nominal, obs)
                if reason is None:
                    try:
                        batch.append((slot, nominal, parse_request(request)))
                        continue
                    except ValueError as exc:
                        self._warn_once(f"revise:{exc}", f"invalid request for {slot.vehicle_id}: {exc}",
                                        slot)
                        reason = f"invalid request: {exc}"
                t1 = time.perf_counter_ns()
                resp = self._fallback(slot, request, reason)
                out.append((slot, self._message(slot, nominal, resp, (time.perf_counter_ns() - t1) / 1e3)))
            except Exception as exc:  # one vehicle's problem never stops the others
                self._warn_once(f"cycle:{type(exc).__name__}", f"vehicle {slot.vehicle_id}: {exc!r}", slot)
        if batch:
            t1 = time.perf_counter_ns()
            try:
                responses = revise_many([inp for _, _, inp in batch])
            except Exception as exc:  # never expected (inputs are parsed): serve one by one
                log.error("revise_many failed (%r); revising one by one", exc)
                responses = []
                for _, _, inp in batch:
                    try:
                        responses.append(revise_parsed(inp))
                    except Exception as exc1:
                        responses.append({"accel_mps2": float(inp.limits.accel_min_mps2),
                                          "steer_rad": 0.0, "status": "fallback",
                                          "reason": f"revision failed: {exc1!r}", "barriers": [],
                                          "road_barriers": [], "min_h": None, "active": []})
            share_us = (time.perf_counter_ns() - t1) / 1e3 / len(batch)
            for (slot, nominal, _), resp in zip(batch, responses, strict=True):
                out.append((slot, self._message(slot, nominal, resp, share_us)))
        sent = 0
        for slot, msg in out:
            try:
                payload = contract.encode_json(msg)
            except ValueError as exc:  # e.g. a NaN in a response: never on the wire
                self._warn_once(f"encode:{exc}", f"vehicle {slot.vehicle_id}: bad response {exc}", slot)
                continue
            self._publisher(slot).put(payload)
            sent += 1
        self.stats["cycles"] += 1
        self.stats["commands"] += sent
        self.stats["last_cycle_us"] = (time.perf_counter_ns() - t0) // 1000
        return sent

    def _publish_status(self) -> None:
        self._last_status = time.monotonic()
        cc = "block" if self.command_cc == zenoh.CongestionControl.BLOCK else "drop"
        msg = contract.stamp({"mode": self.mode, "shard": f"{self.shard[0]}/{self.shard[1]}",
                              "stale_ms": self.stale_ns / 1e6, "vehicles": len(self.slots), "command_cc": cc,
                              **self.stats}, 0)
        with contextlib.suppress(Exception):
            self._status_pub.put(contract.encode_json(msg))

    def run(self, stop: threading.Event) -> None:
        """Cycle on every new scene (or after a period without one). Between scenes the thread wakes every
        few ms to parse states and nominals as they come, so a cycle starts with little left to parse."""
        self._publish_status()
        last_cycle = time.monotonic()
        while not stop.is_set():
            self._wake.wait(_INTAKE_S)
            self._wake.clear()
            if stop.is_set():
                break
            try:
                # Without scenes a cycle still runs every 1.5 periods (so staleness is noticed); not every
                # period, which would add cycles between slightly late scenes.
                if self._intake() or time.monotonic() - last_cycle >= 1.5 * self.period_s:
                    last_cycle = time.monotonic()
                    self.cycle()
            except Exception:
                log.exception("revision cycle failed")
            if time.monotonic() - self._last_status >= 1.0:
                self._publish_status()

    def close(self) -> None:
        entities = [*self._subs, self._token, self._status_pub]
        entities += [s.publisher for s in self.slots.values() if s.publisher is not None]
        for entity in entities:
            with contextlib.suppress(Exception):
                entity.undeclare()


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="revisor worker", description=__doc__.split("\n\n")[0])
    add_connect_flag(p)
    p.add_argument("--mode", choices=MODES, default="full", help="initial revision mode (default full)")
    p.add_argument("--stale-ms", type=float, default=STALE_MS,
                   help=f"perception / ego state older than this gives a stale fallback (ms, default "
                        f"{STALE_MS:g})")
    p.add_argument("--shard", default="0/1", help="i/n: serve the vehicles with crc32(id) %% n == i")
    p.add_argument("--rate-hz", type=float, default=20.0,
                   help="cycle rate when no scene arrives (default 20; scenes trigger cycles themselves)")
    p.add_argument("--command-cc", choices=("drop", "block"), default="drop",
                   help="congestion control of the revised commands (default drop; see the module docstring)")
    p.add_argument("--map", default=None, help="use this local map instead of asking the hub")
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    setup_logging(args.log_level)
    try:
        shard = parse_shard(args.shard)
        if not (args.stale_ms > 0 and args.rate_hz > 0 and math.isfinite(args.stale_ms + args.rate_hz)):
            raise ValueError("--stale-ms and --rate-hz must be positive")
    except ValueError as exc:
        print(f"revisor worker: {exc}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    endpoints = connect_endpoints(args)
    session = open_client_or_report("worker", endpoints)
    if session is None:
        return 1
    worker = None
    try:
        road_map = fetch_map(session, args.map)
        worker = Worker(session, road_map, mode=args.mode, stale_ms=args.stale_ms, shard=shard,
                        rate_hz=args.rate_hz, command_cc=args.command_cc)
        print(f"worker: shard {shard[0]}/{shard[1]} mode={args.mode} stale={args.stale_ms:g} ms "
              f"map={road_map.name}, connected to {' '.join(endpoints)}", flush=True)
        worker.run(stop)
    finally:
        if worker is not None:
            worker.close()
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
