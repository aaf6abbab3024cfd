"""Laws of the worker's request building (pure, no network): the ego is never its own obstacle, others are."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from hub.fusion import CameraObservation, fuse
from perception_bridge.camera import (
    DetectorNoise,
    ObjectTruth,
    default_cameras,
    render_frame,
    supplement_frame,
)
from revision_worker import revise
from revision_worker.requests import (
    RoadWindows,
    build_request,
    obstacles_for,
    obstacles_for_all,
    parse_nominal,
    parse_scene,
    parse_state,
    shard_of,
)
from revisor.errors import InputError
from revisor.geometry import TRACKED_OBSTACLE_COLUMNS
from revisor.maps import load_map

SANDBOX = load_map("mcct_sandbox")
CAMS = default_cameras((0.0, 0.0, 4.0, 3.0), overlap_m=1.0)
NOW_NS = 10**18
DOOR = [[0.12, 0.09], [0.13, 0.09], [0.13, 0.21], [0.12, 0.21]]  # front-left door, opened


def _state(vid: str, x: float, y: float, yaw: float, extras=None) -> dict:
    msg = {"x_m": x, "y_m": y, "yaw_rad": yaw, "speed_mps": 0.5, "length_m": 0.45, "width_m": 0.18,
           "wheelbase_m": 0.27, "stamp_ns": NOW_NS}
    if extras:
        msg["extras"] = extras
    return msg


def _scene(truths, miss_prob: float, seed: int, static=()):
    """The fused scene as the worker receives it (cameras -> supplement -> fusion -> array message)."""
    obs = []
    for k, cam in enumerate(CAMS):
        noise = DetectorNoise(0.005, 0.01, miss_prob)
        f = render_frame(cam, truths, static, noise=noise, rng=np.random.default_rng([seed, k]))
        sup = supplement_frame(f, noise)
        obs.append(CameraObservation(cam.name, NOW_NS, f.boxes, f.labels, sup))
    scene = fuse(obs, NOW_NS)
    return parse_scene(scene.obstacles, {"labels": scene.labels, "stamp_ns": NOW_NS, "resolution_m": 0.02})


def _truth(vid, x, y, yaw, extras=()):
    return ObjectTruth(vid, x, y, yaw, 0.45, 0.18, 0.5 * math.cos(yaw), 0.5 * math.sin(yaw),
                       tuple(np.asarray(e, dtype=float) for e in extras))


pose = st.tuples(st.floats(1.2, 2.8), st.floats(0.8, 2.2), st.floats(-math.pi, math.pi))


@settings(max_examples=40, deadline=None)
@given(p=pose, miss=st.sampled_from([0.0, 0.5, 1.0]), door=st.booleans(), seed=st.integers(0, 1000))
def test_the_ego_is_never_its_own_obstacle_missed_or_with_an_open_door(p, miss, door, seed):
    extras = [DOOR] if door else None
    ego = parse_state(_state("ego", *p, extras=extras), "ego")
    scene = _scene([_truth("ego", *p, extras or ())], miss, seed)
    assert len(scene.obstacles) >= 1  # the cameras did see it (labelled, or only in the grids)
    assert len(obstacles_for(ego, scene, now_ns=NOW_NS)) == 0


@settings(max_examples=40, deadline=None)
@given(p=pose, gap=st.floats(0.05, 0.6), door=st.booleans(), seed=st.integers(0, 1000))
def test_another_vehicle_ahead_and_its_door_stay_obstacles(p, gap, door, seed):
    x, y, yaw = p
    ego = parse_state(_state("ego", x, y, yaw), "ego")
    d = 0.45 + gap
    other = _truth("b", x + d * math.cos(yaw), y + d * math.sin(yaw), yaw, [DOOR] if door else ())
    pts = np.vstack([other.body_world(), *other.extras_world()])
    assume(pts.min() > 0.05 and pts[:, 0].max() < 3.95 and pts[:, 1].max() < 2.95)  # in the cameras' view
    scene = _scene([_truth("ego", x, y, yaw), other], 0.0, seed)
    obs = obstacles_for(ego, scene, now_ns=NOW_NS)
    # The other car, whatever else: its centre lies in one of the ego's obstacles.
    hits = [o for o in obs if math.hypot(o[0] - other.x_m, o[1] - other.y_m) < 0.05]
    assert len(hits) == 1
    if door:  # its door too: a separate box beside it, left for the ego
        assert len(obs) == 2


def test_debris_touching_the_ego_is_kept_unless_the_ego_declares_it():
    ego = parse_state(_state("ego", 2.0, 1.5, 0.0), "ego")
    rock = np.array([[2.24, 1.45], [2.40, 1.45], [2.40, 1.55], [2.24, 1.55]])  # 1.5 cm ahead of the bumper
    scene = _scene([_truth("ego", 2.0, 1.5, 0.0)], 0.0, 0, static=[rock])
    obs = obstacles_for(ego, scene, now_ns=NOW_NS)
    assert len(obs) == 1 and obs[0][0] > 2.2
    assert obs[0][3] > 0.1  # the rock's own box (x, y, yaw, length...), kept whole


def test_far_obstacles_are_left_out_and_the_batch_equals_one_by_one():
    rows = np.array([[2.0, 1.5, 0.45, 0.18, 0.0, 0.0, 0.0, 0.0], [3.0, 1.5, 0.45, 0.18, 0.0, 0.0, 0.0, 0.0],
                     [30.0, 1.5, 0.45, 0.18, 0.0, 0.0, 0.0, 0.0], [2.0, 2.0, 0.3, 0.1, 0.0, 0.0, 0.0, 1.0]])
    scene = parse_scene(rows, {"labels": ["a", "b", "c", ""], "stamp_ns": NOW_NS})
    egos = [parse_state(_state(v, x, 1.5, 0.0), v) for v, x in (("a", 2.0), ("b", 3.0), ("c", 30.0))]
    batch = obstacles_for_all(egos, scene, now_ns=NOW_NS)
    for ego, got in zip(egos, batch, strict=True):
        np.testing.assert_array_equal(got, obstacles_for(ego, scene, now_ns=NOW_NS))
    assert len(batch[0]) == 2 and len(batch[1]) == 2 and len(batch[2]) == 0
    # Obstacle rows are TRACKED_OBSTACLE_COLUMNS: an 8-column scene has no motion beyond its velocity.
    np.testing.assert_array_equal(batch[0][0], [3.0, 1.5, 0.45, 0.18, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])


def test_oncoming_traffic_stays_in_the_request_as_long_as_the_gatekeeper_looks():
    """Encounters oncoming_escape #77: a car ~110 m off coming at 22 m/s dropped out of the braking ego's
    requests whenever the ego's stop plus standing time got short of its arrival, so the gatekeeper, which
    runs its horizon until oncoming traffic could arrive, never saw it on those frames. Coming at the ego
    (a curve's bend included), it is kept up to the gatekeeper's whole horizon; going away, it is not."""
    def scene_of(vx: float, vy: float = 0.0, x: float = 110.0, y: float = 0.0):
        rows = np.array([[x, y, 4.5, 1.8, math.atan2(vy, vx), vx, vy, 0.0]])
        return parse_scene(rows, {"labels": ["t1"], "stamp_ns": NOW_NS})
    ego = parse_state({**_state("e", 0.0, 0.0, 0.0), "speed_mps": 5.0, "length_m": 4.5, "width_m": 1.8,
                       "wheelbase_m": 2.7}, "e")
    assert len(obstacles_for(ego, scene_of(-22.0), now_ns=NOW_NS)) == 1  # oncoming, 5 s off
    assert len(obstacles_for(ego, scene_of(-21.0, 6.0, y=-15.0), now_ns=NOW_NS)) == 1  # on a bend
    assert len(obstacles_for(ego, scene_of(22.0), now_ns=NOW_NS)) == 0  # driving away
    assert len(obstacles_for(ego, scene_of(0.0, 22.0), now_ns=NOW_NS)) == 0  # crossing far ahead, not at it
    assert len(obstacles_for(ego, scene_of(-22.0, x=400.0), now_ns=NOW_NS)) == 0  # beyond 10 s


def test_a_tracked_scene_keeps_its_motion_columns_and_bad_ones_are_refused():
    row = [3.0, 1.5, 0.45, 0.18, 0.1, 0.4, 0.05, 0.0, -1.5, 0.2, 0.03, 0.4]
    scene = parse_scene(np.array([row]), {"labels": ["t4"], "stamp_ns": NOW_NS})
    assert scene.obstacles.shape == (1, len(TRACKED_OBSTACLE_COLUMNS))
    np.testing.assert_array_equal(scene.obstacles[0], row[:7] + row[8:])
    assert scene.speed_mps[0] == pytest.approx(math.hypot(0.4, 0.05) + 2 * 0.03)  # how far it may get
    for bad in (np.zeros((1, 9)), np.array([[*row[:10], -0.1, 0.0]])):
        with pytest.raises(InputError):
            parse_scene(bad, {"labels": ["t4"], "stamp_ns": NOW_NS})


@settings(max_examples=30, deadline=None)
@given(x=st.floats(1.2, 2.6), gap=st.floats(0.01, 0.3), seed=st.integers(0, 1000))
def test_two_egos_side_by_side_each_keeps_the_other_and_drops_itself(x, gap, seed):
    """Track ids know no vehicle: each ego takes out the track that is its own body, never its neighbour's
    (even touching it), and the batch gives the same."""
    y_a, y_b = 1.2, 1.2 + 0.18 + gap
    egos = [parse_state(_state("a", x, y_a, 0.0), "a"), parse_state(_state("b", x + 0.1, y_b, 0.0), "b")]
    scene = _scene([_truth("a", x, y_a, 0.0), _truth("b", x + 0.1, y_b, 0.0)], 0.0, seed)
    assert all(lab.startswith("t") for lab in scene.labels.tolist())
    got = obstacles_for_all(egos, scene, now_ns=NOW_NS)
    for ego, other, obs in zip(egos, egos[::-1], got, strict=True):
        assert len(obs) >= 1
        assert all(math.hypot(o[0] - ego.x_m, o[1] - ego.y_m) > 0.1 for o in obs), "never itself"
        assert any(math.hypot(o[0] - other.x_m, o[1] - other.y_m) < 0.03 for o in obs), "always the other"


def test_road_windows_are_local_prebuilt_and_carry_the_zone_offsets():
    windows = RoadWindows(SANDBOX)
    road = SANDBOX.roads["loop"]
    seen = set()
    for s in np.linspace(0.0, road.path.length_m, 200, endpoint=False):
        x, y, _ = road.path.pose_at(s, -0.2)
        r = windows.road_for(x, y)
        win = r["centerline"]
        seen.add(id(win))
        assert win in windows.windows("loop")  # prebuilt, never built per call
        # local: less than the loop (40 mini-vehicle lengths ahead are ~57 % of the 31.7 m sandbox lap)
        assert win.length_m < 0.75 * road.path.length_m
        pr = win.project(x, y)
        assert pr.s_m >= windows.back_m - 1e-6 and win.length_m - pr.s_m >= windows.ahead_m - 0.05
        assert (r["left_m"], r["right_m"]) == road.offsets_at(road.path.project(x, y).s_m)
    assert len(seen) > 10
    vb = next(z for z in road.zones if z.kind == "virtual_boundary")
    x, y, _ = road.path.pose_at(0.5 * (vb.s_from_m + vb.s_to_m), -0.2)
    assert windows.road_for(x, y)["right_m"] == vb.right_m


def test_a_built_request_is_accepted_by_the_core():
    x, y, yaw = SANDBOX.roads["loop"].path.pose_at(2.0, -0.2)
    ego = parse_state(_state("ego", x, y, yaw), "ego")
    rows = np.array([[x + 0.8, y, 0.45, 0.18, yaw, 0.0, 0.0, 0.0]])
    obs = obstacles_for(ego, parse_scene(rows, {"labels": ["b"], "stamp_ns": NOW_NS}), now_ns=NOW_NS)
    req = build_request(ego, parse_nominal({"accel_mps2": 1.5, "steer_rad": 0.0}, "ego"), obs,
                        RoadWindows(SANDBOX).road_for(x, y), "full")
    resp = revise(req)
    assert resp["status"] in ("revised", "fallback") and resp["accel_mps2"] < 1.5
    assert len(resp["barriers"]) == 1 and len(resp["road_barriers"]) == 2


@pytest.mark.parametrize("msg", [
    {"accel_mps2": float("nan"), "steer_rad": 0.0}, {"accel_mps2": 1.0}, {"accel_mps2": True, "steer_rad": 0},
    {"accel_mps2": 1.0, "steer_rad": 2.0}, {"accel_mps2": 1.0, "steer_rad": 0.0, "stamp_ns": "now"},
])
def test_bad_nominals_are_rejected_naming_the_field(msg):
    with pytest.raises(InputError, match="nominal of v1"):
        parse_nominal(msg, "v1")


@pytest.mark.parametrize("change", [{"x_m": float("inf")}, {"length_m": 0.0}, {"extras": [[[0, 0]]]},
                                    {"limits": "fast"}, {"stamp_ns": 1.5}])
def test_bad_states_are_rejected(change):
    with pytest.raises(InputError):
        parse_state({**_state("v1", 0.0, 0.0, 0.0), **change}, "v1")


def test_bad_scenes_are_rejected():
    good = np.zeros((1, 8))
    good[0, 2:4] = 1.0
    for arr, header in [(np.zeros((1, 5)), {"labels": [""], "stamp_ns": 1}),
                        (np.full((1, 8), np.nan), {"labels": [""], "stamp_ns": 1}),
                        (good, {"labels": [], "stamp_ns": 1}), (good, {"labels": [""]})]:
        with pytest.raises(InputError):
            parse_scene(arr, header)


def test_shards_split_the_fleet_stably():
    ids = [f"v{i}" for i in range(200)]
    parts = [[v for v in ids if shard_of(v, 2) == k] for k in (0, 1)]
    assert sorted(parts[0] + parts[1]) == sorted(ids) and 60 < len(parts[0]) < 140
    assert all(shard_of(v, 1) == 0 for v in ids)


@pytest.mark.parametrize(("length", "width", "res"), [(0.45, 0.18, 0.02), (4.5, 1.8, 0.2), (4.5, 1.8, 1.0)])
@pytest.mark.parametrize("gap", [0.0, 0.02, 0.3])
def test_a_missed_car_just_ahead_is_never_taken_for_the_ego_itself(length, width, res, gap):
    ego = parse_state({**_state("ego", 0.0, 0.0, 0.0), "length_m": length, "width_m": width,
                       "speed_mps": 10.0 * length}, "ego")
    # Only in the grids (unlabelled), a car length and the gap ahead, one perception period old.
    row = np.array([[length + gap, 0.0, length, width, 0.0, 0.0, 0.0, 1.0]])
    scene = parse_scene(row, {"labels": [""], "stamp_ns": NOW_NS - 50_000_000, "resolution_m": res})
    assert len(obstacles_for(ego, scene, now_ns=NOW_NS)) == 1


@settings(max_examples=60, deadline=None)
@given(dx=st.floats(-0.5, 0.5), dy=st.floats(-0.3, 0.3), dyaw=st.floats(-math.pi, math.pi),
       length=st.floats(0.05, 0.6), width=st.floats(0.02, 0.3))
def test_the_quick_own_body_test_equals_the_polygon_areas(dx, dy, dyaw, length, width):
    """Without extras the own-part test decides most rows without polygons (a box inside the grown body,
    or centred outside it); it must decide as the polygon areas do. An extra inside the body changes no
    footprint but takes the polygon path."""
    row = [2.0 + dx, 1.5 + dy, length, width, dyaw, 0.0, 0.0, 0.0, 0.0, 0.0, 0.05, 0.5]
    scene = parse_scene(np.array([row]), {"labels": ["t1"], "stamp_ns": NOW_NS, "resolution_m": 0.02})
    plain = parse_state(_state("ego", 2.0, 1.5, 0.3), "ego")
    inner = parse_state(_state("ego", 2.0, 1.5, 0.3, extras=[[[0.0, 0.0], [0.01, 0.0], [0.0, 0.01]]]), "ego")
    assert len(obstacles_for(plain, scene, now_ns=NOW_NS)) == len(obstacles_for(inner, scene, now_ns=NOW_NS))


def test_the_actual_actuators_reach_the_core():
    """The state's actual wheel angle and acceleration reach the gatekeeper (its hold starts from them):
    through the request (``ego.steer_rad``, ``ego.accel_mps2``) and through the worker's own path
    (:func:`build_input`), the same ego row both ways."""
    from revision_worker.request import parse_request
    from revision_worker.requests import build_input

    x, y, yaw = SANDBOX.roads["loop"].path.pose_at(2.0, -0.2)
    ego = parse_state({**_state("ego", x, y, yaw), "accel_mps2": -1.25, "steer_rad": 0.05}, "ego")
    assert (ego.accel_mps2, ego.steer_rad) == (-1.25, 0.05)
    nominal = parse_nominal({"accel_mps2": 1.5, "steer_rad": 0.0}, "ego")
    road = RoadWindows(SANDBOX).road_for(x, y)
    req = build_request(ego, nominal, np.zeros((0, len(TRACKED_OBSTACLE_COLUMNS))), road, "full")
    assert req["ego"]["accel_mps2"] == -1.25 and req["ego"]["steer_rad"] == 0.05
    via_request = parse_request(req).ego
    direct = build_input(ego, nominal, np.zeros((0, len(TRACKED_OBSTACLE_COLUMNS))), road, "full").ego
    assert via_request[7:].tolist() == direct[7:].tolist() == [0.05, -1.25]
    # not reported: NaN, the gatekeeper then starts from the candidate's
    del req["ego"]["accel_mps2"]
    assert math.isnan(parse_request(req).ego[8])
    with pytest.raises(InputError, match=r"ego\.accel_mps2"):
        parse_request({**req, "ego": {**req["ego"], "accel_mps2": float("nan")}})


@settings(max_examples=80, deadline=None)
@given(accels=st.lists(st.tuples(st.floats(-600.0, 600.0), st.floats(-600.0, 600.0)), min_size=1, max_size=6))
def test_no_tracked_acceleration_reaches_the_core_beyond_a_road_users_grip(accels):
    """A scene's (and a request's) acceleration longer than ``OBSTACLE_ACCEL_MAX_MPS2`` is shortened to it,
    its direction kept; shorter ones pass bit for bit, and the caller's array is left as it was."""
    from revision_worker.request import parse_request
    from revisor.geometry import OBSTACLE_ACCEL_MAX_MPS2, SCENE_COLUMNS

    rows = np.zeros((len(accels), len(SCENE_COLUMNS)))
    rows[:, 0] = np.arange(len(accels)) * 10.0 + 20.0
    rows[:, 2:4] = (4.5, 1.8)
    rows[:, 5] = 8.0
    rows[:, 8:10] = accels
    before = rows.copy()
    scene = parse_scene(rows, {"labels": [f"t{i}" for i in range(len(accels))], "stamp_ns": NOW_NS})
    tracked = np.c_[rows[:, :7], rows[:, 8:12]]
    tracked_before = tracked.copy()
    direct = parse_request({"ego": {"x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.0, "speed_mps": 5.0, "length_m": 4.5,
                            "width_m": 1.8, "wheelbase_m": 2.7},
                            "nominal": {"accel_mps2": 0.0, "steer_rad": 0.0}, "obstacles": tracked}).obstacles
    assert np.array_equal(rows, before) and np.array_equal(tracked, tracked_before)
    for got in (scene.obstacles, direct):
        a_in = np.hypot(rows[:, 8], rows[:, 9])
        a_out = np.hypot(got[:, 7], got[:, 8])
        assert (a_out <= OBSTACLE_ACCEL_MAX_MPS2 * (1 + 1e-12)).all()
        keep = a_in <= OBSTACLE_ACCEL_MAX_MPS2
        assert np.array_equal(got[keep, 7:9], rows[keep, 8:10])
        long_ = ~keep
        assert np.allclose(got[long_, 7] * rows[long_, 9], got[long_, 8] * rows[long_, 8])  # same direction
        assert (got[long_, 7] * rows[long_, 8] + got[long_, 8] * rows[long_, 9] > 0).all()
