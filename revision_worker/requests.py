"""Building one vehicle's revise request from the fleet's messages (pure: no middleware, no clock).

Consumes a vehicle's state message, its nominal command message, the fused scene (``revisor/scene/obstacles``
as arrays) and the road map. Produces the request dict of :func:`revision_worker.revise`:

* ``ego``: the state's pose, speed and size; ``limits`` from the state (the vehicle knows its actuators).
* ``obstacles``: the scene **minus the ego itself**: rows labelled with the ego's id, and every row not
  labelled with another ego's id (the hub's track ids, unlabelled rows) lying mostly (``own_frac``,
  default half of their area) inside the ego's own footprint grown by a margin: the hub's tracker does not
  know which track is which vehicle, so the ego recognises itself by geometry.
  The footprint is the convex hull of the body rectangle and the ``extras`` polygons the ego's state
  declares (its own opened door or protruding load: a vehicle knows its own shape), so neither the ego's
  missed body nor its door becomes its obstacle. The margin covers a grid cell or two and the distance
  the ego moved since the perception frame. Rows that cannot come near the ego within ``horizon_s`` at
  the current speeds (an obstacle's estimated speed plus two sigma of it) are left out: they add barrier
  evaluations and telemetry but no active row. Obstacles are passed as an (K, 11) array in
  ``TRACKED_OBSTACLE_COLUMNS`` order (the tracker's acceleration and uncertainty), not as dicts.
* ``road``: a local window of the centerline of the road the ego is on (``revisor.maps.RoadMap.road_at``),
  as a :class:`revisor.reference_path.ReferencePath` prebuilt once per road and window
  (:class:`RoadWindows`), with
  the drivable ``left_m``/``right_m`` at the ego's arc length (zones such as the virtual boundary apply).

Messages are validated here: :class:`InputError` (a ``ValueError``) names the field.
"""

from __future__ import annotations

import itertools
import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from revision_worker.gatekeeper import GatekeeperParams
from revision_worker.request import RevisionInput, RevisionParams, parse_limits
from revision_worker.request import Road as CoreRoad
from revision_worker.road import project as _project
from revisor import messages
from revisor.errors import InputError
from revisor.geometry import (
    BOX_COLUMNS,
    OBSTACLE_COLUMNS,
    SCENE_COLUMNS,
    TRACKED_OBSTACLE_COLUMNS,
    bounded_accel,
    box_polygons,
    boxes_corners,
)
from revisor.maps import Road, RoadMap
from revisor.reference_path import ReferencePath

try:  # the compiled road projection (RoadWindows.road_for_all) and the batch's gatekeeper call
    from revision_worker import gate_batch_kernel as _gate_kernel
    from revision_worker import road_kernel as _road_kernel
except ImportError:  # pragma: no cover - numba missing: road_for one point at a time
    _road_kernel = _gate_kernel = None

__all__ = [
    "EgoState",
    "Nominal",
    "RoadWindows",
    "SceneArrays",
    "build_input",
    "build_request",
    "obstacles_for",
    "obstacles_for_all",
    "parse_nominal",
    "parse_scene",
    "parse_state",
    "shard_of",
]
DEFAULT_PARAMS = RevisionParams()
GATEKEEPER = GatekeeperParams()  # the core's (revision_worker.core.GATEKEEPER): how far ahead it looks
_N_TRACKED = len(TRACKED_OBSTACLE_COLUMNS)
#: A row moving within this of the line toward an ego is coming at it (:func:`obstacles_for_all`). On a
#: curve of radius R an oncoming car d ahead heads d / (2 R) off that line (16 deg at 100 m on R = 181 m).
APPROACH_ANGLE_RAD = math.radians(40.0)
_COS_APPROACH = math.cos(APPROACH_ANGLE_RAD)



@dataclass(frozen=True)
class EgoState:
    vehicle_id: str
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    length_m: float
    width_m: float
    wheelbase_m: float
    stamp_ns: int | None
    limits: dict[str, float] | None
    extras: tuple[NDArray[np.float64], ...]
    steer_rad: float = math.nan  # the actual front-wheel angle (NaN: not reported)
    accel_mps2: float = math.nan  # the actual acceleration (the actuator's state; NaN: not reported)

    def ego_dict(self) -> dict[str, float]:
        out = {"x_m": self.x_m, "y_m": self.y_m, "yaw_rad": self.yaw_rad, "speed_mps": self.speed_mps,
               "length_m": self.length_m, "width_m": self.width_m, "wheelbase_m": self.wheelbase_m}
        if math.isfinite(self.steer_rad):
            out["steer_rad"] = self.steer_rad
        if math.isfinite(self.accel_mps2):
            out["accel_mps2"] = self.accel_mps2
        return out


@dataclass(frozen=True)
class Nominal:
    accel_mps2: float
    steer_rad: float
    stamp_ns: int | None
    seq: int | None


def parse_state(msg: messages.State | Mapping[str, Any] | bytes, vehicle_id: str) -> EgoState:
    """A state message as an :class:`EgoState`, through the one typed decoder
    (:class:`revisor.messages.State`:
    every field checked and bounded, the size required: no default, no guess). ``InputError`` naming the
    field otherwise."""
    try:
        st = messages.as_message(msg, messages.State)
    except InputError as exc:
        raise InputError(f"state of {vehicle_id}: {exc}") from None
    lim = st.limits
    limits = (None if lim is None else
              {"accel_min_mps2": lim.accel_min_mps2, "accel_max_mps2": lim.accel_max_mps2,
               "steer_max_rad": lim.steer_max_rad})
    extras = tuple(np.asarray(p, dtype=np.float64) for p in st.extras or ())
    return EgoState(vehicle_id, st.x_m, st.y_m, st.yaw_rad, st.speed_mps, st.length_m, st.width_m,
                    st.wheelbase_m, st.stamp_ns, limits, extras, st.steer_rad, st.accel_mps2)


def parse_nominal(msg: messages.Nominal | Mapping[str, Any] | bytes, vehicle_id: str) -> Nominal:
    """A nominal command message (:class:`revisor.messages.Nominal`); ``InputError`` naming the field."""
    try:
        m = messages.as_message(msg, messages.Nominal)
    except InputError as exc:
        raise InputError(f"nominal of {vehicle_id}: {exc}") from None
    return Nominal(m.accel_mps2, m.steer_rad, m.stamp_ns, m.seq)


# ------------------------------------------------------------------------------------------ scene
@dataclass(frozen=True)
class SceneArrays:
    """The fused scene, prepared once per frame for every vehicle's request."""

    obstacles: NDArray[np.float64]  # (M, 11) in the core's TRACKED_OBSTACLE_COLUMNS order
    labels: NDArray[np.object_]  # (M,) track id ("t17"), vehicle id or ""
    unlabelled: NDArray[np.bool_]  # (M,) label "" (no identity at all)
    reach_m: NDArray[np.float64]  # (M,) half diagonal: no part of the box is farther from its centre
    speed_mps: NDArray[np.float64]  # (M,) estimated speed plus two sigma of it (how far it may get)
    stamp_ns: int
    seq: int | None
    resolution_m: float | None = None
    cameras: frozenset[str] = frozenset()  # the cameras whose frames were fused (header camera_stamps)
    dropped: frozenset[str] = frozenset()  # the cameras the fusion left out as stale (header dropped)

    @staticmethod
    def empty(stamp_ns: int) -> SceneArrays:
        return SceneArrays(np.empty((0, _N_TRACKED)), np.empty(0, dtype=object), np.empty(0, dtype=bool),
                           np.empty(0), np.empty(0), stamp_ns, None)


def parse_scene(arr: NDArray[Any], header: Mapping[str, Any]) -> SceneArrays:
    """A decoded ``revisor/scene/obstacles`` message as :class:`SceneArrays` (``InputError`` if bad).

    Rows of ``SCENE_COLUMNS`` (12: the hub's tracked scene) or of ``BOX_COLUMNS`` (8: motion unknown
    beyond the velocity, read as zero acceleration and zero uncertainty)."""
    if arr.ndim != 2 or arr.shape[1] not in (len(SCENE_COLUMNS), len(BOX_COLUMNS)):
        raise InputError(f"scene: expected (M, {len(SCENE_COLUMNS)}) or (M, {len(BOX_COLUMNS)}) rows, "
                         f"got shape {arr.shape}")
    boxes = np.asarray(arr, dtype=np.float64)
    if not np.isfinite(boxes).all():
        raise InputError("scene: non-finite box values")
    if (boxes[:, 2:4] < 0).any():
        raise InputError("scene: negative box size")
    if boxes.shape[1] == len(SCENE_COLUMNS) and (boxes[:, 10:12] < 0).any():
        raise InputError("scene: negative v_sigma_mps or a_sigma_mps2")
    labels = header.get("labels", [""] * len(boxes))
    if (not isinstance(labels, list) or len(labels) != len(boxes)
            or not all(isinstance(x, str) for x in labels)):
        raise InputError("scene: labels must be a list of strings, one per row")
    stamp = header.get("stamp_ns")
    if isinstance(stamp, bool) or not isinstance(stamp, int):
        raise InputError("scene: stamp_ns must be an integer")
    obs = np.zeros((len(boxes), _N_TRACKED))
    obs[:, :len(OBSTACLE_COLUMNS)] = boxes[:, :len(OBSTACLE_COLUMNS)]
    if boxes.shape[1] == len(SCENE_COLUMNS):
        obs[:, len(OBSTACLE_COLUMNS):] = boxes[:, len(BOX_COLUMNS):]
    # The core wants positive sizes; a one-cell-thin grid box may have width 0: give it a hair.
    np.maximum(obs[:, 2:4], 1e-6, out=obs[:, 2:4])
    obs = bounded_accel(obs)  # no acceleration beyond a road user's grip (the tracker's noise)
    lab = np.asarray(labels, dtype=object).reshape(-1)
    speed = np.hypot(obs[:, 5], obs[:, 6]) + 2.0 * obs[:, 9]
    return SceneArrays(obstacles=obs, labels=lab, unlabelled=lab == "",
                       reach_m=0.5 * np.hypot(obs[:, 2], obs[:, 3]), speed_mps=speed,
                       stamp_ns=stamp, seq=header.get("seq") if isinstance(header.get("seq"), int) else None,
                       resolution_m=_positive(header.get("resolution_m")),
                       cameras=_names(header.get("camera_stamps")), dropped=_names(header.get("dropped")))


def _names(value: Any) -> frozenset[str]:
    """Camera names from a header's ``{camera: stamp}`` (or a list); anything else is no camera."""
    if isinstance(value, Mapping | list):
        return frozenset(str(c) for c in list(value)[:256] if isinstance(c, str))
    return frozenset()


def _positive(value: Any) -> float | None:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value) and value > 0
    return float(value) if ok else None


def _footprint(ego: EgoState, grow_m: float) -> shapely.Geometry:
    c, s = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
    hl, hw = 0.5 * ego.length_m, 0.5 * ego.width_m
    parts = [np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]]), *ego.extras]
    rot = np.array([[c, s], [-s, c]])
    # The convex hull, not the union: a grid cluster of the ego's door often joins a strip of its body
    # side, and the rectangle around that cluster fills the corner between door and side.
    pts = np.vstack([p @ rot + (ego.x_m, ego.y_m) for p in parts])
    geom = shapely.convex_hull(shapely.multipoints(pts))
    return geom.buffer(grow_m, join_style="mitre") if grow_m > 0 else geom


def obstacles_for(ego: EgoState, scene: SceneArrays, *, now_ns: int | None = None, horizon_s: float = 2.0,
                  own_frac: float = 0.5, own_margin_m: float | None = None) -> NDArray[np.float64]:
    """The scene's obstacles for ``ego``: without the ego itself, within reach (see the module docstring).

    ``own_margin_m``: growth of the ego's footprint for the own-part test; default two grid cells (or 4 %
    of the ego length without a grid resolution) plus the distance driven since the perception frame, at
    most a quarter of the ego's length.
    """
    return obstacles_for_all([ego], scene, now_ns=now_ns, horizon_s=horizon_s, own_frac=own_frac,
                             own_margin_m=own_margin_m)[0]


def obstacles_for_all(egos: Sequence[EgoState], scene: SceneArrays, *, now_ns: int | None = None,
                      horizon_s: float = 2.0, own_frac: float = 0.5, own_margin_m: float | None = None
                      ) -> list[NDArray[np.float64]]:
    """:func:`obstacles_for` for many egos at once: one (V, M) distance pass instead of V small ones."""
    obs = scene.obstacles
    if obs.shape[0] == 0 or not egos:
        return [obs[:0] for _ in egos]
    ex = np.array([e.x_m for e in egos])
    ey = np.array([e.y_m for e in egos])
    speed = np.abs(np.array([e.speed_mps for e in egos]))
    reach_e = np.array([max(0.5 * math.hypot(e.length_m, e.width_m),
                            max((float(np.hypot(p[:, 0], p[:, 1]).max()) for p in e.extras), default=0.0))
                        for e in egos])
    if own_margin_m is None:
        lag_s = max(0.0, (now_ns - scene.stamp_ns) * 1e-9) if now_ns is not None else 0.0
        if scene.resolution_m:
            cell = np.full(len(egos), scene.resolution_m)
        else:
            cell = 0.02 * np.array([e.length_m for e in egos])
        # Capped at a quarter of the ego's length: on a coarse grid two cells would be a car length, and
        # a missed car touching the ego could then pass for the ego's own part.
        lengths = np.array([e.length_m for e in egos])
        margin = np.minimum(2.0 * cell + speed * lag_s, 0.25 * lengths)
    else:
        margin = np.full(len(egos), float(own_margin_m))
    dist = np.hypot(obs[None, :, 0] - ex[:, None], obs[None, :, 1] - ey[:, None])
    touch = reach_e[:, None] + scene.reach_m[None, :] + margin[:, None]
    # At least ``horizon_s``, and for each ego as long as the gatekeeper looks ahead: its stop from the
    # current speed at its own braking limit plus the standing time (the core certifies commands against
    # every obstacle that can meet the ego before then, oncoming traffic far ahead included).
    brake = np.array([abs((e.limits or {}).get("accel_min_mps2", -6.0)) for e in egos])
    look = np.maximum(horizon_s, GATEKEEPER.hold_s + 2.0 * GATEKEEPER.lag_s + speed / np.maximum(brake, 1e-3)
                      + GATEKEEPER.standing_s)
    keep = dist <= touch + (speed[:, None] + scene.speed_mps[None, :]) * look[:, None]
    # Traffic coming at the ego (its velocity within APPROACH_ANGLE_RAD of the line to the ego: oncoming
    # traffic, on a curve too) is kept for as long as the gatekeeper may look: it runs its horizon until
    # the nearest oncoming car could have arrived where the ego would stand (gatekeeper.horizon_steps),
    # and a car dropped here was never checked. Encounters oncoming_escape #77: a car ~110 m off at 22 m/s
    # flickered in and out of the braking ego's requests with the ego's speed; without it, verified steps
    # led the ego into its lane, each next frame (with it) found nothing safe, and it stopped there.
    vx, vy = obs[None, :, 5], obs[None, :, 6]
    toward = vx * (ex[:, None] - obs[None, :, 0]) + vy * (ey[:, None] - obs[None, :, 1])
    approaching = toward >= _COS_APPROACH * np.hypot(vx, vy) * dist
    far = touch + (speed[:, None] + scene.speed_mps[None, :]) * GATEKEEPER.max_horizon_s
    keep |= approaching & (toward > 0.0) & (dist <= far)
    # A row labelled with an ego's id is that ego (a scene from a source that knows identities): not its
    # own obstacle, and not one of the others' own parts either.
    ids = {e.vehicle_id: i for i, e in enumerate(egos)}
    vehicle_row = np.fromiter((lab in ids for lab in scene.labels.tolist()), dtype=bool, count=obs.shape[0])
    for j in np.flatnonzero(vehicle_row).tolist():
        keep[ids[scene.labels[j]], j] = False
    # Every other row touching an ego's footprint (track ids included: the hub's tracker does not know
    # which track is which vehicle) may be the ego's own body or parts.
    near = keep & ~vehicle_row[None, :] & (dist <= touch)
    pair_i, pair_j = np.nonzero(near)
    if pair_i.size == 0:
        return _rows_per_ego(obs, keep)
    # Every ego sees its own body in the scene, so nearly every ego has such rows: the rectangle tests
    # below run for all (ego, row) pairs in one pass (the same arithmetic as one ego at a time), and only
    # the pairs left undecided go to the polygon areas, ego by ego.
    if own_frac >= 0.5:
        simple = np.fromiter((not egos[i].extras for i in pair_i.tolist()), dtype=bool, count=pair_i.size)
    else:
        simple = np.zeros(pair_i.size, dtype=bool)
    undecided = ~simple
    if simple.any():
        # The footprint is the body grown by the margin, a rectangle: a box with every corner inside it
        # is inside; a box whose centre is outside has at most half its area inside (a line through its
        # centre separates it from the convex footprint, and a box is symmetric about its centre).
        # Only the boxes in between need the polygon areas.
        si, sj = pair_i[simple], pair_j[simple]
        yaw = np.array([e.yaw_rad for e in egos])[si]
        c, s = np.cos(yaw), np.sin(yaw)
        m = margin[si]
        lengths_e = np.array([e.length_m for e in egos])
        widths_e = np.array([e.width_m for e in egos])
        hl, hw = 0.5 * lengths_e[si] + m, 0.5 * widths_e[si] + m
        corners = boxes_corners(obs[sj])
        rel_x, rel_y = corners[:, :, 0] - ex[si, None], corners[:, :, 1] - ey[si, None]
        u, v = rel_x * c[:, None] + rel_y * s[:, None], rel_x * (-s[:, None]) + rel_y * c[:, None]
        inside_all = ((np.abs(u) <= hl[:, None]) & (np.abs(v) <= hw[:, None])).all(axis=1)
        du, dv = obs[sj, 0] - ex[si], obs[sj, 1] - ey[si]
        centre_in = (np.abs(du * c + dv * s) <= hl) & (np.abs(dv * c - du * s) <= hw)
        keep[si[inside_all], sj[inside_all]] = False
        undecided[np.flatnonzero(simple)[centre_in & ~inside_all]] = True
    if undecided.any():
        ui, uj = pair_i[undecided], pair_j[undecided]
        for i in np.unique(ui).tolist():
            idx = uj[ui == i]
            e = egos[i]
            foot = _footprint(e, float(margin[i]))
            polys = box_polygons(obs[idx])
            areas = np.maximum(shapely.area(polys), 1e-12)
            inside = shapely.area(shapely.intersection(polys, foot)) / areas
            keep[i, idx[inside >= own_frac]] = False
    return _rows_per_ego(obs, keep)


def _rows_per_ego(obs: NDArray[np.float64], keep: NDArray[np.bool_]) -> list[NDArray[np.float64]]:
    """``[obs[k] for k in keep]`` (each ego's kept rows, in order) as slices of one gathered array."""
    gathered = obs[np.nonzero(keep)[1]]
    cut = np.concatenate([[0], np.cumsum(keep.sum(axis=1))]).tolist()
    return [gathered[a:b] for a, b in itertools.pairwise(cut)]


# ------------------------------------------------------------------------------------------ roads
class RoadWindows:
    """Every road's centerline cut into overlapping local windows, each a prebuilt :class:`ReferencePath`.

    A window starts every ``stride_m`` and spans ``[start, start + stride_m + back_m + ahead_m]``; the
    ego at arc length ``s`` gets the window with ``s - back_m`` in its first stride, so it always has at
    least ``back_m`` of road behind and ``ahead_m`` ahead. Defaults scale with the map's vehicle: 5 and 40
    vehicle lengths (2.25 m / 18 m in the sandbox, 22.5 m / 180 m for cars), stride 2 lengths.

    Why 40 lengths ahead: the gatekeeper predicts oncoming traffic along the road until it could reach
    the ego (seconds at twice the traffic's speed); an oncoming car beyond the window's end would be
    predicted off the extrapolated (straight) frame, i.e. off the road on a curve. With 12 lengths
    (54 m for cars) every head-on of the encounter testbed's oncoming-escape family was that: the car
    100-180 m off on a curve, predicted to drift out of its lane, the ego let into it.
    """

    def __init__(self, road_map: RoadMap, *, back_m: float | None = None, ahead_m: float | None = None,
                 stride_m: float | None = None) -> None:
        length = road_map.vehicle.length_m
        self.back_m = 5.0 * length if back_m is None else back_m
        self.ahead_m = 40.0 * length if ahead_m is None else ahead_m
        self.stride_m = 2.0 * length if stride_m is None else stride_m
        self.road_map = road_map
        self._windows: dict[str, list[ReferencePath]] = {rid: self._cut(road) for rid,
                                                         road in road_map.roads.items()}
        self._batch: _RoadBatch | None = None
        if _road_kernel is not None:  # the compiled passes' stores hold every window from the start
            every = [w for wins in self._windows.values() for w in wins]
            _road_kernel.preload(every)
            _gate_kernel.preload(every)
            # ... and road_for_all's pass is compiled (or loaded from numba's cache) now, with the types
            # the cycle will use, not in the first control cycle.
            self._batch = _RoadBatch(self)
            first = next(iter(road_map.roads.values())).path.points_m[0]
            self._batch.road_for_all([(float(first[0]), float(first[1]))])

    def _cut(self, road: Road) -> list[ReferencePath]:
        path = road.path
        span = self.back_m + self.ahead_m + self.stride_m
        if path.length_m <= span:
            return [path]  # short road: the whole road is the window
        pts, cum, total = path.points_m, path.cum_s_m, path.length_m
        if path.closed:  # unroll the loop once on either side so windows may cross the seam
            pts = np.vstack([pts[:-1], pts[:-1], pts])
            cum = np.concatenate([cum[:-1] - total, cum[:-1], cum + total])
        n = math.ceil(total / self.stride_m)
        out = []
        for k in range(n):
            a = k * self.stride_m
            b = a + span
            if not path.closed:
                a, b = min(a, max(total - span, 0.0)), min(b, total)
            i0 = max(int(np.searchsorted(cum, a, side="right")) - 1, 0)
            i1 = min(int(np.searchsorted(cum, b, side="left")), len(cum) - 1)
            out.append(ReferencePath(pts[i0:i1 + 1], closed=False))
        return out

    def road_for_all(self, points_m: Sequence[tuple[float, float]]) -> list[dict[str, Any]]:
        """:meth:`road_for` of many points in one compiled pass (:mod:`revision_worker.road_kernel`): the
        same road, window and offsets (the map's own values) for each. ``ValueError`` for a non-finite
        point."""
        if _road_kernel is None:  # pragma: no cover - numba missing
            return [self.road_for(x, y) for x, y in points_m]
        if self._batch is None:
            self._batch = _RoadBatch(self)
        return self._batch.road_for_all(points_m)

    def windows(self, road_id: str) -> list[ReferencePath]:
        return self._windows[road_id]

    def road_for(self, x_m: float, y_m: float) -> dict[str, Any]:
        """The request's ``road`` for a vehicle at (x, y): a local window + the offsets at its arc length."""
        road, s_m, _ = self.road_map.road_at(x_m, y_m, project=_project)
        left, right = road.offsets_at(s_m)
        wins = self._windows[road.id]
        if len(wins) == 1:
            win = wins[0]
        else:
            s0 = s_m - self.back_m
            if road.path.closed:
                s0 %= road.path.length_m
            k = min(max(math.floor(s0 / self.stride_m), 0), len(wins) - 1)
            win = wins[k]
        return {"centerline": win, "left_m": left, "right_m": right, "road_id": road.id,
                "lane_lines_m": road.lane_lines_within(left, right)}


class _RoadBatch:
    """The map's roads, zones and window counts as arrays for ``road_kernel._road_at_many``."""

    def __init__(self, windows: RoadWindows) -> None:
        assert _road_kernel is not None
        roads = list(windows.road_map.roads.values())  # file order: road_at's order
        self.roads = roads
        self.wins = [windows.windows(r.id) for r in roads]
        self.zones = [z for r in roads for z in r.zones]
        self.store = _road_kernel.PathStore()
        slot = self.store.slots([r.path for r in roads])
        zone_off = np.zeros(len(roads) + 1, dtype=np.int64)
        zone_off[1:] = np.cumsum([len(r.zones) for r in roads])
        nan = math.nan
        self.static = (
            slot, np.array([r.path.length_m for r in roads]), np.array([r.left_m for r in roads]),
            np.array([r.right_m for r in roads]), zone_off,
            np.array([z.s_from_m for z in self.zones], dtype=np.float64),
            np.array([z.s_to_m for z in self.zones], dtype=np.float64),
            np.array([nan if z.left_m is None else z.left_m for z in self.zones], dtype=np.float64),
            np.array([nan if z.right_m is None else z.right_m for z in self.zones], dtype=np.float64),
            np.array([z.left_m is not None for z in self.zones], dtype=np.bool_),
            np.array([z.right_m is not None for z in self.zones], dtype=np.bool_),
            np.array([len(w) for w in self.wins], dtype=np.int64), float(windows.back_m),
            float(windows.stride_m), *self.store.arrays())

    def road_for_all(self, points_m: Sequence[tuple[float, float]]) -> list[dict[str, Any]]:
        pts = np.array(points_m, dtype=np.float64).reshape(-1, 2)
        if not np.isfinite(pts).all():
            raise ValueError("cannot find the road of a non-finite point")
        n = pts.shape[0]
        road_i = np.empty(n, dtype=np.int64)
        left_i = np.empty(n, dtype=np.int64)
        right_i = np.empty(n, dtype=np.int64)
        win_i = np.empty(n, dtype=np.int64)
        _road_kernel._road_at_many(np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]),
                                   *self.static, road_i, left_i, right_i, win_i)
        roads, wins, zones = self.roads, self.wins, self.zones
        out = []
        for r, zl, zr, k in zip(road_i.tolist(), left_i.tolist(), right_i.tolist(), win_i.tolist(),
                                strict=True):
            road = roads[r]
            left = zones[zl].left_m if zl >= 0 else road.left_m
            right = zones[zr].right_m if zr >= 0 else road.right_m
            out.append({"centerline": wins[r][k], "left_m": left, "right_m": right, "road_id": road.id,
                        "lane_lines_m": road.lane_lines_within(left, right)})
        return out


def build_request(ego: EgoState, nominal: Nominal, obstacles: NDArray[np.float64],
                  road: Mapping[str, Any] | None, mode: str,
                  params: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The revise request (see ``revision_worker.revise``)."""
    req: dict[str, Any] = {"ego": ego.ego_dict(),
                           "nominal": {"accel_mps2": nominal.accel_mps2, "steer_rad": nominal.steer_rad},
                           "obstacles": obstacles, "mode": mode}
    if road is not None:
        req["road"] = {"centerline": road["centerline"], "left_m": road["left_m"], "right_m": road["right_m"]}
        if road.get("lane_lines_m"):
            req["road"]["lane_lines_m"] = list(road["lane_lines_m"])
    if ego.limits and len(ego.limits) == 3:
        req["limits"] = dict(ego.limits)
    if params:
        req["params"] = dict(params)
    return req


def build_input(ego: EgoState, nominal: Nominal, obstacles: NDArray[np.float64],
                road: Mapping[str, Any] | None, mode: str,
                params: RevisionParams | None = None) -> RevisionInput:
    """The core's input built straight from parsed messages (what :func:`build_request` then
    ``parse_request`` give, without validating the same values a second time on the hot path).

    Everything here was checked where it entered: the ego and the nominal by the typed decoder, the
    obstacles by :func:`parse_scene`, the road by the map loader, the mode by the worker. Only the road's
    offsets at this arc length are compared (a zone could cross them).
    """
    core_road = None
    if road is not None:
        if not road["right_m"] < road["left_m"]:
            raise InputError(f"road.right_m ({road['right_m']}) must be less than road.left_m "
                             f"({road['left_m']})")
        core_road = CoreRoad(road["centerline"], float(road["left_m"]), float(road["right_m"]),
                             tuple(road.get("lane_lines_m") or ()))
    limits = parse_limits(ego.limits)
    return RevisionInput(
        ego=np.array([ego.x_m, ego.y_m, ego.yaw_rad, ego.speed_mps, ego.length_m, ego.width_m,
                      ego.wheelbase_m, ego.steer_rad, ego.accel_mps2]),
        nominal=np.array([nominal.accel_mps2, math.tan(nominal.steer_rad)]),
        nominal_steer_rad=nominal.steer_rad,
        obstacles=obstacles,
        road=core_road,
        limits=limits,
        mode=mode,
        params=params if params is not None else DEFAULT_PARAMS,
    )


def shard_of(vehicle_id: str, n_shards: int) -> int:
    """Stable shard of a vehicle id (crc32, the same in every process and run)."""
    return zlib.crc32(vehicle_id.encode()) % n_shards if n_shards > 1 else 0

