"""Road maps: loaded from ``revisor/maps/{name}.json``, validated, and queried by position.

Consumes a map file (or the same JSON object as received on ``revisor/map``). Produces a
:class:`RoadMap`: roads (centerline + drivable-area offsets, with zones that change the offsets along the
road), lanes (polylines the planners follow, with the lane that follows an open lane), the vehicle
parameters the map is drawn for, suggested camera fields of view, bounds.

Map file schema (all lengths in metres, unknown keys are rejected with their path)::

    {"schema": 1, "name", "description", "scale" (1.0 = full size, 0.1 = 1:10),
     "lane_width_m", "speed_limit_mps", "bounds_m": [x_min, y_min, x_max, y_max],
     "dimensions": {...free-form, documentation only...},
     "vehicle": {VehicleParams fields},
     "roads": [{"id", "closed", "centerline": [[x, y], ...], "left_m" (> 0), "right_m" (< 0),
                "lane_lines_m"?: [d, ...] (the lane lines between the edges, increasing),
                "zones": [{"id", "kind": "merge"|"virtual_boundary"|"narrowing", "s_from_m", "s_to_m",
                           "left_m"?, "right_m"?, "note"?}]}],
     "lanes": [{"id", "road", "closed", "polyline": [[x, y], ...], "next": lane id | null}],
     "cameras": [{"id", "x_min_m", "y_min_m", "x_max_m", "y_max_m"}],
     "static_objects": [{"id", "kind": "debris"|..., "polygon": [[x, y], ...] (world frame, convex)}]}

Offsets are signed lateral distances from the road's centerline, left of the direction of travel positive,
exactly as the revision core's request wants them (``road = {"centerline", "left_m", "right_m"}``).
:meth:`RoadMap.road_request` gives that dict for a vehicle at ``(x, y)``: the road it is on and the offsets
at its arc length (a zone such as the virtual boundary narrows ``right_m`` there).

The default map ``mcct_sandbox`` (an MCCT-like 1:10 sandbox, see its ``description``/``dimensions``):
two-lane stadium loop, 8 m straights, 2.5 m curve radius (road centerline; inner lane 2.3 m, outer 2.7 m),
0.4 m lanes (0.8 m road), loop 31.7 m; an on-ramp joining the outer lane on the bottom straight through a
3 m acceleration lane (drivable right offset -0.8 m there); a virtual boundary on the middle 4 m of the top
straight narrowing the right side to -0.30 m (a 0.18 m wide vehicle centred in the outer lane keeps 1 cm).
Vehicles 0.45 x 0.18 m, wheelbase 0.27 m, accel -3..1.5 m/s^2, steer +-0.5 rad, top speed 2 m/s, speed limit
1.5 m/s. ``full_size_loop`` is the same layout at 1:1; ``long_loop`` a long full-size loop for benchmarks.
Maps are drawn by ``revisor/maps/generate.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from revisor.datafile import array, boolean, join, number, obj, points, read_data_file, string
from revisor.errors import InputError
from revisor.reference_path import Projection, ReferencePath
from revisor.vehicle import VehicleParams

MAPS_DIR = Path(__file__).resolve().parent
DEFAULT_MAP = "mcct_sandbox"
ZONE_KINDS = ("merge", "virtual_boundary", "narrowing")

__all__ = ["DEFAULT_MAP", "Lane", "Road", "RoadMap", "Zone", "list_maps", "load_map",
           "parse_map"]


@dataclass(frozen=True)
class Zone:
    id: str
    kind: str
    s_from_m: float
    s_to_m: float
    left_m: float | None
    right_m: float | None


@dataclass(frozen=True)
class Road:
    id: str
    path: ReferencePath  # the centerline
    left_m: float
    right_m: float
    zones: tuple[Zone, ...]
    lane_lines_m: tuple[float, ...] = ()  # offsets of the lane lines between the edges, increasing

    def lane_lines_within(self, left_m: float, right_m: float) -> tuple[float, ...]:
        """The lane lines strictly inside the drivable band ``(right_m, left_m)`` (a zone may narrow it)."""
        return tuple(d for d in self.lane_lines_m if right_m < d < left_m)

    def offsets_at(self, s_m: float) -> tuple[float, float]:
        """(left_m, right_m) of the drivable area at arc length ``s_m`` (zones override the defaults)."""
        if self.path.closed:
            s_m %= self.path.length_m
        left, right = self.left_m, self.right_m
        for z in self.zones:
            if z.s_from_m <= s_m <= z.s_to_m:
                left = z.left_m if z.left_m is not None else left
                right = z.right_m if z.right_m is not None else right
        return left, right


@dataclass(frozen=True)
class Lane:
    id: str
    road: str
    path: ReferencePath
    next: str | None


@dataclass(frozen=True)
class RoadMap:
    name: str
    scale: float
    lane_width_m: float
    speed_limit_mps: float
    bounds_m: tuple[float, float, float, float]
    vehicle: VehicleParams
    roads: dict[str, Road]
    lanes: dict[str, Lane]
    cameras: tuple[dict[str, Any], ...]  # suggested fields of view (world rectangles)
    static_objects: tuple[dict[str, Any], ...]  # debris etc.: {"id", "kind", "polygon"} world frame
    raw: dict[str, Any]  # the validated JSON object, as served on ``revisor/map``

    def road_at(self, x_m: float, y_m: float, project: Callable[[ReferencePath, float, float], Projection]
                | None = None) -> tuple[Road, float, float]:
        """(road, s_m, d_m) of the road whose drivable area contains the point, in file order (the main
        road first); a point on none of them gets the road whose area is nearest. ``project``: the
        projection to use (default :meth:`ReferencePath.project`; the worker passes its compiled one)."""
        best: tuple[float, Road, float, float] | None = None
        for road in self.roads.values():
            pr = road.path.project(x_m, y_m) if project is None else project(road.path, x_m, y_m)
            if not road.path.closed and not 0.0 <= pr.s_m <= road.path.length_m:
                outside = max(-pr.s_m, pr.s_m - road.path.length_m)
            else:
                left, right = road.offsets_at(pr.s_m)
                outside = max(pr.d_m - left, right - pr.d_m, 0.0)
                if outside == 0.0:
                    return road, pr.s_m, pr.d_m
            if best is None or outside < best[0]:
                best = (outside, road, pr.s_m, pr.d_m)
        assert best is not None
        return best[1], best[2], best[3]

    def road_request(self, x_m: float, y_m: float) -> dict[str, Any]:
        """The revision core's ``road`` for a vehicle at ``(x, y)``: prebuilt centerline ReferencePath +
        offsets."""
        road, s_m, _ = self.road_at(x_m, y_m)
        left, right = road.offsets_at(s_m)
        return {"centerline": road.path, "left_m": left, "right_m": right, "road_id": road.id,
                "lane_lines_m": road.lane_lines_within(left, right)}


def _zone(z: Any, path: str) -> Zone:
    obj(z, path, required=("id", "kind", "s_from_m", "s_to_m"), optional=("left_m", "right_m", "note"))
    zone = Zone(id=string(z, "id", path), kind=string(z, "kind", path, choices=ZONE_KINDS),
                s_from_m=number(z, "s_from_m", path, lo=0.0), s_to_m=number(z, "s_to_m", path, lo=0.0),
                left_m=number(z, "left_m", path, lo=0.0) if "left_m" in z else None,
                right_m=number(z, "right_m", path, hi=0.0) if "right_m" in z else None)
    if zone.s_to_m < zone.s_from_m:
        raise InputError(f"{path}: s_to_m {zone.s_to_m} < s_from_m {zone.s_from_m}")
    return zone


def _lane_lines(r: dict, path: str, left_m: float, right_m: float) -> tuple[float, ...]:
    """A road's optional ``lane_lines_m``: finite, increasing, strictly between its edges."""
    lines = tuple(number({"d": d}, "d", f"{path}.lane_lines_m[{i}]")
                  for i, d in enumerate(array(r, "lane_lines_m", path, [])))
    for i, d in enumerate(lines):
        if not right_m < d < left_m:
            raise InputError(f"{path}.lane_lines_m[{i}]: {d} is not between right_m {right_m} and "
                             f"left_m {left_m}")
        if i and d <= lines[i - 1]:
            raise InputError(f"{path}.lane_lines_m[{i}]: {d} does not increase")
    return lines


def _path(pts: list, closed: bool, where: str) -> ReferencePath:
    try:
        return ReferencePath(pts, closed=closed)
    except ValueError as exc:
        raise InputError(f"{where}: {exc}") from None


def _vehicle(v: Any, path: str) -> VehicleParams:
    names = [f.name for f in fields(VehicleParams)]
    obj(v, path, required=names)
    kw = {n: number(v, n, path) for n in names}
    for n in ("length_m", "width_m", "wheelbase_m", "accel_max_mps2", "steer_max_rad", "steer_rate_max_radps",
              "speed_max_mps"):
        if kw[n] <= 0.0:
            raise InputError(f"{join(path, n)}: must be > 0, got {kw[n]}")
    if kw["accel_min_mps2"] >= 0.0:
        raise InputError(f"{join(path, 'accel_min_mps2')}: must be < 0 (braking), got {kw['accel_min_mps2']}")
    if kw["actuator_tau_s"] < 0.0:
        raise InputError(f"{join(path, 'actuator_tau_s')}: must be >= 0")
    return VehicleParams(**kw)


def parse_map(data: Any, source: str = "map") -> RoadMap:
    """Validate a map object (parsed JSON) and build the :class:`RoadMap`; ``InputError`` names the key."""
    obj(data, "", required=("schema", "name", "scale", "lane_width_m", "speed_limit_mps", "bounds_m",
                            "vehicle", "roads", "lanes"),
        optional=("description", "dimensions", "cameras", "static_objects"))
    try:
        if data["schema"] != 1:
            raise InputError(f"schema: unsupported version {data['schema']!r}, expected 1")
        name = string(data, "name", "")
        scale = number(data, "scale", "", lo=1e-3, hi=10.0)
        lane_w = number(data, "lane_width_m", "", lo=1e-3)
        speed_limit = number(data, "speed_limit_mps", "", lo=0.0)
        bounds = array(data, "bounds_m", "")
        if len(bounds) != 4:
            raise InputError("bounds_m: expected [x_min, y_min, x_max, y_max]")
        bounds_t = tuple(number({"b": b}, "b", f"bounds_m[{i}]") for i, b in enumerate(bounds))
        vehicle = _vehicle(data["vehicle"], "vehicle")
        roads: dict[str, Road] = {}
        for i, r in enumerate(array(data, "roads", "")):
            p = f"roads[{i}]"
            obj(r, p, required=("id", "closed", "centerline", "left_m", "right_m"),
                optional=("zones", "lane_lines_m"))
            rid = string(r, "id", p)
            if rid in roads:
                raise InputError(f"{p}.id: duplicate road id {rid!r}")
            closed = boolean(r, "closed", p, False)
            zones = tuple(_zone(z, f"{p}.zones[{j}]") for j, z in enumerate(array(r, "zones", p, [])))
            left_m, right_m = number(r, "left_m", p, lo=0.0), number(r, "right_m", p, hi=0.0)
            roads[rid] = Road(id=rid, path=_path(points(r, "centerline", p), closed, f"{p}.centerline"),
                              left_m=left_m, right_m=right_m, zones=zones,
                              lane_lines_m=_lane_lines(r, p, left_m, right_m))
        if not roads:
            raise InputError("roads: at least one road is needed")
        lanes: dict[str, Lane] = {}
        for i, ln in enumerate(array(data, "lanes", "")):
            p = f"lanes[{i}]"
            obj(ln, p, required=("id", "road", "closed", "polyline"), optional=("next",))
            lid = string(ln, "id", p)
            if lid in lanes:
                raise InputError(f"{p}.id: duplicate lane id {lid!r}")
            road_id = string(ln, "road", p, choices=roads)
            nxt = ln.get("next")
            if nxt is not None and not isinstance(nxt, str):
                raise InputError(f"{p}.next: expected a lane id or null, got {nxt!r}")
            closed = boolean(ln, "closed", p, False)
            lane_path = _path(points(ln, "polyline", p), closed, f"{p}.polyline")
            lanes[lid] = Lane(id=lid, road=road_id, path=lane_path, next=nxt)
        for lid, ln in lanes.items():
            if ln.next is not None and ln.next not in lanes:
                raise InputError(f"lanes[{lid}].next: unknown lane {ln.next!r}")
        cams = []
        for i, c in enumerate(array(data, "cameras", "", [])):
            p = f"cameras[{i}]"
            obj(c, p, required=("id", "x_min_m", "y_min_m", "x_max_m", "y_max_m"))
            string(c, "id", p)
            for k in ("x_min_m", "y_min_m", "x_max_m", "y_max_m"):
                number(c, k, p)
            cams.append(dict(c))
        statics = []
        for i, so in enumerate(array(data, "static_objects", "", [])):
            p = f"static_objects[{i}]"
            obj(so, p, required=("id", "polygon"), optional=("kind", "note"))
            string(so, "id", p)
            string(so, "kind", p, "debris")
            points(so, "polygon", p, min_len=3)
            statics.append(dict(so))
        if data.get("dimensions") is not None and not isinstance(data["dimensions"], dict):
            raise InputError("dimensions: expected an object")
    except InputError as exc:
        raise InputError(f"{source}: {exc}") from None
    return RoadMap(name=name, scale=scale, lane_width_m=lane_w, speed_limit_mps=speed_limit,
                   bounds_m=bounds_t, vehicle=vehicle, roads=roads, lanes=lanes,  # type: ignore[arg-type]
                   cameras=tuple(cams), static_objects=tuple(statics), raw=data)


def list_maps() -> list[str]:
    return sorted(p.stem for p in MAPS_DIR.glob("*.json"))


def load_map(name_or_path: str = DEFAULT_MAP) -> RoadMap:
    """Load a map by name (``revisor/maps/{name}.json``) or by file path."""
    data, file_name = read_data_file(name_or_path, MAPS_DIR, "map", list_maps())
    return parse_map(data, file_name)
