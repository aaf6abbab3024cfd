"""Boxes and rectangles: one column order, one corner function, polygons, overlap, the barrier's axes.

A *box* is an oriented rectangle. Everywhere in Revisor (wire, fusion, worker, core, dashboard, loops) a
box row has the columns of :data:`BOX_COLUMNS`, in that order::

    x_m, y_m, length_m, width_m, yaw_rad, vx_mps, vy_mps, kind

``x_m, y_m`` is the rectangle's centre, ``yaw_rad`` its heading counter-clockwise from +x, ``length_m``
along the heading. The revision core reads the first seven columns (:data:`OBSTACLE_COLUMNS`); the
perception conversion's supplementary boxes the first five (:data:`SUPPLEMENTARY_COLUMNS`). ``kind`` is
:data:`KIND_DETECTED` (a detector box) or :data:`KIND_SUPPLEMENTARY` (from the occupancy grid, paper
III-A).

Pure numpy (+ shapely for polygon areas); every function takes arrays and broadcasts.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from numpy.typing import ArrayLike, NDArray

__all__ = ["BOX_COLUMNS", "DEFAULT_MARGIN_RATIO", "KIND_DETECTED", "KIND_SUPPLEMENTARY", "MOTION_COLUMNS",
           "OBSTACLE_ACCEL_MAX_MPS2", "OBSTACLE_COLUMNS", "SCENE_COLUMNS", "SUPPLEMENTARY_COLUMNS",
           "TRACKED_OBSTACLE_COLUMNS", "UNKNOWN_SPEED_SIGMA_MPS", "bounded_accel", "box_corners",
           "box_polygons", "boxes_corners", "ellipse_axes", "overlapping_pairs", "rectangles_overlap"]

BOX_COLUMNS = ("x_m", "y_m", "length_m", "width_m", "yaw_rad", "vx_mps", "vy_mps", "kind")
OBSTACLE_COLUMNS = BOX_COLUMNS[:7]  # what the revision core reads of an obstacle
#: A tracked obstacle's estimated motion beyond its velocity (the hub's tracker): acceleration and the
#: 1-sigma uncertainty of the velocity and acceleration estimates (per axis, isotropic). A scene row is
#: ``BOX_COLUMNS + MOTION_COLUMNS``; the revision core takes ``OBSTACLE_COLUMNS`` (N, 7, motion unknown:
#: treated as zero acceleration, zero uncertainty) or ``TRACKED_OBSTACLE_COLUMNS`` (N, 11).
MOTION_COLUMNS = ("ax_mps2", "ay_mps2", "v_sigma_mps", "a_sigma_mps2")
TRACKED_OBSTACLE_COLUMNS = OBSTACLE_COLUMNS + MOTION_COLUMNS
SCENE_COLUMNS = BOX_COLUMNS + MOTION_COLUMNS
#: No obstacle's acceleration counts beyond this (1.2 g, past any road user's tyre grip; accelerations are
#: not scaled in the 1:10 sandbox either). A tracker's estimate above it is noise or a mis-association,
#: not motion: in the SUMO experiment 0.7 % of the tracked rows the worker received had more than 20 m/s^2,
#: up to 555, and each such row's motion set covered everything ahead of it over the gatekeeper's horizon.
OBSTACLE_ACCEL_MAX_MPS2 = 12.0
#: A ``v_sigma_mps`` at or above this says no velocity has been measured yet: a new track's first frame (the
#: hub's tracker starts a track at 20 m/s; one more frame with a camera's noise brings it under 2 m/s).
UNKNOWN_SPEED_SIGMA_MPS = 10.0
SUPPLEMENTARY_COLUMNS = BOX_COLUMNS[:5]


def bounded_accel(obs: NDArray[np.float64]) -> NDArray[np.float64]:
    """``obs`` (rows of ``TRACKED_OBSTACLE_COLUMNS`` or longer, the acceleration in columns 7, 8) with
    every acceleration longer than :data:`OBSTACLE_ACCEL_MAX_MPS2` shortened to it, its direction kept:
    the estimate projected onto what a road user can do. The same array if none is (no copy), else a copy."""
    if obs.shape[0] == 0 or obs.shape[1] < 9:
        return obs
    a = np.hypot(obs[:, 7], obs[:, 8])
    over = a > OBSTACLE_ACCEL_MAX_MPS2
    if not over.any():
        return obs
    out = obs.copy()
    out[over, 7:9] *= (OBSTACLE_ACCEL_MAX_MPS2 / a[over])[:, None]
    return out
KIND_DETECTED = 0.0
KIND_SUPPLEMENTARY = 1.0

# Barrier margin as a fraction of the ego length (scale-free); the core's default, and what the dashboard
# draws with. Defined here so both read the same number.
DEFAULT_MARGIN_RATIO = 0.05
SQRT2 = math.sqrt(2.0)

# Corner signs, counter-clockwise from the front-left corner: (+l, +w), (-l, +w), (-l, -w), (+l, -w).
_SX = np.array([1.0, -1.0, -1.0, 1.0])
_SY = np.array([1.0, 1.0, -1.0, -1.0])


def box_corners(x_m: ArrayLike, y_m: ArrayLike, length_m: ArrayLike, width_m: ArrayLike, yaw_rad: ArrayLike
                ) -> NDArray[np.float64]:
    """``(..., 4, 2)`` corners, counter-clockwise, of rectangles in the box column order (broadcasting).

    Scalars give a (4, 2) array; arrays of shape S give (*S, 4, 2).
    """
    x, y, hl, hw, yaw = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in
                                              (x_m, y_m, length_m, width_m, yaw_rad)))
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    dx = _SX * (0.5 * hl)[..., None]
    dy = _SY * (0.5 * hw)[..., None]
    return np.stack([x[..., None] + c * dx - s * dy, y[..., None] + s * dx + c * dy], axis=-1)


def boxes_corners(boxes: ArrayLike) -> NDArray[np.float64]:
    """``(N, 4, 2)`` corners of box rows ``(N, >= 5)`` in :data:`BOX_COLUMNS` order."""
    b = np.atleast_2d(np.asarray(boxes, dtype=np.float64))
    return box_corners(b[:, 0], b[:, 1], b[:, 2], b[:, 3], b[:, 4])


def box_polygons(boxes: ArrayLike) -> NDArray[np.object_]:
    """Shapely polygons of box rows ``(N, >= 5)``; zero-size boxes get a hair of area (1e-6 m).

    A one-cell-thin supplementary box can have width 0 (cells on one line): the hair keeps overlap
    fractions defined.
    """
    b = np.array(np.asarray(boxes, dtype=np.float64)[:, :5], copy=True)
    np.maximum(b[:, 2:4], 1e-6, out=b[:, 2:4])
    return shapely.polygons(boxes_corners(b))


def rectangles_overlap(a: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
    """Separating-axis test of two convex quadrilaterals (corners in order); touching is no overlap."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        for e in edges:
            axis = np.array([-e[1], e[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() <= pb.min() or pb.max() <= pa.min():
                return False
    return True


def overlapping_pairs(corners: NDArray[np.float64], min_area_m2: float = 1e-9) -> list[tuple[int, int]]:
    """Index pairs (i < j) of rectangles ``(N, 4, 2)`` whose interiors overlap by more than
    ``min_area_m2``."""
    if len(corners) < 2:
        return []
    polys = shapely.polygons(corners)
    tree = shapely.STRtree(polys)
    left, right = tree.query(polys, predicate="intersects")
    keep = left < right
    left, right = left[keep], right[keep]
    if len(left) == 0:
        return []
    areas = shapely.area(shapely.intersection(polys[left], polys[right]))
    return [(int(i), int(j)) for i, j, a in zip(left, right, areas, strict=True) if a > min_area_m2]


def ellipse_axes(ego_length_m: float, ego_width_m: float, obs_length_m: ArrayLike, obs_width_m: ArrayLike,
                 rel_yaw_rad: ArrayLike, margin_m: float = 0.0) -> tuple[NDArray[np.float64],
                                                                         NDArray[np.float64]]:
    """``(l_lon, l_lat)`` of eq. (bf) such that ``h >= 0`` implies no overlap (plus ``margin_m``).

    ``A``, ``B`` are the half-extents, in the ego frame, of the box bounding the Minkowski sum of the two
    rectangles (ego and obstacle at relative heading ``rel_yaw_rad``); the ellipse of semi-axes
    ``sqrt(2) A``, ``sqrt(2) B`` contains that box (its corner ``(A, B)`` lies on it), so an obstacle centre
    outside the ellipse cannot overlap the ego.
    """
    c = np.abs(np.cos(rel_yaw_rad))
    s = np.abs(np.sin(rel_yaw_rad))
    half_lon = 0.5 * ego_length_m + 0.5 * np.asarray(obs_length_m) * c + 0.5 * np.asarray(obs_width_m) * s
    half_lat = 0.5 * ego_width_m + 0.5 * np.asarray(obs_length_m) * s + 0.5 * np.asarray(obs_width_m) * c
    return SQRT2 * half_lon + margin_m, SQRT2 * half_lat + margin_m
