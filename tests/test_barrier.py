"""Laws of the obstacle barrier, eq. (bf), and its rows, eqs. (d cbf), (ob fs cons)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon

from revision_worker.barrier import STOP_TIME_S, barrier_values, ellipse_axes, obstacle_terms
from revisor.geometry import box_corners
from tests.cbf_reference import B_of, h_f_of, h_of, time_derivative

coord = st.floats(-30, 30, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
size = st.floats(0.2, 12.0, allow_nan=False)


@settings(max_examples=3000, deadline=None)
@given(ex=coord, ey=coord, eyaw=angle, el=size, ew=size, ox=coord, oy=coord, oyaw=angle, ol=size, ow=size,
       margin=st.floats(0.0, 0.5))
def test_nonnegative_barrier_implies_no_overlap(ex, ey, eyaw, el, ew, ox, oy, oyaw, ol, ow, margin):
    ego = np.array([ex, ey, eyaw, 5.0, el, ew, 2.7])
    obs = np.array([[ox, oy, ol, ow, oyaw, 0.0, 0.0]])
    h, _ = barrier_values(ego, obs, margin)
    if h[0] >= 0.0:
        a = Polygon(box_corners(ex, ey, el, ew, eyaw))
        b = Polygon(box_corners(ox, oy, ol, ow, oyaw))
        assert a.intersection(b).area <= 1e-9 * min(a.area, b.area)


@settings(max_examples=300, deadline=None)
@given(el=size, ew=size, ol=size, ow=size, rel=angle)
def test_ellipse_passes_through_the_minkowski_box_corner(el, ew, ol, ow, rel):
    """The axes are the tightest of their family: the Minkowski bounding box's corner lies on h = 0."""
    l_lon, l_lat = ellipse_axes(el, ew, ol, ow, rel)
    a = el / 2 + ol / 2 * abs(math.cos(rel)) + ow / 2 * abs(math.sin(rel))
    b = ew / 2 + ol / 2 * abs(math.sin(rel)) + ow / 2 * abs(math.cos(rel))
    assert math.isclose((a / l_lon) ** 2 + (b / l_lat) ** 2, 1.0, rel_tol=1e-9)


def _random_case(rng):
    x, y = rng.uniform(-5, 5, 2)
    v, phi = rng.uniform(0.0, 15.0), rng.uniform(-3, 3)
    # Keep the obstacle away from the ego's lateral axis so a* (chosen by the sign of d_lon) is locally fixed.
    dlon = rng.choice([-1, 1]) * rng.uniform(3, 25)
    dlat = rng.uniform(-8, 8)
    ox = x + dlon * math.cos(phi) - dlat * math.sin(phi)
    oy = y + dlon * math.sin(phi) + dlat * math.cos(phi)
    X = np.array([x, y, v, phi, ox, oy, *rng.uniform(-10, 10, 2)])
    shape = (4.5, 1.8, rng.uniform(0.5, 10), rng.uniform(0.5, 3), rng.uniform(-3, 3), 0.2)
    u = np.array([rng.uniform(-6, 3), rng.uniform(-0.5, 0.5)])
    return X, shape, u


def test_rows_agree_with_matrix_form_and_finite_differences():
    """Analytic h_dot, eq. (d cbf) and eq. (ob fs cons) against an independent implementation whose
    time derivatives are central differences along the true dynamics (frame frozen at the heading)."""
    rng = np.random.default_rng(7)
    L, a1, a2, beta, a_min, a_max = 2.7, 1.0, 1.5, 0.7, -6.0, 3.0
    k1, k0 = a1 + a2, a1 * a2
    for _ in range(500):
        X, shape, u = _random_case(rng)
        ego = np.array([X[0], X[1], X[3], X[2], shape[0], shape[1], L])
        obs = np.array([[X[4], X[5], shape[2], shape[3], shape[4], X[6], X[7]]])
        t = obstacle_terms(ego, obs, accel_min_mps2=a_min, accel_max_mps2=a_max, alpha1=a1, alpha2=a2,
                           beta=beta, margin_m=shape[5])
        phi = X[3]
        h_ref = h_of(X, phi, shape)
        hd_fd = time_derivative(lambda Z, phi=phi, shape=shape: h_of(Z, phi, shape), X, u, L)
        B_ref, _ = B_of(X, u, phi, shape, L, k1, k0)
        hf_ref = h_f_of(X, phi, shape, L, k1, k0, a_min, a_max)
        hf_dot_fd = time_derivative(
            lambda Z, phi=phi, shape=shape: h_f_of(Z, phi, shape, L, k1, k0, a_min, a_max), X, u, L, 1e-5)
        scale = max(1.0, abs(B_ref), abs(hf_dot_fd))
        assert math.isclose(t.h[0], h_ref, rel_tol=1e-12, abs_tol=1e-12)
        assert abs(t.h_dot[0] - hd_fd) <= 1e-7 * max(1.0, abs(hd_fd))
        assert abs((t.cbf_b[0] - t.cbf_G[0] @ u) - B_ref) <= 1e-9 * scale
        assert abs(t.h_f[0] - hf_ref) <= 1e-9 * scale
        assert abs((t.fs_b[0] - t.fs_G[0] @ u) - (hf_dot_fd + beta * hf_ref)) <= 1e-5 * scale


def test_rows_with_an_accelerating_obstacle_agree_with_finite_differences():
    """The tracker's obstacle acceleration (held constant) enters eq. (d cbf) and eq. (ob fs cons): the
    rows still agree with the independent reference along dynamics in which the obstacle accelerates."""
    rng = np.random.default_rng(11)
    L, a1, a2, beta, a_min, a_max = 2.7, 1.0, 1.5, 0.7, -6.0, 3.0
    k1, k0 = a1 + a2, a1 * a2
    checked = 0
    for _ in range(600):
        X, shape, u = _random_case(rng)
        a_obs = rng.uniform(-3.0, 3.0, 2)
        speed = math.hypot(X[6], X[7])
        if speed < 1.0 or (a_obs @ X[6:8]) / speed < -speed / STOP_TIME_S:
            continue  # the braking cap would act: a different law (tested below)
        ego = np.array([X[0], X[1], X[3], X[2], shape[0], shape[1], L])
        obs = np.array([[X[4], X[5], shape[2], shape[3], shape[4], X[6], X[7], a_obs[0], a_obs[1], 0.0, 0.0]])
        t = obstacle_terms(ego, obs, accel_min_mps2=a_min, accel_max_mps2=a_max, alpha1=a1, alpha2=a2,
                           beta=beta, margin_m=shape[5])
        phi = X[3]
        B_ref, _ = B_of(X, u, phi, shape, L, k1, k0, a_obs)
        hf_ref = h_f_of(X, phi, shape, L, k1, k0, a_min, a_max, a_obs)
        hf_dot_fd = time_derivative(
            lambda Z, phi=phi, shape=shape, a_obs=a_obs: h_f_of(Z, phi, shape, L, k1, k0, a_min, a_max,
                                                                 a_obs), X, u, L, 1e-5, a_obs)
        scale = max(1.0, abs(B_ref), abs(hf_dot_fd))
        assert abs((t.cbf_b[0] - t.cbf_G[0] @ u) - B_ref) <= 1e-9 * scale
        assert abs(t.h_f[0] - hf_ref) <= 1e-9 * scale
        assert abs((t.fs_b[0] - t.fs_G[0] @ u) - (hf_dot_fd + beta * hf_ref)) <= 1e-5 * scale
        checked += 1
    assert checked > 200


def test_a_standing_obstacle_cannot_brake():
    """Braking beyond speed / STOP_TIME_S is capped: a standing obstacle's 'deceleration' changes nothing."""
    ego = np.array([0.0, 0.0, 0.0, 10.0, 4.5, 1.8, 2.7])
    still = np.array([[20.0, 0.0, 4.5, 1.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    braking = still.copy()
    braking[0, 7] = -6.0
    kw = dict(accel_min_mps2=-6.0, accel_max_mps2=3.0, alpha1=1.0, alpha2=1.0, beta=1.0, margin_m=0.2)
    a = obstacle_terms(ego, still, **kw)
    b = obstacle_terms(ego, braking, **kw)
    assert np.allclose(a.cbf_b, b.cbf_b) and np.allclose(a.fs_b, b.fs_b)
    moving = still.copy()
    moving[0, 5] = 5.0
    mb = moving.copy()
    mb[0, 7] = -4.0
    # A braking leader ahead demands more braking of the ego (a smaller bound on the row).
    assert obstacle_terms(ego, mb, **kw).cbf_b[0] < obstacle_terms(ego, moving, **kw).cbf_b[0]


def test_second_derivative_matches_finite_differences_of_h():
    """h_ddot (inside eq. (d cbf)) equals the second time derivative of h along the dynamics."""
    rng = np.random.default_rng(3)
    L = 2.7
    for _ in range(200):
        X, shape, u = _random_case(rng)
        phi = X[3]
        eps = 1e-4
        from tests.cbf_reference import xdot

        def h_at(Z, phi=phi, shape=shape):
            return h_of(Z, phi, shape)

        # Integrate the dynamics forward/backward exactly enough with small RK2 steps.
        def flow(Z, dt, u=u):
            mid = Z + 0.5 * dt * xdot(Z, u, L)
            return Z + dt * xdot(mid, u, L)

        hdd_fd = (h_at(flow(X, eps)) - 2 * h_at(X) + h_at(flow(X, -eps))) / eps**2
        B, _ = B_of(X, u, phi, shape, L, 0.0, 0.0)  # k1 = k0 = 0 leaves h_ddot alone
        assert abs(B - hdd_fd) <= 1e-3 * max(1.0, abs(B))
