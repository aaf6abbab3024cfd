"""The compiled road projection and road rows (revision_worker.road_kernel) against the pure-Python reference
(ReferencePath.project, road.road_terms_reference): the same answer within float rounding on straight,
curved and closed paths, at points on, near, far from and beyond the ends of the path."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from revision_worker import road, road_kernel
from revision_worker.requests import RoadWindows
from revisor.maps import load_map
from revisor.reference_path import ReferencePath

_TOL = 1e-9  # float rounding (in practice the results are bit-identical)


def _straight() -> ReferencePath:
    return ReferencePath([[-20.0, 3.0], [0.0, 3.0], [35.0, 3.0], [80.0, 3.0]])


def _curve() -> ReferencePath:
    ang = np.linspace(0.0, 0.5 * math.pi, 25)
    arc = np.stack([40.0 * np.sin(ang), 40.0 * (1.0 - np.cos(ang))], axis=1)
    return ReferencePath(np.vstack([[[-30.0, 0.0], [-10.0, 0.0]], arc, arc[-1] + [[0.0, 25.0]]]))


def _closed() -> ReferencePath:
    ang = np.linspace(0.0, 2.0 * math.pi, 61)[:-1]
    pts = np.stack([30.0 * np.cos(ang), 18.0 * np.sin(ang)], axis=1)
    return ReferencePath(np.vstack([pts, pts[:1]]))


def _long_segment() -> ReferencePath:
    """One 50 km segment: too long to index, every query is the exhaustive search."""
    return ReferencePath([[0.0, 0.0], [50_000.0, 0.0], [50_010.0, 5.0]])


PATHS = {"straight": _straight(), "curve": _curve(), "closed": _closed(), "long_segment": _long_segment(),
         "long_loop": next(iter(load_map("long_loop").roads.values())).path}


def _same_projection(path: ReferencePath, x: float, y: float) -> None:
    ref = path.project(x, y)
    got = road_kernel.project(path, x, y)
    assert got.segment == ref.segment, (x, y)
    for a, b in zip(got[:4], ref[:4], strict=True):
        assert abs(a - b) <= _TOL * max(1.0, abs(b)), (x, y, got, ref)


@settings(max_examples=400, deadline=None)
@given(name=st.sampled_from(sorted(PATHS)), fx=st.floats(-0.3, 1.3), fy=st.floats(-0.3, 1.3),
       far=st.sampled_from([1.0, 1.0, 1.0, 40.0]))
def test_projection_matches_reference(name: str, fx: float, fy: float, far: float) -> None:
    path = PATHS[name]
    lo, hi = path.points_m.min(axis=0), path.points_m.max(axis=0)
    span = np.maximum(hi - lo, 10.0) * far
    centre = 0.5 * (lo + hi)
    _same_projection(path, float(centre[0] + (fx - 0.5) * span[0]), float(centre[1] + (fy - 0.5) * span[1]))


@settings(max_examples=200, deadline=None)
@given(name=st.sampled_from(sorted(PATHS)), k=st.integers(0, 10_000), t=st.floats(-0.5, 1.5),
       off=st.floats(-8.0, 8.0))
def test_projection_near_the_path_and_beyond_its_ends(name: str, k: int, t: float, off: float) -> None:
    """Points along a segment (or its extension past a vertex, and past the ends), offset sideways."""
    path = PATHS[name]
    pts = path.points_m
    i = k % (len(pts) - 1)
    a, b = pts[i], pts[i + 1]
    u = (b - a) / np.linalg.norm(b - a)
    p = a + t * (b - a) + off * np.array([-u[1], u[0]])
    _same_projection(path, float(p[0]), float(p[1]))
    if i in (0, len(pts) - 2):  # beyond an end by a few metres
        end = a if i == 0 else b
        q = end + (-1.0 if i == 0 else 1.0) * abs(off) * 3.0 * u
        _same_projection(path, float(q[0]), float(q[1]))


@settings(max_examples=200, deadline=None)
@given(name=st.sampled_from(sorted(PATHS)), fx=st.floats(0.0, 1.0), fy=st.floats(0.0, 1.0),
       yaw=st.floats(-math.pi, math.pi), speed=st.floats(0.0, 40.0), gamma=st.floats(0.1, 3.0))
def test_road_terms_match_reference(name: str, fx: float, fy: float, yaw: float, speed: float,
                                    gamma: float) -> None:
    path = PATHS[name]
    lo, hi = path.points_m.min(axis=0) - 10.0, path.points_m.max(axis=0) + 10.0
    x, y = float(lo[0] + fx * (hi[0] - lo[0])), float(lo[1] + fy * (hi[1] - lo[1]))
    args = (path, 3.5, -3.5, x, y, yaw, speed, 4.5, 1.8, 2.7, gamma)
    ref = road.road_terms_reference(*args)
    got = road.road_terms(*args)
    for name_, a, b in (("s", got.s_m, ref.s_m), ("d", got.d_m, ref.d_m), ("mu", got.mu_rad, ref.mu_rad),
                        ("kappa", got.curvature_1pm, ref.curvature_1pm),
                        ("heading", got.heading_rad, ref.heading_rad)):
        assert abs(a - b) <= _TOL * max(1.0, abs(b)), name_
    assert np.allclose(got.h, ref.h, rtol=_TOL, atol=_TOL)
    assert np.allclose(got.G, ref.G, rtol=_TOL, atol=_TOL)
    assert np.allclose(got.b, ref.b, rtol=_TOL, atol=_TOL)
    assert got.G.shape == (2, 2) and got.b.shape == (2,)


def test_kernel_constants_and_bad_points() -> None:
    assert road_kernel._MIN_METRIC == road._MIN_METRIC
    path = PATHS["straight"]
    for bad in (math.nan, math.inf):
        try:
            road_kernel.project(path, bad, 0.0)
        except ValueError:
            pass
        else:  # pragma: no cover
            raise AssertionError("a non-finite point must be refused, as ReferencePath.project does")
    # A point far beyond any grid cell (the key encoding's range) still gets the exhaustive answer.
    _same_projection(path, 1e15, -3e14)


# ----------------------------------------------------------------------------- many vehicles at once
@pytest.mark.parametrize("map_name", ["long_loop", "mcct_sandbox", "full_size_loop"])
def test_road_for_all_matches_road_for(map_name: str) -> None:
    """The frame's road windows in one pass: the same road, window object and offsets (zones included:
    the sandbox's merge and virtual boundary) as RoadWindows.road_for point by point, on and off roads."""
    windows = RoadWindows(load_map(map_name))
    rng = np.random.default_rng(7)
    pts = []
    for road_ in windows.road_map.roads.values():
        p = road_.path.points_m
        idx = rng.integers(0, len(p), 150)
        pts += (p[idx] + rng.normal(0.0, 0.5 * windows.road_map.lane_width_m * 3, (150, 2))).tolist()
    lo, hi = np.array(windows.road_map.bounds_m[:2]), np.array(windows.road_map.bounds_m[2:])
    pts += rng.uniform(lo - 20.0, hi + 20.0, (100, 2)).tolist()
    got = windows.road_for_all([tuple(q) for q in pts])
    for q, g in zip(pts, got, strict=True):
        ref = windows.road_for(*q)
        assert g["road_id"] == ref["road_id"] and g["centerline"] is ref["centerline"], q
        assert g["left_m"] == ref["left_m"] and g["right_m"] == ref["right_m"], q


def test_road_terms_rows_are_road_terms_one_by_one() -> None:
    """The batch's road rows (one kernel pass over many windows) are bit for bit road_terms one at a time."""
    windows = RoadWindows(load_map("long_loop"))
    rng = np.random.default_rng(3)
    road_ = next(iter(windows.road_map.roads.values()))
    idx = rng.integers(0, len(road_.path.points_m), 300)
    xy = road_.path.points_m[idx] + rng.normal(0.0, 3.0, (300, 2))
    reqs = windows.road_for_all([tuple(q) for q in xy])
    ego = np.column_stack([xy, rng.uniform(-math.pi, math.pi, 300), rng.uniform(0, 35, 300),
                           np.full(300, 4.5), np.full(300, 1.8), np.full(300, 2.7)])
    gamma = rng.uniform(0.5, 2.0, 300).tolist()
    rows = road.road_terms_rows([r["centerline"] for r in reqs], ego, [r["left_m"] for r in reqs],
                                [r["right_m"] for r in reqs], gamma)
    for i, r in enumerate(reqs):
        one = road.road_terms(r["centerline"], r["left_m"], r["right_m"], *ego[i].tolist(), gamma[i])
        assert rows[i].tolist() == [one.s_m, one.d_m, one.mu_rad, one.curvature_1pm, one.heading_rad, *one.h,
                                    -float(one.G[0, 0]), -float(one.G[0, 1]), *one.b.tolist()]


def test_path_store_keeps_no_path_alive() -> None:
    """The stores know a path by a weak reference: a harness building a road per run (the encounter
    testbed: one RoadWindows per encounter) does not keep every road alive; a new path that happens to get
    a dead path's id gets its own slot."""
    import gc
    import weakref
    store = road_kernel.PathStore()
    p = ReferencePath([[0.0, 0.0], [10.0, 0.0], [20.0, 2.0]])
    ref = weakref.ref(p)
    store.slots([p])
    store.arrays()
    del p
    gc.collect()
    assert ref() is None
    for _ in range(20):  # new paths, some of them at a freed address
        q = ReferencePath([[0.0, 1.0], [5.0, 1.0], [9.0, 4.0], [12.0, 9.0]])
        k = int(store.slots([q])[0])
        tabs, seg_off = store.arrays()[:2]
        assert np.array_equal(tabs[seg_off[k]:seg_off[k + 1]], q.packed()[0])
        del q


def test_path_store_starts_over_when_full() -> None:
    store = road_kernel.PathStore(max_segments=10)
    a, b, c = PATHS["straight"], PATHS["closed"], PATHS["curve"]  # 3, 60 and 27 segments
    assert store.slots([a, a]).tolist() == [0, 0]
    slots = store.slots([a, b, c])  # b does not fit beside a: the store starts over, every slot valid
    tabs, seg_off = store.arrays()[:2]
    for path, k in zip((a, b, c), slots.tolist(), strict=True):
        assert np.array_equal(tabs[seg_off[k]:seg_off[k + 1]], path.packed()[0])


_NO_COMPILE_SCRIPT = r'''
import json, math, numpy as np
from numba.core.registry import CPUDispatcher
from revision_worker import gate_batch_kernel, gatekeeper_kernel, revise_many, road_kernel
from revision_worker.core import revise_parsed
from revision_worker.requests import EgoState, Nominal, RoadWindows, build_input
from revisor.maps import load_map
windows = RoadWindows(load_map("long_loop"))  # start-up: what the worker does before its first cycle
mods = (road_kernel, gate_batch_kernel, gatekeeper_kernel)
disp = {f"{m.__name__}.{n}": getattr(m, n) for m in mods for n in dir(m)
        if isinstance(getattr(m, n), CPUDispatcher)}
before = {k: len(d.signatures) for k, d in disp.items()}
road = next(iter(windows.road_map.roads.values())).path
rng = np.random.default_rng(5)
for _ in range(3):  # three cycles of 40 vehicles, cars around them
    idx = rng.integers(0, len(road.points_m) - 1, 40)
    egos, inputs = [], []
    for k, i in enumerate(idx.tolist()):
        x, y = road.points_m[i]
        yaw = math.atan2(*(road.points_m[i + 1] - road.points_m[i])[::-1])
        egos.append(EgoState(f"v{k}", float(x), float(y), yaw, float(rng.uniform(0, 25)), 4.5, 1.8, 2.7, 0,
                             {"accel_min_mps2": -6.0, "accel_max_mps2": 3.0, "steer_max_rad": 0.5}, ()))
    roads = windows.road_for_all([(e.x_m, e.y_m) for e in egos])
    for e, r in zip(egos, roads):
        obs = np.zeros((3, 11))
        obs[:, 0] = e.x_m + rng.uniform(-30, 30, 3)
        obs[:, 1] = e.y_m + rng.uniform(-4, 4, 3)
        obs[:, 2:4] = (4.5, 1.8)
        obs[:, 5] = rng.uniform(-15, 15, 3)
        nominal = Nominal(float(rng.uniform(-3, 2)), float(rng.uniform(-0.1, 0.1)), 0, 0)
        inputs.append(build_input(e, nominal, obs, r, "full"))
    revise_many(inputs)
    for inp in inputs[:10]:  # the single-vehicle path too
        revise_parsed(inp)
    windows.road_for(egos[0].x_m, egos[0].y_m)
after = {k: len(d.signatures) for k, d in disp.items()}
print(json.dumps({k: [before[k], after[k]] for k in disp if after[k] != before[k]}))
'''


def test_no_compile_lands_in_a_control_cycle() -> None:
    """In a fresh worker-like process, after the imports and the map's RoadWindows (start-up), revising
    frames compiles nothing new: every compiled function was warmed up with the types the cycle uses."""
    import json
    import os
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-c", _NO_COMPILE_SCRIPT], capture_output=True, text=True,
                         timeout=300, env=os.environ.copy(), check=True)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == {}, out.stdout
