"""The scenario schema's extensions as laws, on the real world loop (mode ``off``: the nominal passes).

- ``direction: oncoming``: the vehicle drives toward decreasing s, heading reversed, at its offset in the
  road's own frame (straight and curved roads);
- ``path``: the vehicle follows its own polyline (crossing traffic), and a contact with it is a contact;
- ``planner.reacts_to_ego``: false (the default) a blind BV, true an IDM that follows the ego;
- ``behaviour: stop_and_go``: brake to a standstill, stand ``hold_s``, drive off back to the desired speed;
- ``cut_in`` with a negative ``accel_mps2``: a swerve-in while braking, never harder than the BV's limit;
- the ego's ``lane_change``: the nominal moves to the target offset over ``[at_s, at_s + duration_s]``;
- unknown keys and bad values are rejected with their path.
"""

from __future__ import annotations

import copy
import math
import re

import numpy as np
import pytest

from hub import closed_loop, scenario

STRAIGHT = {"centerline": [[0.0, 0.0], [400.0, 0.0]], "left_m": 5.25, "right_m": -2.5, "lane_lines_m": [1.75]}
CURVED = {"centerline": {"start_xy_m": [0.0, 0.0], "heading_deg": 0.0, "step_m": 0.5,
                         "segments": [{"length_m": 20.0}, {"length_m": 300.0, "radius_m": 150.0}]},
          "left_m": 5.25, "right_m": -2.5, "lane_lines_m": [1.75]}
ROADS = pytest.mark.parametrize("road", [STRAIGHT, CURVED], ids=["straight", "curved"])


def _base(road=STRAIGHT, vehicles=(), ego=None, duration_s=4.0):
    e = {"lane_offset_m": 0.0, "s_m": 20.0, "speed_mps": 10.0, "planner": {"desired_speed_mps": 10.0}}
    e.update(ego or {})
    return {"name": "schema_test", "title": "t", "dt_s": 0.05, "duration_s": duration_s,
            "road": copy.deepcopy(road), "ego": e, "vehicles": list(vehicles)}


def _bv(vid="bv", **kw):
    v = {"id": vid, "lane_offset_m": 3.5, "s_m": 120.0, "speed_mps": 10.0,
         "planner": {"desired_speed_mps": 10.0}}
    v.update(kw)
    return v


def _frenet(sc, run, vid):
    road = closed_loop.ReferencePath(sc.road.centerline_m)
    pose = run.trace[f"pose:{vid}"]
    pr = [road.project(x, y) for x, y, _ in pose]
    return (np.array([p.s_m for p in pr]), np.array([p.d_m for p in pr]),
            np.array([math.remainder(yaw - p.heading_rad, math.tau) for (_, _, yaw), p in zip(pose, pr,
                                                                                                strict=True)]))


# ---------------------------------------------------------------------------------------------- parse
def test_defaults_are_what_the_background_vehicles_always_did():
    sc = scenario.parse(_base(vehicles=[_bv()]))
    v = sc.vehicles[0]
    assert v.direction == "along" and v.path is None and not v.oncoming
    assert v.planner.reacts_to_ego is False
    assert sc.ego.lane_change is None


def test_every_extension_parses_to_its_fields():
    data = _base(ego={"lane_change": {"at_s": 1.0, "to_offset_m": 3.5, "duration_s": 3.0}}, vehicles=[
        _bv("onc", direction="oncoming"),
        _bv("walker", path=[[60.0, -8.0], [60.0, 8.0]], s_m=1.0, lane_offset_m=0.0,
            vehicle={"length_m": 0.6, "width_m": 0.6, "wheelbase_m": 0.4}),
        _bv("lead", lane_offset_m=0.0, behaviour={"kind": "stop_and_go", "at_s": 0.5, "decel_mps2": 4.0,
                                                  "hold_s": 2.0, "accel_mps2": 1.5}),
        _bv("tail", lane_offset_m=0.0, s_m=5.0, planner={"desired_speed_mps": 15.0, "reacts_to_ego": True}),
    ])
    sc = scenario.parse(data)
    assert sc.ego.lane_change == scenario.LaneChange(at_s=1.0, to_offset_m=3.5, duration_s=3.0)
    onc, walker, lead, tail = sc.vehicles
    assert onc.direction == "oncoming" and onc.oncoming
    np.testing.assert_array_equal(walker.path, [[60.0, -8.0], [60.0, 8.0]])
    assert (lead.behaviour.kind, lead.behaviour.decel_mps2, lead.behaviour.hold_s,
            lead.behaviour.accel_mps2) == ("stop_and_go", 4.0, 2.0, 1.5)
    assert tail.planner.reacts_to_ego is True


def test_the_ego_lane_change_may_sit_in_its_planner_too_but_only_once():
    lc = {"at_s": 1.0, "to_offset_m": 3.5, "duration_s": 3.0}
    a = scenario.parse(_base(ego={"lane_change": lc}))
    b = scenario.parse(_base(ego={"planner": {"desired_speed_mps": 10.0, "lane_change": lc}}))
    assert a.ego.lane_change == b.ego.lane_change
    with pytest.raises(ValueError, match=r"ego\.lane_change: given twice"):
        scenario.parse(_base(ego={"lane_change": lc,
                                  "planner": {"desired_speed_mps": 10.0, "lane_change": lc}}))


@pytest.mark.parametrize(("edit", "message"), [
    (lambda d: d["vehicles"][0].update(direction="backwards"), r"vehicles\[0\]\.direction: must be one of"),
    (lambda d: d["vehicles"][0].update(path=[[0.0, 0.0]]), r"vehicles\[0\]\.path: must be at least two"),
    (lambda d: d["vehicles"][0].update(path=[[0.0, 0.0], [0.0, 0.0]]), r"vehicles\[0\]\.path: must have"),
    (lambda d: d["vehicles"][0].update(path="north"), r"vehicles\[0\]\.path"),
    (lambda d: d["vehicles"][0]["planner"].update(reacts_to_ego="yes"),
     r"vehicles\[0\]\.planner\.reacts_to_ego: must be true or false"),
    (lambda d: d["ego"]["planner"].update(reacts_to_ego=True), r"ego\.planner\.reacts_to_ego: unknown key"),
    (lambda d: d["vehicles"][0].update(lane_change={"at_s": 1, "to_offset_m": 0, "duration_s": 1}),
     r"vehicles\[0\]\.lane_change: unknown key"),
    (lambda d: d["vehicles"][0]["planner"].update(lane_change={}),
     r"vehicles\[0\]\.planner\.lane_change: unknown"),
    (lambda d: d["ego"].update(direction="oncoming"), r"ego\.direction: unknown key"),
    (lambda d: d["ego"].update(lane_change={"start_s_m": 1, "length_m": 5, "to_offset_m": 3}),
     r"ego\.lane_change\.start_s_m: unknown key"),
    (lambda d: d["ego"].update(lane_change={"at_s": 1, "to_offset_m": 3}),
     r"ego\.lane_change\.duration_s: missing"),
    (lambda d: d["vehicles"][0].update(behaviour={"kind": "stop_and_go", "at_s": 1, "decel_mps2": 3,
                                                  "hold_s": 1}), r"behaviour\.accel_mps2: missing"),
    (lambda d: d["vehicles"][0].update(behaviour={"kind": "stop_and_go", "at_s": 1, "decel_mps2": 3,
                                                  "hold_s": 1, "accel_mps2": 1, "until_speed_mps": 0}),
     r"behaviour\.until_speed_mps: unknown key"),
    (lambda d: d["vehicles"][0].update(s_m=500.0), r"vehicles\[0\]: s_m: 500.0 lies beyond the end"),
    (lambda d: d.update(perception={"detector": {"pos_sigma": 0.1}}),
     r"perception\.detector\.pos_sigma: unknown key"),
    (lambda d: d.update(perception={"detector": {"miss_prob": 1.5}}),
     r"perception\.detector\.miss_prob: must be <= 0.9"),
    (lambda d: d.update(perception={"detector": {"pos_sigma_m": -0.1}}),
     r"perception\.detector\.pos_sigma_m: must be >= 0"),
    (lambda d: d.update(perception={"detector": {"seed": 1.5}}),
     r"perception\.detector\.seed: must be an integer"),
])
def test_bad_extensions_are_clear_errors(edit, message):
    data = _base(vehicles=[_bv()])
    edit(data)
    with pytest.raises(ValueError, match=message):
        scenario.parse(data)


# ---------------------------------------------------------------------------------------------- motion
@ROADS
def test_an_oncoming_vehicle_drives_backwards_along_the_road_at_its_offset(road):
    sc = scenario.parse(_base(road, vehicles=[_bv(direction="oncoming", s_m=150.0, lane_offset_m=3.5)]))
    run = closed_loop.run(sc, "off")
    s, d, dyaw = _frenet(sc, run, "bv")
    assert s[0] == pytest.approx(150.0, abs=0.02) and d[0] == pytest.approx(3.5, abs=0.02)
    assert np.all(np.diff(s) < 0.0), "toward decreasing s, every step"
    # its path length at 10 m/s; on the curve's inside (radius 150 m, 3.5 m left) that is more road s
    scale = 1.0 if isinstance(road["centerline"], list) else 150.0 / (150.0 - 3.5)
    assert s[0] - s[-1] == pytest.approx(10.0 * run.metrics["simulated_s"] * scale, rel=0.01)
    assert np.max(np.abs(d - 3.5)) < 0.05, "it keeps its lane"
    assert np.min(np.abs(dyaw)) > math.radians(175.0), "heading reversed"


@ROADS
def test_an_oncoming_vehicle_s_cut_in_offsets_are_in_the_road_frame(road):
    """A cut-in of an oncoming car to offset 0 ends in the ego's lane (the road frame's 0), not mirrored."""
    sc = scenario.parse(_base(road, duration_s=3.0, vehicles=[_bv(
        direction="oncoming", s_m=200.0, behaviour={"kind": "cut_in", "at_s": 0.0, "to_offset_m": 0.0,
                                                    "duration_s": 1.5})]))
    _, d, _ = _frenet(sc, closed_loop.run(sc, "off"), "bv")
    assert abs(d[-1]) < 0.15 and d[0] == pytest.approx(3.5, abs=0.02)


def test_a_path_vehicle_follows_its_own_polyline_and_a_contact_with_it_counts():
    """A pedestrian-sized object crossing the road at x = 60 m ahead of the ego: it stays on its path, and
    the ego (blind to it: it is off the lane when the IDM looks) hits it."""
    walker = _bv("walker", path=[[60.0, -6.0], [60.0, 10.0]], s_m=0.0, lane_offset_m=0.0, speed_mps=1.5,
                 vehicle={"length_m": 0.6, "width_m": 0.6, "wheelbase_m": 0.4},
                 planner={"desired_speed_mps": 1.5})
    sc = scenario.parse(_base(vehicles=[walker], ego={"speed_mps": 10.0, "s_m": 20.0}, duration_s=6.0))
    run = closed_loop.run(sc, "off")
    pose = run.trace["pose:walker"]
    assert np.max(np.abs(pose[:, 0] - 60.0)) < 0.05, "on its path (x = 60 m)"
    assert np.all(np.diff(pose[:, 1]) > 0.0), "moving along it (+y)"
    assert np.max(np.abs(np.array([math.remainder(y - math.pi / 2, math.tau) for y in pose[:, 2]]))) < 0.05
    m = run.metrics
    assert m["collision"] and m["collision_with"] == "walker"


def test_an_oncoming_vehicle_on_its_own_path_runs_the_path_backwards():
    v = _bv("car", path=[[50.0, -30.0], [50.0, 30.0]], s_m=50.0, lane_offset_m=0.0, direction="oncoming")
    sc = scenario.parse(_base(vehicles=[v], duration_s=2.0))
    pose = closed_loop.run(sc, "off").trace["pose:car"]
    assert pose[0, 1] == pytest.approx(20.0, abs=1e-6), "s = 50 m along the path: y = -30 + 50"
    assert np.all(np.diff(pose[:, 1]) < 0.0)
    assert abs(math.remainder(pose[0, 2] + math.pi / 2, math.tau)) < 1e-6


@ROADS
def test_stop_and_go_brakes_to_a_standstill_stands_hold_s_then_drives_off_to_its_desired_speed(road):
    lead = _bv("lead", lane_offset_m=3.5, s_m=60.0, speed_mps=10.0,
               behaviour={"kind": "stop_and_go", "at_s": 1.0, "decel_mps2": 5.0, "hold_s": 2.0,
                          "accel_mps2": 2.0})
    sc = scenario.parse(_base(road, vehicles=[lead], duration_s=12.0))
    run = closed_loop.run(sc, "off")
    t = run.trace["t_s"]
    s, d, _ = _frenet(sc, run, "lead")
    v = np.gradient(s, t)
    stopped = np.flatnonzero(np.abs(np.diff(s)) < 1e-9)
    assert len(stopped), "it stood still"
    t_stop, t_go = t[stopped[0]], t[stopped[-1] + 1]
    # 10 m/s at 5 m/s2 (through the actuator lag): about 2 s of braking after at_s
    assert 2.8 < t_stop < 3.4
    assert t_go - t_stop == pytest.approx(2.0, abs=0.12), "stands hold_s"
    assert np.all(np.diff(s[: stopped[0]]) > 0.0) and np.all(np.diff(s[stopped[-1] + 1:]) > 0.0)
    assert v[-1] == pytest.approx(10.0, abs=0.3), "back at its desired speed (its IDM from then on)"
    assert np.max(np.abs(d - 3.5)) < 0.05


def test_stop_and_go_of_a_car_already_standing_counts_its_hold_from_the_start():
    lead = _bv("lead", lane_offset_m=3.5, s_m=60.0, speed_mps=0.0,
               behaviour={"kind": "stop_and_go", "at_s": 0.0, "decel_mps2": 5.0, "hold_s": 1.5,
                          "accel_mps2": 2.0})
    sc = scenario.parse(_base(vehicles=[lead], duration_s=3.0))
    run = closed_loop.run(sc, "off")
    x = run.trace["pose:lead"][:, 0]
    moving = np.flatnonzero(np.diff(x) > 1e-9)
    assert run.trace["t_s"][moving[0]] == pytest.approx(1.5, abs=0.06)


def test_a_swerve_in_while_braking_brakes_at_most_at_the_vehicle_s_own_limit():
    cutter = _bv("cutter", lane_offset_m=3.5, s_m=40.0, speed_mps=15.0, vehicle={"accel_min_mps2": -4.0},
                 planner={"desired_speed_mps": 15.0, "lookahead_time_s": 0.6},
                 behaviour={"kind": "cut_in", "at_s": 0.5, "to_offset_m": 0.0, "duration_s": 2.0,
                            "accel_mps2": -8.0})
    sc = scenario.parse(_base(vehicles=[cutter], duration_s=4.0, ego={"speed_mps": 5.0, "s_m": 1.0}))
    assert closed_loop.bv_disturbance(sc.vehicles[0]).accel_mps2 == -4.0
    run = closed_loop.run(sc, "off")
    t = run.trace["t_s"]
    s, d, _ = _frenet(sc, run, "cutter")
    v = np.gradient(s, t)
    k = int(np.argmin(np.abs(t - 2.5)))
    assert v[k] == pytest.approx(15.0 - 4.0 * 2.0, abs=0.6), "braked at its own 4 m/s2 for about 2 s"
    assert abs(d[-1]) < 0.3, "and moved into the ego's lane"


@ROADS
def test_the_ego_lane_change_moves_the_nominal_to_the_target_offset_in_the_given_time(road):
    sc = scenario.parse(_base(road, duration_s=7.0, ego={"lane_change": {"at_s": 1.0, "to_offset_m": 3.5,
                                                                         "duration_s": 3.0}}))
    run = closed_loop.run(sc, "off")
    t, lat = run.trace["t_s"], run.trace["lateral_offset_m"]
    assert np.max(np.abs(lat[t <= 1.0])) < 0.05, "nothing before at_s"
    mid = lat[np.argmin(np.abs(t - 2.5))]
    assert 1.0 < mid < 2.6, f"half-way at the middle of the change (got {mid:.2f} m)"
    assert lat[-1] == pytest.approx(3.5, abs=0.15), "in the target lane after the change"
    assert not run.metrics["road_departure"]


def test_the_ego_lane_change_is_blind_to_the_target_lane_until_it_is_over():
    """A slow car in the target lane just ahead: the nominal keeps its speed during the change (its IDM still
    watches the old lane) and only then brakes for it."""
    slow = _bv("slow", lane_offset_m=3.5, s_m=45.0, speed_mps=5.0, planner={"desired_speed_mps": 5.0})
    sc = scenario.parse(_base(vehicles=[slow], duration_s=3.0, ego={
        "lane_change": {"at_s": 0.5, "to_offset_m": 3.5, "duration_s": 2.0}}))
    run = closed_loop.run(sc, "off")
    t, a0 = run.trace["t_s"], run.trace["accel0_mps2"]
    during = (t > 0.5) & (t < 2.5)
    assert np.all(a0[during] > -0.5), "no braking for the target lane's car during the change"
    assert np.min(a0[(t >= 2.5) & np.isfinite(a0)]) < -1.0, "braking for it once in the lane"


def test_a_bv_blind_to_the_ego_runs_into_it_and_one_that_reacts_follows_it():
    def tail(reacts):
        return _bv("tail", lane_offset_m=0.0, s_m=5.0, speed_mps=15.0,
                   planner={"desired_speed_mps": 15.0, "reacts_to_ego": reacts})

    ego = {"speed_mps": 8.0, "planner": {"desired_speed_mps": 8.0}}
    blind = closed_loop.run(scenario.parse(_base(vehicles=[tail(False)], ego=ego, duration_s=6.0)), "off")
    seeing = closed_loop.run(scenario.parse(_base(vehicles=[tail(True)], ego=ego, duration_s=6.0)), "off")
    assert blind.metrics["collision"] and blind.metrics["collision_with"] == "tail"
    assert not seeing.metrics["collision"] and seeing.metrics["min_distance_m"] > 1.0


def test_an_unknown_key_in_an_extension_names_its_path():
    data = _base(vehicles=[_bv(behaviour={"kind": "stop_and_go", "at_s": 1, "decel_mps2": 3, "hold_s": 1,
                                          "accel_mps2": 1, "jerk": 2})])
    with pytest.raises(ValueError, match=re.escape("vehicles[0].behaviour.jerk") + ": unknown key"):
        scenario.parse(data)
