"""Road-boundary constraints in the Frenet frame: eqs. (frenet system), (road boundary), (road cons).

With the ego projected on the road's reference path (arc length ``s``, signed offset ``d``, reference
heading ``theta``, curvature ``kappa``; ``mu = phi - theta``), eq. (frenet system) gives::

    d_dot  = v sin(mu)
    mu_dot = -kappa v cos(mu) / (1 - d kappa) + v t / L
    d_ddot = a sin(mu) + v cos(mu) mu_dot          (affine in u = [a, t])

Eq. (road boundary) with the ego's own lateral extent inside the caller's edges (``right_m < left_m``,
signed offsets of the drivable area from the centerline, left positive)::

    h_r0 = d - (right_m + e),   h_r1 = (left_m - e) - d,
    e = (w/2) cos(mu) + (l/2) |sin(mu)| + (l/2)^2 |kappa| / 2

``e`` is how far the rectangle's corners reach sideways from the reference line: at the current heading
error, plus, on a curve, the sagitta by which the straight body's ends leave the bending road (``w/2``
on a straight road when aligned). It is treated as a constant when differentiating, like the frozen
ego frame. Eq. (road cons) with
``gamma_j = gamma``: ``h_ddot + 2 gamma h_dot + gamma^2 h >= 0`` for both, returned as ``G u <= b`` rows.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from revisor.reference_path import Projection, ReferencePath, wrap_angle

try:  # the compiled projection and rows (the same arithmetic as road_terms_reference)
    from revision_worker import road_kernel as _kernel
except ImportError:  # pragma: no cover - numba missing: plain Python, slower
    _kernel = None

_MIN_METRIC = 0.1  # 1 - d kappa: the ego is never near the road's centre of curvature; keep finite


class RoadTerms(NamedTuple):
    """Frenet state of the ego and the two rows of eq. (road cons)."""

    s_m: float
    d_m: float
    mu_rad: float
    curvature_1pm: float
    heading_rad: float
    h: tuple[float, float]  # (h_r0 right edge, h_r1 left edge) [m]
    G: np.ndarray  # (2, 2)
    b: np.ndarray  # (2,)


def project(path: ReferencePath, x_m: float, y_m: float) -> Projection:
    """:meth:`ReferencePath.project`, compiled (:func:`revision_worker.road_kernel.project`) when numba is
    there: the same result, ~2x cheaper per call."""
    return path.project(x_m, y_m) if _kernel is None else _kernel.project(path, x_m, y_m)


def road_terms(path: ReferencePath, left_m: float, right_m: float, x_m: float, y_m: float, yaw_rad: float,
               speed_mps: float, length_m: float, width_m: float, wheelbase_m: float,
               gamma: float) -> RoadTerms:
    """The ego's Frenet state on ``path`` and the rows of eq. (road cons) (compiled:
    :mod:`revision_worker.road_kernel`; :func:`road_terms_reference` is the same in Python)."""
    if _kernel is None:  # pragma: no cover - numba missing
        return road_terms_reference(path, left_m, right_m, x_m, y_m, yaw_rad, speed_mps, length_m, width_m,
                                    wheelbase_m, gamma)
    s, d, mu, kappa, heading, h_r0, h_r1, c_a, c_t, b0, b1 = _kernel.road_terms_tuple(
        path, left_m, right_m, x_m, y_m, yaw_rad, speed_mps, length_m, width_m, wheelbase_m, gamma)
    return RoadTerms(s_m=s, d_m=d, mu_rad=mu, curvature_1pm=kappa, heading_rad=heading, h=(h_r0, h_r1),
                     G=np.array([[-c_a, -c_t], [c_a, c_t]]), b=np.array([b0, b1]))


def road_terms_rows(paths: list[ReferencePath], ego: np.ndarray, left_m: list[float], right_m: list[float],
                    gamma: list[float]) -> np.ndarray:
    """:func:`road_terms` of many egos (rows of ``ego``: x, y, yaw, speed, length, width, wheelbase, ...;
    each on its own path) in one compiled pass: an (n, 11) array, row ``i`` the values of
    ``(s, d, mu, kappa, heading, h_r0, h_r1, c_a, c_t, b0, b1)`` with ``G = [[-c_a, -c_t], [c_a, c_t]]``,
    ``b = [b0, b1]``, exactly as :func:`road_terms` gives them one at a time."""
    if _kernel is None:  # pragma: no cover - numba missing
        out = np.empty((len(paths), 11))
        for i, (path, e) in enumerate(zip(paths, np.asarray(ego).tolist(), strict=True)):
            t = road_terms_reference(path, left_m[i], right_m[i], *e[:7], gamma[i])
            out[i] = (t.s_m, t.d_m, t.mu_rad, t.curvature_1pm, t.heading_rad, *t.h, -t.G[0, 0], -t.G[0, 1],
                      *t.b)
        return out
    return _kernel.road_terms_many(paths, ego, np.array(left_m, dtype=np.float64),
                                   np.array(right_m, dtype=np.float64), np.array(gamma, dtype=np.float64))


def lateral_extent_m(width_m: float, length_m: float, mu_rad: Any, kappa_1pm: Any = 0.0) -> Any:
    """How far the body's corners reach sideways from its centre's offset (the module docstring's ``e``):
    ``(w/2) |cos mu| + (l/2) |sin mu| + (l/2)^2 |kappa| / 2``; floats or numpy arrays alike."""
    half_l = 0.5 * length_m
    return (0.5 * width_m * np.abs(np.cos(mu_rad)) + half_l * np.abs(np.sin(mu_rad))
            + 0.5 * half_l * half_l * np.abs(kappa_1pm))


def road_terms_reference(path: ReferencePath, left_m: float, right_m: float, x_m: float, y_m: float,
                         yaw_rad: float, speed_mps: float, length_m: float, width_m: float,
                         wheelbase_m: float, gamma: float) -> RoadTerms:
    """:func:`road_terms` in plain Python on :meth:`ReferencePath.project` (the kernel's reference)."""
    proj = path.project(x_m, y_m)
    d, kappa = proj.d_m, proj.curvature_1pm
    mu = wrap_angle(yaw_rad - proj.heading_rad)
    sin_mu, cos_mu = math.sin(mu), math.cos(mu)
    extent = lateral_extent_m(width_m, length_m, mu, kappa)
    h_r0 = d - (right_m + extent)
    h_r1 = (left_m - extent) - d
    d_dot = speed_mps * sin_mu
    metric = max(1.0 - d * kappa, _MIN_METRIC)
    drift = -kappa * speed_mps * speed_mps * cos_mu * cos_mu / metric  # d_ddot at u = 0
    c_a = sin_mu  # d d_ddot / d a
    c_t = speed_mps * speed_mps * cos_mu / wheelbase_m  # d d_ddot / d t
    g2 = gamma * gamma
    G = np.array([[-c_a, -c_t], [c_a, c_t]])
    b = np.array([drift + 2.0 * gamma * d_dot + g2 * h_r0,
                  -drift - 2.0 * gamma * d_dot + g2 * h_r1])
    return RoadTerms(s_m=proj.s_m, d_m=d, mu_rad=mu, curvature_1pm=kappa, heading_rad=proj.heading_rad,
                     h=(h_r0, h_r1), G=G, b=b)


def straddled_lane_centre_m(d_m: float, width_m: float, right_m: float, left_m: float,
                            lane_lines_m: tuple[float, ...], tolerance_m: float) -> float | None:
    """The centre offset of the lane that holds the ego's centre ``d_m`` if its body (``width_m``) reaches
    across one of that lane's *lane lines* (not the road's edges) by more than ``tolerance_m``; ``None``
    if it does not, if the road has no lane lines, if the centre is off the drivable band, or if the lane
    is too narrow to hold the body with that tolerance. Lanes are the intervals between ``right_m``, the
    lines and ``left_m``."""
    if not lane_lines_m or not right_m <= d_m <= left_m:
        return None
    bounds = (right_m, *lane_lines_m, left_m)
    i = max(j for j in range(len(bounds) - 1) if bounds[j] <= d_m)
    lo, hi = bounds[i], bounds[i + 1]
    half = 0.5 * width_m
    if hi - lo < width_m + 2.0 * tolerance_m:
        return None
    over_right = i > 0 and d_m - half < lo - tolerance_m
    over_left = i + 1 < len(bounds) - 1 and d_m + half > hi + tolerance_m
    return 0.5 * (lo + hi) if over_right or over_left else None


def lane_keeping_steer_rad(terms: RoadTerms, left_m: float, right_m: float, width_m: float,
                           speed_mps: float, wheelbase_m: float, steer_max_rad: float,
                           curvature_1pm: float | None = None, d_target_m: float | None = None) -> float:
    """Steer that follows the road's curvature at the current offset (or toward ``d_target_m``).

    Used by the braking fallback and the gatekeeper's backup: on a curve, braking with the wheel straight
    leaves the road, so the backup steers along the road (curvature feed-forward and heading feedback,
    Stanley-like; ``curvature_1pm``: the curvature to feed forward, by default the road's at the ego) at
    the offset it has, even off the drivable band: steering back onto the road while
    braking hard would cross the traffic there, and the gatekeeper certifies the backup as "brake where
    you are" (``left_m``/``right_m`` are kept for the caller's signature). With ``d_target_m`` the
    Stanley term ``atan2(e, v + 0.5)`` (gain 1/s) also steers the offset error ``e`` to it: the fallback
    taking a straddling ego back into one lane (:func:`straddled_lane_centre_m`).
    """
    d_target = terms.d_m if d_target_m is None else d_target_m
    kappa = terms.curvature_1pm if curvature_1pm is None else curvature_1pm  # the caller's (smoother)
    kappa_here = kappa / max(1.0 - terms.d_m * kappa, _MIN_METRIC)
    steer = (math.atan(wheelbase_m * kappa_here) - terms.mu_rad
             - math.atan2(1.0 * (terms.d_m - d_target), speed_mps + 0.5))
    return min(max(steer, -steer_max_rad), steer_max_rad)
