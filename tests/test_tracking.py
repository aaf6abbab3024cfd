"""Laws of the hub's tracker (:mod:`hub.tracking`) against ground truth: scripted braking leaders and cut-ins
seen by a noisy detector that misses, at full size and in the 1:10 sandbox; velocity and acceleration
errors, id switches, a new track's unknown velocity, coasting through misses, grid blobs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hub.tracking import Tracker, TrackerParams, scale_of
from revisor.geometry import KIND_DETECTED, KIND_SUPPLEMENTARY, SCENE_COLUMNS

DT = 0.05  # 20 Hz frames
COL = {name: i for i, name in enumerate(SCENE_COLUMNS)}


def braking_leader(t, brake_at=2.0, v0=15.0, decel=6.0):
    """(x, y, vx, vy, ax, ay) at full size: a leader at v0 that brakes at ``decel`` from ``brake_at`` to a
    stop, and a car alongside at 12 m/s."""
    if t < brake_at:
        lead = (20.0 + v0 * t, 0.0, v0, 0.0, 0.0, 0.0)
    else:
        tb = min(t - brake_at, v0 / decel)
        moving = t - brake_at < v0 / decel
        lead = (20.0 + v0 * brake_at + v0 * tb - 0.5 * decel * tb * tb, 0.0, v0 - decel * tb, 0.0,
                -decel if moving else 0.0, 0.0)
    return {"lead": lead, "side": (5.0 + 12.0 * t, 3.5, 12.0, 0.0, 0.0, 0.0)}


def cut_in(t, start=1.0, duration=2.0, lane=3.5, v0=14.0, decel=2.0):
    """A car from the adjacent lane cutting in over ``duration`` while braking, and a car ahead."""
    tt = max(t - start, 0.0)
    x, vx, ax = 10.0 + v0 * t - 0.5 * decel * tt * tt, v0 - decel * tt, -decel if t > start else 0.0
    s = min(tt / duration, 1.0)
    w = 2.0 * math.pi
    y = lane * (1.0 - (s - math.sin(w * s) / w))
    inside = 0.0 < tt < duration
    vy = -lane * (1.0 - math.cos(w * s)) / duration if inside else 0.0
    ay = -lane * w * math.sin(w * s) / duration ** 2 if inside else 0.0
    return {"cut": (x, y, vx, vy, ax, ay), "ahead": (40.0 + 12.0 * t, 0.0, 12.0, 0.0, 0.0, 0.0)}


def run(script, *, scale=1.0, pos_sigma=0.05, miss=0.05, seed=0, duration=6.0, params=None):
    """Drive the tracker with a noisy detector over a script (full-size units, Froude-scaled to ``scale``).
    Returns per truth object the velocity and acceleration errors after its first 0.5 s (full-size
    time), the id switches, and the normalised velocity errors (error / reported sigma)."""
    root = math.sqrt(scale)
    rng = np.random.default_rng(seed)
    tracker = Tracker(params or TrackerParams.for_scale(scale, pos_sigma_m=pos_sigma * scale))
    dv, da, nees, switches, last, seen_t = [], [], [], 0, {}, {}
    for k in range(round(duration / root / DT) + 1):
        t = k * DT  # the frame time (real seconds at this scale)
        truth = {name: (x * scale, y * scale, vx * root, vy * root, ax, ay)
                 for name, (x, y, vx, vy, ax, ay) in script(t / root).items()}
        z = [[x + rng.normal(0, pos_sigma * scale), y + rng.normal(0, pos_sigma * scale), 4.5 * scale,
              1.8 * scale, math.atan2(vy, vx) + rng.normal(0, 0.01), 0.0, 0.0, KIND_DETECTED]
             for x, y, vx, vy, _ax, _ay in truth.values() if rng.random() >= miss]
        rows, ids = tracker.update(np.array(z).reshape(-1, 8), t)
        for name, (x, y, vx, vy, ax, ay) in truth.items():
            if not len(rows):
                continue
            d = np.hypot(rows[:, 0] - x, rows[:, 1] - y)
            j = int(np.argmin(d))
            if d[j] > 0.5 * 4.5 * scale:
                continue
            if name in last and last[name] != ids[j]:
                switches += 1
            last[name] = ids[j]
            seen_t.setdefault(name, t)
            if t - seen_t[name] >= 0.5 * root:
                r = rows[j]
                dv.append(math.hypot(r[COL["vx_mps"]] - vx, r[COL["vy_mps"]] - vy))
                da.append(math.hypot(r[COL["ax_mps2"]] - ax, r[COL["ay_mps2"]] - ay))
                nees.append(dv[-1] / r[COL["v_sigma_mps"]])
    return np.array(dv), np.array(da), switches, np.array(nees)


def rmse(e):
    return float(np.sqrt(np.mean(np.square(e))))


# ------------------------------------------------------------------------------------------ accuracy
@pytest.mark.parametrize("scale", [1.0, 0.1])
@pytest.mark.parametrize(("script", "v_max", "a_max"), [(braking_leader, 0.45, 2.0), (cut_in, 0.45, 2.3)])
def test_velocity_and_acceleration_errors_on_scripted_manoeuvres(script, v_max, a_max, scale):
    """5 cm detector noise (full size; 5 mm in the sandbox), 5 % misses, 20 Hz, ten seeds: the velocity
    error (RMSE) stays under ``v_max`` m/s full size (sqrt-scaled in the sandbox), the acceleration error
    under ``a_max`` m/s^2 (the leader's stop, a step from -6 to 0, included), and no id ever switches."""
    dv, da, switches = [], [], 0
    for seed in range(10):
        v, a, s, _ = run(script, scale=scale, seed=seed)
        dv.append(v)
        da.append(a)
        switches += s
    assert switches == 0
    assert rmse(np.concatenate(dv)) < v_max * math.sqrt(scale)
    assert rmse(np.concatenate(da)) < a_max


def test_the_reported_velocity_sigma_is_honest():
    """The velocity error over its reported 1-sigma (per axis, so the 2-D error norm is Rayleigh-like):
    its RMS is near sqrt(2), and it is rarely beyond 3.5."""
    nees = np.concatenate([run(cut_in, seed=s)[3] for s in range(10)])
    assert 0.7 < rmse(nees) < 2.5
    assert np.mean(nees > 3.5) < 0.02


@settings(max_examples=20, deadline=None)
@given(v0=st.floats(6.0, 30.0), decel=st.floats(2.0, 8.0), brake_at=st.floats(0.5, 2.5),
       seed=st.integers(0, 10_000), miss=st.sampled_from([0.0, 0.05, 0.15]))
def test_a_braking_leader_is_one_track_and_its_braking_is_seen_within_a_few_frames(v0, decel, brake_at, seed,
                                                                                   miss):
    """Whatever the speed, deceleration and miss rate: one id for the whole run, and the tracker reports
    at least half of the deceleration within 0.75 s of its onset (about 0.33 s on average without misses,
    see benchmarks/bench_tracking.py), while the constant-velocity model never does."""
    rng = np.random.default_rng(seed)
    tracker = Tracker(TrackerParams.for_scale(1.0))
    ids, seen_after = set(), None
    stop_s = v0 / decel
    for k in range(round((brake_at + min(1.0, stop_s)) / DT)):
        t = k * DT
        x, y, *_ = braking_leader(t, brake_at=brake_at, v0=v0, decel=decel)["lead"]
        z = np.array([[x + rng.normal(0, 0.05), y + rng.normal(0, 0.05), 4.5, 1.8, 0.0, 0.0, 0.0, 0.0]])
        if k > 1 and rng.random() < miss:
            z = z[:0]
        rows, labels = tracker.update(z, t)
        ids.update(labels)
        if seen_after is None and t > brake_at and len(rows) and rows[0, COL["ax_mps2"]] < -0.5 * decel:
            seen_after = t - brake_at
    assert len(ids) == 1
    assert seen_after is not None and seen_after <= 0.75


# ------------------------------------------------------------------------------------------ life cycle
def test_a_new_track_has_unknown_velocity_then_the_finite_difference_then_an_acceleration():
    p = TrackerParams.for_scale(1.0)
    tr = Tracker(p)
    rows, ids = tr.update(np.array([[10.0, 0.0, 4.5, 1.8, 0.0, 0.0, 0.0, 0.0]]), 0.0)
    assert ids == ["t1"] and rows.shape == (1, len(SCENE_COLUMNS))
    assert rows[0, COL["vx_mps"]] == 0.0 and rows[0, COL["v_sigma_mps"]] == p.speed_sigma0_mps
    rows, _ = tr.update(np.array([[10.75, 0.0, 4.5, 1.8, 0.0, 0.0, 0.0, 0.0]]), 0.05)  # 15 m/s
    assert rows[0, COL["vx_mps"]] == pytest.approx(15.0, rel=0.01)
    assert rows[0, COL["v_sigma_mps"]] < 2.0  # known now (two frames, 5 cm noise)
    # The third frame gives an acceleration, if the detector is good enough to see one in three frames.
    fine = Tracker(TrackerParams.for_scale(1.0, pos_sigma_m=0.001))
    for k, x in enumerate((10.0, 10.75, 11.49)):  # second difference -1 cm: -4 m/s^2
        rows, _ = fine.update(np.array([[x, 0.0, 4.5, 1.8, 0.0, 0.0, 0.0, 0.0]]), k * DT)
    assert rows[0, COL["ax_mps2"]] == pytest.approx(-4.0, abs=1.0)
    assert rows[0, COL["a_sigma_mps2"]] < p.accel_sigma0_mps2


def test_a_missed_car_coasts_with_growing_uncertainty_then_goes():
    p = TrackerParams.for_scale(1.0)
    tr = Tracker(p)
    for k in range(10):
        rows, ids = tr.update(np.array([[10.0 * k * DT, 0.0, 4.5, 1.8, 0.0, 0.0, 0.0, 0.0]]), k * DT)
    sigma = [rows[0, COL["v_sigma_mps"]]]
    for k in range(10, 10 + p.coast_frames):  # missed: still there, where it would be, less certain
        rows, coasting = tr.update(np.empty((0, 8)), k * DT)
        assert coasting == ids and rows[0, 0] == pytest.approx(10.0 * k * DT, abs=0.1)
        sigma.append(rows[0, COL["v_sigma_mps"]])
    assert np.all(np.diff(sigma) > 0)
    rows, gone = tr.update(np.empty((0, 8)), (10 + p.coast_frames) * DT)
    assert gone == [] and len(tr) == 1  # not reported any more, kept a while to take it back
    k = 10 + p.coast_frames + 1
    rows, back = tr.update(np.array([[10.0 * k * DT, 0.0, 4.5, 1.8, 0.0, 0.0, 0.0, 0.0]]), k * DT)
    assert back == ids, "the same car after a long miss keeps its id"


def test_a_one_frame_grid_blob_is_static_and_uncertain_and_a_persisting_one_gets_its_motion():
    p = TrackerParams.for_scale(0.1, resolution_m=0.02)
    tr = Tracker(p)
    blob = [1.0, 1.0, 0.1, 0.06, 0.0, 0.0, 0.0, KIND_SUPPLEMENTARY]
    rows, ids = tr.update(np.array([blob]), 0.0)
    assert rows[0, COL["vx_mps"]] == 0.0 and rows[0, COL["v_sigma_mps"]] == p.speed_sigma0_mps
    assert rows[0, COL["kind"]] == KIND_SUPPLEMENTARY
    for k in range(1, 12):  # a small object drifting at 0.2 m/s, its cells snapping to the 2 cm grid
        x = math.floor((1.0 + 0.2 * k * DT) / 0.02) * 0.02 + 0.01
        rows, now = tr.update(np.array([[x, 1.0, 0.1, 0.06, 0.0, 0.0, 0.0, KIND_SUPPLEMENTARY]]), k * DT)
        assert now == ids
    assert rows[0, COL["vx_mps"]] == pytest.approx(0.2, abs=0.1) and rows[0, 0] == x  # the box as measured
    # A blob that vanishes (absorbed into a detection, or gone) is not reported.
    assert tr.update(np.empty((0, 8)), 12 * DT)[1] == []


def test_a_car_missed_by_the_detector_but_in_the_grid_keeps_its_track_and_velocity():
    tr = Tracker(TrackerParams.for_scale(0.1, resolution_m=0.02))
    for k in range(8):
        box = [0.5 * k * DT, 0.0, 0.45, 0.18, 0.0, 0.0, 0.0, KIND_DETECTED]
        rows, ids = tr.update(np.array([box]), k * DT)
    blob = [0.5 * 8 * DT + 0.005, 0.0, 0.47, 0.2, 0.0, 0.0, 0.0, KIND_SUPPLEMENTARY]  # a cell coarser
    rows, now = tr.update(np.array([blob]), 8 * DT)
    assert now == ids and rows[0, COL["vx_mps"]] == pytest.approx(0.5, abs=0.1)


def test_side_by_side_cars_never_swap_ids():
    """Two cars a lane apart at the same speed, one of them missed now and then: each keeps its id."""
    rng = np.random.default_rng(4)
    tr = Tracker(TrackerParams.for_scale(1.0))
    first = None
    for k in range(80):
        t = k * DT
        cars = [[10.0 + 20.0 * t, 0.0], [10.5 + 20.0 * t, 3.5]]
        z = np.array([[x + rng.normal(0, 0.05), y + rng.normal(0, 0.05), 4.5, 1.8, 0.0, 0.0, 0.0, 0.0]
                      for x, y in cars if rng.random() > 0.2]).reshape(-1, 8)
        rows, ids = tr.update(z, t)
        lane = {round(r[1] / 3.5): i for r, i in zip(rows, ids, strict=True)}
        if first is None and len(lane) == 2:
            first = lane
        elif first is not None:
            assert all(first[k] == v for k, v in lane.items())
    assert first is not None


def test_a_clock_that_steps_back_restarts_and_a_late_frame_does_not_predict_backwards():
    tr = Tracker(TrackerParams.for_scale(1.0))
    box = np.array([[0.0, 0.0, 4.5, 1.8, 0.0, 0.0, 0.0, 0.0]])
    tr.update(box, 10.0)
    tr.update(box, 10.05)
    _rows, ids = tr.update(box, 10.02)  # a late camera's frame: an update without a prediction
    assert ids == ["t1"] and tr.t_s == 10.05
    _rows, ids = tr.update(box, 3.0)  # the clock stepped back: new tracks
    assert ids == ["t2"]


def test_the_scale_comes_from_the_detections():
    boxes = np.array([[0, 0, 0.45, 0.18, 0, 0, 0, KIND_DETECTED],
                      [0, 0, 3.0, 3.0, 0, 0, 0, KIND_SUPPLEMENTARY]])
    assert scale_of(boxes) == pytest.approx(0.1)
    assert scale_of(np.empty((0, 8))) == 1.0
    with pytest.raises(ValueError):
        TrackerParams(coast_frames=9, keep_frames=8)
    with pytest.raises(ValueError):
        Tracker().update(np.zeros((2, 5)), 0.0)


@pytest.mark.parametrize("scale", [1.0, 0.1])
def test_no_id_switch_over_forty_seeds_with_frequent_misses(scale):
    """15 % misses, both manoeuvres: the sandbox's Froude-scaled lane change ends within a dozen frames,
    faster than the motion model foresees (the filter overshoots by most of a car width); the track still
    takes its car back (second-chance pairing), never a new id."""
    switches = sum(run(script, scale=scale, seed=seed, miss=0.15)[2]
                   for script in (braking_leader, cut_in) for seed in range(40))
    assert switches == 0
