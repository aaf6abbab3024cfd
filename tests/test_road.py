"""Frenet reference paths and the road rows of eqs. (frenet system), (road boundary), (road cons)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from revision_worker.road import road_terms, straddled_lane_centre_m
from revisor.reference_path import ReferencePath

RADIUS = 50.0


def circle(n=3000, radius=RADIUS):
    th = np.linspace(0.0, 2 * math.pi, n)
    return ReferencePath(np.c_[radius * np.cos(th),
                               radius * np.sin(th)])  # CCW loop: left = towards the centre


def test_circle_projection_matches_geometry():
    p = circle()
    assert p.closed and p.length_m == pytest.approx(2 * math.pi * RADIUS, rel=1e-5)
    for ang, r in [(0.3, 52.0), (2.0, 47.5), (-1.0, 50.0), (3.1, 55.0)]:
        pr = p.project(r * math.cos(ang), r * math.sin(ang))
        assert pr.d_m == pytest.approx(RADIUS - r, abs=2e-3)
        assert pr.curvature_1pm == pytest.approx(1 / RADIUS, rel=1e-3)
        assert math.remainder(pr.heading_rad - (ang + math.pi / 2), math.tau) == pytest.approx(0, abs=2e-3)
        assert pr.s_m == pytest.approx((ang % math.tau) * RADIUS, abs=0.05)


CIRCLE = circle()  # built once: a ReferencePath is immutable, and smoothing 3000 points per example is slow


@settings(max_examples=200, deadline=None)
@given(s=st.floats(0, 300), d=st.floats(-3, 3))
def test_pose_at_and_project_are_inverse(s, d):
    p = CIRCLE
    x, y, _ = p.pose_at(s, d)
    pr = p.project(x, y)
    assert pr.d_m == pytest.approx(d, abs=5e-3)
    assert math.remainder(pr.s_m - s, p.length_m) == pytest.approx(0, abs=5e-2)


def test_polyline_curvature_is_smooth_across_vertices():
    p = ReferencePath(circle(60).points_m)  # coarse polygon: raw curvature would be 0 with spikes
    angles = np.linspace(0.1, 6, 500)
    ks = [p.project(RADIUS * math.cos(a), RADIUS * math.sin(a)).curvature_1pm for a in angles]
    assert np.allclose(ks, 1 / RADIUS, rtol=0.02)


def test_road_rows_match_finite_differences_on_a_curve():
    """eq. (road cons) rows equal h_ddot + 2 gamma h_dot + gamma^2 h computed from the exact circle
    geometry by central differences along eq. (veh system)."""
    p = circle()
    L, gamma, left, right, w, length = 2.7, 1.5, 2.0, -5.0, 1.8, 0.0  # length 0: extent = w/2 exactly
    rng = np.random.default_rng(5)

    def d_exact(x, y):
        return RADIUS - math.hypot(x, y)

    def flow(X, u, dt):
        def f(Z):
            return np.array([Z[2] * math.cos(Z[3]), Z[2] * math.sin(Z[3]), u[0], Z[2] * u[1] / L])
        mid = X + 0.5 * dt * f(X)
        return X + dt * f(mid)

    for _ in range(100):
        ang, r = rng.uniform(0, 6), RADIUS + rng.uniform(-3, 3)
        x, y = r * math.cos(ang), r * math.sin(ang)
        yaw = ang + math.pi / 2 + rng.uniform(-0.2, 0.2)
        v = rng.uniform(1, 20)
        u = np.array([rng.uniform(-6, 3), rng.uniform(-0.3, 0.3)])
        t = road_terms(p, left, right, x, y, yaw, v, length, w, L, gamma)
        X = np.array([x, y, v, yaw])
        eps = 1e-3
        dp, d0, dm = (d_exact(*flow(X, u, e)[:2]) for e in (eps, 0.0, -eps))
        d_dot, d_ddot = (dp - dm) / (2 * eps), (dp - 2 * d0 + dm) / eps**2
        h0 = d0 - (right + w / 2 * abs(math.cos(t.mu_rad)))
        h1 = (left - w / 2 * abs(math.cos(t.mu_rad))) - d0
        expect0 = d_ddot + 2 * gamma * d_dot + gamma**2 * h0
        expect1 = -d_ddot - 2 * gamma * d_dot + gamma**2 * h1
        got0, got1 = t.b - t.G @ u
        assert got0 == pytest.approx(expect0, abs=2e-2 * max(1, abs(expect0)))
        assert got1 == pytest.approx(expect1, abs=2e-2 * max(1, abs(expect1)))


def test_bad_centerlines_rejected():
    with pytest.raises(ValueError, match="at least two"):
        ReferencePath([[1.0, 1.0], [1.0, 1.0]])
    with pytest.raises(ValueError, match="NaN"):
        ReferencePath([[0.0, 0.0], [float("nan"), 1.0]])
    with pytest.raises(ValueError, match="shape"):
        ReferencePath([1.0, 2.0, 3.0])


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), x=st.floats(-80, 80), y=st.floats(-80, 80))
def test_indexed_projection_equals_exhaustive_search(seed, x, y):
    """The grid index is an accelerator only: same nearest segment and distance as a full search."""
    rng = np.random.default_rng(seed)
    pts = np.cumsum(rng.normal(size=(60, 2)) * rng.uniform(0.2, 5.0), axis=0)
    p = ReferencePath(pts)
    fast = p.project(x, y)
    i = p._nearest_segment_exhaustive(x, y)
    slow = p._frenet_on_segment(i, x, y)
    def dist(pr):
        sx, sy, ux, uy, seg_len = p._scalars[pr.segment][:5]
        t = min(max((x - sx) * ux + (y - sy) * uy, 0.0), seg_len)
        return math.hypot(x - sx - t * ux, y - sy - t * uy)
    assert dist(fast) == pytest.approx(dist(slow), abs=1e-9)


# ------------------------------------------------------------------ straddling a lane line
LANES = (-5.25, -1.75, 1.75, 5.25)  # three 3.5 m lanes: the band and its two lane lines
LINES = LANES[1:-1]


@settings(max_examples=300, deadline=None)
@given(d=st.floats(-6.0, 6.0), width=st.floats(0.5, 2.5), tol=st.floats(0.0, 0.3))
def test_a_straddling_body_gets_the_centre_of_the_lane_that_holds_its_centre(d, width, tol):
    """The centre of the lane holding ``d`` exactly when the body reaches across one of that lane's lane
    lines by more than ``tol``; never for the road's edges (off the band the offset is kept)."""
    got = straddled_lane_centre_m(d, width, LANES[0], LANES[-1], LINES, tol)
    if not LANES[0] <= d <= LANES[-1]:
        assert got is None
        return
    i = max(j for j in range(3) if LANES[j] <= d)
    lo, hi = LANES[i], LANES[i + 1]
    across = (i > 0 and d - 0.5 * width < lo - tol) or (i < 2 and d + 0.5 * width > hi + tol)
    assert (got is not None) == across
    if got is not None:
        assert got == pytest.approx(0.5 * (lo + hi))
        assert lo + 0.5 * width <= got <= hi - 0.5 * width  # the body fits there


def test_no_lane_lines_or_a_lane_too_narrow_means_no_target():
    assert straddled_lane_centre_m(1.5, 1.8, -3.5, 3.5, (), 0.1) is None
    assert straddled_lane_centre_m(0.3, 1.8, -1.0, 1.0, (0.0,), 0.1) is None  # 1 m lanes, 1.8 m body
