"""Obstacle barrier of eq. (bf) and its constraint rows, eqs. (d cbf), (fs cbf) and (ob fs cons).

Pure numpy, vectorised over the obstacles. Notation (``../shared/notes/math.md``): ego state
``x = [x, y, v, phi]``, control ``u = [a, t]`` with ``t = tan(delta)``, wheelbase ``L``.

Barrier, eq. (bf), in the ego frame *frozen at the current heading* (the paper: the ego coordinate "won't
rotate when the ego vehicle steers"), with ``d = (d_lon, d_lat)`` the obstacle centre in that frame::

    h = sqrt(d_lon^2 / l_lon^2 + d_lat^2 / l_lat^2) - c_safe,      c_safe = 1

``l_lon``, ``l_lat`` (:func:`ellipse_axes`) depend on both shapes and the relative heading so that
**h >= 0 implies the two rectangles do not overlap**: the obstacle centre must be outside the Minkowski sum
of the rectangles, which lies inside the axis-aligned box of half-extents ``A``, ``B``; the ellipse with
semi-axes ``sqrt(2) A``, ``sqrt(2) B`` passes through that box's corners and contains it.

In the frozen frame the relative velocity is ``w = R (v_obs - v [cos phi, sin phi])`` and, with a
constant-velocity obstacle, ``w_dot = (-a, -v^2 t / L)`` (eq. (veh system)). Writing ``a_ = 1/l_lon^2``,
``b_ = 1/l_lat^2``, ``q = h + 1``, ``m1 = a_ d_lon w_lon + b_ d_lat w_lat``,
``m2 = a_ w_lon^2 + b_ w_lat^2``::

    h_dot  = m1 / q
    h_ddot = m2 / q - m1^2 / q^3  +  g_a a + g_t t,   g_a = -a_ d_lon / q,  g_t = -(v^2/L) b_ d_lat / q

Eq. (d cbf) with linear class-K functions: ``B(u) = h_ddot + (alpha1 + alpha2) h_dot + alpha1 alpha2 h >= 0``
(the paper's obstacle-velocity terms are the ``v_obs`` parts of ``w``). One linear row in ``u``.

Feasibility, eqs. (fs cbf), (ob fs cons), with the paper's remark: ``u* = (a*, 0)``, ``a* = a_min``
when braking raises ``B`` (``g_a < 0``: obstacle ahead) and ``a_max`` otherwise; ``h_F = B(x, x_obs, u*)`` and
the row ``h_F_dot + beta h_F >= 0`` where ``h_F_dot = grad_d h_F . w + grad_w h_F . w_dot`` is again affine
in ``u`` (gradients analytic below; checked against finite differences in the tests). ``h_F`` also
depends on the heading through ``g_a`` (braking acts along the current heading, which turns when steering
even though the frame is frozen): that term is included.

Every row is returned as ``G u <= b`` for the QP of eq. (whole cbf).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from revisor.geometry import ellipse_axes

SQRT2 = float(np.sqrt(2.0))
_Q_MIN = 1e-6  # centres coincide: the barrier's gradient is undefined, keep rows finite


class ObstacleTerms(NamedTuple):
    """Barrier values and QP rows for N obstacles (all arrays of length N, rows (N, 2))."""

    h: np.ndarray  # eq. (bf)
    h_dot: np.ndarray
    cbf_G: np.ndarray  # eq. (d cbf) as  cbf_G @ u <= cbf_b
    cbf_b: np.ndarray
    fs_G: np.ndarray  # eq. (ob fs cons) as  fs_G @ u <= fs_b
    fs_b: np.ndarray
    h_f: np.ndarray  # eq. (fs cbf) at u*


def frame_quantities(x_m: float, y_m: float, yaw_rad: float, speed_mps: float, obs: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Obstacle positions and relative velocities in the ego frame: ``(d_lon, d_lat, w_lon, w_lat)``.

    ``obs`` columns: x_m, y_m, length_m, width_m, yaw_rad, vx_mps, vy_mps (``OBSTACLE_COLUMNS``).
    """
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    rx = obs[:, 0] - x_m
    ry = obs[:, 1] - y_m
    d_lon = c * rx + s * ry
    d_lat = c * ry - s * rx
    w_lon = c * obs[:, 5] + s * obs[:, 6] - speed_mps
    w_lat = c * obs[:, 6] - s * obs[:, 5]
    return d_lon, d_lat, w_lon, w_lat


def _frame_rows(x_m, y_m, yaw_rad, speed_mps, obs):
    """:func:`frame_quantities` with one ego per obstacle row (all arguments arrays of length N)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    rx = obs[:, 0] - x_m
    ry = obs[:, 1] - y_m
    return (c * rx + s * ry, c * ry - s * rx, c * obs[:, 5] + s * obs[:, 6] - speed_mps,
            c * obs[:, 6] - s * obs[:, 5])


class BarrierState(NamedTuple):
    """Eq. (bf) for N obstacles with the intermediates the constraint rows reuse."""

    h: np.ndarray
    h_dot: np.ndarray
    d1: np.ndarray  # d_lon
    d2: np.ndarray  # d_lat
    w1: np.ndarray  # w_lon
    w2: np.ndarray  # w_lat
    a_: np.ndarray  # 1 / l_lon^2
    b_: np.ndarray  # 1 / l_lat^2
    inv_q: np.ndarray
    m1: np.ndarray
    r1: np.ndarray  # the obstacle's acceleration in the frozen frame, lon (0 for constant velocity)
    r2: np.ndarray  # ... lat


def barrier_state(ego: np.ndarray | list, obs: np.ndarray, margin_m: float | np.ndarray) -> BarrierState:
    """Eq. (bf) and ``h_dot`` per obstacle. ``ego`` = EGO_FIELDS (x, y, yaw, v, length, width, L).

    ``ego`` is one vehicle (shape (7,)) or one row per obstacle (shape (N, 7), each obstacle seen from its
    own ego, for many vehicles in one pass); ``margin_m`` is a scalar or per row.
    """
    if np.ndim(ego) == 2:
        x_m, y_m, yaw_rad, speed_mps, length_m, width_m = (ego[:, k] for k in range(6))
        d1, d2, w1, w2 = _frame_rows(x_m, y_m, yaw_rad, speed_mps, obs)
    else:
        x_m, y_m, yaw_rad, speed_mps, length_m, width_m = (float(v) for v in ego[:6])
        d1, d2, w1, w2 = frame_quantities(x_m, y_m, yaw_rad, speed_mps, obs)
    l_lon, l_lat = ellipse_axes(length_m, width_m, obs[:, 2], obs[:, 3], obs[:, 4] - yaw_rad, margin_m)
    a_ = 1.0 / (l_lon * l_lon)
    b_ = 1.0 / (l_lat * l_lat)
    q = np.maximum(np.sqrt(a_ * d1 * d1 + b_ * d2 * d2), _Q_MIN)
    inv_q = 1.0 / q
    m1 = a_ * d1 * w1 + b_ * d2 * w2
    r1, r2 = _obstacle_accel(obs, yaw_rad)
    return BarrierState(h=q - 1.0, h_dot=m1 * inv_q, d1=d1, d2=d2, w1=w1, w2=w2, a_=a_, b_=b_,
                        inv_q=inv_q, m1=m1, r1=r1, r2=r2)


STOP_TIME_S = 1.0  # a braking obstacle is assumed to decelerate by at most its speed per this time
ACCEL_SIGMAS = 2.0  # an estimated acceleration within this many of its sigmas is taken as none


def _obstacle_accel(obs: np.ndarray, yaw_rad: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The obstacle's estimated acceleration (the tracker's ``ax_mps2, ay_mps2``) in the frozen ego frame.

    Held constant in eq. (d cbf) (``r_ddot = a_obs - a_ego``). Braking (the part against its velocity) is
    capped at ``speed / STOP_TIME_S``: a constant deceleration would have a slow car reverse within the
    horizon the barrier looks at; a standing obstacle is held standing (the tracker sees it start).
    (N, 7) obstacles: zeros.
    """
    n = obs.shape[0]
    if obs.shape[1] < 9:
        z = np.zeros(n)
        return z, z
    ax, ay = obs[:, 7], obs[:, 8]
    if obs.shape[1] >= 11:  # counted only where it stands out of the tracker's noise (2 sigma)
        sig = np.hypot(ax, ay) > ACCEL_SIGMAS * obs[:, 10]
        ax, ay = np.where(sig, ax, 0.0), np.where(sig, ay, 0.0)
    vx, vy = obs[:, 5], obs[:, 6]
    speed = np.hypot(vx, vy)
    ux = np.where(speed > 1e-6, vx / np.maximum(speed, 1e-12), 0.0)
    uy = np.where(speed > 1e-6, vy / np.maximum(speed, 1e-12), 0.0)
    along = ax * ux + ay * uy
    capped = np.maximum(along, -speed / STOP_TIME_S)
    still = speed <= 1e-6  # no direction to brake along: a standing obstacle is held standing
    ax = np.where(still, 0.0, ax + (capped - along) * ux)
    ay = np.where(still, 0.0, ay + (capped - along) * uy)
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return c * ax + s * ay, c * ay - s * ax


def barrier_values(ego: np.ndarray, obs: np.ndarray, margin_m: float) -> tuple[np.ndarray, np.ndarray]:
    """``(h, h_dot)`` per obstacle."""
    st = barrier_state(ego, obs, margin_m)
    return st.h, st.h_dot


def obstacle_terms(ego: np.ndarray, obs: np.ndarray, *, accel_min_mps2: float, accel_max_mps2: float,
                   alpha1: float, alpha2: float, beta: float, margin_m: float) -> ObstacleTerms:
    """Barrier values and the rows of eqs. (d cbf) and (ob fs cons) for every obstacle in ``obs``."""
    return constraint_rows(barrier_state(ego, obs, margin_m), float(ego[3]), float(ego[6]),
                           accel_min_mps2=accel_min_mps2, accel_max_mps2=accel_max_mps2, alpha1=alpha1,
                           alpha2=alpha2, beta=beta)


def constraint_rows(st: BarrierState, speed: float, wheelbase: float, *, accel_min_mps2: float,
                    accel_max_mps2: float, alpha1: float, alpha2: float, beta: float) -> ObstacleTerms:
    """Rows of eqs. (d cbf) and (ob fs cons) from a :class:`BarrierState` (see the module docstring)."""
    d1, d2, w1, w2, a_, b_, inv_q, m1 = st.d1, st.d2, st.w1, st.w2, st.a_, st.b_, st.inv_q, st.m1
    h, h_dot = st.h, st.h_dot
    m2 = a_ * w1 * w1 + b_ * w2 * w2
    inv_q2 = inv_q * inv_q
    # The obstacle's own acceleration enters r_ddot = a_obs - a_ego: + (a_ d_lon r_lon + b_ d_lat r_lat) / q.
    p_acc = a_ * d1 * st.r1 + b_ * d2 * st.r2
    h_ddot0 = m2 * inv_q - m1 * m1 * inv_q2 * inv_q + p_acc * inv_q
    v2_over_l = speed * speed / wheelbase
    q_d1 = a_ * d1 * inv_q
    q_d2 = b_ * d2 * inv_q
    g_a = -q_d1
    g_t = -v2_over_l * q_d2
    k1 = alpha1 + alpha2
    k0 = alpha1 * alpha2

    # eq. (d cbf): h_ddot0 + g_a a + g_t t + k1 h_dot + k0 h >= 0
    cbf_G = np.stack([-g_a, -g_t], axis=1)
    cbf_b = h_ddot0 + k1 * h_dot + k0 * h

    # eq. (fs cbf): u* = (a*, 0) maximising B over the accel bounds (the paper's remark).
    a_star = np.where(g_a < 0.0, accel_min_mps2, accel_max_mps2)
    h_f = h_ddot0 + g_a * a_star + k1 * h_dot + k0 * h

    # Gradients of h_F with respect to the frame position d and relative velocity w (a* held fixed).
    m1_d1, m1_d2 = a_ * w1, b_ * w2
    m1_w1, m1_w2 = a_ * d1, b_ * d2
    inv_q2 = inv_q * inv_q
    hd_d1 = m1_d1 * inv_q - m1 * q_d1 * inv_q2
    hd_d2 = m1_d2 * inv_q - m1 * q_d2 * inv_q2
    c3 = 3.0 * m1 * m1 * inv_q2 * inv_q2
    c2 = 2.0 * m1 * inv_q2 * inv_q
    hdd_d1 = -m2 * q_d1 * inv_q2 - c2 * m1_d1 + c3 * q_d1 + a_ * st.r1 * inv_q - p_acc * q_d1 * inv_q2
    hdd_d2 = -m2 * q_d2 * inv_q2 - c2 * m1_d2 + c3 * q_d2 + b_ * st.r2 * inv_q - p_acc * q_d2 * inv_q2
    hdd_w1 = 2.0 * a_ * w1 * inv_q - c2 * m1_w1
    hdd_w2 = 2.0 * b_ * w2 * inv_q - c2 * m1_w2
    ga_d1 = -a_ * inv_q + a_ * d1 * q_d1 * inv_q2
    ga_d2 = a_ * d1 * q_d2 * inv_q2
    hf_d1 = hdd_d1 + a_star * ga_d1 + k1 * hd_d1 + k0 * q_d1
    hf_d2 = hdd_d2 + a_star * ga_d2 + k1 * hd_d2 + k0 * q_d2
    hf_w1 = hdd_w1 + k1 * m1_w1 * inv_q
    hf_w2 = hdd_w2 + k1 * m1_w2 * inv_q

    # g_a is the ego's braking direction seen in the frozen frame: it turns with the heading, so h_F
    # also depends on phi through g_a a*:  d(g_a)/d(phi) = -b_ d_lat / q, times phi_dot = v t / L.
    hf_phi_t = -a_star * b_ * d2 * inv_q * (speed / wheelbase)

    # eq. (ob fs cons): hf_d . w + hf_w . w_dot + hf_phi_t t + beta h_F >= 0, w_dot = (-a, -v^2 t / L)
    fs_G = np.stack([hf_w1, hf_w2 * v2_over_l - hf_phi_t], axis=1)
    # (with the obstacle's acceleration: w_dot = (r_lon - a, r_lat - v^2 t / L))
    fs_b = hf_d1 * w1 + hf_d2 * w2 + hf_w1 * st.r1 + hf_w2 * st.r2 + beta * h_f
    return ObstacleTerms(h=h, h_dot=h_dot, cbf_G=cbf_G, cbf_b=cbf_b, fs_G=fs_G, fs_b=fs_b, h_f=h_f)


def situation_gains(st: BarrierState, speed_mps: float | np.ndarray, wheelbase_m: float | np.ndarray,
                    accel_min_mps2: float | np.ndarray, tan_steer_max: float | np.ndarray,
                    alpha_gain: float, alpha_max: float) -> np.ndarray:
    """Class-K gain ``alpha1 = alpha2`` of eq. (d cbf) per obstacle, scheduled on the situation.

    The feasibility bound ``alpha <= 2 A / c`` (``revision_worker.core.class_k_gains``) holds for the speed
    ``c`` at which the gap to *this* obstacle closes and the authority ``A`` the ego has *in that
    direction*: braking along its heading (``|accel_min|``), steering across it (``v^2 tan(delta_max) / L``,
    at most ``|accel_min|``: at low speed the wheel cannot push the ego sideways). With the obstacle at
    bearing ``theta`` in the frozen frame, ``c = -(d . w) / |d|`` and
    ``A = |accel_min| |cos theta| + A_lat |sin theta|``; ``alpha = min(alpha_max, alpha_gain A / c)``.
    A stopped car straight ahead gives the speed-only schedule (``c = v``); a car alongside closing in
    sideways gets a small gain (an early reaction) when the ego is slow; receding traffic gets
    ``alpha_max``. Evaluated once per call and held constant in the derivatives, like the frozen frame.
    """
    dist = np.maximum(np.hypot(st.d1, st.d2), 1e-9)
    closing = np.maximum(-(st.d1 * st.w1 + st.d2 * st.w2) / dist, 1e-3)
    brake = np.abs(accel_min_mps2)
    lat = np.minimum(brake, np.square(speed_mps) * tan_steer_max / wheelbase_m)
    authority = brake * np.abs(st.d1) / dist + lat * np.abs(st.d2) / dist
    return np.minimum(alpha_max, alpha_gain * authority / closing)
