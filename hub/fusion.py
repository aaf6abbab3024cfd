"""Multi-camera fusion and tracking: the cameras' boxes and supplementary boxes in, one tracked obstacle
list (the scene) out.

Consumes one :class:`CameraObservation` per camera (its latest frame): the detector boxes (N, 8) in
``revisor.geometry.BOX_COLUMNS`` order with per-row ``labels``, and the paper's supplementary boxes
(K, 5) ``[x_m, y_m, length_m, width_m, yaw_rad]`` from that camera's occupancy grid. A BEV camera measures
poses and sizes, not velocities nor identities: the fleet's cameras publish ``vx_mps = vy_mps = 0`` and
empty labels, and the fusion never reads the camera velocity columns. Produces a :class:`Scene`:
obstacles (M, 12) in ``SCENE_COLUMNS`` order (the boxes, the tracker's velocity, acceleration and their
1-sigma uncertainty), one **track id** per row (``"t17"``, :mod:`hub.tracking`), ``stamp_ns`` = the
**oldest** camera stamp used (a consumer judging staleness by it is never optimistic) and every used
camera's stamp.

Where fields of view overlap, the same object must not become two obstacles:

1. **Stale frames are dropped**: a camera whose frame is older than ``max_age_ms`` does not contribute
   (its stamp is reported under ``dropped``).
2. **Detections merge into one per object**: detections of *different* cameras overlapping by at least
   ``merge_overlap`` of the smaller one's area (polygon intersection) are one object, the mean of the
   cameras' boxes (circular mean of yaw). Two detections of one camera never merge (the detector told
   them apart). Labelled detections (a source that knows identities) merge by label instead; two labels
   never merge.
3. **Absorption**: a supplementary box lying mostly (``absorb_frac`` of its area) inside a detection
   grown by ``absorb_margin_m`` is that object's body as another camera's grid saw it (a missed detection
   there, or the sliver a noisy box leaves uncovered). The detection grows along its own axes over the
   part within the margin and the supplementary box disappears. An opened door or a protruding load lies
   mostly *outside* its vehicle's box and stays a separate (kind = supplementary) obstacle, as in the paper.
4. **Supplementary boxes** left from *different* cameras merge when they overlap by at least
   ``merge_overlap`` of the smaller one's area. In a merged group the largest box absorbs the others as in
   step 3 (a field-of-view edge clips what one camera sees); if some are not absorbable, the group becomes
   the minimum-area rectangle over all corners (the union is covered: conservative). Boxes of one camera
   never merge with each other: the camera already told them apart.
5. **Tracking** (:class:`hub.tracking.Tracker`, kept across frames by the caller): the frame's fused boxes
   (:func:`fuse_boxes`, steps 1-4) are associated with the tracks; each row of the scene is a track, with
   its estimated motion. A car missed by every camera coasts a few frames at its predicted position.

Pure numpy + shapely; no middleware, no clock (``now_ns`` is an argument). The thin Zenoh service around it
is :mod:`hub.fusion_service`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import shapely
from numpy.typing import NDArray

from hub.tracking import Tracker, TrackerParams, scale_of
from revisor.geometry import (
    BOX_COLUMNS,
    KIND_DETECTED,
    KIND_SUPPLEMENTARY,
    SCENE_COLUMNS,
    box_polygons,
    boxes_corners,
)

__all__ = ["CameraObservation", "FusionParams", "Scene", "fuse", "fuse_boxes", "min_area_box"]

_N = len(BOX_COLUMNS)
_NS = len(SCENE_COLUMNS)


@dataclass(frozen=True)
class FusionParams:
    """Tuning of :func:`fuse`. Lengths in metres; defaults suit the 1:10 sandbox (scale the margin)."""

    max_age_ms: float = 200.0  # a camera frame older than this is dropped
    merge_overlap: float = 0.3  # boxes of two cameras merge above this overlap / smaller area
    absorb_frac: float = 0.6  # a supplementary box this much inside a detection (grown) is its body
    absorb_margin_m: float = 0.04  # growth of the detection for absorption (noise + a grid cell)

    def __post_init__(self) -> None:
        if not (self.max_age_ms > 0 and 0 < self.merge_overlap <= 1 and 0 < self.absorb_frac <= 1
                and self.absorb_margin_m >= 0):
            raise ValueError(f"bad fusion parameters {self}")

    def for_grid(self, resolution_m: float) -> FusionParams:
        """These parameters with the absorption margin covering at least two cells of a grid of
        ``resolution_m`` (0.02 m sandbox cells, 0.2-0.4 m full-size cells): whatever the scale, a grid view
        of a vehicle's body is absorbed into its box."""
        if 2.0 * resolution_m > self.absorb_margin_m:
            return replace(self, absorb_margin_m=2.0 * resolution_m)
        return self


@dataclass(frozen=True)
class CameraObservation:
    """One camera's latest frame as the fusion sees it."""

    camera: str
    stamp_ns: int
    boxes: NDArray[np.float64]  # (N, 8) BOX_COLUMNS
    labels: Sequence[str]  # N entries, "" = unlabelled
    supplementary: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 5)))  # (K, 5)

    def __post_init__(self) -> None:
        b = np.asarray(self.boxes)
        s = np.asarray(self.supplementary)
        if b.ndim != 2 or b.shape[1] != _N:
            raise ValueError(f"camera {self.camera!r}: boxes must be (N, {_N}), got {b.shape}")
        if s.ndim != 2 or s.shape[1] != 5:
            raise ValueError(f"camera {self.camera!r}: supplementary must be (K, 5), got {s.shape}")
        if len(self.labels) != len(b):
            raise ValueError(f"camera {self.camera!r}: {len(self.labels)} labels for {len(b)} boxes")
        if not (np.isfinite(b).all() and np.isfinite(s).all()):
            raise ValueError(f"camera {self.camera!r}: non-finite box values")
        if (b[:, 2:4] < 0).any() or (s[:, 2:4] < 0).any():
            raise ValueError(f"camera {self.camera!r}: negative box size")


@dataclass(frozen=True)
class Scene:
    """The fused obstacles of all fresh cameras."""

    obstacles: NDArray[np.float64]  # (M, 12) SCENE_COLUMNS (fuse); (M, 8) BOX_COLUMNS (fuse_boxes)
    labels: list[str]  # track ids (fuse)
    stamp_ns: int | None  # oldest camera stamp used; None when no camera was fresh
    camera_stamps: dict[str, int]  # cameras used -> their frame stamps
    dropped: dict[str, int]  # stale cameras -> their frame stamps
    centres: NDArray[np.float64] | None = None  # (M, 2) fuse_boxes: where each object was measured


# ------------------------------------------------------------------------------------------ geometry


def min_area_box(points_xy: NDArray[np.float64]) -> tuple[float, float, float, float, float]:
    """Minimum-area rectangle ``(x, y, length, width, yaw)`` covering the points (length >= width)."""
    from perception_bridge.conversion import min_area_rectangle

    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    hull = shapely.convex_hull(shapely.multipoints(pts))
    if isinstance(hull, shapely.Polygon):
        ring = np.asarray(hull.exterior.coords)[:-1]
    else:  # collinear or a single point
        ring = np.asarray(hull.coords) if hasattr(hull, "coords") else pts
    return min_area_rectangle(ring)


def _grow_to_cover(box: NDArray[np.float64], points_xy: NDArray[np.float64]) -> None:
    """Grow ``box`` (row of BOX_COLUMNS, in place) along its own axes until it covers the points."""
    c, s = math.cos(box[4]), math.sin(box[4])
    rel = points_xy - box[:2]
    u = rel @ (c, s)
    v = rel @ (-s, c)
    hl, hw = 0.5 * box[2], 0.5 * box[3]
    u_lo, u_hi = min(-hl, u.min()), max(hl, u.max())
    v_lo, v_hi = min(-hw, v.min()), max(hw, v.max())
    mu, mv = 0.5 * (u_lo + u_hi), 0.5 * (v_lo + v_hi)
    box[0] += mu * c - mv * s
    box[1] += mu * s + mv * c
    box[2], box[3] = u_hi - u_lo, v_hi - v_lo


def _components(n: int, pairs: NDArray[np.intp]) -> list[list[int]]:
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in pairs.tolist():
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return list(groups.values())


# ------------------------------------------------------------------------------------------ fusion
def _mean_boxes(groups: Sequence[NDArray[np.float64]]) -> NDArray[np.float64]:
    """One detection per group of the same object's boxes: the mean box (circular mean of yaw), no
    velocity (the tracker estimates it)."""
    out = np.empty((len(groups), _N))
    for i, group in enumerate(groups):
        out[i] = group.mean(axis=0)
        out[i, 4] = math.atan2(np.sin(group[:, 4]).mean(), np.cos(group[:, 4]).mean())
    out[:, 5:7] = 0.0
    out[:, 7] = KIND_DETECTED
    return out


def _overlap_groups(rows: NDArray[np.float64], cams: NDArray[np.intp], min_overlap: float
                    ) -> list[list[int]]:
    """Connected groups of boxes of *different* cameras overlapping by ``min_overlap`` of the smaller."""
    if len(rows) <= 1 or (cams == cams[0]).all():  # one camera: it told its boxes apart
        return [[i] for i in range(len(rows))]
    polys = box_polygons(rows)
    a, b = shapely.STRtree(polys).query(polys, predicate="intersects")
    keep = (a < b) & (cams[a] != cams[b])
    a, b = a[keep], b[keep]
    if a.size == 0:
        return [[i] for i in range(len(rows))]
    inter = shapely.area(shapely.intersection(polys[a], polys[b]))
    areas = shapely.area(polys)
    linked = inter >= min_overlap * np.minimum(areas[a], areas[b])
    return _components(len(rows), np.stack([a[linked], b[linked]], axis=1))


def _merge_detections(obs: Sequence[CameraObservation], params: FusionParams
                      ) -> tuple[NDArray[np.float64], list[str]]:
    """The detections of all cameras, one per object: labelled ones by label, the others (what cameras
    publish: no ids) by overlap across cameras; labels ("" for the unlabelled)."""
    by_label: dict[str, list[NDArray[np.float64]]] = {}
    rows, cams = [], []
    for k, o in enumerate(obs):
        if not len(o.boxes):
            continue
        mask = np.fromiter((not lab for lab in o.labels), dtype=bool, count=len(o.labels))
        if not mask.all():
            for row, label in zip(o.boxes[~mask], [lab for lab in o.labels if lab], strict=True):
                by_label.setdefault(label, []).append(row)
        if mask.any():
            rows.append(o.boxes[mask])
            cams.append(np.full(int(mask.sum()), k, dtype=np.intp))
    labels = list(by_label)
    out = [_mean_boxes([np.asarray(by_label[label]) for label in labels])]
    if rows:
        det, cam = np.concatenate(rows), np.concatenate(cams)
        if len(rows) == 1:  # one camera: it told its boxes apart
            out.append(_single(det))
            labels += [""] * len(det)
        elif all(len(r) == len(rows[0]) and np.array_equal(r, rows[0]) for r in rows[1:]):
            # Every camera with the very same boxes (one detector behind several grid windows, as in the
            # world loop): each box is one object, no overlap test needed.
            out.append(_single(rows[0]))
            labels += [""] * len(rows[0])
        else:
            groups = []
            for g in _overlap_groups(det, cam, params.merge_overlap):
                if len(set(cam[g].tolist())) < len(g):  # two boxes of one camera: two objects, never merged
                    groups += [det[[i]] for i in g]
                else:
                    groups.append(det[g])
            out.append(_mean_boxes(groups))
            labels += [""] * len(groups)
    return np.vstack(out), labels


def _single(det: NDArray[np.float64]) -> NDArray[np.float64]:
    """Boxes that are one object each, as :func:`_mean_boxes` gives them."""
    out = np.array(det, dtype=np.float64)
    out[:, 5:7] = 0.0
    out[:, 7] = KIND_DETECTED
    return out


def _supplementary(obs: Sequence[CameraObservation]) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """All supplementary boxes as (U, 8) rows and the index of the camera each came from."""
    rows, cams = [], []
    for k, o in enumerate(obs):
        s = o.supplementary
        if len(s):
            sup = np.zeros((len(s), _N))
            sup[:, :5] = s
            sup[:, 7] = KIND_SUPPLEMENTARY
            rows.append(sup)
            cams += [k] * len(s)
    if not rows:
        return np.empty((0, _N)), np.empty(0, np.intp)
    return np.vstack(rows), np.asarray(cams, dtype=np.intp)


def _merge_supplementary(rows: NDArray[np.float64], cams: NDArray[np.intp], params: FusionParams
                      ) -> NDArray[np.float64]:
    groups = _overlap_groups(rows, cams, params.merge_overlap)
    if len(groups) == len(rows):
        return rows
    areas = shapely.area(box_polygons(rows))
    corners = boxes_corners(rows)
    out = np.empty((len(groups), _N))
    for i, g in enumerate(groups):
        if len(g) == 1:
            out[i] = rows[g[0]]
            continue
        # The largest box is the object as the camera that sees most of it saw it; the others are
        # absorbed into it like bodies into a detection (a field-of-view edge clips them). Whatever
        # is not absorbable makes the group the minimum-area rectangle over all corners.
        g_arr = np.asarray(g)
        anchor = int(g_arr[np.argmax(areas[g_arr])])
        box = rows[anchor].copy()
        others = g_arr[g_arr != anchor]
        keep = _absorb_mask(box[None], rows[others], params)
        if keep.any():
            box[:5] = min_area_box(np.vstack([boxes_corners(box[None]).reshape(-1, 2),
                                              corners[others[keep]].reshape(-1, 2)]))
        out[i] = box
        out[i, 5:7] = rows[g_arr, 5:7].mean(axis=0)
        out[i, 7] = rows[g_arr, 7].min()  # a detection in the group makes it a detection
    return out


def _absorb_mask(detections: NDArray[np.float64], rows: NDArray[np.float64], params: FusionParams
                 ) -> NDArray[np.bool_]:
    """Grow detections over the supplementary boxes that are their bodies (in place); mask of the rows left.

    A detection grows only over the part of the absorbed box within ``absorb_margin_m`` of it: that
    is the body a noisy detection left out; the rest is the hull-to-rectangle over-approximation of a
    grid cluster (e.g. a body clipped by a field-of-view edge), not the vehicle.
    """
    if len(detections) == 0 or len(rows) == 0:
        return np.ones(len(rows), dtype=bool)
    grown = detections.copy()
    grown[:, 2:4] += 2.0 * params.absorb_margin_m
    lab_polys = box_polygons(grown)
    polys = box_polygons(rows)
    tree = shapely.STRtree(lab_polys)
    u, v = tree.query(polys, predicate="intersects")  # u: supplementary index, v: detection index
    if u.size == 0:
        return np.ones(len(rows), dtype=bool)
    common = shapely.intersection(polys[u], lab_polys[v])
    inside = shapely.area(common) / shapely.area(polys[u])
    ok = inside >= params.absorb_frac
    u, v, inside, common = u[ok], v[ok], inside[ok], common[ok]
    if u.size == 0:
        return np.ones(len(rows), dtype=bool)
    # A supplementary box between two vehicles goes to the one that contains more of it.
    order = np.lexsort((-inside, u))
    u, v, common = u[order], v[order], common[order]
    first = np.ones(u.size, dtype=bool)
    first[1:] = u[1:] != u[:-1]
    for vi, poly in zip(v[first].tolist(), common[first], strict=True):
        _grow_to_cover(detections[vi], shapely.get_coordinates(poly))
    absorbed = np.zeros(len(rows), dtype=bool)
    absorbed[u[first]] = True
    return ~absorbed


def fuse_boxes(observations: Sequence[CameraObservation], now_ns: int,
               params: FusionParams = FusionParams()) -> Scene:
    """Steps 1-4 of the module docstring: one frame's fused boxes (M, 8) ``BOX_COLUMNS``, zero velocity,
    labels "" unless the cameras gave some; no tracking."""
    max_age_ns = int(params.max_age_ms * 1e6)
    fresh = [o for o in observations if now_ns - o.stamp_ns <= max_age_ns]
    dropped = {o.camera: int(o.stamp_ns) for o in observations if now_ns - o.stamp_ns > max_age_ns}
    if not fresh:
        return Scene(np.empty((0, _N)), [], None, {}, dropped)
    detections, labels = _merge_detections(fresh, params)
    centres = detections[:, :2].copy()  # where the detectors saw them (absorption grows the boxes)
    rows, cams = _supplementary(fresh)
    # Absorb each camera's own boxes first: merging a vehicle's grid clusters of several cameras first
    # would make one box larger than the vehicle, only partly inside its detection.
    if len(rows):
        keep = _absorb_mask(detections, rows, params)
        rows, cams = rows[keep], cams[keep]
    rows = _merge_supplementary(rows, cams, params)
    if len(rows):
        rows[:, 5:7] = 0.0
    obstacles = np.vstack([detections, rows]) if len(rows) else detections
    return Scene(obstacles=obstacles, labels=labels + [""] * len(rows),
                 stamp_ns=min(int(o.stamp_ns) for o in fresh),
                 camera_stamps={o.camera: int(o.stamp_ns) for o in fresh}, dropped=dropped,
                 centres=np.vstack([centres, rows[:, :2]]))


def fuse(observations: Sequence[CameraObservation], now_ns: int,
         params: FusionParams = FusionParams(), tracker: Tracker | None = None) -> Scene:
    """Fuse the cameras' latest frames into one scene (see the module docstring for the rules) and track
    it: obstacles (M, 12) ``SCENE_COLUMNS``, labels the track ids.

    ``tracker`` keeps the tracks across frames (the hub's fusion service and the world loop hold one);
    without one, a fresh tracker sees this frame alone: every object is new, velocity 0 with the large
    prior uncertainty of an unknown velocity.

    A camera frame the tracker has already seen (stamped at or before its last update: a late camera's
    previous frame, still fresh) gives no detections to the tracker a second time: the same old position
    at a newer time would read as a car slowing down. Its objects coast at their predicted positions
    instead; its supplementary boxes stay (a grid track is reported only when its box is there)."""
    if tracker is not None and tracker.t_s is not None:
        t_last = tracker.t_s
        new = [o.stamp_ns * 1e-9 > t_last for o in observations]
        if any(new):
            observations = [o if n else replace(o, boxes=np.empty((0, _N)), labels=[])
                            for o, n in zip(observations, new, strict=True)]
    boxes = fuse_boxes(observations, now_ns, params)
    if boxes.stamp_ns is None:
        return replace(boxes, obstacles=np.empty((0, _NS)))
    if tracker is None:
        tracker = Tracker(TrackerParams.for_scale(scale_of(boxes.obstacles)))
    newest_ns = max(boxes.camera_stamps.values())
    rows, ids = tracker.update(boxes.obstacles, newest_ns * 1e-9, boxes.centres)
    return replace(boxes, obstacles=rows, labels=ids, centres=None)
