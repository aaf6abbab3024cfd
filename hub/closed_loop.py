"""The paper's scenarios as a world of :mod:`hub.world`: planner -> the fleet's worker -> vehicle model.

Consumes a :class:`hub.scenario.Scenario`, a revision mode (``off`` | ``obstacles`` | ``full``) and whether
supplementary boxes from the occupancy grid are used; produces a :class:`RunResult` with the metrics of the
run and a per-step trace for plots. Deterministic: no randomness, no wall clock in the loop.

The scenario is a :class:`ScenarioWorld` (the road, the ego's lane-following planner, the background
vehicles' scripts); everything between the world and the ego's wheels is :func:`hub.world.run_world`, i.e.
the fleet's perception, fusion and revision worker (:class:`revision_worker.cycle.WorkerCycle`):

* every background vehicle (BV) acts out its scripted behaviour (:class:`BvDriver`): pure pursuit on its
  reference line (the road, or its own ``path``; driven against the line's direction if ``oncoming``)
  with a lateral offset that ramps for a cut-in or a swerve, IDM toward its desired speed, a scripted
  hard brake or a stop-and-go. BVs ignore the ego on purpose (they are the disturbance) unless their
  planner ``reacts_to_ego``. A truck's load is an ``extra`` of its body: only the occupancy grid sees it;
* the ego's planner (:class:`EgoPlanner`: ``vehicle_agents.planners.LaneFollower``, whose IDM is blind to
  cut-ins, plus an optional blind lane change) gives the nominal command; the worker gets the ego's
  state, that nominal and the fused scene, and builds the request as it does in the fleet: the scene
  minus the ego, the obstacles within reach, a local window of the road
  (:class:`revision_worker.requests.RoadWindows` on the scenario's one-road map);
* the checks: the ego's rectangle against every other body and load (a collision ends the run: what
  follows a crash says nothing about the revision), and the ego's corners against the drivable area in
  the Frenet frame of the road.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hub.scenario import Scenario, VehicleSpec
from hub.world import Body, Contact, GridWindow, Perception, StepRecord, run_world, single_road_map
from perception_bridge.camera import DetectorNoise
from revision_worker.requests import RoadWindows
from revisor import fault
from revisor.contract import MODES
from revisor.geometry import box_corners
from revisor.reference_path import ReferencePath, wrap_angle
from revisor.vehicle import VehicleParams
from vehicle_agents.disturbances import (
    NO_EFFECT,
    CutIn,
    Disturbance,
    Effect,
    Swerve,
    brake,
    effect,
    note_stop,
    smoothstep,
    stop_and_go,
)
from vehicle_agents.dynamics import VehicleState, step
from vehicle_agents.planners import IdmParams, LaneFollower, Neighbour, idm_accel, pure_pursuit_steer

#: The ego stands still below this speed (the standstill metrics).
STANDSTILL_MPS = 0.1


@dataclass
class RunResult:
    scenario: str
    mode: str
    supplementary: bool
    metrics: dict[str, Any]
    trace: dict[str, np.ndarray] = field(repr=False)
    #: The run's collisions (the contacts of its first contact step: the run ends there), each judged by
    #: the one fault rule (:func:`judge`): ``{t_s, other, part, kind, ego_at_fault, reason}``.
    collisions: list[dict[str, Any]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """JSON-ready: the run's identity, its metrics and its judged collisions."""
        return {"scenario": self.scenario, "mode": self.mode, "supplementary": self.supplementary,
                **self.metrics, "collisions": [dict(c) for c in self.collisions]}


# ----------------------------------------------------------------------------------------------------------
# Background vehicles: scripted behaviour on top of the shared planners
# ----------------------------------------------------------------------------------------------------------


def bv_disturbance(spec: VehicleSpec) -> Disturbance | None:
    """A BV's scripted behaviour as a disturbance of the shared library (``vehicle_agents.disturbances``,
    the one the fleet's agents run); ``None``: plain lane following. Offsets from the vehicle's reference
    line (the road centerline, or its own ``path``) in that line's own frame, whatever the direction.
    Forced accelerations stay within the BV's own limits (a swerve-in while braking brakes at most at its
    ``accel_min_mps2``)."""
    b, p = spec.behaviour, spec.params
    if b.kind == "brake":  # for ever from at_s, down to until_speed_mps (within the BV's limits)
        return brake(b.at_s, p, accel_mps2=-b.decel_mps2, until_speed_mps=b.until_speed_mps)
    if b.kind == "cut_in":
        accel = None if b.accel_mps2 is None else min(max(b.accel_mps2, p.accel_min_mps2), p.accel_max_mps2)
        return CutIn(start_s=b.at_s, from_offset_m=spec.lane_offset_m, to_offset_m=b.to_offset_m,
                     ramp_s=b.duration_s, duration_s=b.duration_s, accel_mps2=accel)
    if b.kind == "swerve":
        return Swerve(start_s=b.at_s, offset_m=b.offset_m, ramp_s=b.duration_s, hold_s=b.hold_s,
                      base_offset_m=spec.lane_offset_m, shape="smoothstep")
    if b.kind == "stop_and_go":
        assert b.accel_mps2 is not None  # required by the schema
        return stop_and_go(b.at_s, p, decel_mps2=b.decel_mps2, hold_s=b.hold_s, accel_mps2=b.accel_mps2,
                           resume_speed_mps=spec.planner.desired_speed_mps)
    return None


def _idm(spec: VehicleSpec) -> IdmParams:
    p = spec.planner
    extra = {} if p.brake_limit_mps2 is None else {"max_decel_mps2": p.brake_limit_mps2}
    return IdmParams(desired_speed_mps=p.desired_speed_mps, time_headway_s=p.time_headway_s,
                     min_gap_m=p.min_gap_m, accel_mps2=p.accel_mps2, comfort_decel_mps2=p.comfort_decel_mps2,
                     **extra)


def reference_of(spec: VehicleSpec, road: ReferencePath) -> tuple[ReferencePath, float]:
    """The line a vehicle drives along and the sign of offsets on it: the road's centerline or the
    vehicle's own ``path``, reversed for an ``oncoming`` vehicle (then ``s' = L - s`` and ``d' = -d``: the
    same place in the line's own frame, so sign -1)."""
    line = road if spec.path is None else ReferencePath(spec.path)
    if not spec.oncoming:
        return line, 1.0
    return ReferencePath(line.points_m[::-1].copy()), -1.0


class BvDriver:
    """One background vehicle's driver: its scripted behaviour on its reference line (road or own path,
    either direction), pure pursuit at the behaviour's offset, and its IDM: a free road toward its
    desired speed (blind to the ego and to every other vehicle: the disturbance) or, with
    ``planner.reacts_to_ego``, the ego as its leader when the ego is ahead within ``leader_window_m`` of its
    line. The one state it keeps: when a ``stop_and_go`` came to a standstill."""

    def __init__(self, spec: VehicleSpec, road: ReferencePath) -> None:
        self.spec = spec
        self.ref, self.sign = reference_of(spec, road)
        self.disturbance = bv_disturbance(spec)
        self.idm = _idm(spec)
        self.stopped_s: float | None = None

    def initial_state(self) -> VehicleState:
        s = self.spec.s_m if self.sign > 0 else self.ref.length_m - self.spec.s_m
        x, y, yaw = self.ref.pose_at(s, self.sign * self.spec.lane_offset_m)
        return VehicleState(x_m=x, y_m=y, yaw_rad=yaw, speed_mps=self.spec.speed_mps)

    def effect(self, state: VehicleState, t_s: float) -> Effect:
        d = self.disturbance
        if d is None:
            return NO_EFFECT
        self.stopped_s = note_stop(d, self.stopped_s, t_s, state.speed_mps)
        return effect(d, t_s, state.speed_mps, self.stopped_s)

    def _ego_gap(self, state: VehicleState, ego: VehicleState, ego_params: VehicleParams,
                 offset_m: float) -> tuple[float | None, float]:
        me, it = self.ref.project(state.x_m, state.y_m), self.ref.project(ego.x_m, ego.y_m)
        ds = it.s_m - me.s_m
        if ds <= 0.0 or ds > 100.0 or abs(it.d_m - offset_m) > self.spec.planner.leader_window_m:
            return None, 0.0
        return (ds - 0.5 * (self.spec.params.length_m + ego_params.length_m),
                ego.speed_mps * math.cos(wrap_angle(ego.yaw_rad - it.heading_rad)))

    def command(self, state: VehicleState, t_s: float, ego: VehicleState | None = None,
                ego_params: VehicleParams | None = None) -> tuple[float, float]:
        """(accel_mps2, steer_rad) at ``t_s``: the disturbance's forced acceleration, else the IDM."""
        spec = self.spec
        e = self.effect(state, t_s)
        offset = self.sign * (spec.lane_offset_m if e.offset_m is None else e.offset_m)
        lookahead = e.lookahead_scale * max(spec.planner.min_lookahead_m,
                                            spec.planner.lookahead_time_s * state.speed_mps)
        steer = pure_pursuit_steer(state, self.ref, spec.params.wheelbase_m, lookahead,
                                   lateral_offset_m=offset)
        if e.accel_mps2 is not None:
            return e.accel_mps2, steer
        if spec.planner.reacts_to_ego and ego is not None and ego_params is not None:
            gap, lead_v = self._ego_gap(state, ego, ego_params, offset)
            if gap is not None:  # the planner's own braking authority, as the ego's LaneFollower
                return max(idm_accel(state.speed_mps, gap, lead_v, self.idm), -self.idm.max_decel_mps2), steer
        return idm_accel(state.speed_mps, None, 0.0, self.idm), steer


def bv_command(spec: VehicleSpec, state: VehicleState, road: ReferencePath, t_s: float) -> tuple[float,
                                                                                                 float]:
    """(accel_mps2, steer_rad) of a stateless, ego-blind BV at ``t_s`` (a :class:`BvDriver` made for the
    call: a ``stop_and_go`` then never sees its standstill; the world keeps one driver per BV)."""
    return BvDriver(spec, road).command(state, t_s)


def load_extras(spec: VehicleSpec) -> tuple[np.ndarray, ...]:
    """The vehicle's load parts as polygons in its own frame (``extras``, as a state message declares)."""
    return tuple(box_corners(part.x_m, part.y_m, part.length_m, part.width_m, 0.0) for part in spec.load)


class EgoPlanner:
    """The ego's nominal planner: :class:`vehicle_agents.planners.LaneFollower` on its lane; with a
    ``lane_change`` it steers (pure pursuit on the road) toward the smoothstep offset of the change over
    ``[at_s, at_s + duration_s]`` (the offset due where the look-ahead point will be reached) while its
    IDM still watches the lane it leaves (blind to the target lane: a lane change a safety layer has to
    check), and follows the target lane from then on."""

    def __init__(self, road: ReferencePath, spec: VehicleSpec) -> None:
        self.road, self.spec, self.lc = road, spec, spec.lane_change
        p = spec.planner

        def follower(offset_m: float) -> LaneFollower:
            return LaneFollower(lane=ReferencePath(road.offset_polyline(offset_m)), idm=_idm(spec),
                                lookahead_time_s=p.lookahead_time_s, min_lookahead_m=p.min_lookahead_m,
                                leader_window_m=p.leader_window_m)

        self.before = follower(spec.lane_offset_m)
        self.after = None if self.lc is None else follower(self.lc.to_offset_m)

    def target_offset_m(self, t_s: float) -> float:
        """The lateral offset from the road centerline the planner aims at now."""
        lc = self.lc
        if lc is None:
            return self.spec.lane_offset_m
        return self.spec.lane_offset_m + (lc.to_offset_m - self.spec.lane_offset_m) * smoothstep(
            (t_s - lc.at_s) / lc.duration_s)

    def command(self, t_s: float, state: VehicleState, params: VehicleParams,
                others: Sequence[Neighbour]) -> tuple[float, float]:
        lc = self.lc
        if lc is None or t_s < lc.at_s:
            return self.before.command(state, params, others)
        if self.after is not None and t_s >= lc.at_s + lc.duration_s:
            return self.after.command(state, params, others)
        accel, _ = self.before.command(state, params, others)
        p = self.spec.planner
        lookahead = max(p.min_lookahead_m, p.lookahead_time_s * state.speed_mps)
        # aim at the offset the plan has where the look-ahead point will be reached
        ahead_s = t_s + lookahead / max(state.speed_mps, 1.0)
        steer = pure_pursuit_steer(state, self.road, params.wheelbase_m, lookahead,
                                   lateral_offset_m=self.target_offset_m(ahead_s))
        return accel, min(max(steer, -params.steer_max_rad), params.steer_max_rad)


# ----------------------------------------------------------------------------------------------------------
# The scenario as a world
# ----------------------------------------------------------------------------------------------------------


class ScenarioWorld:
    """A :class:`hub.world.World`: one ego ("ego") on the scenario's road among scripted BVs."""

    def __init__(self, scenario: Scenario) -> None:
        self.sc = scenario
        self.dt_s = scenario.dt_s
        self.road = ReferencePath(scenario.road.centerline_m)
        ego = scenario.ego
        self.roads = RoadWindows(single_road_map(scenario.name, self.road, scenario.road.left_m,
                                                 scenario.road.right_m, ego.params,
                                                 lane_lines_m=scenario.road.lane_lines_m))
        self.planner = EgoPlanner(self.road, ego)
        x, y, yaw = self.road.pose_at(ego.s_m, ego.lane_offset_m)
        self.ego = VehicleState(x_m=x, y_m=y, yaw_rad=yaw, speed_mps=ego.speed_mps)
        self.drivers = [BvDriver(v, self.road) for v in scenario.vehicles]
        self.others = [d.initial_state() for d in self.drivers]
        self._extras = {v.id: load_extras(v) for v in scenario.vehicles}
        self.collision: Contact | None = None
        self.contacts: list[Contact] = []  # every contact of the first contact step

    def egos(self) -> Mapping[str, VehicleParams]:
        return {"ego": self.sc.ego.params}

    def ego_state(self, vehicle_id: str) -> VehicleState:
        return self.ego

    def ego_extras(self, vehicle_id: str) -> tuple[np.ndarray, ...]:
        return ()

    def bodies(self, t_s: float) -> list[Body]:
        p = self.sc.ego.params
        out = [Body("ego", self.ego.x_m, self.ego.y_m, self.ego.yaw_rad, self.ego.speed_mps, p.length_m,
                    p.width_m)]
        for s, v in zip(self.others, self.sc.vehicles, strict=True):
            out.append(Body(v.id, s.x_m, s.y_m, s.yaw_rad, s.speed_mps, v.params.length_m, v.params.width_m,
                            self._extras[v.id], "load"))
        return out

    def on_contacts(self, contacts: list[Contact], t_s: float) -> bool:
        if contacts and self.collision is None:
            self.collision = contacts[0]
            self.contacts = list(contacts)
        return bool(contacts)

    def finished(self, t_s: float) -> bool:
        return False

    def nominal(self, vehicle_id: str, t_s: float, bodies: Sequence[Body]) -> tuple[float, float]:
        neighbours = [Neighbour(s.x_m, s.y_m, s.yaw_rad, s.speed_mps, v.params.length_m, v.params.width_m)
                      for s, v in zip(self.others, self.sc.vehicles, strict=True)]
        # the IDM's own braking limit
        return self.planner.command(t_s, self.ego, self.sc.ego.params, neighbours)

    def advance(self, ego_states: Mapping[str, VehicleState], t_s: float) -> None:
        ego_p = self.sc.ego.params
        self.others = [step(s, v.params, *d.command(s, t_s, self.ego, ego_p), self.dt_s)
                       for s, v, d in zip(self.others, self.sc.vehicles, self.drivers, strict=True)]
        self.ego = ego_states["ego"]

    def departure_m(self, vehicle_id: str) -> float:
        p, e = self.sc.ego.params, self.ego
        depth = 0.0
        for cx, cy in box_corners(e.x_m, e.y_m, p.length_m, p.width_m, e.yaw_rad):
            d = self.road.project(float(cx), float(cy)).d_m
            depth = max(depth, d - self.sc.road.left_m, self.sc.road.right_m - d)
        return max(depth, 0.0)

    def lateral_offset_m(self, state: VehicleState) -> float:
        return self.road.project(state.x_m, state.y_m).d_m - self.sc.ego.lane_offset_m


# ----------------------------------------------------------------------------------------------------------
# Who is at fault: the one rule (revisor.fault) on the scenario's road
# ----------------------------------------------------------------------------------------------------------


def lane_boundaries(scenario: Scenario) -> tuple[float, ...]:
    """The road's edges and lane lines, sorted: the lanes are the intervals between them."""
    r = scenario.road
    return tuple(sorted({r.right_m, *r.lane_lines_m, r.left_m}))


def direction_lanes(scenario: Scenario) -> dict[str, tuple[float, float] | None]:
    """The lanes each direction of travel owns, as (right edge, left edge) offsets: the span of the lanes
    its road vehicles start in (the ego included; a lane-change target is no claim: the ego may plan an
    overtaking move into the other direction's lane). ``None``: no vehicle of that direction on the road,
    or both directions start in a common lane (ownership unknown)."""
    b = lane_boundaries(scenario)

    def span(offsets: list[float]) -> tuple[float, float] | None:
        lanes = {int(np.searchsorted(b, d)) for d in offsets if b[0] < d < b[-1]}
        return None if not lanes else (b[min(lanes) - 1], b[max(lanes)])

    road_bound = [v for v in scenario.vehicles if v.path is None]
    along = [scenario.ego.lane_offset_m] + [v.lane_offset_m for v in road_bound if not v.oncoming]
    out = {"along": span(along),
           "oncoming": span([v.lane_offset_m for v in road_bound if v.oncoming])}
    a, o = out["along"], out["oncoming"]
    if a is not None and o is not None and a[1] > o[0] and o[1] > a[0]:
        return {"along": None, "oncoming": None}
    return out


def _party(road: ReferencePath, scenario: Scenario, t: np.ndarray, pose: np.ndarray, speed: float,
           length_m: float, width_m: float, lanes: tuple[float, float] | None) -> fault.Party:
    x, y, yaw = (float(v) for v in pose[-1])
    d = np.array([road.project(float(px), float(py)).d_m for px, py, _ in pose])
    facts = fault.lane_facts(t, d, lane_boundaries(scenario), 0.5 * width_m)
    corners = [road.project(float(cx), float(cy)).d_m for cx, cy in box_corners(x, y, length_m, width_m, yaw)]
    return fault.Party(x, y, yaw, length_m, width_m, facts.lateral_speed_mps, facts.since_lane_change_s,
                       facts.changing_lane, None, fault.outside_lanes((min(corners), max(corners)), lanes),
                       speed, facts.lane, facts.lane_before)


def judge(scenario: Scenario, trace: Mapping[str, np.ndarray], contact: Contact) -> dict[str, Any]:
    """The verdict of the one fault rule (:func:`revisor.fault.classify`) on an ego contact of a run of
    ``scenario``, from the run's ``trace`` up to the contact's time (the ego's ``x_m``, ``y_m``,
    ``yaw_rad``, ``speed_mps`` and every vehicle's ``pose:{id}`` and ``speed:{id}``, per step ``t_s``).

    The lane information comes from the vehicles' lateral offset histories on the scenario's road
    (:func:`revisor.fault.lane_facts`; lanes between the road's edges and lane lines), a vehicle's own
    direction's lanes from :func:`direction_lanes` (unknown for vehicles on their own ``path``); no
    right-of-way links. ``{t_s, other, part, kind, ego_at_fault, reason}``."""
    road = ReferencePath(scenario.road.centerline_m)
    t = np.asarray(trace["t_s"], dtype=np.float64)
    n = int(np.searchsorted(t, contact.t_s + 1e-9))
    if n == 0:
        raise ValueError(f"the trace has no step at or before the contact at {contact.t_s} s")
    t = t[:n]
    lanes = direction_lanes(scenario)
    e, ep = scenario.ego, scenario.ego.params
    ego_pose = np.column_stack([trace["x_m"][:n], trace["y_m"][:n], trace["yaw_rad"][:n]])
    ego = _party(road, scenario, t, ego_pose, float(trace["speed_mps"][n - 1]), ep.length_m, ep.width_m,
                 lanes["along"] if e.path is None else None)
    spec = next(v for v in scenario.vehicles if v.id == contact.other)
    own = None if spec.path is not None else lanes["oncoming" if spec.oncoming else "along"]
    other = _party(road, scenario, t, np.asarray(trace[f"pose:{spec.id}"])[:n],
                   float(trace[f"speed:{spec.id}"][n - 1]), spec.params.length_m, spec.params.width_m, own)
    v = fault.classify(ego, other)
    return {"t_s": round(float(contact.t_s), 6), "other": contact.other, "part": contact.part, "kind": v.kind,
            "ego_at_fault": v.ego_at_fault, "reason": v.reason}


def perception_of(scenario: Scenario, supplementary: bool) -> Perception:
    """The scenario's sensors: every vehicle detected (with the file's detector noise and misses; by default
    exact and every one), plus its grid if it has one."""
    g, d = scenario.grid, scenario.detector
    grid = None if g is None else GridWindow(g.resolution_m, g.half_size_m)
    noise = DetectorNoise(pos_sigma_m=d.pos_sigma_m, yaw_sigma_rad=d.yaw_sigma_rad, miss_prob=d.miss_prob)
    return Perception(grid=grid, supplementary=supplementary, noise=noise, seed=d.seed)


# ----------------------------------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------------------------------

_TRACE_KEYS = ("t_s", "x_m", "y_m", "yaw_rad", "speed_mps", "lateral_offset_m", "accel0_mps2", "steer0_rad",
               "accel_mps2", "steer_rad", "min_h", "departure_m", "n_supplementary")


def run(scenario: Scenario, mode: str, *, supplementary: bool = True,
        params: Mapping[str, Any] | None = None, failure_dir: Path | str | None = None) -> RunResult:
    """Run one scenario in one revision mode; deterministic (no randomness, no wall clock in the loop).

    ``params``: revision tuning for every request (default: the scenario file's ``revision.params``)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    world = ScenarioWorld(scenario)
    tr: dict[str, list] = {k: [] for k in _TRACE_KEYS}
    poses: dict[str, list] = {v.id: [] for v in scenario.vehicles}
    speeds: dict[str, list] = {v.id: [] for v in scenario.vehicles}
    min_dist = [math.inf]

    def observe(rec: StepRecord) -> None:
        s = rec.state
        n_sup = math.nan if math.isnan(rec.command[0]) else rec.n_supplementary  # nan: the final record
        body = rec.body
        h = None if body is None else body.get("min_h")
        if body is not None and h is None and body.get("barriers"):
            h = min(body["barriers"])
        min_dist[0] = min(min_dist[0], rec.min_distance_m)
        for key, val in (("t_s", rec.t_s), ("x_m", s.x_m), ("y_m", s.y_m), ("yaw_rad", s.yaw_rad),
                         ("speed_mps", s.speed_mps), ("lateral_offset_m", world.lateral_offset_m(s)),
                         ("accel0_mps2", rec.nominal[0]), ("steer0_rad", rec.nominal[1]),
                         ("accel_mps2", rec.command[0]), ("steer_rad", rec.command[1]),
                         ("min_h", math.nan if h is None else float(h)), ("departure_m", rec.departure_m),
                         ("n_supplementary", n_sup)):
            tr[key].append(val)

    def on_world(t_s: float, bodies: list[Body]) -> None:
        for b in bodies:
            if b.id in poses:
                poses[b.id].append((b.x_m, b.y_m, b.yaw_rad))
                speeds[b.id].append(b.speed_mps)

    wall0 = time.perf_counter()
    res = run_world(world, mode=mode, perception=perception_of(scenario, supplementary),
                    duration_s=scenario.duration_s, params=params or scenario.revision_params or None,
                    failure_dir=failure_dir, failure_tag=f"{scenario.name}_{mode}_", observer=observe,
                    on_world=on_world)
    trace = {k: np.asarray(v, dtype=np.float64) for k, v in tr.items()}
    for vid, xy in poses.items():
        trace[f"pose:{vid}"] = np.asarray(xy, dtype=np.float64)  # (steps, [x_m, y_m, yaw_rad])
        trace[f"speed:{vid}"] = np.asarray(speeds[vid], dtype=np.float64)
    acc_delta = np.abs(trace["accel_mps2"] - trace["accel0_mps2"])
    steer_delta = np.abs(trace["steer_rad"] - trace["steer0_rad"])
    max_depth = float(np.max(trace["departure_m"]))
    hs = trace["min_h"][np.isfinite(trace["min_h"])]
    collision = world.collision
    collisions = [judge(scenario, trace, c) for c in world.contacts]
    first = collisions[0] if collisions else None
    solve = np.asarray(res.solve_us) / 1e3
    driven = np.isfinite(trace["accel0_mps2"])  # the final record carries no command
    still = driven & (trace["speed_mps"] < STANDSTILL_MPS)
    metrics = {
        "collision": collision is not None,
        "collision_time_s": None if collision is None else round(collision.t_s, 6),
        "collision_with": None if collision is None else collision.part,
        "collision_kind": None if first is None else first["kind"],
        "ego_at_fault": None if first is None else first["ego_at_fault"],
        "fault_reason": None if first is None else first["reason"],
        "min_distance_m": float(min_dist[0]) if math.isfinite(min_dist[0]) else None,
        "min_h": float(hs.min()) if len(hs) else None,
        "max_lateral_offset_m": float(np.max(np.abs(trace["lateral_offset_m"]))),
        "road_departure": max_depth > 0.0,
        "road_departure_depth_m": max_depth,
        "mean_abs_delta_accel_mps2": float(np.nanmean(acc_delta)) if len(acc_delta) > 1 else 0.0,
        "mean_abs_delta_steer_rad": float(np.nanmean(steer_delta)) if len(steer_delta) > 1 else 0.0,
        "min_speed_mps": float(np.min(trace["speed_mps"])),
        # seconds below STANDSTILL_MPS; "held": of those, the ones in which the nominal asked to accelerate
        # (the ego held still against its planner's wish: a frozen ego, if it lasts)
        "standstill_s": float(np.count_nonzero(still)) * scenario.dt_s,
        "held_standstill_s": float(np.count_nonzero(still & (trace["accel0_mps2"] > 0.0))) * scenario.dt_s,
        "fallbacks": res.statuses.get("fallback", 0),
        "revised_steps": res.statuses.get("revised", 0),
        "steps": res.steps,
        "simulated_s": float(trace["t_s"][-1]),
        "runtime_s": time.perf_counter() - wall0,
        "revise_ms_mean": float(np.mean(solve)) if len(solve) else 0.0,
        "revise_ms_max": float(np.max(solve)) if len(solve) else 0.0,
        "failures": [f.to_json() for f in res.failures],
    }
    return RunResult(scenario=scenario.name, mode=mode, supplementary=supplementary, metrics=metrics,
                     trace=trace, collisions=collisions)
