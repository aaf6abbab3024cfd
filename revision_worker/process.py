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

Layout: the whole policy above (slots, staleness, fallbacks, request building, the batch, the telemetry)
is the pure :class:`revision_worker.cycle.WorkerCycle` (no Zenoh, ``now_ns`` passed in); this module only
subscribes, decodes the bytes into ``EgoState``/``Nominal``/``SceneArrays`` (``revision_worker.requests``),
calls the cycle, adds the envelope (``revisor.contract.stamp``), publishes and reports its status.

The pool (:mod:`revision_worker.pool`): any number of workers started alike form one pool; each vehicle
is answered by exactly one live worker (rendezvous hashing over the live workers' names, ``--name``,
default ``w<pid>``). Each worker declares the liveliness token ``revisor/alive/worker/{name}`` and puts a
heartbeat on ``revisor/status/worker/heartbeat/{name}`` every 40 ms from its cycle loop; it watches the
others' tokens (a killed worker's vanishes within milliseconds) and heartbeats (a frozen one misses them:
out after ``--pool-timeout-ms``, 120 ms), so a dead or frozen worker's vehicles are answered by the others
from their next cycle on. A worker joins (token, heartbeats, commands) only once it holds a fresh scene (or
after ``--warmup-ms`` without any), so its first commands are real revisions; the worker it takes vehicles
from keeps answering them for 500 ms (make-before-break; the vehicle keeps the first answer to each
nominal). A worker whose own loop stood still longer than the pool timeout (it was frozen) leaves the
pool, drops the batch it was computing, and rejoins on the next fresh scene: what it held is stale (a
worker alone in its pool carries on: nobody took its vehicles over, and stale inputs give fallbacks).
Before its first join a worker rehearses one cycle over the whole fleet (answers discarded), so its first
real answers are not slowed by cold code paths.
States and nominals of the vehicles another worker serves are kept as raw bytes (parsed only if they
become this worker's), so a pool of n workers does not parse the whole fleet n times.

Batches (:mod:`revisor.batch`): a vehicle process sends the states and the nominals of one cycle of all
its vehicles as one message on ``revisor/fleet/{group}/state`` and ``.../cmd/nominal``; the worker takes
each item exactly as if it had come on the vehicle's own key (same decoder, same per-vehicle rejection
with a logged reason: one bad item costs only its own vehicle), and answers every vehicle whose newest
nominal came in group G's batch with one message per cycle on ``revisor/fleet/{G}/cmd/revised``; a
vehicle whose nominal came on its own key (an outside planner, a single vehicle) is answered on its own
``cmd/revised`` key as before. A malformed batch envelope is rejected whole, logged (rate-limited).

Static sharding remains: ``--shard i/n`` restricts this worker to the vehicles whose crc32(id) % n == i
(the pool then runs among the workers of that shard).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import sys
import threading
import time
from typing import Any

import zenoh

from revision_worker.coverage import CameraFields
from revision_worker.cycle import FORGET_NS, MAX_SLOTS, STALE_MS, WorkerCycle
from revision_worker.pool import HANDOFF_S, HEARTBEAT_S, TIMEOUT_S, WorkerPool
from revision_worker.requests import RoadWindows, parse_nominal, parse_scene, parse_state
from revisor import batch, contract
from revisor.contract import MODES
from revisor.errors import InputError
from revisor.map_client import fetch_map
from revisor.maps import RoadMap
from revisor.messages import ModeCommand, decode
from revisor.reject_log import RejectLog
from revisor.transport import (
    add_config_flag,
    add_connect_flag,
    connect_endpoints,
    open_role_session,
    setup_logging,
    stop_on_signals,
)

__all__ = ["STALE_MS", "Worker", "main", "parse_shard"]

log = logging.getLogger("revisor.worker")

_INTAKE_S = 0.005  # between scenes, parse incoming states and nominals this often
# Batches waiting for the next intake (every 5 ms: a few per vehicle process); beyond this a flood is
# refused (logged), never queued without bound.
MAX_PENDING_BATCHES = 256
WARMUP_S = 1.0  # join the pool without a fresh scene after this long (a fleet without perception)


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


def _limits_of(road_map: RoadMap) -> dict[str, float]:
    v = road_map.vehicle
    return {"accel_min_mps2": v.accel_min_mps2, "accel_max_mps2": v.accel_max_mps2,
            "steer_max_rad": v.steer_max_rad}


class Worker:
    """The revision worker on a Zenoh session; ``run(stop)`` is the cycle loop, ``close()`` undeclares.

    The policy is ``self.core`` (a :class:`revision_worker.cycle.WorkerCycle`); this class subscribes,
    decodes, stamps the envelope and publishes.
    """

    def __init__(self, session: zenoh.Session, road_map: RoadMap, *, mode: str = "full",
                 stale_ms: float = STALE_MS, shard: tuple[int, int] = (0, 1), rate_hz: float = 20.0,
                 command_cc: str = "drop", name: str | None = None, pool_timeout_s: float = TIMEOUT_S,
                 handoff_s: float = HANDOFF_S, warmup_s: float = WARMUP_S) -> None:
        if command_cc not in ("drop", "block"):
            raise ValueError(f"command_cc must be 'drop' or 'block', got {command_cc!r}")
        self.shard = shard
        self.rejects = RejectLog(log)  # once per cause, rate-limited: a fuzzer cannot flood the log
        self._shard_text = f"{shard[0]}/{shard[1]}"
        self.name = name or f"w{os.getpid()}"
        if any(c in self.name for c in "/*$#?") or not self.name.isprintable():
            raise ValueError(f"worker name {self.name!r} must be one key chunk")
        self.pool = WorkerPool(self.name, timeout_s=pool_timeout_s, handoff_s=handoff_s)
        self.core = WorkerCycle(RoadWindows(road_map), mode=mode, stale_ms=stale_ms, shard=shard,
                                name=self.name, warn=self.rejects.warn,
                                cameras=CameraFields(road_map.cameras),
                                default_limits=_limits_of(road_map))
        self.core.serving = set()  # nothing until this worker has joined the pool
        self.session = session
        self.command_cc = (zenoh.CongestionControl.BLOCK if command_cc == "block"
                           else zenoh.CongestionControl.DROP)
        self.period_s = 1.0 / rate_hz
        self._publishers: dict[str, Any] = {}
        self._seq: dict[str, int] = {}
        self._warned: set[tuple[str, str]] = set()
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._new_states: dict[str, tuple[bytes, int]] = {}
        self._new_nominals: dict[str, tuple[bytes, int]] = {}
        self._new_scene: tuple[bytes, int] | None = None
        self._new_batches: list[tuple[str, str, bytes, int]] = []  # (kind, group, payload, arrival ns)
        # Where each vehicle's newest nominal came from: its group's batch (answered in that group's batch)
        # or, absent, its own key (answered on its own key).
        self._route: dict[str, str] = {}
        self._batch_publishers: dict[str, Any] = {}
        self._batch_seq = 0
        self._new_mode: bytes | None = None
        # Every vehicle of this shard heard of -> when last (ns): forgotten after FORGET_NS of silence and
        # beyond MAX_SLOTS (the least recently heard), as the core forgets its slots, so ids a fuzzer
        # invents do not grow the worker (nor the pool's hashing of them every cycle) without bound.
        self._known: dict[str, int] = {}
        self._next_forget_s = -math.inf
        self._parked_states: dict[str, tuple[bytes, int]] = {}  # raw, of vehicles another worker serves
        self._parked_nominals: dict[str, tuple[bytes, int]] = {}
        self._serving: set[str] = set()
        self.joined = False
        self._warmup_s = warmup_s
        self._gate_s = time.monotonic()  # (re)start: a scene received after this lets the worker join
        self._fresh_scene_s = -math.inf  # when the last scene with a fresh stamp arrived
        self._last_hb_s = -math.inf
        self._hb_seq = 0
        self._ignore_hb_until: dict[str, float] = {}  # a heartbeat overtaking its worker's token loss
        self.rejoins = 0
        self._cycles_joined = 0  # cycles run since joining (in the heartbeat: peers count it once >= 1)
        self._status_pub = session.declare_publisher(contract.key_worker_status(),
                                                     congestion_control=zenoh.CongestionControl.DROP,
                                                     priority=zenoh.Priority.DATA_LOW)
        self._subs = [
            session.declare_subscriber(contract.ALL_STATES, self._on_state),
            session.declare_subscriber(contract.ALL_NOMINAL, self._on_nominal),
            session.declare_subscriber(contract.ALL_BATCH_STATES, self._on_batch("state")),
            session.declare_subscriber(contract.ALL_BATCH_NOMINAL, self._on_batch("nominal")),
            session.declare_subscriber(contract.key_scene(), self._on_scene),
            session.declare_subscriber(contract.key_worker_mode(), self._on_mode),
        ]
        self._hb_pub = session.declare_publisher(contract.key_worker_heartbeat(self.name),
                                                 congestion_control=zenoh.CongestionControl.DROP,
                                                 priority=zenoh.Priority.REAL_TIME, express=True)
        self._subs.append(session.declare_subscriber(contract.ALL_WORKER_HEARTBEATS, self._on_heartbeat))
        self._subs.append(session.liveliness().declare_subscriber(contract.ALL_WORKERS_ALIVE, self._on_alive,
                                                                   history=True))
        self._token: Any = None  # declared on joining the pool
        self._last_status = 0.0

    @property
    def mode(self) -> str:
        return self.core.mode

    @property
    def stats(self) -> dict[str, int]:
        return self.core.stats

    # ------------------------------------------------------------------ callbacks: store the newest bytes
    def _mine(self, key: str) -> str | None:
        try:
            vid = contract.vehicle_id_of(key)
        except ValueError:
            return None
        return vid if self.core.mine(vid) else None

    def _on_state(self, sample: zenoh.Sample) -> None:
        vid = self._mine(str(sample.key_expr))
        if vid is not None:
            payload = sample.payload.to_bytes()
            rx_ns = time.time_ns()
            with self._lock:
                self._new_states[vid] = (payload, rx_ns)
                self._known[vid] = rx_ns

    def _on_nominal(self, sample: zenoh.Sample) -> None:
        vid = self._mine(str(sample.key_expr))
        if vid is not None:
            payload = sample.payload.to_bytes()
            rx_ns = time.time_ns()
            with self._lock:
                self._new_nominals[vid] = (payload, rx_ns)
                self._known[vid] = rx_ns

    def _on_batch(self, kind: str):
        def on_batch(sample: zenoh.Sample) -> None:
            try:
                group = contract.group_of(str(sample.key_expr))
            except ValueError:
                return
            payload = sample.payload.to_bytes()
            with self._lock:
                full = len(self._new_batches) >= MAX_PENDING_BATCHES
                if not full:
                    self._new_batches.append((kind, group, payload, time.time_ns()))
            if full:
                self.rejects.reject(f"batch {kind}", f"more than {MAX_PENDING_BATCHES} batches waiting: "
                                    f"dropped one of group {group!r}")
        return on_batch

    def _on_heartbeat(self, sample: zenoh.Sample) -> None:
        # Judged by arrival on this clock, not by the stamp inside: another host's clock cannot fake it.
        peer = str(sample.key_expr).rsplit("/", 1)[-1]
        now_s = time.monotonic()
        try:
            beat = contract.decode_json(sample.payload.to_bytes())
        except InputError:
            return
        if beat.get("shard") != self._shard_text:
            return  # a worker of another static shard: not in this pool
        cycles = beat.get("cycles")
        if not isinstance(cycles, int) or cycles < 1:
            # Joined but not one cycle done yet: its vehicles stay with their old owners until it has
            # answered (a joiner slow to its first cycle left 480 ms without a command on a loaded box).
            return
        with self._lock:
            if now_s >= self._ignore_hb_until.get(peer, -math.inf):
                self.pool.heard(peer, now_s)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        peer = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.DELETE and peer != self.name:
            with self._lock:
                self.pool.lost(peer)
                # Heartbeats travel on another priority than the token's withdrawal: one sent just before
                # the death may arrive just after it. A worker that is really back beats again anyway.
                self._ignore_hb_until[peer] = time.monotonic() + 2 * HEARTBEAT_S
            log.info("pool: worker %s left (token withdrawn)", peer)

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

    # ------------------------------------------------------------------ intake (cycle thread): decode
    def _intake(self) -> bool:
        """Decode what arrived since the last intake into the core; True if a new good scene came in."""
        new_scene = False
        with self._lock:
            states, self._new_states = self._new_states, {}
            nominals, self._new_nominals = self._new_nominals, {}
            scene, self._new_scene = self._new_scene, None
            mode, self._new_mode = self._new_mode, None
            batches, self._new_batches = self._new_batches, []
        core = self.core
        if self._route:
            for vid in nominals:
                self._route.pop(vid, None)  # came on its own key: answered on its own key
        if batches:
            self._unbatch(batches, states, nominals)
        if mode is not None:
            self._apply_mode(mode)
        if scene is not None:
            payload, rx_ns = scene
            try:
                arr, header = contract.decode_array(payload)
                parsed = parse_scene(arr, header)
                core.set_scene(parsed, rx_ns)
                new_scene = True
                if abs(time.time_ns() - parsed.stamp_ns) <= core.stale_ns:
                    self._fresh_scene_s = time.monotonic()
            except (InputError, ValueError) as exc:
                core.set_scene(None, rx_ns, str(exc))
        serving = self._serving
        for vid in [v for v in states if v not in serving]:
            self._parked_states[vid] = states.pop(vid)
        for vid in [v for v in nominals if v not in serving]:
            self._parked_nominals[vid] = nominals.pop(vid)
        self._parse(states, nominals)
        return new_scene

    def _unbatch(self, batches: list[tuple[str, str, bytes, int]], states: dict[str, tuple[bytes, int]],
                 nominals: dict[str, tuple[bytes, int]]) -> None:
        """The items of this shard's vehicles into ``states`` / ``nominals`` (the newest per vehicle wins,
        whichever way it came); a nominal's group is remembered as where to answer. A bad envelope or a
        bad id is logged and counted here; a bad item's *message* is rejected later, by its vehicle's
        parse, like any per-vehicle message."""
        heard: dict[str, int] = {}
        for kind, group, payload, rx_ns in batches:
            try:
                items, bad = batch.split(payload)
            except InputError as exc:
                self.core.stats["rejected"] += 1
                self.rejects.reject(f"batch {kind} of {group}", str(exc))
                continue
            for vid, reason in bad:
                self.core.stats["rejected"] += 1
                self.rejects.reject(f"batch {kind} item", f"group {group}: item {vid!r}: {reason}")
            into = states if kind == "state" else nominals
            for vid, item in items:
                if not self.core.mine(vid):
                    continue
                old = into.get(vid)
                if old is not None and old[1] > rx_ns:
                    continue
                into[vid] = (item, rx_ns)
                heard[vid] = max(rx_ns, heard.get(vid, 0))
                if kind == "nominal":
                    self._route[vid] = group
        if heard:
            with self._lock:
                known = self._known
                for vid, rx_ns in heard.items():
                    known[vid] = max(rx_ns, known.get(vid, 0))

    def _parse(self, states: dict[str, tuple[bytes, int]], nominals: dict[str, tuple[bytes, int]]) -> None:
        core = self.core
        for vid, (payload, rx_ns) in states.items():
            try:
                state = parse_state(payload, vid)  # the one typed decoder (revisor.messages.State)
            except InputError as exc:
                core.set_state(vid, None, rx_ns, str(exc))
            else:
                core.set_state(vid, state, rx_ns)
        for vid, (payload, rx_ns) in nominals.items():
            try:
                nominal = parse_nominal(payload, vid)
            except InputError as exc:
                core.set_nominal(vid, None, rx_ns, str(exc))
            else:
                core.set_nominal(vid, nominal, rx_ns)

    # ------------------------------------------------------------------ the pool
    def _update_serving(self, now_s: float) -> None:
        """Which vehicles this worker answers now; newly taken ones get their parked messages parsed."""
        if now_s >= self._next_forget_s or len(self._known) > MAX_SLOTS:
            self._forget_silent(time.time_ns())
            self._next_forget_s = now_s + 1.0
        if not self.joined:
            serving: set[str] = set()
        else:
            with self._lock:
                known = sorted(self._known)
                serving = self.pool.serves(known, now_s)
        taken = serving - self._serving
        if taken:
            states = {v: self._parked_states.pop(v) for v in taken if v in self._parked_states}
            nominals = {v: self._parked_nominals.pop(v) for v in taken if v in self._parked_nominals}
            self._parse(states, nominals)
        self._serving = serving
        self.core.serving = serving

    def _forget_silent(self, now_ns: int) -> list[str]:
        """Forget the vehicles not heard of for ``FORGET_NS`` and, beyond ``MAX_SLOTS``, the least recently
        heard (their parked messages and sequence numbers with them); returns their ids."""
        with self._lock:
            known = self._known
            gone = [vid for vid, rx_ns in known.items() if now_ns - rx_ns > FORGET_NS]
            for vid in gone:
                del known[vid]
            if len(known) > MAX_SLOTS:
                oldest = sorted(known, key=known.__getitem__)[:len(known) - MAX_SLOTS]
                for vid in oldest:
                    del known[vid]
                gone += oldest
        for table in (self._parked_states, self._parked_nominals):
            for vid in [v for v in table if v not in known]:
                del table[vid]
        if len(self._seq) > len(known):
            live = set(self.core.vehicle_ids())
            for vid in [v for v in self._seq if v not in known and v not in live]:
                del self._seq[vid]
        return gone

    def _maybe_join(self, now_s: float) -> None:
        if self.joined:
            return
        if self._fresh_scene_s < self._gate_s and now_s - self._gate_s < self._warmup_s:
            return
        if self._token is None:  # the first join: rehearse, then announce
            self._rehearse()
            self._token = self.session.liveliness().declare_token(contract.key_alive("worker", self.name))
        self.joined = True
        self._cycles_joined = 0
        self._heartbeat(now_s)
        with self._lock:
            live = self.pool.live(now_s)
        log.info("pool: %s joined (live workers: %s)", self.name, ", ".join(live))

    def _rehearse(self) -> None:
        """One cycle over every vehicle heard of, its answers thrown away: the first real cycle after
        joining must not be the first cycle this process runs (cold code paths made a joiner's first
        answers late on a loaded box: 250 ms without a command around a join)."""
        self._parse(dict(self._parked_states), dict(self._parked_nominals))  # the parked copies stay
        core, saved = self.core, dict(self.core.stats)
        core.serving = None
        try:
            core.step(time.time_ns())
        except Exception:
            log.exception("rehearsal cycle failed")
        finally:
            core.serving = set()
            core.stats.update(saved)

    def _has_peers(self) -> bool:
        return len(self.pool.last_live) > 1

    def _leave_after_freeze(self, now_s: float, stood_s: float) -> None:
        """This worker stood still (SIGSTOP, a stall) past the pool timeout: the others have taken its
        vehicles and everything it holds is old. Stop answering and rejoin on the next fresh scene."""
        self.rejoins += 1
        self.joined = False
        self._gate_s = now_s
        with self._lock:
            self.pool.resumed(now_s)
        self._update_serving(now_s)
        log.warning("pool: %s stood still for %.0f ms (> %.0f ms): left the pool, rejoining on a fresh scene",
                    self.name, stood_s * 1e3, self.pool.timeout_s * 1e3)

    def _heartbeat(self, now_s: float) -> None:
        self._last_hb_s = now_s
        self._hb_seq += 1
        with contextlib.suppress(Exception):
            self._hb_pub.put(contract.encode_json(contract.stamp(
                {"worker": self.name, "shard": self._shard_text, "serving": len(self._serving),
                 "cycles": self._cycles_joined},
                self._hb_seq)))

    def _apply_mode(self, payload: bytes) -> None:
        try:
            mode = decode(payload, ModeCommand).mode
        except InputError as exc:
            self.core.stats["rejected"] += 1
            self.rejects.reject("mode switch", str(exc))
            return
        if mode != self.core.mode:
            log.info("mode %s -> %s", self.core.mode, mode)
            self.core.set_mode(mode)
        self._publish_status()

    # ------------------------------------------------------------------ the revision cycle
    def _publisher(self, vid: str) -> Any:
        pub = self._publishers.get(vid)
        if pub is None:
            pub = self._publishers[vid] = self.session.declare_publisher(
                contract.key_revised(vid), congestion_control=self.command_cc,
                priority=zenoh.Priority.REAL_TIME, express=True)
        return pub

    def _batch_publisher(self, group: str) -> Any:
        pub = self._batch_publishers.get(group)
        if pub is None:
            pub = self._batch_publishers[group] = self.session.declare_publisher(
                contract.key_batch_revised(group), congestion_control=self.command_cc,
                priority=zenoh.Priority.REAL_TIME, express=True)
        return pub

    def _forget_routes(self) -> None:
        """Routes and batch publishers of vehicles neither served nor parked any more (bounded memory)."""
        live = set(self.core.vehicle_ids()) | set(self._parked_nominals)
        for vid in [v for v in self._route if v not in live]:
            del self._route[vid]
        groups = set(self._route.values())
        for group in [g for g in self._batch_publishers if g not in groups]:
            with contextlib.suppress(Exception):
                self._batch_publishers.pop(group).undeclare()

    def cycle(self) -> int:
        """Decode what arrived, run one core cycle, stamp and publish; returns how many commands went out."""
        start_s = time.monotonic()
        self._update_serving(start_s)
        self._intake()
        t0 = time.perf_counter_ns()
        out = self.core.step(time.time_ns())
        if len(self._publishers) > len(self.core.vehicle_ids()):  # vehicles forgotten by the core
            for vid in set(self._publishers) - set(self.core.vehicle_ids()):
                with contextlib.suppress(Exception):
                    self._publishers.pop(vid).undeclare()
        stood_s = time.monotonic() - start_s
        # Frozen mid-cycle while others could take over: they have, and these answers are on old inputs.
        # (A lone worker sends them: nobody else would, and the vehicles refuse whatever is too old.)
        if stood_s > self.pool.timeout_s and self._has_peers():
            self._leave_after_freeze(time.monotonic(), stood_s)
            self.core.stats["commands"] -= len(out)
            return 0
        if len(self._route) > len(self.core.vehicle_ids()) + len(self._parked_nominals):
            self._forget_routes()
        sent = 0
        batches: dict[str, dict[str, bytes]] = {}
        route = self._route
        for vid, body in out:
            seq = self._seq[vid] = self._seq.get(vid, 0) + 1
            try:
                payload = contract.encode_json(contract.stamp(body, seq, vid))
            except ValueError as exc:  # e.g. a NaN in a response: never on the wire
                key = (vid, f"encode:{exc}")
                if key not in self._warned:
                    self._warned.add(key)
                    log.warning("vehicle %s: bad response %s", vid, exc)
                continue
            group = route.get(vid)
            if group is None:
                self._publisher(vid).put(payload)
            else:  # its nominal came in this group's batch: answered in one message for the group
                batches.setdefault(group, {})[vid] = payload
            sent += 1
        if batches:
            self._batch_seq += 1
            encoded = [(self._batch_publisher(g), batch.encode(items, self._batch_seq))
                       for g, items in batches.items()]
            # The freeze check once more, just before the batches leave (they leave together, after the
            # per-vehicle ones): a stop between the check above and here must not send them late.
            stood_s = time.monotonic() - start_s
            if stood_s > self.pool.timeout_s and self._has_peers():
                self._leave_after_freeze(time.monotonic(), stood_s)
                unsent = sum(len(items) for items in batches.values())
                self.core.stats["commands"] -= len(out) - (sent - unsent)
                return sent - unsent
            for pub, messages in encoded:
                for message in messages:
                    pub.put(message)
        if self.joined:
            self._cycles_joined += 1
        stats = self.core.stats
        stats["commands"] -= len(out) - sent  # the status counts the commands that went out
        stats["last_cycle_us"] = (time.perf_counter_ns() - t0) // 1000  # including the puts
        return sent

    def _publish_status(self) -> None:
        self._last_status = time.monotonic()
        cc = "block" if self.command_cc == zenoh.CongestionControl.BLOCK else "drop"
        core = self.core
        shard = f"{self.shard[0]}/{self.shard[1]}" if self.shard[1] > 1 else self.name
        msg = contract.stamp({"mode": core.mode, "shard": shard,
                              "stale_ms": core.stale_ns / 1e6, "vehicles": len(self._serving),
                              "command_cc": cc, **core.stats}, 0)
        with contextlib.suppress(Exception):
            self._status_pub.put(contract.encode_json(msg))

    def run(self, stop: threading.Event) -> None:
        """Cycle on every new scene (or after a period without one). Between scenes the thread wakes every
        few ms to parse states and nominals as they come, so a cycle starts with little left to parse."""
        self._publish_status()
        last_cycle = mark = time.monotonic()
        while not stop.is_set():
            self._wake.wait(_INTAKE_S)
            self._wake.clear()
            if stop.is_set():
                break
            try:
                now_s = time.monotonic()
                if now_s - mark > self.pool.timeout_s and self.joined and self._has_peers():
                    self._leave_after_freeze(now_s, now_s - mark)
                self._maybe_join(now_s)
                if self.joined and now_s - self._last_hb_s >= HEARTBEAT_S:
                    self._heartbeat(now_s)
                # Without scenes a cycle still runs every 1.5 periods (so staleness is noticed); not every
                # period, which would add cycles between slightly late scenes.
                if self._intake() or time.monotonic() - last_cycle >= 1.5 * self.period_s:
                    last_cycle = time.monotonic()
                    self.cycle()
            except Exception:
                log.exception("revision cycle failed")
            mark = time.monotonic()
            if time.monotonic() - self._last_status >= 1.0:
                self._publish_status()

    def close(self) -> None:
        entities = [*self._subs, self._token, self._status_pub, self._hb_pub, *self._publishers.values(),
                    *self._batch_publishers.values()]
        for entity in entities:
            with contextlib.suppress(Exception):
                entity.undeclare()


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="revisor worker", description=__doc__.split("\n\n")[0])
    add_connect_flag(p)
    add_config_flag(p)
    p.add_argument("--mode", choices=MODES, default="full", help="initial revision mode (default full)")
    p.add_argument("--stale-ms", type=float, default=STALE_MS,
                   help=f"perception / ego state older than this gives a stale fallback (ms, default "
                        f"{STALE_MS:g})")
    p.add_argument("--shard", default="0/1",
                   help="i/n: only the vehicles with crc32(id) %% n == i (static; default: the whole pool)")
    p.add_argument("--name", default="", help="this worker's name in the pool (default w<pid>; unique)")
    p.add_argument("--pool-timeout-ms", type=float, default=TIMEOUT_S * 1e3,
                   help="a peer not heard for this long is out of the pool (default %(default)g)")
    p.add_argument("--warmup-ms", type=float, default=WARMUP_S * 1e3,
                   help="join the pool without a fresh scene after this long (default %(default)g)")
    p.add_argument("--rate-hz", type=float, default=20.0,
                   help="cycle rate when no scene arrives (default 20; scenes trigger cycles themselves)")
    p.add_argument("--command-cc", choices=("drop", "block"), default="drop",
                   help="congestion control of the revised commands (default drop; see the module docstring)")
    p.add_argument("--map", default=None, help="use this local map instead of asking the hub")
    p.add_argument("--replay", default=None, metavar="FILE.mcap",
                   help="offline: run the cycle on a recording (`revisor record`) instead of the network")
    p.add_argument("--out", default=None, metavar="FILE.mcap", help="with --replay: write the commands here")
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
    if args.replay:
        return _replay(args, shard)
    stop = stop_on_signals()
    endpoints = connect_endpoints(args)
    session = open_role_session("worker", args)
    if session is None:
        return 1
    worker = None
    try:
        road_map = fetch_map(session, args.map)
        worker = Worker(session, road_map, mode=args.mode, stale_ms=args.stale_ms, shard=shard,
                        rate_hz=args.rate_hz, command_cc=args.command_cc, name=args.name or None,
                        pool_timeout_s=args.pool_timeout_ms * 1e-3, warmup_s=args.warmup_ms * 1e-3)
        print(f"worker: {worker.name} shard {shard[0]}/{shard[1]} mode={args.mode} "
              f"stale={args.stale_ms:g} ms "
              f"map={road_map.name}, connected to {' '.join(endpoints)}", flush=True)
        worker.run(stop)
    finally:
        if worker is not None:
            worker.close()
        session.close()
    return 0


def _replay(args: argparse.Namespace, shard: tuple[int, int]) -> int:
    """``--replay FILE``: the cycle on a recording, offline (:mod:`revision_worker.replay`)."""
    from revision_worker.replay import replay_file
    from revisor.maps import load_map

    try:
        road_map = load_map(args.map) if args.map else None
        summary = replay_file(args.replay, args.out, road_map, mode=args.mode, stale_ms=args.stale_ms,
                              shard=shard)
    except (InputError, OSError) as exc:
        print(f"revisor worker: {exc}", file=sys.stderr)
        return 2
    print(f"worker: replayed {args.replay}: {summary}" + (f" -> {args.out}" if args.out else ""), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
