"""The road projection and the road rows compiled with numba:
:meth:`revisor.reference_path.ReferencePath.project` and :func:`revision_worker.road.road_terms` as plain
loops on the path's packed arrays (:meth:`ReferencePath.packed`).

Why compiled: every vehicle of every cycle is projected on its road twice (the road window of
``RoadWindows.road_for`` and eq. (road cons) on the window), and the pure-Python projection plus the
road rows cost ~14 µs per vehicle, a quarter of a passthrough vehicle's cost. Here a call costs about
numba's dispatch (~1 µs).

Same arithmetic, in the same order, as the Python code: the same grid (the cell's candidate segments in
ascending order, the first nearest one kept), the exhaustive search when the nearest candidate is farther
than a cell, the same interpolation and extrapolation past an open path's ends. ``ReferencePath.project``
stays the reference (``tests/test_road_kernel.py`` compares both on straight, curved and closed paths and
points beyond the ends).

Compiled once per machine (``cache=True``) and loaded at import by :func:`warm_up`, so no control cycle
waits for the compiler.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from revisor.reference_path import GRID_KEY_BASE, GRID_KEY_LIMIT, Projection, ReferencePath

__all__ = ["project", "road_terms_tuple", "warm_up"]

_MIN_METRIC = 0.1  # revision_worker.road._MIN_METRIC (1 - d kappa kept away from 0)
_TWO_PI = 2.0 * math.pi


@njit(cache=True)
def _wrap(angle):
    """``reference_path.wrap_angle``: Python's float ``%`` (numba keeps its sign rule)."""
    return (angle + math.pi) % _TWO_PI - math.pi


@njit(cache=True)
def _nearest(x, y, tab, keys, starts, items, cell):
    """Index of the nearest segment: the grid cell's candidates if the best is within a cell, else all."""
    n_keys = keys.shape[0]
    if n_keys:
        fx = np.floor(x / cell)  # a float: a point far out must not overflow the int conversion
        fy = np.floor(y / cell)
        if abs(fx) < GRID_KEY_LIMIT and abs(fy) < GRID_KEY_LIMIT:
            key = np.int64(fx) * GRID_KEY_BASE + np.int64(fy)
            j = np.searchsorted(keys, key)
            if j < n_keys and keys[j] == key:
                best = -1
                best_d2 = np.inf
                for m in range(starts[j], starts[j + 1]):
                    k = items[m]
                    rx = x - tab[k, 0]
                    ry = y - tab[k, 1]
                    ux = tab[k, 2]
                    uy = tab[k, 3]
                    seg_len = tab[k, 4]
                    t = rx * ux + ry * uy
                    t = 0.0 if t < 0.0 else seg_len if t > seg_len else t
                    dx = rx - t * ux
                    dy = ry - t * uy
                    d2 = dx * dx + dy * dy
                    if d2 < best_d2:
                        best = k
                        best_d2 = d2
                if best_d2 <= cell * cell:
                    return best
    # ReferencePath._nearest_segment_exhaustive (np.argmin: the first of equal minima)
    best = 0
    best_d2 = np.inf
    for k in range(tab.shape[0]):
        rx = x - tab[k, 0]
        ry = y - tab[k, 1]
        along = rx * tab[k, 2] + ry * tab[k, 3]
        along = min(max(along, 0.0), tab[k, 4])
        dx = rx - along * tab[k, 2]
        dy = ry - along * tab[k, 3]
        d2 = dx * dx + dy * dy
        if d2 < best_d2 or k == 0:
            best = k
            best_d2 = d2
    return best


@njit(cache=True)
def _project(x, y, tab, keys, starts, items, cell, closed):
    """``(s, d, heading (wrapped), curvature, segment)``: ``ReferencePath._frenet_on_segment``."""
    i = _nearest(x, y, tab, keys, starts, items, cell)
    sx = tab[i, 0]
    sy = tab[i, 1]
    ux = tab[i, 2]
    uy = tab[i, 3]
    seg_len = tab[i, 4]
    along = (x - sx) * ux + (y - sy) * uy
    along_c = min(max(along, 0.0), seg_len)
    d = -(x - sx) * uy + (y - sy) * ux
    f = along_c / seg_len
    heading = tab[i, 5] + f * (tab[i, 6] - tab[i, 5])
    kappa = tab[i, 7] + f * (tab[i, 8] - tab[i, 7])
    extrapolate = not closed and ((i == 0 and along < 0.0) or (i == tab.shape[0] - 1 and along > seg_len))
    s = tab[i, 9] + (along if extrapolate else along_c)
    return s, d, _wrap(heading), kappa, i


@njit(cache=True)
def _road_terms(x, y, yaw, speed, length, width, wheelbase, left, right, gamma, tab, keys, starts, items,
                cell, closed):
    """``revision_worker.road.road_terms`` as a flat tuple:
    ``(s, d, mu, kappa, heading, h_r0, h_r1, c_a, c_t, b0, b1)`` with ``G = [[-c_a, -c_t], [c_a, c_t]]``."""
    s, d, heading, kappa, _ = _project(x, y, tab, keys, starts, items, cell, closed)
    mu = _wrap(yaw - heading)
    sin_mu = math.sin(mu)
    cos_mu = math.cos(mu)
    half_l = 0.5 * length
    extent = 0.5 * width * abs(cos_mu) + half_l * abs(sin_mu) + 0.5 * half_l * half_l * abs(kappa)
    h_r0 = d - (right + extent)
    h_r1 = (left - extent) - d
    d_dot = speed * sin_mu
    metric = max(1.0 - d * kappa, _MIN_METRIC)
    drift = -kappa * speed * speed * cos_mu * cos_mu / metric
    c_a = sin_mu
    c_t = speed * speed * cos_mu / wheelbase
    g2 = gamma * gamma
    b0 = drift + 2.0 * gamma * d_dot + g2 * h_r0
    b1 = -drift - 2.0 * gamma * d_dot + g2 * h_r1
    return s, d, mu, kappa, heading, h_r0, h_r1, c_a, c_t, b0, b1


def project(path: ReferencePath, x_m: float, y_m: float) -> Projection:
    """:meth:`ReferencePath.project`, compiled (``ValueError`` for a non-finite point, as there)."""
    x_m, y_m = float(x_m), float(y_m)
    if not (math.isfinite(x_m) and math.isfinite(y_m)):
        raise ValueError(f"cannot project a non-finite point ({x_m}, {y_m})")
    s, d, heading, kappa, seg = _project(x_m, y_m, *path.packed())
    return Projection(s_m=s, d_m=d, heading_rad=heading, curvature_1pm=kappa, segment=seg)


def road_terms_tuple(path: ReferencePath, left_m: float, right_m: float, x_m: float, y_m: float,
                     yaw_rad: float, speed_mps: float, length_m: float, width_m: float, wheelbase_m: float,
                     gamma: float) -> tuple[float, ...]:
    """:func:`_road_terms` for one ego (floats in, the flat tuple out)."""
    return _road_terms(float(x_m), float(y_m), float(yaw_rad), float(speed_mps), float(length_m),
                       float(width_m), float(wheelbase_m), float(left_m), float(right_m), float(gamma),
                       *path.packed())


def warm_up() -> None:
    """Compile (or load from the cache) now, on a tiny path, not in the first control cycle."""
    path = ReferencePath([[0.0, 0.0], [10.0, 0.0], [20.0, 1.0]])
    project(path, 5.0, 1.0)
    road_terms_tuple(path, 2.0, -2.0, 5.0, 1.0, 0.0, 5.0, 4.5, 1.8, 2.7, 1.5)


warm_up()
