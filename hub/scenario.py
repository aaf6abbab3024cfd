"""Scenario files: load and validate the data that describes one of the paper's section-IV experiments.

Consumes ``hub/scenarios/NAME.json`` (one file per scenario) or any dict of the same form; produces a frozen
:class:`Scenario` that :mod:`hub.closed_loop` runs. Nothing here moves a vehicle.

A scenario file holds (every length in metres, every time in seconds, angles as their key says)::

    name, title, paper, description            strings; name equals the file's stem
    dt_s (0.005..0.1), duration_s, short_duration_s (optional: the CI form)
    road: {centerline, left_m (> 0), right_m (< 0), lane_lines_m: [d, ...] (plots; with the edges the lanes
          of the fault rule, revisor.fault)}
        centerline: [[x, y], ...]  or  {start_xy_m, heading_deg, step_m, segments: [{length_m, radius_m?}]}
        (a segment with radius_m is an arc, left turn positive; arcs are sampled every step_m)
    ego: {lane_offset_m, s_m, speed_mps, vehicle, planner, lane_change (optional)}
        lane_change (also accepted as planner.lane_change): {at_s, to_offset_m, duration_s}: the nominal
        planner steers from lane_offset_m to to_offset_m along a smoothstep over [at_s, at_s + duration_s]
        (seconds of scenario time), blind to the vehicles in the target lane: its IDM keeps watching the
        lane it leaves until the move is over, then the target lane
    vehicles: [{id, lane_offset_m, s_m, speed_mps, vehicle, planner, behaviour, load, direction, path}, ...]
        vehicle: {preset: car|truck|mini, ...any VehicleParams field to override}
        planner: {desired_speed_mps, time_headway_s, min_gap_m, accel_mps2, comfort_decel_mps2,
                  lookahead_time_s, min_lookahead_m, leader_window_m, brake_limit_mps2,
                  reacts_to_ego (background vehicles only; default false: blind to the ego, a free-road IDM;
                  true: its IDM follows the ego when the ego is ahead within leader_window_m of its line)}
        behaviour: {kind: lane_follow} | {kind: brake, at_s, decel_mps2, until_speed_mps}
                 | {kind: cut_in, at_s, to_offset_m, duration_s, accel_mps2}
                   (accel_mps2 < 0: a swerve-in while braking, clamped to the vehicle's accel_min_mps2)
                 | {kind: swerve, at_s, offset_m, duration_s, hold_s}
                 | {kind: stop_and_go, at_s, decel_mps2, hold_s, accel_mps2}
                   (brakes at decel_mps2 from at_s to a standstill, stands hold_s, then accelerates at
                   accel_mps2 until it is back at its desired speed; its IDM takes over from there)
        load: [{x_m, y_m, length_m, width_m}, ...]  parts sticking out of the body, in the vehicle frame
              (x forward, y left); visible only in the occupancy grid
        direction: along | oncoming (default along): an oncoming vehicle drives against the direction of its
              reference line (toward decreasing s, heading reversed); s_m, lane_offset_m and every offset
              of its behaviour stay in the reference's own frame (left of the centerline positive)
        path: [[x, y], ...] (>= 2 points; optional): the vehicle's own reference line instead of the road's
              centerline (crossing traffic); s_m, lane_offset_m and behaviour offsets are along/beside it
    perception: {grid: {resolution_m, half_size_m}, detector: {pos_sigma_m, yaw_sigma_rad, miss_prob, seed}}
        (optional) grid: rasterise an occupancy grid around the ego; detector: the detector's Gaussian pose
        noise (1 sigma) and miss probability per frame, drawn from ``seed`` (default: exact poses, no miss)
    revision: {params: {...}}  (optional tuning handed to revision_worker.revise unchanged)

Unknown keys are rejected with the key's path (``vehicles[2].behaviour.kynd``), as are wrong types and
out-of-range values: every problem is an ``InputError`` (a ``ValueError``) naming the file and the path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from revisor.datafile import read_data_file
from revisor.errors import InputError, finite_number
from revisor.vehicle import VehicleParams

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"

#: Vehicle shapes a file can start from; every field can still be overridden in the file.
PRESETS: dict[str, VehicleParams] = {
    "car": VehicleParams(),
    "truck": VehicleParams(length_m=10.0, width_m=2.5, wheelbase_m=6.0, accel_min_mps2=-5.0,
                           accel_max_mps2=1.5, steer_max_rad=0.5, speed_max_mps=30.0),
    # MCCT mini-vehicle (~1:10): the sandbox cars of the paper's physical validation.
    "mini": VehicleParams(length_m=0.45, width_m=0.18, wheelbase_m=0.27, accel_min_mps2=-3.0,
                          accel_max_mps2=1.5, steer_max_rad=0.5, steer_rate_max_radps=4.0,
                          speed_max_mps=2.0, actuator_tau_s=0.05),
}

BEHAVIOUR_KINDS = ("lane_follow", "brake", "cut_in", "swerve", "stop_and_go")
DIRECTIONS = ("along", "oncoming")


# ----------------------------------------------------------------------------------------------------------
# The validated, frozen form
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RoadSpec:
    centerline_m: np.ndarray  # (N, 2), densely sampled
    left_m: float  # drivable area, signed offsets from the centerline (left positive)
    right_m: float
    lane_lines_m: tuple[float, ...] = ()


@dataclass(frozen=True)
class PlannerSpec:
    """The ego's and the background vehicles' planner settings (LaneFollower + IDM)."""

    desired_speed_mps: float
    time_headway_s: float = 1.2
    min_gap_m: float = 2.0
    accel_mps2: float = 1.5
    comfort_decel_mps2: float = 2.0
    lookahead_time_s: float = 1.0
    min_lookahead_m: float = 2.0
    leader_window_m: float = 0.8
    # The nominal command's braking authority (an ACC brakes at most ~3.5 m/s2, ISO 15622); the revision
    # may still use the vehicle's full actuator range. None = the vehicle's own limit.
    brake_limit_mps2: float | None = None
    # A background vehicle's IDM: False (the default, what BVs always did) = a free road, blind to the ego
    # (and to every other vehicle): the disturbance. True = it follows the ego as its leader.
    reacts_to_ego: bool = False


@dataclass(frozen=True)
class Behaviour:
    kind: str = "lane_follow"
    at_s: float = 0.0
    decel_mps2: float = 0.0  # brake / stop_and_go (> 0)
    until_speed_mps: float = 0.0  # brake
    to_offset_m: float = 0.0  # cut_in: final lateral offset from the reference line (road centerline)
    offset_m: float = 0.0  # swerve: lateral excursion relative to the lane
    duration_s: float = 0.0  # cut_in / swerve: time of the lateral move
    hold_s: float = 0.0  # swerve: time at the excursion; stop_and_go: time standing still
    # cut_in: longitudinal acceleration during the move (None = planner; < 0 brakes while swerving in);
    # stop_and_go: the drive-off acceleration (> 0)
    accel_mps2: float | None = None


@dataclass(frozen=True)
class LoadPart:
    """A rectangle fixed to a vehicle's body frame (x forward, y left), seen only by the grid."""

    x_m: float
    y_m: float
    length_m: float
    width_m: float


@dataclass(frozen=True)
class LaneChange:
    """The ego planner's lane change: from ``lane_offset_m`` to ``to_offset_m`` (offsets from the road
    centerline), a smoothstep over ``[at_s, at_s + duration_s]`` of scenario time."""

    at_s: float
    to_offset_m: float
    duration_s: float


@dataclass(frozen=True)
class VehicleSpec:
    id: str
    lane_offset_m: float
    s_m: float
    speed_mps: float
    params: VehicleParams
    planner: PlannerSpec
    behaviour: Behaviour = field(default_factory=Behaviour)
    load: tuple[LoadPart, ...] = ()
    lane_change: LaneChange | None = None  # the ego only
    direction: str = "along"  # "along" | "oncoming" (background vehicles)
    path: np.ndarray | None = None  # (N, 2): its own reference line instead of the road's centerline

    @property
    def oncoming(self) -> bool:
        return self.direction == "oncoming"


@dataclass(frozen=True)
class GridSpec:
    resolution_m: float
    half_size_m: float


@dataclass(frozen=True)
class DetectorSpec:
    """The detector's imperfections (``perception.detector``); all 0: exact poses, every vehicle seen."""

    pos_sigma_m: float = 0.0
    yaw_sigma_rad: float = 0.0
    miss_prob: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class Scenario:
    name: str
    title: str
    paper: str
    description: str
    dt_s: float
    duration_s: float
    short_duration_s: float
    road: RoadSpec
    ego: VehicleSpec
    vehicles: tuple[VehicleSpec, ...]
    grid: GridSpec | None = None
    revision_params: dict[str, Any] = field(default_factory=dict)
    detector: DetectorSpec = DetectorSpec()

    def shortened(self) -> Scenario:
        """The CI form: the same scenario, cut to ``short_duration_s``."""
        return replace(self, duration_s=self.short_duration_s)


# ----------------------------------------------------------------------------------------------------------
# A small reader that tracks which keys were used and names the path in every error
# ----------------------------------------------------------------------------------------------------------

_REQUIRED = object()


class _Obj:
    def __init__(self, data: Any, path: str, where: str) -> None:
        if not isinstance(data, dict):
            raise InputError(f"{where}: {path or 'the top level'} must be an object, "
                             f"got {type(data).__name__}")
        self.data, self.path, self.where = data, path, where
        self.used: set[str] = set()

    def _key(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def error(self, key: str, problem: str) -> InputError:
        return InputError(f"{self.where}: {self._key(key)}: {problem}")

    def check_keys(self, allowed: set[str]) -> None:
        """Reject unknown keys first, so a typo is reported as a typo and not as a missing key."""
        for key in self.data:
            if key not in allowed:
                raise self.error(key, f"unknown key (allowed: {', '.join(sorted(allowed))})")

    def raw(self, key: str, default: Any = _REQUIRED) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is _REQUIRED:
                raise self.error(key, "missing")
            return default
        return self.data[key]

    def num(self, key: str, default: Any = _REQUIRED, *, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False) -> float:
        value = self.raw(key, default)
        if value is None and default is None:
            return None  # type: ignore[return-value]
        try:
            value = finite_number(value, "value")
        except InputError:
            raise self.error(key, f"must be a finite number, got {value!r}") from None
        if lo is not None and (value <= lo if lo_open else value < lo):
            raise self.error(key, f"must be {'>' if lo_open else '>='} {lo}, got {value}")
        if hi is not None and value > hi:
            raise self.error(key, f"must be <= {hi}, got {value}")
        return value

    def text(self, key: str, default: Any = _REQUIRED, *, choices: tuple[str, ...] | None = None) -> str:
        value = self.raw(key, default)
        if not isinstance(value, str):
            raise self.error(key, f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(key, f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def obj(self, key: str, default: Any = _REQUIRED) -> _Obj | None:
        value = self.raw(key, default)
        if value is None and default is None:
            return None
        return _Obj(value, self._key(key), self.where)

    def items(self, key: str, default: Any = _REQUIRED) -> list[tuple[str, Any]]:
        value = self.raw(key, default)
        if not isinstance(value, list):
            raise self.error(key, f"must be a list, got {type(value).__name__}")
        return [(f"{self._key(key)}[{i}]", v) for i, v in enumerate(value)]


# ----------------------------------------------------------------------------------------------------------
# Sections
# ----------------------------------------------------------------------------------------------------------


def _sample_segments(spec: _Obj) -> np.ndarray:
    spec.check_keys({"start_xy_m", "heading_deg", "step_m", "segments"})
    start = spec.raw("start_xy_m", [0.0, 0.0])
    if (not isinstance(start, list) or len(start) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in start)):
        raise spec.error("start_xy_m", f"must be [x_m, y_m], got {start!r}")
    heading = math.radians(spec.num("heading_deg", 0.0))
    step_m = spec.num("step_m", 0.5, lo=0.05, hi=10.0)
    x, y = float(start[0]), float(start[1])
    points = [(x, y)]
    segs = spec.items("segments")
    if not segs:
        raise spec.error("segments", "needs at least one segment")
    for path, raw in segs:
        seg = _Obj(raw, path, spec.where)
        seg.check_keys({"length_m", "radius_m"})
        length = seg.num("length_m", lo=0.0, lo_open=True, hi=1e5)
        radius = seg.num("radius_m", None)
        if radius is not None and abs(radius) < 1.0:
            raise seg.error("radius_m", f"must satisfy |radius_m| >= 1 (left turn positive), got {radius}")
        n = max(1, math.ceil(length / step_m))
        ds = length / n
        for _ in range(n):
            if radius is None:
                x += ds * math.cos(heading)
                y += ds * math.sin(heading)
            else:
                # Exact chord of the arc: stays on the circle however coarse the step.
                dth = ds / radius
                chord = 2.0 * radius * math.sin(0.5 * dth)
                x += chord * math.cos(heading + 0.5 * dth)
                y += chord * math.sin(heading + 0.5 * dth)
                heading += dth
            points.append((x, y))
    return np.asarray(points, dtype=np.float64)


def _road(o: _Obj) -> RoadSpec:
    o.check_keys({"centerline", "left_m", "right_m", "lane_lines_m"})
    raw = o.raw("centerline")
    if isinstance(raw, dict):
        pts = _sample_segments(_Obj(raw, o._key("centerline"), o.where))
    else:
        try:
            pts = np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise o.error("centerline", f"must be [[x_m, y_m], ...] or a segments object: {exc}") from None
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2 or not np.all(np.isfinite(pts)):
            raise o.error("centerline", "must be at least two finite [x_m, y_m] points")
    left = o.num("left_m", lo=0.0, lo_open=True)
    right = o.num("right_m", hi=-1e-9)
    lines = []
    for path, v in o.items("lane_lines_m", []):
        lines.append(finite_number(v, f"{o.where}: {path}"))
    return RoadSpec(centerline_m=pts, left_m=left, right_m=right, lane_lines_m=tuple(lines))


_PARAM_FIELDS = {f.name for f in fields(VehicleParams)}


def _vehicle_params(o: _Obj) -> VehicleParams:
    o.check_keys({"preset"} | _PARAM_FIELDS)
    base = PRESETS[o.text("preset", "car", choices=tuple(PRESETS))]
    overrides = {name: o.num(name, lo=0.0, lo_open=True) for name in sorted(_PARAM_FIELDS - {
        "accel_min_mps2", "actuator_tau_s"}) if name in o.data}
    if "accel_min_mps2" in o.data:
        overrides["accel_min_mps2"] = o.num("accel_min_mps2", hi=-1e-9)
    if "actuator_tau_s" in o.data:
        overrides["actuator_tau_s"] = o.num("actuator_tau_s", lo=0.0)
    params = replace(base, **overrides)
    if params.steer_max_rad >= 0.5 * math.pi:
        raise o.error("steer_max_rad", f"must be < pi/2, got {params.steer_max_rad}")
    return params


def _planner(o: _Obj, *, ego: bool) -> PlannerSpec:
    allowed = {f.name for f in fields(PlannerSpec)} - {"reacts_to_ego"}
    o.check_keys(allowed | {"lane_change"} if ego else allowed | {"reacts_to_ego"})
    reacts = o.raw("reacts_to_ego", False)
    if not isinstance(reacts, bool):
        raise o.error("reacts_to_ego", f"must be true or false, got {reacts!r}")
    return PlannerSpec(
        desired_speed_mps=o.num("desired_speed_mps", lo=0.0, hi=100.0),
        time_headway_s=o.num("time_headway_s", 1.2, lo=0.0, hi=10.0),
        min_gap_m=o.num("min_gap_m", 2.0, lo=0.0, hi=100.0),
        accel_mps2=o.num("accel_mps2", 1.5, lo=0.0, lo_open=True, hi=20.0),
        comfort_decel_mps2=o.num("comfort_decel_mps2", 2.0, lo=0.0, lo_open=True, hi=20.0),
        lookahead_time_s=o.num("lookahead_time_s", 1.0, lo=0.0, hi=10.0),
        min_lookahead_m=o.num("min_lookahead_m", 2.0, lo=0.0, lo_open=True, hi=100.0),
        leader_window_m=o.num("leader_window_m", 0.8, lo=0.0, hi=100.0),
        brake_limit_mps2=o.num("brake_limit_mps2", None, lo=0.0, lo_open=True, hi=20.0),
        reacts_to_ego=reacts,
    )


_BEHAVIOUR_KEYS = {
    "lane_follow": {"kind"},
    "brake": {"kind", "at_s", "decel_mps2", "until_speed_mps"},
    "cut_in": {"kind", "at_s", "to_offset_m", "duration_s", "accel_mps2"},
    "swerve": {"kind", "at_s", "offset_m", "duration_s", "hold_s"},
    "stop_and_go": {"kind", "at_s", "decel_mps2", "hold_s", "accel_mps2"},
}


def _behaviour(o: _Obj) -> Behaviour:
    kind = o.text("kind", choices=BEHAVIOUR_KINDS)
    o.check_keys(_BEHAVIOUR_KEYS[kind])
    if kind == "lane_follow":
        return Behaviour()
    at_s = o.num("at_s", lo=0.0)
    if kind == "brake":
        return Behaviour(kind=kind, at_s=at_s, decel_mps2=o.num("decel_mps2", lo=0.0, lo_open=True, hi=15.0),
                         until_speed_mps=o.num("until_speed_mps", 0.0, lo=0.0))
    if kind == "cut_in":
        return Behaviour(kind=kind, at_s=at_s, to_offset_m=o.num("to_offset_m"),
                         duration_s=o.num("duration_s", lo=0.0, lo_open=True, hi=60.0),
                         accel_mps2=o.num("accel_mps2", None, lo=-15.0, hi=10.0))
    if kind == "stop_and_go":
        return Behaviour(kind=kind, at_s=at_s, decel_mps2=o.num("decel_mps2", lo=0.0, lo_open=True, hi=15.0),
                         hold_s=o.num("hold_s", lo=0.0, hi=600.0),
                         accel_mps2=o.num("accel_mps2", lo=0.0, lo_open=True, hi=10.0))
    return Behaviour(kind=kind, at_s=at_s, offset_m=o.num("offset_m"),
                     duration_s=o.num("duration_s", lo=0.0, lo_open=True, hi=60.0),
                     hold_s=o.num("hold_s", 0.0, lo=0.0, hi=60.0))


def _load(path: str, raw: Any, where: str) -> LoadPart:
    o = _Obj(raw, path, where)
    o.check_keys({"x_m", "y_m", "length_m", "width_m"})
    return LoadPart(x_m=o.num("x_m"), y_m=o.num("y_m"), length_m=o.num("length_m", lo=0.0, lo_open=True),
                    width_m=o.num("width_m", lo=0.0, lo_open=True))


def _lane_change(o: _Obj) -> LaneChange:
    o.check_keys({"at_s", "to_offset_m", "duration_s"})
    return LaneChange(at_s=o.num("at_s", lo=0.0), to_offset_m=o.num("to_offset_m"),
                      duration_s=o.num("duration_s", lo=0.0, lo_open=True, hi=60.0))


def _path(o: _Obj, key: str) -> np.ndarray:
    try:
        pts = np.asarray(o.raw(key), dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise o.error(key, f"must be [[x_m, y_m], ...]: {exc}") from None
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2 or not np.all(np.isfinite(pts)):
        raise o.error(key, "must be at least two finite [x_m, y_m] points")
    if float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))) <= 0.0:
        raise o.error(key, "must have a positive length")
    return pts


def _vehicle(o: _Obj, *, ego: bool) -> VehicleSpec:
    common = {"lane_offset_m", "s_m", "speed_mps", "vehicle", "planner"}
    bv_only = {"id", "behaviour", "load", "direction", "path"}
    o.check_keys(common | {"lane_change"} if ego else common | bv_only)
    vid = "ego" if ego else o.text("id")
    if not ego and (not vid or vid == "ego"):
        raise o.error("id", f"must be a non-empty name other than 'ego', got {vid!r}")
    params = _vehicle_params(o.obj("vehicle", {}))
    planner_obj: _Obj = o.obj("planner")  # type: ignore[assignment]  (required: never None)
    planner = _planner(planner_obj, ego=ego)
    speed = o.num("speed_mps", lo=0.0, hi=params.speed_max_mps)
    behaviour = Behaviour() if ego else _behaviour(o.obj("behaviour", {"kind": "lane_follow"}))
    load = () if ego else tuple(_load(p, v, o.where) for p, v in o.items("load", []))
    lane_change = None
    if ego:
        lc, lc_planner = o.obj("lane_change", None), planner_obj.obj("lane_change", None)
        if lc is not None and lc_planner is not None:
            raise o.error("lane_change", "given twice (here and in planner.lane_change): give it once")
        lc = lc if lc is not None else lc_planner
        lane_change = None if lc is None else _lane_change(lc)
    direction = "along" if ego else o.text("direction", "along", choices=DIRECTIONS)
    path = None if ego or "path" not in o.data else _path(o, "path")
    return VehicleSpec(id=vid, lane_offset_m=o.num("lane_offset_m"), s_m=o.num("s_m", lo=0.0),
                       speed_mps=speed, params=params, planner=planner, behaviour=behaviour, load=load,
                       lane_change=lane_change, direction=direction, path=path)


def parse(data: Any, *, where: str = "scenario") -> Scenario:
    """Validate a scenario given as plain data (the decoded JSON); ``where`` names it in errors."""
    top = _Obj(data, "", where)
    top.check_keys({"name", "title", "paper", "description", "dt_s", "duration_s", "short_duration_s", "road",
                    "ego", "vehicles", "perception", "revision"})
    name = top.text("name")
    if not name.replace("_", "").isalnum():
        raise top.error("name", f"must be letters, digits and '_', got {name!r}")
    dt_s = top.num("dt_s", lo=0.005, hi=0.1)
    duration_s = top.num("duration_s", lo=dt_s, hi=600.0)
    short = top.num("short_duration_s", duration_s, lo=dt_s, hi=duration_s)
    road = _road(top.obj("road"))
    ego = _vehicle(top.obj("ego"), ego=True)
    vehicles = tuple(_vehicle(_Obj(v, p, where), ego=False) for p, v in top.items("vehicles"))
    for i, v in enumerate((ego, *vehicles)):
        line = road.centerline_m if v.path is None else v.path
        length = float(np.sum(np.linalg.norm(np.diff(line, axis=0), axis=1)))
        if v.s_m > length:
            raise top.error("ego" if i == 0 else f"vehicles[{i - 1}]",
                            f"s_m: {v.s_m} lies beyond the end of its reference line ({length:.1f} m)")
    ids = [v.id for v in vehicles]
    if len(set(ids)) != len(ids):
        raise top.error("vehicles", f"ids must be unique, got {ids}")
    grid = None
    detector = DetectorSpec()
    perception = top.obj("perception", None)
    if perception is not None:
        perception.check_keys({"grid", "detector"})
        g = perception.obj("grid", None)
        if g is not None:
            g.check_keys({"resolution_m", "half_size_m"})
            res = g.num("resolution_m", lo=0.01, hi=2.0)
            grid = GridSpec(resolution_m=res, half_size_m=g.num("half_size_m", lo=5 * res, hi=200.0))
        d = perception.obj("detector", None)
        if d is not None:
            d.check_keys({"pos_sigma_m", "yaw_sigma_rad", "miss_prob", "seed"})
            seed = d.num("seed", 0, lo=0, hi=2.0 ** 31)
            if seed != int(seed):
                raise d.error("seed", f"must be an integer, got {seed}")
            detector = DetectorSpec(pos_sigma_m=d.num("pos_sigma_m", 0.0, lo=0.0, hi=2.0),
                                    yaw_sigma_rad=d.num("yaw_sigma_rad", 0.0, lo=0.0, hi=0.5),
                                    miss_prob=d.num("miss_prob", 0.0, lo=0.0, hi=0.9), seed=int(seed))
    revision = top.obj("revision", None)
    params: dict[str, Any] = {}
    if revision is not None:
        revision.check_keys({"params"})
        p = revision.obj("params", {})
        for key in p.data:
            params[key] = p.num(key)  # revise validates the names; here only the type
    return Scenario(name=name, title=top.text("title"), paper=top.text("paper", ""),
                    description=top.text("description", ""), dt_s=dt_s, duration_s=duration_s,
                    short_duration_s=short, road=road, ego=ego, vehicles=vehicles, grid=grid,
                    revision_params=params, detector=detector)


def list_names(directory: Path = SCENARIO_DIR) -> list[str]:
    """Names of the scenario files, sorted."""
    return sorted(p.stem for p in directory.glob("*.json"))


def load(name_or_path: str | Path, directory: Path = SCENARIO_DIR) -> Scenario:
    """Load ``directory/NAME.json`` (or a path to a .json file) and validate it."""
    data, file_name = read_data_file(name_or_path, directory, "scenario", list_names(directory))
    stem = Path(file_name).stem
    scenario = parse(data, where=file_name)
    if scenario.name != stem:
        raise InputError(f"{file_name}: name: must equal the file's stem {stem!r}, got {scenario.name!r}")
    return scenario
