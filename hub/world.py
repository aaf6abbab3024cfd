"""The one in-process world loop: a simulated world, the fleet's perception, the fleet's worker, the one
vehicle model. Pure and deterministic (no network, no wall clock in the loop; the clock is the world's).

Every closed loop of Revisor drives this loop: the paper's scenarios (:mod:`hub.closed_loop`), the SUMO
experiment (:mod:`hub.experiments.sumo_run`) and the tests' closed loops. Only the *world* differs: a
:class:`World` adapter says what is really there and moves everything that is not an ego. What happens
between the world and the egos' wheels is the fleet's own code, so a figure measured here is a figure of
the fleet:

1. **truth**: ``world.bodies(t)``: every vehicle (egos included) as a :class:`Body`, with the irregular
   parts it carries (``extras``: a load, an opened door; polygons in its own frame);
2. **contacts**: every ego's body and extras against every other body and its extras, separating-axis
   test of :func:`revisor.geometry.rectangles_overlap` (touching is no contact); the world decides what a
   contact means (:meth:`World.on_contacts`: end the run, or tow the other away);
3. **perception** as the fleet builds it (:func:`perceive`): the detector's boxes in
   :data:`revisor.geometry.BOX_COLUMNS` as a BEV camera measures them (poses and sizes, no velocity, no
   id; egos included: the worker recognises each ego in its own scene by its footprint), missed and
   noised by a seeded :class:`perception_bridge.camera.DetectorNoise`;
   if the world has an occupancy grid, one grid window around each ego rasterised by the fleet's camera
   (:func:`perception_bridge.camera.render_frame`: bodies and extras) and converted by the bridge's
   :func:`perception_bridge.camera.supplement_frame`; all of it fused by the hub's
   :func:`hub.fusion.fuse` (absorption margin widened to two grid cells, as the hub does),
   tracked across frames by one :class:`hub.tracking.Tracker` per run (track ids, estimated velocity and
   acceleration with their uncertainty) and parsed by the worker's
   :func:`revision_worker.requests.parse_scene`;
4. **the worker**: :class:`revision_worker.cycle.WorkerCycle`, the pure cycle of ``revisor worker``, fed
   with the egos' states, their planners' nominal commands (``world.nominal``) and the scene, on the
   simulated clock ``now_ns = t``: the same ego exclusion, obstacle selection, road window
   (``world.roads.road_for``), stale rules and fallback as the fleet;
5. **the egos' wheels**: the revised command (or, when the worker sends none, the last one for up to the
   watchdog time and then full braking holding the wheel, as ``vehicle_agents.agent``) moves each ego by
   :func:`vehicle_agents.dynamics.step`; ``world.advance`` moves the rest of the world.

Failures are never silent: a worker cycle that raises, a command whose reason says the revision failed
or the request was invalid, or an ego with a fresh nominal that got no command is a :class:`Failure`,
listed in the result with the request saved as JSON under ``failure_dir`` (if given). The ego then gets
what the fleet's vehicle would get (the worker's fallback, or the watchdog), never its nominal.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import shapely
from numpy.typing import NDArray

from hub.fusion import CameraObservation, FusionParams, fuse
from hub.tracking import Tracker, TrackerParams
from perception_bridge.camera import (
    CameraFrame,
    CameraSpec,
    DetectorNoise,
    ObjectTruth,
    render_frame,
    supplement_frame,
)
from revision_worker.cycle import WorkerCycle
from revision_worker.requests import EgoState, Nominal, SceneArrays, parse_scene
from revisor.geometry import BOX_COLUMNS, KIND_DETECTED, KIND_SUPPLEMENTARY, box_corners, rectangles_overlap
from revisor.maps import Road, RoadMap
from revisor.reference_path import ReferencePath
from revisor.vehicle import VehicleParams
from vehicle_agents.dynamics import VehicleState, step

__all__ = ["NO_NOISE", "WATCHDOG_S", "Body", "Contact", "Failure", "GridWindow", "Perception", "StepRecord",
           "World", "WorldResult", "ego_state_of", "failure_reason", "perceive", "perception_tracker",
           "run_world", "single_road_map"]

WATCHDOG_S = 0.2  # the vehicles' watchdog time (vehicle_agents.agent)
NO_NOISE = DetectorNoise(pos_sigma_m=0.0, yaw_sigma_rad=0.0, miss_prob=0.0)
_N_COLS = len(BOX_COLUMNS)
#: Reasons of the worker's fallback that mean the revision itself failed (not a defined safe fallback).
FAILURE_PREFIXES = ("revision failed", "invalid request", "revise refused")


# ------------------------------------------------------------------------------------------ the world
@dataclass(frozen=True)
class Body:
    """One vehicle as it really is: the body rectangle, its speed along its heading, and its extras."""

    id: str
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    length_m: float
    width_m: float
    extras: tuple[NDArray[np.float64], ...] = ()  # convex polygons in the vehicle frame (x fwd, y left)
    extra_kind: str = "extra"  # how a contact with an extra is named: "{id}:{extra_kind}[{i}]"

    def truth(self) -> ObjectTruth:
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        return ObjectTruth(self.id, self.x_m, self.y_m, self.yaw_rad, self.length_m, self.width_m,
                           self.speed_mps * c, self.speed_mps * s, self.extras)

    def parts(self) -> list[tuple[str, NDArray[np.float64]]]:
        """(name, world corners) of the body and of each extra."""
        out = [(self.id, box_corners(self.x_m, self.y_m, self.length_m, self.width_m, self.yaw_rad))]
        if self.extras:
            c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
            rot = np.array([[c, s], [-s, c]])
            out += [(f"{self.id}:{self.extra_kind}[{i}]", np.asarray(p, dtype=np.float64) @ rot
                     + (self.x_m, self.y_m)) for i, p in enumerate(self.extras)]
        return out

    @property
    def reach_m(self) -> float:
        r = 0.5 * math.hypot(self.length_m, self.width_m)
        for p in self.extras:
            r = max(r, float(np.hypot(p[:, 0], p[:, 1]).max()))
        return r


@dataclass(frozen=True)
class Contact:
    """An ego's part overlapping another vehicle's part at ``t_s``."""

    t_s: float
    ego: str
    other: str  # the other vehicle's id
    part: str  # the other's part: its id, or "{id}:{extra_kind}[{i}]"


class Roads(Protocol):
    def road_for(self, x_m: float, y_m: float) -> dict[str, Any]: ...


class World(Protocol):
    """What the loop needs of a simulated world (a scenario, SUMO, a test's script)."""

    dt_s: float
    roads: Roads | None  # the worker's road lookup (``road_for(x, y)``); None = requests without a road

    def egos(self) -> Mapping[str, VehicleParams]:
        """The vehicles the worker revises, with their shape and actuators (fixed for the run)."""
        ...

    def ego_state(self, vehicle_id: str) -> VehicleState:
        """An ego's current state (the loop moves the egos and hands them back through ``advance``)."""
        ...

    def ego_extras(self, vehicle_id: str) -> tuple[NDArray[np.float64], ...]:
        """The parts an ego declares in its state message (its own load or door), vehicle frame."""
        ...

    def bodies(self, t_s: float) -> list[Body]:
        """Every vehicle really there now, egos included."""
        ...

    def on_contacts(self, contacts: list[Contact], t_s: float) -> bool:
        """The egos' new contacts this step (possibly none); True ends the run."""
        ...

    def finished(self, t_s: float) -> bool:
        """True when the run is over for a reason of the world's (a goal reached)."""
        ...

    def nominal(self, vehicle_id: str, t_s: float, bodies: Sequence[Body]) -> tuple[float, float]:
        """The ego planner's nominal command (accel_mps2, steer_rad) now."""
        ...

    def advance(self, ego_states: Mapping[str, VehicleState], t_s: float) -> None:
        """Take the egos' new states and move everything else by ``dt_s``."""
        ...

    def departure_m(self, vehicle_id: str) -> float:
        """How far the ego is beyond its drivable area now (0 inside), for the metrics."""
        ...


def single_road_map(name: str, centerline: ReferencePath, left_m: float, right_m: float,
                    vehicle: VehicleParams, lane_lines_m: Sequence[float] = ()) -> RoadMap:
    """A one-road :class:`revisor.maps.RoadMap` (for :class:`revision_worker.requests.RoadWindows`: the
    worker's own road windows on a scenario's road; ``lane_lines_m``: its lane lines, increasing)."""
    pts = centerline.points_m
    lo, hi = pts.min(axis=0) - (left_m - right_m), pts.max(axis=0) + (left_m - right_m)
    road = Road(id=name, path=centerline, left_m=float(left_m), right_m=float(right_m), zones=(),
                lane_lines_m=tuple(sorted(float(d) for d in lane_lines_m if right_m < d < left_m)))
    return RoadMap(name=name, scale=vehicle.length_m / 4.5, lane_width_m=float(left_m - right_m),
                   speed_limit_mps=vehicle.speed_max_mps, bounds_m=(float(lo[0]), float(lo[1]),
                                                                    float(hi[0]), float(hi[1])),
                   vehicle=vehicle, roads={name: road}, lanes={}, cameras=(), static_objects=(), raw={})


# ------------------------------------------------------------------------------------------ perception
@dataclass(frozen=True)
class GridWindow:
    """A world-aligned occupancy grid around each ego (origin snapped to the cells: no shimmer)."""

    resolution_m: float
    half_size_m: float

    def camera(self, name: str, x_m: float, y_m: float) -> CameraSpec:
        res = self.resolution_m
        n = round(2.0 * self.half_size_m / res)
        x0 = math.floor((x_m - self.half_size_m) / res) * res
        y0 = math.floor((y_m - self.half_size_m) / res) * res
        return CameraSpec(name, x0, y0, x0 + n * res, y0 + n * res, res)


@dataclass(frozen=True)
class Perception:
    """What the world's sensors give: the detector (range, noise, misses) and the grid around each ego."""

    detector_range_m: float | None = None  # vehicles within this distance of some ego (None: all)
    noise: DetectorNoise = NO_NOISE
    grid: GridWindow | None = None
    supplementary: bool = True  # False: the grid is not converted (the paper's ablation)
    period_s: float | None = None  # a frame every period (None: every step)
    static_polygons: tuple[NDArray[np.float64], ...] = ()  # debris, world frame (grid only)
    seed: int = 0


def _detect(bodies: Sequence[Body], centres: Sequence[tuple[float, float]], p: Perception,
            rng: np.random.Generator) -> tuple[NDArray[np.float64], list[str]]:
    """The detector's boxes (N, 8), main body only, as a BEV camera measures them: noisy poses and sizes,
    no velocity (``vx = vy = 0``) and no id (labels ""); noise and misses drawn for every vehicle in range,
    missed or not (one miss does not shift the others' random stream). Also returns which vehicle each box
    shows (ground truth, for metrics; never given to the fusion)."""
    seen = []
    for b in bodies:
        if p.detector_range_m is None or any(math.hypot(b.x_m - x, b.y_m - y) <= p.detector_range_m
                                             for x, y in centres):
            seen.append(b)
    n, nz = len(seen), p.noise
    d_pos = rng.normal(0.0, nz.pos_sigma_m, (n, 2)) if nz.pos_sigma_m > 0 else np.zeros((n, 2))
    d_yaw = rng.normal(0.0, nz.yaw_sigma_rad, n) if nz.yaw_sigma_rad > 0 else np.zeros(n)
    hit = rng.random(n) >= nz.miss_prob if nz.miss_prob > 0 else np.ones(n, dtype=bool)
    rows, truth = [], []
    for i in np.flatnonzero(hit).tolist():
        b = seen[i]
        yaw = math.remainder(b.yaw_rad + float(d_yaw[i]), math.tau)
        rows.append([b.x_m + d_pos[i, 0], b.y_m + d_pos[i, 1], b.length_m, b.width_m, yaw, 0.0, 0.0,
                     KIND_DETECTED])
        truth.append(b.id)
    return np.asarray(rows, dtype=np.float64).reshape(-1, _N_COLS), truth


def perception_tracker(perception: Perception, vehicle_length_m: float) -> Tracker:
    """The hub's tracker for a world whose vehicles are ``vehicle_length_m`` long (the map's scale), with
    the detector's noise and the grid's resolution of ``perception``."""
    res = perception.grid.resolution_m if perception.grid is not None else None
    return Tracker(TrackerParams.for_scale(vehicle_length_m / 4.5, pos_sigma_m=perception.noise.pos_sigma_m,
                                           resolution_m=res))


def perceive(bodies: Sequence[Body], egos: Mapping[str, tuple[float, float]], p: Perception, now_ns: int,
             rng: np.random.Generator, seq: int = 0, tracker: Tracker | None = None
             ) -> tuple[SceneArrays, NDArray[np.float64], list[str]]:
    """One perception frame at ``now_ns``: the worker's :class:`SceneArrays`, and the fused, tracked
    scene's (M, 12) ``SCENE_COLUMNS`` rows and track ids (for telemetry: ``kind`` tells the supplementary
    boxes apart).

    ``egos``: id -> (x, y) of the vehicles the grid windows follow. ``tracker``: the hub's tracks, kept
    across frames by the caller (:func:`run_world`); without one every object of this frame is new
    (velocity unknown).
    """
    boxes, _truth = _detect(bodies, list(egos.values()), p, rng)
    labels = [""] * len(boxes)
    observations: list[CameraObservation] = []
    params = FusionParams()
    if p.grid is not None and p.supplementary:
        truths = [b.truth() for b in bodies]
        still = np.random.default_rng(0)  # render_frame draws nothing with NO_NOISE
        for vid, (x, y) in egos.items():
            cam = p.grid.camera(f"grid:{vid}", x, y)
            grid = render_frame(cam, truths, p.static_polygons, noise=NO_NOISE, rng=still).grid
            frame = CameraFrame(cam.name, boxes, labels, grid, cam.resolution_m, cam.origin_xy_m)
            observations.append(CameraObservation(cam.name, now_ns, boxes, labels,
                                                  supplement_frame(frame, p.noise)))
        params = params.for_grid(p.grid.resolution_m)  # as the hub's fusion policy does
    else:
        observations.append(CameraObservation("detector", now_ns, boxes, labels))
    if tracker is None:
        length = float(np.median(boxes[:, 2])) if len(boxes) else 4.5
        tracker = perception_tracker(p, length)
    scene = fuse(observations, now_ns, params, tracker)
    stamp = scene.stamp_ns if scene.stamp_ns is not None else now_ns
    header: dict[str, Any] = {"labels": list(scene.labels), "stamp_ns": stamp, "seq": seq}
    if p.grid is not None and p.supplementary:
        header["resolution_m"] = p.grid.resolution_m
    return parse_scene(scene.obstacles, header), scene.obstacles, list(scene.labels)


# ------------------------------------------------------------------------------------------ results
@dataclass(frozen=True)
class Failure:
    """A revision that failed: never a silent nominal. ``request_file``: the request as JSON (if saved)."""

    t_s: float
    vehicle_id: str
    reason: str
    request_file: str | None

    def to_json(self) -> dict[str, Any]:
        return {"t_s": round(self.t_s, 6), "vehicle_id": self.vehicle_id, "reason": self.reason,
                "request_file": self.request_file}


@dataclass(frozen=True)
class StepRecord:
    """One ego at one step: what it was, what its planner wanted, what the worker said, what it applied."""

    t_s: float
    vehicle_id: str
    state: VehicleState
    nominal: tuple[float, float]
    command: tuple[float, float]  # what reached the wheels' command input
    body: dict[str, Any] | None  # the worker's revised body (None: no command, the watchdog acted)
    min_distance_m: float  # to any other vehicle part now
    departure_m: float
    n_supplementary: int  # supplementary boxes in the fused scene


@dataclass
class WorldResult:
    steps: int = 0
    simulated_s: float = 0.0
    contacts: list[Contact] = field(default_factory=list)
    failures: list[Failure] = field(default_factory=list)
    statuses: dict[str, int] = field(default_factory=dict)  # over all egos and steps ("watchdog" too)
    solve_us: list[float] = field(default_factory=list)
    final_bodies: list[Body] = field(default_factory=list)  # the world at the end (or at the stop)
    final_records: dict[str, StepRecord] = field(default_factory=dict)


def failure_reason(body: Mapping[str, Any] | None) -> str | None:
    """Why a worker body is a failure (the revision raised / the request was refused), else None."""
    if body is None:
        return None
    reason = str(body.get("reason") or "")
    return reason if body.get("status") == "fallback" and reason.startswith(FAILURE_PREFIXES) else None


def _jsonable(value: Any) -> Any:
    if isinstance(value, ReferencePath):
        return value.points_m.tolist()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    return value


def _save_failure(failure_dir: Path | None, tag: str, t_s: float, vid: str, reason: str,
                  request: Any) -> str | None:
    if failure_dir is None:
        return None
    failure_dir.mkdir(parents=True, exist_ok=True)
    path = failure_dir / f"{tag}{vid}_t{t_s:09.3f}.json"
    path.write_text(json.dumps({"t_s": t_s, "vehicle_id": vid, "reason": reason,
                                "request": _jsonable(request)}, indent=1) + "\n", encoding="utf-8")
    return str(path)


# ------------------------------------------------------------------------------------------ contacts
def _contacts(bodies: Sequence[Body], ego_ids: Sequence[str], t_s: float
              ) -> tuple[list[Contact], dict[str, float]]:
    """Every ego part against every other vehicle's parts (SAT); min distance per ego (shapely)."""
    parts = {b.id: b.parts() for b in bodies}
    by_id = {b.id: b for b in bodies}
    contacts, dist = [], {}
    for vid in ego_ids:
        ego = by_id.get(vid)
        if ego is None:
            continue
        mine = parts[vid]
        mine_poly = shapely.union_all(shapely.polygons([c for _, c in mine]))
        best = math.inf
        for other in bodies:
            if other.id == vid:
                continue
            if math.hypot(other.x_m - ego.x_m, other.y_m - ego.y_m) > ego.reach_m + other.reach_m + 50.0:
                continue
            theirs = parts[other.id]
            d = shapely.distance(mine_poly, shapely.polygons([c for _, c in theirs]))
            best = min(best, float(np.min(d)))
            if float(np.min(d)) > 0.0:
                continue
            hit = next((name for name, c in theirs if any(rectangles_overlap(m, c) for _, m in mine)), None)
            if hit is not None:
                contacts.append(Contact(t_s, vid, other.id, hit))
        dist[vid] = best
    return contacts, dist


# ------------------------------------------------------------------------------------------ the loop
def ego_state_of(vid: str, s: VehicleState, p: VehicleParams, extras: tuple[NDArray[np.float64], ...],
               stamp_ns: int) -> EgoState:
    """What the worker decodes from the ego's state message (``vehicle_agents.agent.state_message``)."""
    limits = {"accel_min_mps2": p.accel_min_mps2, "accel_max_mps2": p.accel_max_mps2,
              "steer_max_rad": p.steer_max_rad}
    return EgoState(vid, s.x_m, s.y_m, s.yaw_rad, s.speed_mps, p.length_m, p.width_m, p.wheelbase_m, stamp_ns,
                    limits, tuple(np.asarray(e, dtype=np.float64) for e in extras), s.steer_rad, s.accel_mps2)


def run_world(world: World, *, mode: str, perception: Perception, duration_s: float,
              stale_ms: float = 200.0, params: Mapping[str, Any] | None = None,
              failure_dir: Path | str | None = None, failure_tag: str = "",
              observer: Callable[[StepRecord], None] | None = None,
              on_world: Callable[[float, list[Body]], None] | None = None) -> WorldResult:
    """Run ``world`` for ``duration_s`` (or until it stops) with the fleet's perception and worker in
    ``mode``. ``observer`` gets every ego's :class:`StepRecord`; ``on_world`` the bodies of every step
    (the last call is the step the run ended on)."""
    fdir = Path(failure_dir) if failure_dir is not None else None
    dt = world.dt_s
    ego_params = dict(world.egos())
    ego_ids = list(ego_params)
    cyc = WorkerCycle(world.roads, mode=mode, stale_ms=stale_ms, params=params)
    rng = np.random.default_rng([perception.seed, 11])
    tracker = perception_tracker(perception, max((p.length_m for p in ego_params.values()), default=4.5))
    result = WorldResult()
    last_cmd: dict[str, tuple[float, tuple[float, float]]] = {}
    period_ns = None if perception.period_s is None else round(perception.period_s * 1e9)
    next_frame_ns = 0
    n_steps = round(duration_s / dt)
    seq = 0
    n_sup = 0
    for k in range(n_steps + 1):
        t = k * dt
        now_ns = round(t * 1e9)
        bodies = world.bodies(t)
        contacts, dist = _contacts(bodies, ego_ids, t)
        result.contacts += contacts
        stop = world.on_contacts(contacts, t)
        if contacts:
            bodies = world.bodies(t)  # the world may have towed vehicles away
        result.final_bodies = bodies
        if on_world is not None:
            on_world(t, bodies)
        result.simulated_s = t
        if stop or k == n_steps or world.finished(t):
            for vid in ego_ids:
                rec = StepRecord(t, vid, world.ego_state(vid), (math.nan, math.nan), (math.nan, math.nan),
                                 None, dist.get(vid, math.inf), world.departure_m(vid), n_sup)
                result.final_records[vid] = rec
                if observer is not None:
                    observer(rec)
            break
        # ---- the worker's inputs: states, nominals, the scene (a frame per perception period)
        states = {vid: world.ego_state(vid) for vid in ego_ids}
        nominals: dict[str, tuple[float, float]] = {}
        for vid in ego_ids:
            cyc.set_state(vid, ego_state_of(vid, states[vid], ego_params[vid], world.ego_extras(vid), now_ns),
                          now_ns)
            nominals[vid] = world.nominal(vid, t, bodies)
            cyc.set_nominal(vid, Nominal(float(nominals[vid][0]), float(nominals[vid][1]), now_ns, k), now_ns)
        if period_ns is None or now_ns >= next_frame_ns:
            if period_ns is not None:
                next_frame_ns += period_ns
            scene, rows, _ = perceive(bodies, {v: (states[v].x_m, states[v].y_m) for v in ego_ids},
                                      perception, now_ns, rng, seq, tracker)
            seq += 1
            n_sup = int(np.count_nonzero(rows[:, 7] == KIND_SUPPLEMENTARY)) if len(rows) else 0
            cyc.set_scene(scene, now_ns)
        # ---- one worker cycle
        try:
            bodies_out = dict(cyc.step(now_ns))
        except Exception as exc:  # the cycle never raises by design: if it does, it is a failure
            bodies_out = {}
            requests = cyc.last_requests()
            for vid in ego_ids:
                reason = f"worker cycle raised {exc!r}"
                path = _save_failure(fdir, failure_tag, t, vid, reason, requests.get(vid) or {
                    "ego": states[vid].__dict__, "nominal": nominals[vid]})
                result.failures.append(Failure(t, vid, reason, path))
        requests = cyc.last_requests()
        # ---- the egos' wheels
        new_states: dict[str, VehicleState] = {}
        for vid in ego_ids:
            p = ego_params[vid]
            body = bodies_out.get(vid)
            why = failure_reason(body)
            if body is None and not any(f.t_s == t and f.vehicle_id == vid for f in result.failures):
                why = "the worker sent no command for a vehicle with a fresh nominal"
            if why is not None:
                path = _save_failure(fdir, failure_tag, t, vid, why, requests.get(vid))
                result.failures.append(Failure(t, vid, why, path))
            if body is not None:
                cmd = (float(body["accel_mps2"]), float(body["steer_rad"]))
                last_cmd[vid] = (t, cmd)
                status = str(body.get("status", "?"))
                if body.get("solve_us") is not None:
                    result.solve_us.append(float(body["solve_us"]))
            elif vid in last_cmd and t - last_cmd[vid][0] <= WATCHDOG_S + 1e-9:
                cmd, status = last_cmd[vid][1], "held"
            else:  # the vehicle's watchdog: full braking, holding the wheel
                cmd, status = (p.accel_min_mps2, states[vid].steer_rad), "watchdog"
            result.statuses[status] = result.statuses.get(status, 0) + 1
            rec = StepRecord(t, vid, states[vid], nominals[vid], cmd, body, dist.get(vid, math.inf),
                             world.departure_m(vid), n_sup)
            if observer is not None:
                observer(rec)
            new_states[vid] = step(states[vid], p, cmd[0], cmd[1], dt)
        result.steps += 1
        world.advance(new_states, t)
    return result
