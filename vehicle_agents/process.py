"""`revisor vehicles`: one process running a group of simulated vehicles over Zenoh.

Consumes ``revisor/vehicle/{id}/cmd/revised`` (per own vehicle), ``revisor/scene/obstacles`` (the fused
scene: what the built-in planners see of the vehicles in other processes), ``revisor/control/sim``
(pause / resume / disturb). Produces, per vehicle, ``revisor/vehicle/{id}/state`` (``--state-hz``, default
50) and, for built-in planners, ``revisor/vehicle/{id}/cmd/nominal`` (``--nominal-hz``, default 20); a
liveliness token ``revisor/alive/vehicles/{name}``. Physics at ``--physics-hz`` (default 50).

Batched (the default; ``--per-vehicle-keys`` turns it off): the states of one tick go out as ONE message
on ``revisor/fleet/{name}/state`` and the nominals of one planner cycle as one on
``revisor/fleet/{name}/cmd/nominal`` (:mod:`revisor.batch`: items byte for byte the per-vehicle messages),
and the process also listens on ``revisor/fleet/{name}/cmd/revised``, where a worker answers the vehicles
whose nominals came batched. One zenoh put per tick instead of one per vehicle (~50 us of CPU each).
A vehicle driven by an outside planner keeps its per-vehicle state key (its planner reads it there);
every vehicle keeps listening on its own ``cmd/revised`` key as well.

The fleet is multi-process: the launcher starts one such process per group of up to
``vehicles_per_process`` vehicles of the scenario (``--ids`` picks the group; every process resolves the
same scenario). ``--stats-out FILE`` writes, at exit, per-vehicle counts and latencies of the revised
commands received (end-to-end from the perception frame's stamp, and from the nominal's stamp).
All the behaviour is in :mod:`vehicle_agents.agent`, run for all the process's vehicles at once by
:class:`vehicle_agents.group.AgentGroup`; this module only moves messages and keeps time.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import math
import sys
import threading
import time
from typing import Any

import numpy as np
import zenoh

from revisor import batch, contract
from revisor.errors import InputError
from revisor.fleet_scenarios import DEFAULT_SCENARIO, FleetScenario, list_scenarios, load_scenario
from revisor.messages import Revised, SimControl, decode
from revisor.reject_log import RejectLog
from revisor.transport import (
    add_config_flag,
    add_connect_flag,
    connect_endpoints,
    open_role_session,
    setup_logging,
    stop_on_signals,
)
from vehicle_agents.agent import SUPERSEDED, WATCHDOG_S, VehicleAgent
from vehicle_agents.group import AgentGroup, PlanError
from vehicle_agents.planners import Neighbour

log = logging.getLogger("revisor.vehicles")

SCENE_STALE_S = 0.5  # an older scene is not used by the planners
MAX_SAMPLES = 100_000  # per vehicle and series: 80 min of commands at 20 Hz, ~2.4 MB per vehicle at most
# The loop wakes at a watchdog deadline + this (the agent fires on "older than", strictly), and counts a
# wake-up within WAKE_EARLY_S of the next physics tick as that tick (Event.wait may return a little early).
WATCHDOG_LATE_S = 0.0005
WAKE_EARLY_S = 0.001


class VehicleStats:
    """Counters and latency samples of one vehicle's revised commands (for the benchmark).

    The samples are kept only when someone will read them (``--stats-out``: ``keep_samples``), and even
    then at most ``MAX_SAMPLES`` of each (the newest): a benchmark run may last hours.
    """

    def __init__(self, keep_samples: bool = True) -> None:
        self.received = 0
        self.rejected = 0
        self.superseded = 0  # second answers to one nominal (pool hand-over), dropped by the vehicle's rule
        n = MAX_SAMPLES if keep_samples else 0
        self.e2e_ms: collections.deque[float] = collections.deque(maxlen=n)
        self.nominal_ms: collections.deque[float] = collections.deque(maxlen=n)
        self.watchdog_ticks = 0
        self.first_rx_s: float | None = None
        self.last_rx_s: float | None = None
        self.rx_s: collections.deque[float] = collections.deque(maxlen=n)  # arrival times (monotonic)
        self.applied_from: collections.Counter[str] = collections.Counter()  # accepted commands per "worker"

    def as_dict(self) -> dict[str, Any]:
        return {"received": self.received, "rejected": self.rejected, "superseded": self.superseded,
                "e2e_ms": list(self.e2e_ms), "nominal_to_revised_ms": list(self.nominal_ms),
                "watchdog_ticks": self.watchdog_ticks, "first_rx_s": self.first_rx_s,
                "last_rx_s": self.last_rx_s, "rx_s": [round(t, 4) for t in self.rx_s],
                "applied_from": dict(self.applied_from)}


class FleetProcess:
    """A group of :class:`VehicleAgent` s on one Zenoh session."""

    def __init__(self, session: zenoh.Session, scenario: FleetScenario, ids: list[str], name: str,
                 physics_hz: float = 50.0, state_hz: float = 50.0, nominal_hz: float = 20.0,
                 watchdog_s: float = WATCHDOG_S, stats_warmup_s: float = 0.0,
                 record_samples: bool = True, batched: bool = True) -> None:
        """``record_samples``: keep every revised command's arrival time and latencies (``--stats-out``,
        for the benchmark); off, only the counters are kept, so a long run does not grow (3 floats per
        command: ~6 MB a minute for 50 vehicles). ``batched``: states and nominals as one message per cycle
        on the group's batch keys (``name`` is the group), else one per vehicle on its own keys."""
        if batched and not contract.is_key_chunk(name):
            raise ValueError(f"process name {name!r} must be one key chunk (it names the batch keys)")
        self.session = session
        self.name = name
        self.batched = batched
        self.record_samples = record_samples
        self.scenario = scenario
        self.physics_dt_s = 1.0 / physics_hz
        self.state_period_s = 1.0 / state_hz
        self.nominal_period_s = 1.0 / nominal_hz
        now = time.monotonic()
        self.stats_from_s = now + stats_warmup_s  # samples before this are not counted (start-up)
        self.agents = {vid: VehicleAgent(scenario.vehicle(vid), scenario.road_map, now, watchdog_s=watchdog_s)
                       for vid in ids}
        self.stats = {vid: VehicleStats(record_samples) for vid in ids}
        # All of them stepped, planned and described at once (vehicle_agents.group): same results as one
        # by one, a fraction of the CPU.
        self.group = AgentGroup(list(self.agents.values()))
        self.paused = False
        self._seq = 0
        self._inbox: dict[str, tuple[Revised, float, int]] = {}  # latest per vehicle, arrival s and ns
        self._scene: tuple[bytes, float] | None = None
        self._control: collections.deque[dict[str, Any]] = collections.deque()
        self.rejects = RejectLog(log)
        def publisher(key: str, priority: zenoh.Priority) -> zenoh.Publisher:
            # DROP: newest wins, a dropped sample is superseded within 20-50 ms, and a slow subscriber
            # (dashboard, logger) can never throttle the vehicles (BLOCK would). Not express: a process
            # publishes all its vehicles in one burst, and batching that burst costs ~8 us of CPU per put
            # instead of ~40-65 us (measured on this 2-core box), at a fraction of a millisecond of latency.
            return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                             priority=priority, express=False)

        # Per-vehicle keys: every vehicle unbatched; batched, only those an outside planner drives (it
        # reads its vehicle's state on the vehicle's key; it publishes the nominal itself).
        single = [vid for vid in ids if not batched or self.agents[vid].spec.external]
        self._state_pub = {vid: publisher(contract.key_state(vid), zenoh.Priority.DATA_HIGH)
                           for vid in single}
        self._nominal_pub = {vid: publisher(contract.key_nominal(vid), zenoh.Priority.REAL_TIME)
                             for vid in single if not self.agents[vid].spec.external}
        self._batch_seq = 0
        self._batch_state_pub = self._batch_nominal_pub = None
        if batched:
            self._batch_state_pub = publisher(contract.key_batch_states(name), zenoh.Priority.DATA_HIGH)
            self._batch_nominal_pub = publisher(contract.key_batch_nominals(name), zenoh.Priority.REAL_TIME)
        self._subs = [session.declare_subscriber(contract.key_revised(vid), self._revised_cb(vid))
                      for vid in ids]
        if batched:
            self._subs.append(session.declare_subscriber(contract.key_batch_revised(name), self._on_batch))
        self._subs.append(session.declare_subscriber(contract.key_scene(), self._on_scene))
        self._subs.append(session.declare_subscriber(contract.key_sim_control(), self._on_control))
        self._token = session.liveliness().declare_token(contract.key_alive("vehicles", name))
        # One token per vehicle (revisor/alive/vehicle/{id}): a state of any other id is reported as invented.
        self._vehicle_tokens = [session.liveliness().declare_token(contract.key_alive("vehicle", vid))
                                for vid in ids]

    # ------------------------------------------------------------------ callbacks (zenoh threads: short)
    def _revised_cb(self, vid: str):
        def on_revised(sample: zenoh.Sample) -> None:
            self._on_revised(vid, sample.payload.to_bytes(), time.monotonic(), time.time_ns())

        return on_revised

    def _on_batch(self, sample: zenoh.Sample) -> None:
        """A worker's batch for this group: each item as if it had come on its vehicle's own key."""
        rx_ns = time.time_ns()
        rx_s = time.monotonic()
        try:  # (one typed decode of the whole batch; item by item only if an item is bad)
            items, bad = batch.decode_items(sample.payload.to_bytes(), Revised)
        except InputError as exc:
            self._warn("revised batch", f"rejected revised batch: {exc}")
            return
        for vid, reason in bad:
            self._warn("revised batch item", f"rejected revised batch item {vid!r}: {reason}")
        for vid, msg in items:
            if vid in self.agents:  # (another process of the same name's vehicle: not ours)
                self._on_decoded(vid, msg, rx_s, rx_ns)

    def _on_revised(self, vid: str, payload: bytes, rx_s: float, rx_ns: int) -> None:
        try:
            # Typed and bounded at the edge: a 401-digit number or deep nesting is a rejection, not a
            # crash of the vehicle process (and of its watchdog with it).
            msg: Revised | InputError = decode(payload, Revised)
        except InputError as exc:
            msg = exc
        self._on_decoded(vid, msg, rx_s, rx_ns)

    def _on_decoded(self, vid: str, msg: Revised | InputError, rx_s: float, rx_ns: int) -> None:
        stats = self.stats[vid]
        if isinstance(msg, InputError):
            stats.rejected += 1
            self._warn(vid, f"{vid}: rejected revised command: {msg}")
            return
        self._inbox[vid] = (msg, rx_s, rx_ns)
        if rx_s < self.stats_from_s:
            return
        stats.received += 1
        stats.first_rx_s = stats.first_rx_s or rx_s
        stats.last_rx_s = rx_s
        if not self.record_samples:
            return
        stats.rx_s.append(rx_s)
        frame_ns = msg.perception_stamp_ns  # the camera frame the worker used
        if frame_ns is not None:
            stats.e2e_ms.append((rx_ns - frame_ns) * 1e-6)
        nominal_ns = msg.nominal_stamp_ns
        if nominal_ns is not None:
            stats.nominal_ms.append((rx_ns - nominal_ns) * 1e-6)

    def _on_scene(self, sample: zenoh.Sample) -> None:
        self._scene = (sample.payload.to_bytes(), time.monotonic())

    def _on_control(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), SimControl)
        except InputError as exc:
            self._warn("sim control", f"rejected sim control message: {exc}")
            return
        if len(self._control) < 64:  # applied every physics tick; a flood beyond that is dropped
            self._control.append(msg)

    def _warn(self, key: str, text: str) -> None:
        """Once per cause, rate-limited (:class:`RejectLog`): a flood of bad input must not flood the log."""
        self.rejects.reject(key, text)

    # ------------------------------------------------------------------ main loop pieces
    def _apply_control(self, now_s: float) -> None:
        while self._control:
            msg = self._control.popleft()
            if msg.command == "pause":
                self.paused = True
            elif msg.command == "resume":
                self.paused = False
            else:  # "disturb" (the decoder admits nothing else, and checked vehicle and kind)
                if msg.vehicle not in self.agents:
                    continue  # another process's vehicle (or unknown): not ours to answer
                reason = self.agents[msg.vehicle].disturb(str(msg.kind), now_s)
                if reason:
                    log.warning("disturb rejected: %s", reason)
                else:
                    log.info("disturbance %s on %s", msg.kind, msg.vehicle)

    def _take_revised(self) -> None:
        for vid in list(self._inbox):
            msg, rx_s, rx_ns = self._inbox.pop(vid)
            # Judged as of its arrival (in the callback), not of this tick up to 20 ms later: its age "on
            # arrival", and the watchdog counting from the arrival (else it fired up to a tick late).
            reason = self.agents[vid].on_revised(msg, rx_s, rx_ns)
            if not reason:
                self.stats[vid].applied_from[str(msg.worker)] += 1
            elif reason.startswith(SUPERSEDED):
                self.stats[vid].superseded += 1  # expected during a worker hand-over: no warning
            else:
                self.stats[vid].rejected += 1
                self._warn(vid, f"{vid}: rejected revised command: {reason}")

    def _scene_rows(self, now_s: float) -> tuple[np.ndarray, list[str]]:
        """Fresh fused obstacles as (M, 8) rows + labels, minus this process's own vehicles."""
        scene = self._scene
        if scene is None or now_s - scene[1] > SCENE_STALE_S:
            return np.zeros((0, 8)), []
        try:
            arr, header = contract.decode_array(scene[0])
            labels = header.get("labels") or [""] * len(arr)
            if not isinstance(labels, list):
                raise InputError(f"scene labels must be a list, got {type(labels).__name__}")
            if arr.ndim != 2 or arr.shape[1] < 7 or len(labels) != len(arr) or not np.isfinite(arr).all():
                raise InputError(f"scene rows of shape {arr.shape} with {len(labels)} labels")
        except InputError as exc:
            self._warn("scene", f"ignoring malformed scene: {exc}")
            self._scene = None
            return np.zeros((0, 8)), []
        keep = np.array([not (isinstance(lb, str) and lb in self.agents) for lb in labels], dtype=bool)
        # The hub's rows are track ids: an own vehicle is the row centred on its body or on its load/door.
        if keep.any():
            keep &= ~self.group.own_rows(arr[:, 0], arr[:, 1])
        idx = np.flatnonzero(keep)
        return arr[idx], [labels[i] for i in idx.tolist()]

    def _candidates(self, now_s: float) -> np.ndarray:
        """All vehicles a planner may see, one (K, 7) array per cycle: this process's own vehicles
        (exact) then the fresh fused scene minus them. Columns x, y, length, width, yaw, speed, own-index
        (-1 for scene rows), so each planner's filter is a few numpy operations."""
        rows, _ = self._scene_rows(now_s)
        own = self.group.own_candidates()
        if not len(rows):
            return own
        scene = np.column_stack([rows[:, :5], np.hypot(rows[:, 5], rows[:, 6]), np.full(len(rows), -1.0)])
        return np.vstack([own, scene])

    @staticmethod
    def _neighbours(agent: VehicleAgent, index: int, cand: np.ndarray) -> list[Neighbour]:
        """Vehicles the planner may follow: within its radius and not behind it (the leader search
        projects each candidate on the lane, the planner's main cost)."""
        r = agent.neighbour_radius_m()
        x, y = agent.state.x_m, agent.state.y_m
        c, s = math.cos(agent.state.yaw_rad), math.sin(agent.state.yaw_rad)
        dx, dy = cand[:, 0] - x, cand[:, 1] - y
        near = ((np.abs(dx) < r) & (np.abs(dy) < r) & (dx * c + dy * s > -agent.params.length_m)
                & (cand[:, 6] != index))
        return [Neighbour(float(row[0]), float(row[1]), float(row[4]), float(row[5]), float(row[2]),
                          float(row[3])) for row in cand[near]]

    def _publish_nominal(self, now_s: float) -> None:
        cand = self._candidates(now_s)
        items: dict[str, bytes] = {}
        agents = list(self.agents.values())
        nominals = self.group.nominals(now_s, cand, lambda i: self._neighbours(agents[i], i, cand))
        for (vid, agent), cmd in zip(self.agents.items(), nominals, strict=True):
            if agent.spec.external:
                continue
            if isinstance(cmd, PlanError):  # never let one bad input stop the fleet
                self._warn(f"plan-{vid}", f"{vid}: planner failed ({cmd.__cause__}); no nominal this cycle")
                continue
            if cmd is None:
                continue
            if not agent.spec.revised:
                continue  # an unrevised disturber applies its nominal itself; nobody revises it
            msg = {"accel_mps2": cmd[0], "steer_rad": cmd[1], "planner": agent.spec.planner.kind,
                   "disturbance": agent.disturbance.kind if agent.disturbance else None}
            self._seq += 1
            payload = contract.encode_json(contract.stamp(msg, self._seq, vid))
            pub = self._nominal_pub.get(vid)
            if pub is not None:
                pub.put(payload)
            else:
                items[vid] = payload
        self._put_batch(self._batch_nominal_pub, items)

    def _publish_states(self) -> None:
        items: dict[str, bytes] = {}
        rows = self.group.states.tolist()  # (Python floats: msgspec's fast path)
        for (vid, agent), row in zip(self.agents.items(), rows, strict=True):
            self._seq += 1
            msg = agent.state_message_of(*row, paused=self.paused)
            payload = contract.encode_json(contract.stamp(msg, self._seq, vid))
            pub = self._state_pub.get(vid)
            if pub is not None:
                pub.put(payload)
            else:
                items[vid] = payload
        self._put_batch(self._batch_state_pub, items)

    def _put_batch(self, pub: Any, items: dict[str, bytes]) -> None:
        if pub is None or not items:
            return
        self._batch_seq += 1
        for payload in batch.encode(items, self._batch_seq):
            pub.put(payload)

    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        t0 = last = time.monotonic()
        next_tick = t0
        next_state = t0
        next_nominal = t0
        while not stop.is_set():
            now = time.monotonic()
            if duration_s is not None and now - t0 >= duration_s:
                break
            self._apply_control(now)
            self._take_revised()
            if now >= next_nominal:
                self._publish_nominal(now)
                next_nominal += self.nominal_period_s
                if next_nominal < now:  # fell behind (overloaded): skip, do not burst
                    next_nominal = now + self.nominal_period_s
            dt = min(now - last, 3.0 * self.physics_dt_s)  # a stall must not teleport the vehicles
            last = now
            fired = False
            was = [agent.watchdog for agent in self.agents.values()]
            self.group.step(now, dt, self.paused)  # every agent's command (and watchdog) its own
            for (vid, agent), before in zip(self.agents.items(), was, strict=True):
                if agent.watchdog:
                    self.stats[vid].watchdog_ticks += 1
                    fired |= not before
            if now >= next_state or fired:  # a watchdog that fired is said at once, not a period later
                self._publish_states()
            if now >= next_state:
                next_state += self.state_period_s
                if next_state < now:
                    next_state = now + self.state_period_s
            if now >= next_tick - WAKE_EARLY_S:  # (not when woken early for a watchdog's deadline)
                next_tick += self.physics_dt_s
            # Sleep to the next physics tick, or to the earliest watchdog deadline if that comes first: a
            # watchdog fires at its deadline (+ WATCHDOG_LATE_S), not on the next 20 ms tick after it.
            deadline = min((a.watchdog_deadline_s() for a in self.agents.values()), default=math.inf)
            delay = min(next_tick, deadline + WATCHDOG_LATE_S) - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            elif time.monotonic() > next_tick:
                next_tick = time.monotonic()

    def close(self) -> None:
        for entity in [*self._subs, self._token, *self._vehicle_tokens, *self._state_pub.values(),
                       *self._nominal_pub.values(), self._batch_state_pub, self._batch_nominal_pub]:
            if entity is None:
                continue
            try:
                entity.undeclare()
            except Exception as exc:  # closing must go on whatever one entity says
                log.debug("undeclare failed: %s", exc)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="revisor vehicles", description=__doc__.split("\n\n")[0])
    add_connect_flag(p)
    add_config_flag(p)
    p.add_argument("--scenario", default=DEFAULT_SCENARIO,
                   help=f"fleet scenario ({', '.join(list_scenarios())})")
    p.add_argument("--vehicles", type=int, default=None, help="fleet size N (as given to `revisor up`)")
    p.add_argument("--external", action="append", default=[], metavar="ID",
                   help="vehicle driven by an outside planner (repeatable, as given to `revisor up`)")
    p.add_argument("--ids", default="", help="comma-separated vehicle ids to run here (default: all)")
    p.add_argument("--name", default="", help="name of this process's liveliness token (default: first id)")
    p.add_argument("--physics-hz", type=float, default=50.0)
    p.add_argument("--state-hz", type=float, default=50.0)
    p.add_argument("--nominal-hz", type=float, default=20.0)
    p.add_argument("--watchdog-ms", type=float, default=WATCHDOG_S * 1e3,
                   help="brake to a stop when no revised command arrived for this long (default 200)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--seed", type=int, default=0, help="accepted for symmetry with `revisor up` (unused)")
    p.add_argument("--stats-out", default="", help="write per-vehicle revised-command statistics (JSON)")
    p.add_argument("--per-vehicle-keys", action="store_true",
                   help="publish each vehicle's state and nominal on its own key (no batches; e.g. under "
                        "`revisor up --secure`, whose access control is per vehicle key)")
    p.add_argument("--stats-warmup", type=float, default=0.0, help="do not count the first S seconds")
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    setup_logging(args.log_level)
    try:
        scenario = load_scenario(args.scenario, args.vehicles, args.external)
    except InputError as exc:
        print(f"revisor vehicles: {exc}", file=sys.stderr)
        return 2
    ids = [i for i in args.ids.split(",") if i] or [v.id for v in scenario.vehicles]
    unknown = [i for i in ids if i not in {v.id for v in scenario.vehicles}]
    if unknown:
        print(f"revisor vehicles: unknown vehicle ids {unknown} in scenario {scenario.name}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    endpoints = connect_endpoints(args)
    session = open_role_session("vehicles", args)
    if session is None:
        return 1
    fleet = FleetProcess(session, scenario, ids, args.name or f"grp-{ids[0]}", args.physics_hz, args.state_hz,
                         args.nominal_hz, args.watchdog_ms * 1e-3, args.stats_warmup,
                         record_samples=bool(args.stats_out), batched=not args.per_vehicle_keys)
    print(f"vehicles: running {','.join(ids)} ({scenario.name}) via {' '.join(endpoints)}", flush=True)
    try:
        fleet.run(stop, args.duration)
    finally:
        fleet.close()
        session.close()
        if args.stats_out:
            with open(args.stats_out, "w") as f:
                json.dump({vid: s.as_dict() for vid, s in fleet.stats.items()}, f)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
