"""An independent, matrix-form implementation of eqs. (bf), (d cbf), (fs cbf) for tests only.

Written from ``../shared/notes/math.md`` in its own notation (``M = R^T diag(1/l_lon^2, 1/l_lat^2) R`` with R
frozen at ``frame_yaw``), deliberately unlike the vectorised frame formulas of ``revision_worker.barrier``,
so that agreement between the two means something. Time derivatives are taken by central differences
along the true dynamics of eq. (veh system) and a constant-velocity obstacle.
"""

from __future__ import annotations

import numpy as np

from revision_worker.barrier import ellipse_axes


def _m(frame_yaw, l_lon, l_lat):
    c, s = np.cos(frame_yaw), np.sin(frame_yaw)
    R = np.array([[c, s], [-s, c]])
    return R.T @ np.diag([1 / l_lon**2, 1 / l_lat**2]) @ R


def h_of(X, frame_yaw, shape):
    """X = [x, y, v, phi, ox, oy, ovx, ovy]; shape = (ego_l, ego_w, obs_l, obs_w, obs_yaw, margin)."""
    l_lon, l_lat = ellipse_axes(shape[0], shape[1], shape[2], shape[3], shape[4] - frame_yaw, shape[5])
    M = _m(frame_yaw, float(l_lon), float(l_lat))
    r = X[4:6] - X[0:2]
    return float(np.sqrt(r @ M @ r)) - 1.0


def B_of(X, u, frame_yaw, shape, L, k1, k0, a_obs=(0.0, 0.0)):
    """eq. (d cbf) in matrix form, for control u = [a, tan delta]; ``a_obs``: the obstacle's constant
    acceleration (world frame)."""
    l_lon, l_lat = ellipse_axes(shape[0], shape[1], shape[2], shape[3], shape[4] - frame_yaw, shape[5])
    M = _m(frame_yaw, float(l_lon), float(l_lat))
    v, phi = X[2], X[3]
    e = np.array([np.cos(phi), np.sin(phi)])
    n = np.array([-np.sin(phi), np.cos(phi)])
    r = X[4:6] - X[0:2]
    rd = X[6:8] - v * e
    rdd = np.asarray(a_obs, dtype=float) - (u[0] * e + v * v * u[1] / L * n)
    q = np.sqrt(r @ M @ r)
    hd = r @ M @ rd / q
    hdd = (rd @ M @ rd + r @ M @ rdd) / q - (r @ M @ rd) ** 2 / q**3
    return float(hdd + k1 * hd + k0 * (q - 1.0)), float(hd)


def xdot(X, u, L, a_obs=(0.0, 0.0)):
    v, phi = X[2], X[3]
    return np.array([v * np.cos(phi), v * np.sin(phi), u[0], v * u[1] / L, X[6], X[7], a_obs[0], a_obs[1]])


def h_f_of(X, frame_yaw, shape, L, k1, k0, a_min, a_max, a_obs=(0.0, 0.0)):
    """eq. (fs cbf) with the paper's u* = (a_min or a_max, 0), whichever gives the larger B."""
    return max(B_of(X, (a_min, 0.0), frame_yaw, shape, L, k1, k0, a_obs)[0],
               B_of(X, (a_max, 0.0), frame_yaw, shape, L, k1, k0, a_obs)[0])


def time_derivative(fun, X, u, L, eps=1e-6, a_obs=(0.0, 0.0)):
    """d/dt fun(X(t)) along the dynamics under constant u, by central differences."""
    f = xdot(X, u, L, a_obs)
    return (fun(X + eps * f) - fun(X - eps * f)) / (2 * eps)
