"""Fleet scenarios: which vehicles run, where they start, how they plan, which disturbances they make.

Consumes ``revisor/fleet_scenarios/{name}.json`` (validated; unknown keys are rejected with their path) and
the
road map it names. Produces a resolved :class:`FleetScenario`: concrete :class:`VehicleSpec` s with start
poses, planner parameters and disturbance schedules, after ``--vehicles N`` (keep the first N listed, add
generated ones in the largest free gaps of the scenario's lanes) and ``--external ID`` (that vehicle takes
its nominal commands from outside). Resolution is deterministic, so every vehicle process resolves the same
fleet and picks its own ids from it.

Scenario file schema::

    {"schema": 1, "name", "description", "map": map name,
     "vehicles_per_process": K (the launcher runs ceil(N / K) vehicle processes),
     "planner": {planner defaults, see PLANNER_KEYS},
     "vehicles": [{"id", "lane", "s_m", "speed_mps"?, "planner"?: {overrides, "kind"}, "revised"?: true,
                   "role"?: "ego"|"background", "extras"?: [[[x, y], ...], ...] (vehicle frame polygons),
                   "disturbances"?: [{"kind": "brake"|"cut_in"|"swerve", "at_s", "duration_s"?,
                                      "every_s"?, "accel_mps2"?, "to_lane"?, "amplitude_m"?}]}],
     "generate": {"lanes": [lane ids], "desired_speed_mps": [lo, hi]},
     "external_slots": [{"lane", "s_m"}]}

Planner kinds: ``lane_follower`` (IDM on the in-lane leader + pure pursuit, blind to cut-ins),
``pure_pursuit`` (path tracker at the desired speed, no leader at all), ``stopped`` (holds still: a broken
down car), ``external`` (nominal commands come from an outside process).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from revisor.datafile import array, boolean, join, number, obj, points, read_data_file, string
from revisor.errors import InputError
from revisor.maps import RoadMap, load_map

SCENARIOS_DIR = Path(__file__).resolve().parent
DEFAULT_SCENARIO = "sandbox_fleet"
PLANNER_KINDS = ("lane_follower", "pure_pursuit", "stopped", "external")
DISTURBANCE_KINDS = ("brake", "cut_in", "swerve")
# name -> (default, lo, hi); speeds in m/s, distances in m, times in s. Defaults fit the 1:10 sandbox.
PLANNER_KEYS: dict[str, tuple[float, float, float]] = {
    "desired_speed_mps": (1.0, 0.0, 100.0),
    "time_headway_s": (1.0, 0.0, 10.0),
    "min_gap_m": (0.3, 0.0, 100.0),
    "accel_mps2": (1.0, 0.01, 10.0),  # IDM maximum acceleration
    "comfort_decel_mps2": (1.5, 0.01, 10.0),
    "lookahead_time_s": (0.6, 0.0, 10.0),
    "min_lookahead_m": (0.5, 0.01, 100.0),
    "leader_window_m": (0.1, 0.0, 100.0),  # a vehicle is a leader once its centre is this close to the lane
    "speed_gain_1ps": (1.5, 0.0, 20.0),  # pure_pursuit speed controller
}
# How long a disturbance lasts when its entry (or an on-demand trigger) gives no duration, in s.
DEFAULT_DURATION_S = {"brake": 1.5, "cut_in": 3.0, "swerve": 2.0}


@dataclass(frozen=True)
class PlannerSpec:
    kind: str
    desired_speed_mps: float
    time_headway_s: float
    min_gap_m: float
    accel_mps2: float
    comfort_decel_mps2: float
    lookahead_time_s: float
    min_lookahead_m: float
    leader_window_m: float
    speed_gain_1ps: float


@dataclass(frozen=True)
class DisturbanceSpec:
    kind: str
    at_s: float  # seconds after the vehicle process started
    duration_s: float
    every_s: float | None  # repeat period, None = once
    accel_mps2: float | None  # brake: commanded acceleration (default: the vehicle's full braking)
    to_lane: str | None  # cut_in: target lane (default: the neighbouring lane)
    amplitude_m: float  # swerve: peak lateral offset, left positive


@dataclass(frozen=True)
class VehicleSpec:
    id: str
    lane: str
    s_m: float
    speed_mps: float
    planner: PlannerSpec
    revised: bool  # False: applies its nominal directly (an uncontrolled disturber), never revised
    role: str
    extras: tuple[tuple[tuple[float, float], ...], ...]
    disturbances: tuple[DisturbanceSpec, ...]

    @property
    def external(self) -> bool:
        return self.planner.kind == "external"


@dataclass(frozen=True)
class FleetScenario:
    name: str
    description: str
    map_name: str
    road_map: RoadMap
    vehicles_per_process: int
    vehicles: tuple[VehicleSpec, ...]

    def vehicle(self, vehicle_id: str) -> VehicleSpec:
        for v in self.vehicles:
            if v.id == vehicle_id:
                return v
        raise KeyError(vehicle_id)

def _planner(raw: Any, path: str, base: dict[str, Any]) -> PlannerSpec:
    obj(raw, path, optional=("kind", *PLANNER_KEYS))
    merged = {**base, **raw}
    kind = string(merged, "kind", path, "lane_follower", PLANNER_KINDS)
    values = {k: number(merged, k, path, d, lo=lo, hi=hi) for k, (d, lo, hi) in PLANNER_KEYS.items()}
    return PlannerSpec(kind=kind, **values)


def _disturbance(raw: Any, path: str, road_map: RoadMap) -> DisturbanceSpec:
    obj(raw, path, required=("kind", "at_s"),
        optional=("duration_s", "every_s", "accel_mps2", "to_lane", "amplitude_m"))
    kind = string(raw, "kind", path, choices=DISTURBANCE_KINDS)
    to_lane = string(raw, "to_lane", path, choices=road_map.lanes) if "to_lane" in raw else None
    default_duration = DEFAULT_DURATION_S[kind]
    return DisturbanceSpec(
        kind=kind, at_s=number(raw, "at_s", path, lo=0.0),
        duration_s=number(raw, "duration_s", path, default_duration, lo=0.05, hi=3600.0),
        every_s=number(raw, "every_s", path, lo=0.1) if "every_s" in raw else None,
        accel_mps2=number(raw, "accel_mps2", path, hi=0.0) if "accel_mps2" in raw else None,
        to_lane=to_lane, amplitude_m=number(raw, "amplitude_m", path, 0.5 * road_map.lane_width_m))


def _vehicle(raw: Any, path: str, road_map: RoadMap, planner_base: dict[str, Any]) -> VehicleSpec:
    obj(raw, path, required=("id", "lane", "s_m"),
        optional=("speed_mps", "planner", "revised", "role", "extras", "disturbances"))
    vid = string(raw, "id", path)
    if not vid or "/" in vid or any(c in vid for c in "*$#?"):
        raise InputError(f"{join(path, 'id')}: {vid!r} is not a valid key chunk")
    extras = []
    for i, _poly in enumerate(array(raw, "extras", path, [])):
        extras.append(tuple(tuple(p) for p in points({"p": _poly}, "p", f"{path}.extras[{i}]", min_len=3)))
    return VehicleSpec(
        id=vid, lane=string(raw, "lane", path, choices=road_map.lanes), s_m=number(raw, "s_m", path),
        speed_mps=number(raw, "speed_mps", path, 0.0, lo=0.0),
        planner=_planner(raw.get("planner", {}), f"{path}.planner", planner_base),
        revised=boolean(raw, "revised", path, True),
        role=string(raw, "role", path, "ego", ("ego", "background")),
        extras=tuple(extras),  # type: ignore[arg-type]
        disturbances=tuple(_disturbance(d, f"{path}.disturbances[{j}]", road_map)
                           for j, d in enumerate(array(raw, "disturbances", path, []))))


def _largest_gap(occupied: list[float], length_m: float, closed: bool) -> tuple[float, float]:
    """(midpoint, size) of the largest free gap between the occupied arc lengths of one lane."""
    if not occupied:
        return 0.0, length_m
    s = sorted(x % length_m if closed else x for x in occupied)
    best = (0.0, -1.0)
    pairs = list(zip(s, [*s[1:], s[0] + length_m], strict=True)) if closed else list(itertools.pairwise(s))
    for a, b in pairs:
        if b - a > best[1]:
            best = (((a + b) / 2.0) % length_m, b - a)
    return best


def load_scenario(name_or_path: str = DEFAULT_SCENARIO, vehicles: int | None = None,
                  external: tuple[str, ...] | list[str] = ()) -> FleetScenario:
    """Load, validate and resolve a scenario (``--vehicles N``, ``--external ID ...``)."""
    raw, file_name = read_data_file(name_or_path, SCENARIOS_DIR, "fleet scenario", list_scenarios())
    try:
        return _resolve(raw, vehicles, tuple(external))
    except InputError as exc:
        raise InputError(f"{file_name}: {exc}") from None


def _resolve(raw: Any, n_vehicles: int | None, external: tuple[str, ...]) -> FleetScenario:
    obj(raw, "", required=("schema", "name", "map", "vehicles"),
        optional=("description", "vehicles_per_process", "planner", "generate", "external_slots"))
    if raw["schema"] != 1:
        raise InputError(f"schema: unsupported version {raw['schema']!r}, expected 1")
    road_map = load_map(string(raw, "map", ""))
    planner_base = raw.get("planner", {})
    obj(planner_base, "planner", optional=("kind", *PLANNER_KEYS))
    per_process = int(number(raw, "vehicles_per_process", "", 10, lo=1, hi=1000))
    listed = [_vehicle(v, f"vehicles[{i}]", road_map, planner_base)
              for i, v in enumerate(array(raw, "vehicles", ""))]
    ids = [v.id for v in listed]
    if len(set(ids)) != len(ids):
        raise InputError(f"vehicles: duplicate ids in {ids}")
    gen = raw.get("generate", {"lanes": [], "desired_speed_mps": [1.0, 1.0]})
    obj(gen, "generate", optional=("lanes", "desired_speed_mps"))
    gen_lanes = [string({"l": ln}, "l", f"generate.lanes[{i}]", choices=road_map.lanes)
                 for i, ln in enumerate(array(gen, "lanes", "generate", []))]
    speeds = array(gen, "desired_speed_mps", "generate", [1.0, 1.0])
    if len(speeds) != 2:
        raise InputError("generate.desired_speed_mps: expected [lo, hi]")
    lo_v, hi_v = (number({"v": v}, "v", f"generate.desired_speed_mps[{i}]", lo=0.0)
                  for i, v in enumerate(speeds))
    slots = []
    for i, s in enumerate(array(raw, "external_slots", "", [])):
        pth = f"external_slots[{i}]"
        obj(s, pth, required=("lane", "s_m"))
        slots.append((string(s, "lane", pth, choices=road_map.lanes), number(s, "s_m", pth)))

    vehicles = listed if n_vehicles is None else listed[:max(0, n_vehicles)]
    n_missing = 0 if n_vehicles is None else max(0, n_vehicles - len(vehicles))
    base = _planner({}, "planner", planner_base)
    ext_planner = replace(base, kind="external")
    min_gap = road_map.vehicle.length_m + base.min_gap_m
    free_slots = list(slots)
    # External vehicles first (they take the scenario's slots), then the generated ones fill the gaps.
    for ext_id in external:
        existing = [i for i, v in enumerate(vehicles) if v.id == ext_id]
        if existing:
            i = existing[0]
            vehicles[i] = replace(vehicles[i], planner=ext_planner, disturbances=(), speed_mps=0.0)
            continue
        spec = VehicleSpec(id=ext_id, lane="", s_m=0.0, speed_mps=0.0, planner=ext_planner, revised=True,
                           role="ego", extras=(), disturbances=())
        while free_slots:
            lane, s_m = free_slots.pop(0)
            if all(v.lane != lane or _lane_distance(road_map, lane, v.s_m, s_m) >= min_gap for v in vehicles):
                vehicles.append(replace(spec, lane=lane, s_m=s_m))
                break
        else:
            lanes = gen_lanes or [next(iter(road_map.lanes))]
            placed = _generate(road_map, vehicles, 1, lanes, (0.0, 0.0), ext_planner)[0]
            vehicles.append(replace(spec, lane=placed.lane, s_m=placed.s_m))
    if n_missing:
        if not gen_lanes:
            raise InputError(f"--vehicles {n_vehicles}: the scenario lists {len(listed)} vehicles "
                            "and has no generate.lanes")
        vehicles = vehicles + _generate(road_map, vehicles, n_missing, gen_lanes, (lo_v, hi_v), base)
    return FleetScenario(name=string(raw, "name", ""), description=str(raw.get("description", "")),
                         map_name=road_map.name, road_map=road_map, vehicles_per_process=per_process,
                         vehicles=tuple(vehicles))


def _generate(road_map: RoadMap, existing: list[VehicleSpec], count: int, lanes: list[str],
              speed_range: tuple[float, float], planner: PlannerSpec) -> list[VehicleSpec]:
    """``count`` vehicles placed one by one in the largest free gap of the lanes, taken in turn."""
    taken = {v.id for v in existing}
    occupied: dict[str, list[float]] = {ln: [v.s_m for v in existing if v.lane == ln] for ln in lanes}
    min_gap = 2.0 * (road_map.vehicle.length_m + planner.min_gap_m)
    out = []
    n = 0
    for k in range(count):
        lane_id = max(lanes, key=lambda ln: _largest_gap(occupied[ln], road_map.lanes[ln].path.length_m,
                                                         road_map.lanes[ln].path.closed)[1])
        path = road_map.lanes[lane_id].path
        s_m, gap = _largest_gap(occupied[lane_id], path.length_m, path.closed)
        if gap < min_gap:
            raise InputError(f"--vehicles: no room for vehicle {len(existing) + k + 1} on lanes {lanes} "
                            f"(largest gap {gap:.2f} m < {min_gap:.2f} m); use a larger map")
        occupied[lane_id].append(s_m)
        while f"v{n}" in taken:
            n += 1
        vid = f"v{n}"
        taken.add(vid)
        frac = (k * 0.618034) % 1.0  # spread desired speeds deterministically over the range
        speed = speed_range[0] + frac * (speed_range[1] - speed_range[0])
        out.append(VehicleSpec(id=vid, lane=lane_id, s_m=s_m, speed_mps=0.0,
                               planner=replace(planner, desired_speed_mps=speed), revised=True, role="ego",
                               extras=(), disturbances=()))
    return out


def _lane_distance(road_map: RoadMap, lane: str, s1_m: float, s2_m: float) -> float:
    path = road_map.lanes[lane].path
    ds = abs(s1_m - s2_m)
    return min(ds % path.length_m, path.length_m - ds % path.length_m) if path.closed else ds


def list_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIOS_DIR.glob("*.json"))


def start_pose(road_map: RoadMap, spec: VehicleSpec) -> tuple[float, float, float]:
    """World ``(x_m, y_m, yaw_rad)`` of a vehicle's start (on its lane at ``s_m``)."""
    return road_map.lanes[spec.lane].path.pose_at(spec.s_m, 0.0)

