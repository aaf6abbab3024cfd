"""CommonRoad scenarios (e.g. the NGSIM-derived ones) as our world: roads for the revision, recorded traffic.

Consumes a CommonRoad XML file (read with ``commonroad-io``, the CommonRoad project's own reader: the
format has several versions, lanelet adjacency and obstacle kinds that a hand-written parser would get
subtly wrong). Produces a :class:`ReplayScenario`:

* **lanelets** (:class:`Lanelet`): centre, left and right bounds as polylines, same-direction
  adjacency, successors;
* **the map** (:meth:`ReplayScenario.map_data`): a map object of :mod:`revisor.maps` (schema 1, validated
  by :func:`revisor.maps.parse_map`), so the revision's road rows, the worker's road windows, the cameras
  and the dashboard use the real lanes exactly as they use our own maps. One road per lanelet: its
  centerline (extended by its first predecessor's and successor's, so a vehicle near a lanelet's end has
  road ahead) and the drivable area's signed offsets (``left_m`` > 0, ``right_m`` < 0): the paved area,
  i.e. the union of all lanelets, cut along the road's normal every :data:`ZONE_STEP_M` (one zone per
  sample: lanes widen, ramps join). One lane per lanelet (``next``: its first successor); four cameras
  tiling the bounds;
* **recorded vehicles** (:class:`RecordedVehicle`): rectangle, and per recorded step the centre's
  position, orientation and speed; :meth:`RecordedVehicle.pose_at` interpolates to any time (our step is
  finer than the recording's 0.1 s): positions and speeds linearly, the heading along the shorter arc.

Times are the recording's: step ``k`` is at ``k * dt_s``. Pure: no role, no middleware.
"""

from __future__ import annotations

import logging
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from revisor.errors import InputError
from revisor.reference_path import ReferencePath

__all__ = ["ZONE_STEP_M", "Lanelet", "RecordedVehicle", "ReplayScenario", "load_map_any", "load_scenario"]

#: Spacing of the drivable-offset samples along a road (one map zone each).
ZONE_STEP_M = 5.0
#: How far the drivable area may reach from a road's centerline (a six-lane freeway plus shoulders: 25 m).
MAX_OFFSET_M = 30.0
#: A vehicle too small to be a road vehicle in a recording is still replayed with at least this size.
MIN_SIZE_M = 0.5

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Lanelet:
    id: int
    center_m: NDArray[np.float64]  # (N, 2)
    left_m: NDArray[np.float64]  # (N, 2) left bound
    right_m: NDArray[np.float64]  # (N, 2) right bound
    adj_left: int | None  # same-direction neighbours only
    adj_right: int | None
    successors: tuple[int, ...]
    predecessors: tuple[int, ...]

    def polygon(self) -> shapely.Polygon:
        return shapely.Polygon(np.vstack([self.left_m, self.right_m[::-1]])).buffer(0)


@dataclass(frozen=True, eq=False)  # hashed by identity: per-vehicle caches (vehicle_agents.replay)
class RecordedVehicle:
    """One recorded road user: its rectangle and its states at the recorded steps ``steps``."""

    id: str
    length_m: float
    width_m: float
    dt_s: float
    steps: NDArray[np.int64]  # (K,) recording step of each state (consecutive)
    xy_m: NDArray[np.float64]  # (K, 2) centre
    yaw_rad: NDArray[np.float64]  # (K,) unwrapped (no jumps of 2 pi between states)
    speed_mps: NDArray[np.float64]  # (K,)

    @property
    def t0_s(self) -> float:
        return float(self.steps[0]) * self.dt_s

    @property
    def t1_s(self) -> float:
        return float(self.steps[-1]) * self.dt_s

    def present(self, t_s: float) -> bool:
        return self.t0_s - 1e-9 <= t_s <= self.t1_s + 1e-9

    def pose_at(self, t_s: float) -> tuple[float, float, float, float]:
        """(x_m, y_m, yaw_rad, speed_mps) at ``t_s``, interpolated; clamped to the first / last state."""
        u = (t_s - self.t0_s) / self.dt_s
        n = len(self.steps)
        if u <= 0.0 or n == 1:
            i, f = 0, 0.0
        elif u >= n - 1:
            i, f = n - 2, 1.0
        else:
            i = math.floor(u)
            f = u - i
        j = min(i + 1, n - 1)
        x = self.xy_m[i, 0] + f * (self.xy_m[j, 0] - self.xy_m[i, 0])
        y = self.xy_m[i, 1] + f * (self.xy_m[j, 1] - self.xy_m[i, 1])
        yaw = self.yaw_rad[i] + f * (self.yaw_rad[j] - self.yaw_rad[i])
        v = self.speed_mps[i] + f * (self.speed_mps[j] - self.speed_mps[i])
        return float(x), float(y), float(math.remainder(yaw, math.tau)), float(v)

    def path_points_m(self, min_spacing_m: float = 0.5) -> NDArray[np.float64]:
        """The recorded centre positions thinned to at least ``min_spacing_m`` apart (a standing vehicle's
        jitter would make a path with zero-length, random-heading segments)."""
        keep = [self.xy_m[0]]
        for p in self.xy_m[1:]:
            if math.hypot(p[0] - keep[-1][0], p[1] - keep[-1][1]) >= min_spacing_m:
                keep.append(p)
        return np.asarray(keep, dtype=np.float64)

    def path_length_m(self) -> float:
        if len(self.xy_m) < 2:
            return 0.0
        return float(np.sum(np.linalg.norm(np.diff(self.xy_m, axis=0), axis=1)))


@dataclass
class ReplayScenario:
    """A CommonRoad scenario as Revisor sees it (module docstring)."""

    name: str
    source: str
    dt_s: float
    lanelets: dict[int, Lanelet]
    vehicles: dict[str, RecordedVehicle]
    _drivable: shapely.Geometry | None = field(default=None, repr=False)
    _map: dict[str, Any] | None = field(default=None, repr=False)
    _polygons: dict[int, shapely.Geometry] | None = field(default=None, repr=False)

    @property
    def n_steps(self) -> int:
        """The recording's last step (0 = the first)."""
        return max((int(v.steps[-1]) for v in self.vehicles.values()), default=0)

    @property
    def duration_s(self) -> float:
        return self.n_steps * self.dt_s

    def drivable(self) -> shapely.Geometry:
        """The paved area: the union of every lanelet."""
        if self._drivable is None:
            self._drivable = shapely.union_all([ln.polygon() for ln in self.lanelets.values()])
            shapely.prepare(self._drivable)
        return self._drivable

    def bounds_m(self) -> tuple[float, float, float, float]:
        pts = np.vstack([np.vstack([ln.left_m, ln.right_m]) for ln in self.lanelets.values()])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        return float(lo[0]) - 5.0, float(lo[1]) - 5.0, float(hi[0]) + 5.0, float(hi[1]) + 5.0

    def road_centerline_m(self, lanelet_id: int) -> NDArray[np.float64]:
        """A lanelet's centre, extended by its first predecessor's and first successor's."""
        ln = self.lanelets[lanelet_id]
        parts = []
        if ln.predecessors and ln.predecessors[0] in self.lanelets:
            parts.append(self.lanelets[ln.predecessors[0]].center_m[:-1])
        parts.append(ln.center_m)
        if ln.successors and ln.successors[0] in self.lanelets:
            parts.append(self.lanelets[ln.successors[0]].center_m[1:])
        return np.vstack(parts)

    def offsets_along(self, path: ReferencePath, step_m: float = ZONE_STEP_M
                      ) -> list[tuple[float, float, float, float]]:
        """``(s_from, s_to, left_m, right_m)`` of the paved area along ``path``: at each sample the stretch
        of the path's normal through the centreline that lies on the union of lanelets (at most
        :data:`MAX_OFFSET_M` each side)."""
        area = self.drivable()
        n = max(math.ceil(path.length_m / step_m), 1)
        out = []
        for k in range(n):
            a, b = k * step_m, min((k + 1) * step_m, path.length_m)
            s = 0.5 * (a + b)
            x, y, yaw = path.pose_at(s)
            nx, ny = -math.sin(yaw), math.cos(yaw)
            ds = np.linspace(-MAX_OFFSET_M, MAX_OFFSET_M, int(2 * MAX_OFFSET_M / 0.1) + 1)
            inside = shapely.contains_xy(area, x + ds * nx, y + ds * ny)
            mid = len(ds) // 2
            if not inside[mid]:  # the centre line itself leaves the paved area here: a thin strip
                out.append((a, b, 0.5, -0.5))
                continue
            hi = mid
            while hi + 1 < len(ds) and inside[hi + 1]:
                hi += 1
            lo = mid
            while lo - 1 >= 0 and inside[lo - 1]:
                lo -= 1
            out.append((a, b, max(float(ds[hi]), 0.1), min(float(ds[lo]), -0.1)))
        return out

    def map_data(self) -> dict[str, Any]:
        """The scenario's lanes as a map object of :mod:`revisor.maps` (schema 1; see the module doc)."""
        if self._map is not None:
            return self._map
        roads, lanes = [], []
        widths = []
        for lid, ln in self.lanelets.items():
            widths.append(float(np.median(np.linalg.norm(ln.left_m - ln.right_m, axis=1))))
            path = ReferencePath(self.road_centerline_m(lid))
            zones = self.offsets_along(path)
            left = min(z[2] for z in zones)
            right = max(z[3] for z in zones)
            roads.append({
                "id": f"lanelet{lid}", "closed": False,
                "centerline": np.round(path.points_m, 3).tolist(),
                "left_m": round(left, 3), "right_m": round(right, 3),
                "zones": [{"id": f"z{k}", "kind": "narrowing", "s_from_m": round(a, 3), "s_to_m": round(b, 3),
                           "left_m": round(zl, 3), "right_m": round(zr, 3)}
                          for k, (a, b, zl, zr) in enumerate(zones)]})
            nxt = next((s for s in ln.successors if s in self.lanelets), None)
            lanes.append({"id": f"lanelet{lid}", "road": f"lanelet{lid}", "closed": False,
                          "polyline": np.round(ln.center_m, 3).tolist(),
                          "next": None if nxt is None else f"lanelet{nxt}"})
        speeds = [float(np.max(v.speed_mps)) for v in self.vehicles.values() if len(v.speed_mps)]
        # Four cameras tiling the bounds, overlapping by 15 % of a tile (as the fleet's default cameras).
        x0, y0, x1, y1 = self.bounds_m()
        tx, ty = 0.5 * (x1 - x0), 0.5 * (y1 - y0)
        ov = 0.075 * min(tx, ty)
        cameras = [{"id": f"cam{2 * j + i}", "x_min_m": round(x0 + i * tx - (ov if i else 0.0), 2),
                    "y_min_m": round(y0 + j * ty - (ov if j else 0.0), 2),
                    "x_max_m": round(x0 + (i + 1) * tx + (0.0 if i else ov), 2),
                    "y_max_m": round(y0 + (j + 1) * ty + (0.0 if j else ov), 2)}
                   for j in range(2) for i in range(2)]
        self._map = {
            "schema": 1, "name": self.name,
            "description": f"CommonRoad scenario {self.name} ({self.source}): {len(self.lanelets)} lanelets, "
                           f"{len(self.vehicles)} recorded vehicles, {self.duration_s:.1f} s",
            "scale": 1.0, "lane_width_m": round(float(np.median(widths)), 3) if widths else 3.5,
            "speed_limit_mps": round(max(speeds, default=15.0), 2),
            "bounds_m": [round(b, 3) for b in self.bounds_m()],
            "vehicle": {"length_m": 4.5, "width_m": 1.8, "wheelbase_m": 2.7, "accel_min_mps2": -6.0,
                        "accel_max_mps2": 3.0, "steer_max_rad": 0.5, "steer_rate_max_radps": 1.0,
                        "speed_max_mps": 40.0, "actuator_tau_s": 0.1},
            "roads": roads, "lanes": lanes, "cameras": cameras,
        }
        return self._map

    def lanelet_at(self, x_m: float, y_m: float, yaw_rad: float | None = None) -> int | None:
        """The lanelet containing the point (the one whose heading is closest to ``yaw_rad`` if several
        overlap, e.g. in an intersection), else None."""
        best: tuple[float, int] | None = None
        if self._polygons is None:
            self._polygons = {lid: ln.polygon() for lid, ln in self.lanelets.items()}
            for poly in self._polygons.values():
                shapely.prepare(poly)
        for lid, ln in self.lanelets.items():
            if not shapely.contains_xy(self._polygons[lid], x_m, y_m):
                continue
            if yaw_rad is None:
                return lid
            pr = ReferencePath(ln.center_m).project(x_m, y_m)
            err = abs(math.remainder(yaw_rad - pr.heading_rad, math.tau))
            if best is None or err < best[0]:
                best = (err, lid)
        return None if best is None else best[1]


def _vehicle(obstacle: Any, dt_s: float) -> RecordedVehicle | None:
    shape = obstacle.obstacle_shape
    length = float(getattr(shape, "length", 0.0) or 0.0)
    width = float(getattr(shape, "width", 0.0) or 0.0)
    if length <= 0.0 or width <= 0.0:  # a circle or polygon: its bounding box
        try:
            minx, miny, maxx, maxy = shape.shapely_object.bounds
            length, width = maxx - minx, maxy - miny
        except AttributeError:
            return None
    states = [obstacle.initial_state]
    traj = getattr(obstacle.prediction, "trajectory", None)
    if traj is not None:
        states += [s for s in traj.state_list if s.time_step > obstacle.initial_state.time_step]
    steps, xy, yaw, v = [], [], [], []
    for s in states:
        ts = int(s.time_step)
        if steps and ts != steps[-1] + 1:  # a gap in the recording: keep the first contiguous part
            break
        pos = np.asarray(s.position, dtype=np.float64)
        if pos.shape != (2,) or not np.all(np.isfinite(pos)):
            break
        steps.append(ts)
        xy.append(pos)
        yaw.append(float(getattr(s, "orientation", 0.0) or 0.0))
        v.append(float(getattr(s, "velocity", 0.0) or 0.0))
    if not steps:
        return None
    return RecordedVehicle(id=str(obstacle.obstacle_id), length_m=max(length, MIN_SIZE_M),
                           width_m=max(width, MIN_SIZE_M), dt_s=dt_s, steps=np.asarray(steps, dtype=np.int64),
                           xy_m=np.asarray(xy), yaw_rad=np.unwrap(np.asarray(yaw)),
                           speed_mps=np.abs(np.asarray(v)))


def load_scenario(path: str | Path) -> ReplayScenario:
    """Read a CommonRoad XML file; an unreadable file or one without lanelets is an :class:`InputError`."""
    from commonroad.common.file_reader import CommonRoadFileReader

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such CommonRoad file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # commonroad-io logs unknown scenario tags (e.g. 'illegal_cut_in') at WARNING: not our concern
            level = logging.getLogger("commonroad").level
            logging.getLogger("commonroad").setLevel(logging.ERROR)
            try:
                sc, _ = CommonRoadFileReader(str(p)).open()
            finally:
                logging.getLogger("commonroad").setLevel(level)
    except Exception as exc:  # the reader raises many kinds (XML, schema, value errors)
        raise InputError(f"{p}: not a readable CommonRoad scenario ({type(exc).__name__}: {exc})") from None
    dt = float(sc.dt)
    lanelets = {}
    for ln in sc.lanelet_network.lanelets:
        lanelets[int(ln.lanelet_id)] = Lanelet(
            id=int(ln.lanelet_id), center_m=np.asarray(ln.center_vertices, dtype=np.float64),
            left_m=np.asarray(ln.left_vertices, dtype=np.float64),
            right_m=np.asarray(ln.right_vertices, dtype=np.float64),
            adj_left=int(ln.adj_left) if ln.adj_left is not None and ln.adj_left_same_direction else None,
            adj_right=int(ln.adj_right) if ln.adj_right is not None and ln.adj_right_same_direction else None,
            successors=tuple(int(s) for s in ln.successor),
            predecessors=tuple(int(s) for s in ln.predecessor))
    if not lanelets:
        raise InputError(f"{p}: the scenario has no lanelets")
    vehicles = {}
    for ob in sc.dynamic_obstacles:
        rv = _vehicle(ob, dt)
        if rv is not None:
            vehicles[rv.id] = rv
    return ReplayScenario(name=str(sc.scenario_id), source=p.name, dt_s=dt, lanelets=lanelets,
                          vehicles=vehicles)


def load_map_any(name_or_path: str) -> Any:
    """A :class:`revisor.maps.RoadMap` from a map name / JSON file, or from a CommonRoad ``.xml`` file (its
    lanelets, :meth:`ReplayScenario.map_data`): the hub serves either on ``revisor/map``."""
    from revisor.maps import load_map, parse_map

    if name_or_path.lower().endswith(".xml"):
        sc = load_scenario(name_or_path)
        return parse_map(sc.map_data(), sc.name)
    return load_map(name_or_path)
