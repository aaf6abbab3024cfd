"""The revision worker's cycle as a pure core: the safety policy of ``revisor worker`` without a network.

Consumes, per vehicle of its shard, the newest decoded ego state and nominal command (or the reason they
were rejected) with the time they arrived, the newest fused scene, the mode and, once per cycle, ``now_ns``.
Produces, per cycle, one revised-command body per vehicle to answer: the core's response ``accel_mps2,
steer_rad, status, barriers, road_barriers, reason, min_h, active`` + telemetry ``mode, solve_us,
perception_stamp_ns, scene_seq, nominal_seq, nominal_stamp_ns, nominal {accel_mps2, steer_rad}, worker``.
The envelope (``id, stamp_ns, seq, schema``, :func:`revisor.contract.stamp`) is the caller's: the Zenoh node
(:mod:`revision_worker.process`) or an in-process world loop.

No middleware, no wall clock: the caller decodes the messages (:func:`revision_worker.requests.parse_state`
and friends), passes the arrival times and ``now_ns``. The only clock read is a performance counter for
``solve_us`` and ``last_cycle_us`` (``timer=``, injectable).

The rules (``stale_ms``, default 200 ms, the vehicles' watchdog time), per vehicle with a nominal:

* a nominal older than ``stale_ms`` (by its ``stamp_ns``, else by arrival) gets no command at all: the
  planner is gone and the vehicle's own watchdog brakes;
* a vehicle with a nominal but no state yet is skipped (warned once);
* a rejected nominal gets the fallback command with reason ``rejected nominal: <why>``;
* mode ``off``: the nominal passes (the core still reports its barriers);
* modes ``obstacles``/``full``: an ego state or a scene older than ``stale_ms`` (or no scene at all) gives
  the fallback (maximum braking, steering along the road) with reason ``stale ego state (...)`` /
  ``stale perception (...)``; otherwise the request (scene minus the ego, the road window) is revised.

All vehicles to revise go through one :func:`revision_worker.revise_many` call; if that raises (never
expected) they are revised one by one. One vehicle's problem never costs another its command.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from revision_worker import fallback_command, revise_many
from revision_worker.core import revise_parsed
from revision_worker.coverage import CameraFields
from revision_worker.request import RevisionParams, parse_params
from revision_worker.requests import (
    EgoState,
    Nominal,
    SceneArrays,
    build_input,
    build_request,
    obstacles_for_all,
    shard_of,
)
from revisor.contract import MODES

__all__ = ["STALE_MS", "Roads", "WorkerCycle"]

log = logging.getLogger("revisor.worker")

STALE_MS = 200.0
# A vehicle heard of neither a state nor a nominal for this long is forgotten (its slot freed): a fuzzer
# inventing vehicle ids must not grow the worker without bound. At most MAX_SLOTS vehicles are kept.
FORGET_NS = 30_000_000_000
MAX_SLOTS = 8192
# Stamps are judged on the judge's clock: age = now - stamp. Older than the stale bound is stale; stamped
# more than this far in the future is not believed either (a source whose clock runs ahead would hide that
# its data is old), and gives the same fallback with a "clock skew" reason. Clocks are assumed synchronised
# (NTP/PTP) to better than this; a process out of sync makes its data fall back, visibly and safely.
MAX_AHEAD_MS = 50.0
_NO_OBSTACLES = np.empty((0, 11))  # TRACKED_OBSTACLE_COLUMNS


def _log_warning(message: str) -> None:
    log.warning("%s", message)


class Roads(Protocol):
    """What the cycle needs of the map (:class:`revision_worker.requests.RoadWindows` is one)."""

    def road_for(self, x_m: float, y_m: float) -> dict[str, Any]: ...


@dataclass
class _Slot:
    """What the cycle knows about one vehicle."""

    vehicle_id: str
    state: EgoState | None = None
    state_rx_ns: int = 0
    nominal: Nominal | None = None
    nominal_rx_ns: int = 0
    nominal_error: str | None = None  # the newest nominal was rejected (why)
    warned: set[str] = field(default_factory=set)


class WorkerCycle:
    """Per-vehicle slots, the fused scene and the mode; :meth:`step` is one revision cycle.

    ``roads``: anything with ``road_for(x_m, y_m)`` (a ``RoadWindows``) or ``None`` (requests without a road).
    ``params``: revision tuning (:class:`revision_worker.RevisionParams` or its fields as a dict; validated
    once here) for every request; default the core's defaults.
    ``warn``: called with each warning, once per vehicle and reason (default: the ``revisor.worker`` log).
    ``timer``: the performance counter (ns) for ``solve_us`` / ``last_cycle_us``.
    """

    def __init__(self, roads: Roads | None, *, mode: str = "full", stale_ms: float = STALE_MS,
                 shard: tuple[int, int] = (0, 1), params: RevisionParams | Mapping[str, Any] | None = None,
                 name: str = "0of1", warn: Callable[[str], None] | None = None,
                 timer: Callable[[], int] = time.perf_counter_ns,
                 cameras: CameraFields | None = None,
                 default_limits: Mapping[str, float] | None = None) -> None:
        self.roads = roads
        self.mode = "full"
        self.set_mode(mode)
        self.stale_ns = int(stale_ms * 1e6)
        self.max_ahead_ns = int(MAX_AHEAD_MS * 1e6)
        # The vehicles this worker answers now (the pool's assignment, revision_worker.pool); None = all.
        self.serving: set[str] | None = None
        # The map's camera fields: a vehicle needing a dropped camera's field that no live camera covers
        # gets the stale-perception fallback (revision_worker.coverage). A camera once fused and now absent
        # from a scene counts as dropped too (a restarted hub has never heard of a dead bridge's cameras).
        self.cameras = cameras
        self._cameras_seen: set[str] = set()
        # The fleet's vehicle limits (the map's vehicle): what a state without its own limits gets, so its
        # fallback brakes at what the vehicle can do (-3 m/s^2 for a mini-vehicle), never at the core's
        # full-size default (-6 m/s^2).
        self.default_limits = dict(default_limits) if default_limits else None
        self.shard = shard
        self.params = parse_params(params)
        # The request dicts (fallbacks, saved failures) carry the tuning only when it is not the default.
        self._params_field = None if params is None else dataclasses.asdict(self.params)
        self.name = name
        self.stats: dict[str, int] = {"cycles": 0, "commands": 0, "rejected": 0, "fallback": 0,
                                      "last_cycle_us": 0}
        self.scene: SceneArrays | None = None
        self._warn = warn if warn is not None else _log_warning
        self._timer = timer
        self._slots: dict[str, _Slot] = {}
        self._forgot_ns = 0
        self._warned: set[str] = set()
        self._requests: dict[str, dict[str, Any]] = {}

    # ------------------------------------------------------------------ inputs
    def set_mode(self, mode: str) -> None:
        """Switch the mode (one of ``revisor.contract.MODES``); ``ValueError`` otherwise."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.mode = mode

    def mine(self, vehicle_id: str) -> bool:
        """Whether this shard serves ``vehicle_id``."""
        return shard_of(vehicle_id, self.shard[1]) == self.shard[0]

    def vehicle_ids(self) -> list[str]:
        """The vehicles this cycle has heard of (a state or a nominal, good or rejected)."""
        return list(self._slots)

    def set_state(self, vehicle_id: str, state: EgoState | None, rx_ns: int,
                  error: str | None = None) -> None:
        """The newest state of a vehicle, received at ``rx_ns``; ``state=None`` + ``error``: it was
        rejected (the previous good state is kept and ages into "stale" if no good one follows). Other
        shards' vehicles are ignored."""
        if not self.mine(vehicle_id):
            return
        slot = self._slot(vehicle_id)
        if state is not None:
            if state.limits is None and self.default_limits is not None:
                state = dataclasses.replace(state, limits=self.default_limits)
            slot.state = state
            slot.state_rx_ns = rx_ns
            return
        error = error or "no state"
        self.stats["rejected"] += 1
        self._warn_once(f"state:{error}", f"rejected state of {vehicle_id}: {error}", slot)

    def set_nominal(self, vehicle_id: str, nominal: Nominal | None, rx_ns: int,
                    error: str | None = None) -> None:
        """The newest nominal command of a vehicle, received at ``rx_ns``; ``nominal=None`` + ``error``: it
        was rejected, and the vehicle gets a fallback naming the reason. Other shards' vehicles are
        ignored."""
        if not self.mine(vehicle_id):
            return
        slot = self._slot(vehicle_id)
        slot.nominal_rx_ns = rx_ns
        if nominal is not None:
            slot.nominal = nominal
            slot.nominal_error = None
            return
        error = error or "no nominal"
        slot.nominal = None
        slot.nominal_error = error
        self.stats["rejected"] += 1
        self._warn_once(f"nominal:{error}", f"rejected nominal of {vehicle_id}: {error}", slot)

    def set_scene(self, scene: SceneArrays | None, rx_ns: int, error: str | None = None) -> None:
        """The newest fused scene (its age counts from its ``stamp_ns``; ``rx_ns`` is not used);
        ``scene=None`` + ``error``: it was rejected and the previous scene is kept (it ages into stale)."""
        if scene is not None:
            self._cameras_seen |= scene.cameras
            missing = self._cameras_seen - scene.cameras
            if missing - scene.dropped:
                scene = dataclasses.replace(scene, dropped=scene.dropped | missing)
            self.scene = scene
            return
        error = error or "no scene"
        self.stats["rejected"] += 1
        self._warn_once(f"scene:{error}", f"rejected scene: {error}")

    # ------------------------------------------------------------------ internals
    def _warn_once(self, key: str, message: str, slot: _Slot | None = None) -> None:
        seen = slot.warned if slot is not None else self._warned
        if key not in seen:
            seen.add(key)
            self._warn(message)

    def _slot(self, vid: str) -> _Slot:
        slot = self._slots.get(vid)
        if slot is None:
            if len(self._slots) >= MAX_SLOTS:  # full: forget the vehicle heard of least recently
                oldest = min(self._slots.values(), key=lambda s: max(s.state_rx_ns, s.nominal_rx_ns))
                del self._slots[oldest.vehicle_id]
            slot = self._slots[vid] = _Slot(vid)
        return slot

    def forget_silent(self, now_ns: int, after_ns: int = FORGET_NS) -> list[str]:
        """Forget the vehicles heard of neither a state nor a nominal for ``after_ns``; their ids."""
        gone = [vid for vid, s in self._slots.items()
                if now_ns - max(s.state_rx_ns, s.nominal_rx_ns) > after_ns]
        for vid in gone:
            del self._slots[vid]
        return gone

    @staticmethod
    def _age_ns(stamp_ns: int | None, rx_ns: int, now_ns: int) -> int:
        return now_ns - (stamp_ns if stamp_ns is not None else rx_ns)

    def _plan(self, slot: _Slot, now_ns: int) -> tuple[Nominal, str | None] | None:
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
        if state_age < -self.max_ahead_ns:
            return slot.nominal, f"stale ego state (clock skew: stamped {-state_age / 1e6:.0f} ms ahead)"
        scene = self.scene
        if scene is None:
            return slot.nominal, "stale perception (no scene received)"
        if now_ns - scene.stamp_ns > self.stale_ns:
            return slot.nominal, (f"stale perception ({(now_ns - scene.stamp_ns) / 1e6:.0f} ms > "
                                  f"{self.stale_ns / 1e6:.0f} ms)")
        if scene.stamp_ns - now_ns > self.max_ahead_ns:
            ahead_ms = (scene.stamp_ns - now_ns) / 1e6
            return slot.nominal, f"stale perception (clock skew: stamped {ahead_ms:.0f} ms ahead)"
        if scene.dropped and self.cameras is not None:
            reach_m = 0.5 * math.hypot(ego.length_m, ego.width_m)
            blind = self.cameras.blind(ego.x_m, ego.y_m, reach_m, ego.speed_mps, scene.dropped, scene.cameras)
            if blind:
                return slot.nominal, (f"stale perception (camera {','.join(blind)} dropped and no other "
                                      "camera covers the vehicle)")
        return slot.nominal, None

    def _roads_for(self, todo: list[tuple[_Slot, Nominal, str | None]]) -> list[dict[str, Any]] | None:
        """Every planned vehicle's road in one pass, when the map offers it (``road_for_all``); ``None``:
        :meth:`_request` asks per vehicle (also when the pass fails: then the failing vehicle is named)."""
        road_for_all = getattr(self.roads, "road_for_all", None)
        if road_for_all is None or not todo:
            return None
        try:
            return road_for_all([(slot.state.x_m, slot.state.y_m) for slot, _, _ in todo])
        except Exception:
            return None

    def _request(self, slot: _Slot, nominal: Nominal, obstacles: np.ndarray,
                 roads: list[dict[str, Any]] | None = None, k: int = 0) -> dict[str, Any]:
        ego = slot.state
        assert ego is not None
        road = None
        if roads is not None:
            road = roads[k]
        elif self.roads is not None:
            try:
                road = self.roads.road_for(ego.x_m, ego.y_m)
            except Exception as exc:  # a map problem must not cost the vehicle its command
                self._warn_once(f"road:{exc}", f"no road for {slot.vehicle_id}: {exc}", slot)
        return build_request(ego, nominal, obstacles, road, self.mode, self._params_field)

    def _fallback(self, slot: _Slot, request: dict[str, Any], reason: str) -> dict[str, Any]:
        try:
            return fallback_command(request, reason)
        except ValueError as exc:
            # The request built from validated messages was refused: say so, and brake.
            self._warn_once(f"revise:{exc}", f"revise refused the request of {slot.vehicle_id}: {exc}", slot)
            # Brake at the fleet's known limits (the map's vehicle), not the core's full-size default.
            request["limits"] = dict(self.default_limits) if self.default_limits else request.get("limits")
            try:
                return fallback_command(request, f"invalid request: {exc}")
            except ValueError:
                request.pop("limits", None)
                return fallback_command(request, f"invalid request: {exc}")

    def _body(self, slot: _Slot, nominal: Nominal, resp: dict[str, Any], solve_us: float) -> dict[str, Any]:
        """The revised command body: the core's response + telemetry (no envelope)."""
        if resp.get("status") == "fallback":
            self.stats["fallback"] += 1
        scene = self.scene
        resp.update(mode=self.mode, solve_us=round(solve_us, 1),
                    perception_stamp_ns=scene.stamp_ns if scene is not None else None,
                    scene_seq=scene.seq if scene is not None else None,
                    nominal_seq=slot.nominal.seq if slot.nominal else None,
                    nominal_stamp_ns=slot.nominal.stamp_ns if slot.nominal else None,
                    nominal={"accel_mps2": nominal.accel_mps2, "steer_rad": nominal.steer_rad},
                    worker=self.name)
        return resp

    # ------------------------------------------------------------------ the cycle
    def step(self, now_ns: int) -> list[tuple[str, dict[str, Any]]]:
        """One revision cycle at ``now_ns`` over every vehicle of this shard: (vehicle id, body) per command.

        All vehicles to revise go through one ``revise_many`` call (the core's vectorised batch): at fleet
        sizes the per-call overhead of ``revise`` dominates. ``solve_us`` is then each vehicle's share of
        the batch; fallbacks are timed one by one. ``stats["commands"]`` counts the bodies returned.
        """
        t0 = self._timer()
        if now_ns - self._forgot_ns > 1_000_000_000:
            self._forgot_ns = now_ns
            self.forget_silent(now_ns)
        requests: dict[str, dict[str, Any]] = {}
        todo: list[tuple[_Slot, Nominal, str | None]] = []
        serving = self.serving
        for slot in list(self._slots.values()):
            if serving is not None and slot.vehicle_id not in serving:
                continue  # another worker of the pool answers it
            try:
                planned = self._plan(slot, now_ns)
            except Exception as exc:
                self._warn_once(f"plan:{type(exc).__name__}", f"vehicle {slot.vehicle_id}: {exc!r}", slot)
                continue
            if planned is not None:
                todo.append((slot, *planned))
        # The scene minus each ego, for all egos at once (one distance pass).
        # Also in mode "off": the unrevised baseline still reports its barriers (min_h) for the dashboard.
        revising = [i for i, (_, _, reason) in enumerate(todo) if reason is None]
        obstacles: list[np.ndarray] = [_NO_OBSTACLES] * len(todo)
        scene = self.scene
        if revising and scene is not None and -self.max_ahead_ns <= now_ns - scene.stamp_ns <= self.stale_ns:
            egos = [todo[i][0].state for i in revising]
            for i, obs in zip(revising, obstacles_for_all(egos, scene, now_ns=now_ns), strict=True):
                obstacles[i] = obs
        out: list[tuple[str, dict[str, Any]]] = []
        batch: list[tuple[_Slot, Nominal, Any]] = []
        roads = self._roads_for(todo)
        for k, ((slot, nominal, reason), obs) in enumerate(zip(todo, obstacles, strict=True)):
            try:
                request = self._request(slot, nominal, obs, roads, k)
                requests[slot.vehicle_id] = request
                if reason is None:
                    try:
                        # Built from the parsed messages directly: no second validation of the same values.
                        batch.append((slot, nominal, build_input(slot.state, nominal, obs,
                                                                 request.get("road"),
                                                                 self.mode, self.params)))
                        continue
                    except ValueError as exc:
                        self._warn_once(f"revise:{exc}", f"invalid request for {slot.vehicle_id}: {exc}",
                                        slot)
                        reason = f"invalid request: {exc}"
                t1 = self._timer()
                resp = self._fallback(slot, request, reason)
                out.append((slot.vehicle_id, self._body(slot, nominal, resp, (self._timer() - t1) / 1e3)))
            except Exception as exc:  # one vehicle's problem never stops the others
                self._warn_once(f"cycle:{type(exc).__name__}", f"vehicle {slot.vehicle_id}: {exc!r}", slot)
        if batch:
            t1 = self._timer()
            try:
                responses = revise_many([inp for _, _, inp in batch])
            except Exception as exc:  # never expected (inputs are parsed): serve one by one
                log.error("revise_many failed (%r); revising one by one", exc)
                responses = [self._revise_one(inp) for _, _, inp in batch]
            share_us = (self._timer() - t1) / 1e3 / len(batch)
            for (slot, nominal, _), resp in zip(batch, responses, strict=True):
                out.append((slot.vehicle_id, self._body(slot, nominal, resp, share_us)))
        self._requests = requests
        self.stats["cycles"] += 1
        self.stats["commands"] += len(out)
        self.stats["last_cycle_us"] = (self._timer() - t0) // 1000
        return out

    @staticmethod
    def _revise_one(inp: Any) -> dict[str, Any]:
        try:
            return revise_parsed(inp)
        except Exception as exc:
            return {"accel_mps2": float(inp.limits.accel_min_mps2), "steer_rad": 0.0, "status": "fallback",
                    "reason": f"revision failed: {exc!r}", "barriers": [], "road_barriers": [], "min_h": None,
                    "active": []}

    def last_requests(self) -> dict[str, dict[str, Any]]:
        """vehicle id -> the request built for it in the last :meth:`step` (references, not copies: a
        fallback may have dropped its ``limits``)."""
        return dict(self._requests)
