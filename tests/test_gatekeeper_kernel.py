"""The compiled gatekeeper gives the numpy reference's verdicts (random scenes, straight and curved roads)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from revision_worker import gatekeeper_kernel
from revision_worker.gatekeeper import GatekeeperParams, ego_rollout, horizon_steps, obstacle_sets, verify
from revisor.reference_path import ReferencePath

PRM = GatekeeperParams()
NO_SIDE = GatekeeperParams(side_followers_absolved=False)
STANDING_TOWARD = GatekeeperParams(standing_toward_counts=True)
NO_DEEPER = GatekeeperParams(standing_no_deeper=False)


def _road(curved: bool) -> ReferencePath:
    if not curved:
        return ReferencePath(np.c_[np.linspace(-100.0, 300.0, 81), np.zeros(81)])
    th = np.linspace(-0.4, 1.6, 200)
    return ReferencePath(np.c_[150.0 * np.sin(th), 150.0 - 150.0 * np.cos(th)])


def _scene(rng: np.random.Generator, road: ReferencePath | None):
    s0 = 60.0
    if road is not None:
        x, y, h = road.pose_at(s0, rng.uniform(-1.0, 4.5))
    else:
        x, y, h = 0.0, 0.0, 0.0
    yaw = h + rng.uniform(-0.2, 0.2)
    # a standing ego in some scenes (the drive-off rule)
    ego = np.array([x, y, yaw, rng.uniform(0.0, 25.0) * (rng.random() > 0.15), 4.5, 1.8, 2.7])
    if rng.random() < 0.5:  # the actual wheel angle reported (the hold then turns the wheel from it)
        ego = np.append(ego, rng.uniform(-0.4, 0.4))
        if rng.random() < 0.6:  # ... and the actual acceleration (the hold reaches the candidate's from it)
            ego = np.append(ego, rng.uniform(-6.0, 3.0) if rng.random() < 0.8 else np.nan)
    n = int(rng.integers(1, 7))
    obs = np.zeros((n, 11))
    for i in range(n):
        if road is not None:
            lane = rng.choice([0.0, 3.5]) + rng.normal(0, 0.3)
            ox, oy, oh = road.pose_at(s0 + rng.uniform(-30.0, 70.0), lane)
        else:
            ox, oy, oh = rng.uniform(-30, 70), rng.uniform(-6, 6), 0.0
        direction = rng.choice([0.0, math.pi, rng.uniform(-math.pi, math.pi)], p=[0.6, 0.25, 0.15])
        oyaw = oh + direction
        speed = rng.uniform(0.0, 25.0) * (rng.random() > 0.2)
        lat = rng.normal(0.0, 1.0) * (rng.random() < 0.3)
        c, s = math.cos(oyaw), math.sin(oyaw)
        obs[i, :7] = [ox, oy, rng.uniform(0.5, 10.0), rng.uniform(0.5, 2.5), oyaw, speed * c - lat * s,
                      speed * s + lat * c]
        obs[i, 7:9] = rng.normal(0.0, 2.0, 2) * (rng.random() < 0.5)
        obs[i, 9:11] = np.abs(rng.normal(0.0, 0.5, 2))
    c = int(rng.integers(1, 8))
    cand_a = rng.uniform(-6.0, 3.0, c)
    cand_t = np.tan(rng.uniform(-0.3, 0.3, c))
    return ego, obs, cand_a, cand_t, rng.normal(0.0, 0.5)


@pytest.mark.parametrize("road_kind", ["none", "straight", "curved"])
def test_kernel_matches_the_numpy_reference(road_kind):
    rng = np.random.default_rng({"none": 1, "straight": 2, "curved": 3}[road_kind])
    road = None if road_kind == "none" else _road(road_kind == "curved")
    params = gatekeeper_kernel.params_vector(PRM)
    params_st = gatekeeper_kernel.params_vector(STANDING_TOWARD)
    no_road = (np.zeros((1, 2)), np.ones((1, 2)), np.ones(1), np.zeros(2), np.zeros(2), False, 1.0)
    arrays = road.arrays() if road is not None else no_road
    params_nd = gatekeeper_kernel.params_vector(NO_DEEPER)
    n_conflicts = n_side = n_standing = n_deeper = n_lanes = n_return = 0
    for _ in range(300):
        ego, obs, cand_a, cand_t, lateral = _scene(rng, road)
        steps = horizon_steps(float(ego[3]), -6.0, PRM, ego, obs, road)
        heading_err = float(rng.normal(0.0, 0.1))
        # the road's lane line between its lanes at 0 and 3.5 m, in half the scenes
        lanes = (1.75,) if road is not None and rng.random() < 0.5 else ()
        # the backup steering back to a lane's centre (core.backup_return_d_m) in half the road scenes
        ret = float(rng.choice([0.0, 3.5])) if road is not None and rng.random() < 0.5 else math.nan
        sets = obstacle_sets(ego, obs, -6.0, road, PRM, steps, lateral, heading_err, lanes)
        roll = ego_rollout(ego, cand_a, cand_t, -6.0, road, PRM, steps, 0.5, ret)
        ref = verify(ego, roll, sets, PRM, -6.0, cand_t)
        if lanes:
            plain = obstacle_sets(ego, obs, -6.0, road, PRM, steps, lateral, heading_err)
            n_lanes += int((ref.verified != verify(ego, roll, plain, PRM, -6.0, cand_t).verified).sum())
        if not math.isnan(ret):
            kept = ego_rollout(ego, cand_a, cand_t, -6.0, road, PRM, steps, 0.5)
            n_return += int((ref.verified != verify(ego, kept, sets, PRM, -6.0, cand_t).verified).sum())
        got = gatekeeper_kernel.check(ego, -6.0, cand_a, cand_t, obs, road is not None, *arrays, params,
                                      lateral, 0.5, heading_err, steps, np.array(lanes), ret)
        assert np.array_equal(ref.verified, got[0]), (ego, obs, cand_a, cand_t)
        assert np.allclose(ref.first_conflict_s, got[1])
        assert np.array_equal(ref.obstacle, got[2])
        n_conflicts += int((~ref.verified).sum())
        n_side += int((ref.verified != verify(ego, roll, sets, NO_SIDE, -6.0, cand_t).verified).sum())
        ref_st = verify(ego, roll, sets, STANDING_TOWARD, -6.0, cand_t)
        n_standing += int((ref.verified != ref_st.verified).sum())
        got_st = gatekeeper_kernel.check(ego, -6.0, cand_a, cand_t, obs, road is not None, *arrays,
                                         params_st, lateral, 0.5, heading_err, steps, np.array(lanes), ret)
        assert np.array_equal(ref_st.verified, got_st[0]) and np.array_equal(ref_st.obstacle, got_st[2])
        ref_nd = verify(ego, roll, sets, NO_DEEPER, -6.0, cand_t)
        n_deeper += int((ref.verified != ref_nd.verified).sum())
        got_nd = gatekeeper_kernel.check(ego, -6.0, cand_a, cand_t, obs, road is not None, *arrays,
                                         params_nd, lateral, 0.5, heading_err, steps, np.array(lanes), ret)
        assert np.array_equal(ref_nd.verified, got_nd[0]) and np.array_equal(ref_nd.obstacle, got_nd[2])
    assert n_conflicts > 50  # the scenes exercise both verdicts
    assert n_side > 0, n_side  # ... and the side-follower rule
    assert n_standing > 0, n_standing  # ... and the standing rule's option
    assert n_deeper > 0, n_deeper  # ... and the no-deeper standing rule
    assert road is None or n_lanes > 0, n_lanes  # ... and the same-lane follower rule
    assert road is None or n_return > 0, n_return  # ... and the backup's return into a lane


def test_cached_kernels_call_only_their_own_file():
    """numba's cache keys a function's machine code on the stamp of its own source file only: a
    ``cache=True`` function calling a compiled function of another file keeps the callee of the day it was
    cached after that file changes (``gate_batch_kernel``'s loop ran an old ``check`` so). Every cached
    compiled function of the package calls compiled functions of its own file only."""
    import ast
    import importlib
    from pathlib import Path

    from numba.core.registry import CPUDispatcher

    root = Path(gatekeeper_kernel.__file__).parent
    checked = 0
    for path in sorted(root.glob("*.py")):
        tree = ast.parse(path.read_text())
        module = None
        for node in ast.walk(tree):
            if not isinstance(node, ast.FunctionDef):
                continue
            cached = any(isinstance(d, ast.Call) and getattr(d.func, "id", "") == "njit"
                         and any(k.arg == "cache" for k in d.keywords) for d in node.decorator_list)
            if not cached:
                continue
            module = module or importlib.import_module(f"revision_worker.{path.stem}")
            for call in ast.walk(node):
                if isinstance(call, ast.Call) and isinstance(call.func, ast.Name):
                    target = getattr(module, call.func.id, None)
                    if isinstance(target, CPUDispatcher):
                        checked += 1
                        assert target.py_func.__module__ == module.__name__, (
                            f"{path.name}:{node.name} calls {call.func.id} of {target.py_func.__module__}")
    assert checked > 10


@pytest.mark.parametrize("road_kind", ["none", "curved"])
def test_sets_built_once_serve_every_hold_and_clearance(road_kind):
    """``core._Gate`` builds the kernel's obstacle sets once and checks the fallback stages, the
    drive-through's whole-horizon hold and the contact-only checks on them: the same verdicts as
    :func:`gatekeeper_kernel.check` building them with each parameter set."""
    import dataclasses

    rng = np.random.default_rng({"none": 11, "curved": 13}[road_kind])
    road = None if road_kind == "none" else _road(True)
    no_road = (np.zeros((1, 2)), np.ones((1, 2)), np.ones(1), np.zeros(2), np.zeros(2), False, 1.0)
    arrays = road.arrays() if road is not None else no_road
    params = gatekeeper_kernel.params_vector(PRM)
    n_differ = 0
    for _ in range(150):
        ego, obs, cand_a, cand_t, lateral = _scene(rng, road)
        steps = horizon_steps(float(ego[3]), -6.0, PRM, ego, obs, road)
        heading_err = float(rng.normal(0.0, 0.1))
        ret = 0.0 if road is not None and rng.random() < 0.5 else math.nan
        sets = gatekeeper_kernel.obstacle_sets(ego, -6.0, obs, road is not None, *arrays, params, lateral,
                                               heading_err, steps, np.zeros(0))
        verdicts = []
        for changes in ({}, {"clearance_ratio": 0.0}, {"hold_s": steps * PRM.dt_s},
                        {"hold_s": steps * PRM.dt_s, "clearance_ratio": 0.0}):
            p = gatekeeper_kernel.params_vector(dataclasses.replace(PRM, **changes))
            got = gatekeeper_kernel.check_sets(ego, -6.0, cand_a, cand_t, *sets, road is not None, *arrays, p,
                                               0.5, steps, ret)
            ref = gatekeeper_kernel.check(ego, -6.0, cand_a, cand_t, obs, road is not None, *arrays, p,
                                          lateral, 0.5, heading_err, steps, np.zeros(0), ret)
            for a, b in zip(got, ref, strict=True):
                assert np.array_equal(a, b), changes
            verdicts.append(got[0])
        n_differ += any(not np.array_equal(verdicts[0], v) for v in verdicts[1:])
    assert n_differ > 5  # the variants do change verdicts: the test tells them apart
