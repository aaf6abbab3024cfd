"""The one fault rule (revisor.fault) as laws, and the scenario suite judging its collisions with it.

Cases: rear-end with and without a cut-in (either end), side swipe (either mover), head-on (outside its own
direction's lanes, moved sideways, neither), crossing (right of way, equal rights); the lane information
from a lateral offset history (:func:`revisor.fault.lane_facts`); and in the closed loop: every collision
of a scenario run carries a verdict with its reason (:func:`hub.closed_loop.judge`).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hub import closed_loop, scenario
from revisor import fault

laws = settings(deadline=None, max_examples=200)


def party(x, y, yaw=0.0, lat_v=0.0, since=math.inf, changing=False, prio=None, outside=None, speed=10.0,
          length=4.5, width=1.8):
    return fault.Party(x, y, yaw, length, width, lat_v, since, changing, prio, outside, speed)


# ------------------------------------------------------------------------------------------ rear-end
@laws
@given(st.floats(4.0, 4.6), st.floats(-0.8, 0.8), st.floats(0.0, 30.0))
def test_rear_ending_a_leader_is_the_ego_s_fault_unless_it_cut_in_within_2_s(gap, lat, since):
    v = fault.classify(party(0, 0), party(gap, lat, since=since))
    assert v.kind == "rear_end_ego_behind"
    assert v.ego_at_fault == (since > fault.CUT_IN_WINDOW_S)
    assert not fault.classify(party(0, 0), party(gap, lat, changing=True)).ego_at_fault


@laws
@given(st.floats(4.0, 4.6), st.floats(-0.8, 0.8), st.floats(0.0, 30.0))
def test_being_rear_ended_is_not_the_ego_s_fault_unless_the_ego_cut_in_within_2_s(gap, lat, since):
    v = fault.classify(party(0, 0, since=since), party(-gap, lat))
    assert v.kind == "rear_end_ego_ahead"
    assert v.ego_at_fault == (since <= fault.CUT_IN_WINDOW_S)
    assert fault.classify(party(0, 0, changing=True), party(-gap, lat)).ego_at_fault


def test_a_lane_change_out_of_the_others_lane_is_no_cut_in():
    """Encounters hard_brake #117, #1102, #1378: the ego swerved toward the next lane, stopped with its centre
    just over the lane line, and the follower in the ego's own lane ran into it. Leaving the follower's
    lane is no cut-in in front of it; entering it is. Without lanes (None) any change counts, as before;
    the same holds for a leader (the ego hitting a leader that is leaving its lane is the ego's fault)."""
    follower = fault.Party(-4.4, -1.8, 0.0, 4.5, 1.8, 0.0, math.inf, False, lane="2")
    left = party(0, 0, since=1.0)
    for ego_lane, before, at_fault in (("3", "2", False), ("2", "3", True), ("3", None, True),
                                      (None, None, True)):
        ego = fault.Party(0.0, 0.0, 0.0, 4.5, 1.8, 0.0, 1.0, False, lane=ego_lane, lane_before=before)
        v = fault.classify(ego, follower)
        assert v.kind == "rear_end_ego_ahead" and v.ego_at_fault == at_fault, (ego_lane, before, v)
    # in the follower's lane for longer than the window, straddling on the way out: no cut-in either
    leaving = fault.Party(0.0, 0.0, 0.0, 4.5, 1.8, 0.3, 5.0, True, lane="2")
    assert not fault.classify(leaving, follower).ego_at_fault
    assert fault.classify(left, follower).ego_at_fault  # lanes unknown
    # the leader leaving the ego's lane is no cut-in either: hitting it is the ego's fault
    leader_out = fault.Party(4.4, 1.8, 0.0, 4.5, 1.8, 0.0, 1.0, False, lane="3", lane_before="2")
    leader_in = fault.Party(4.4, 1.8, 0.0, 4.5, 1.8, 0.0, 1.0, False, lane="2", lane_before="3")
    ego_in_2 = fault.Party(0.0, 0.0, 0.0, 4.5, 1.8, 0.0, math.inf, False, lane="2")
    assert fault.classify(ego_in_2, leader_out).ego_at_fault
    assert not fault.classify(ego_in_2, leader_in).ego_at_fault


def test_coming_back_into_the_others_lane_long_after_leaving_it_is_a_cut_in():
    """SUMO seed 15: a car had left the ego's lane (2 -> 3) long before; now, mid lane change, it swerves
    back into lane 2 right in front of the ego and brakes, and the ego behind touches it. Its old lane change
    is no "move out" any more: the manoeuvre now is toward the ego's lane, a cut-in, not the ego's fault.
    The same car leaving lane 2 within the window is a move out (the ego hitting it is at fault)."""
    ego = fault.Party(0.0, 0.0, 0.0, 4.6, 1.9, 0.0, math.inf, False, lane="2")
    coming_back = fault.Party(3.9, 1.5, -0.15, 4.5, 1.8, -1.8, 20.0, True, lane="3", lane_before="2")
    v = fault.classify(ego, coming_back)
    assert v.kind == "rear_end_ego_behind" and not v.ego_at_fault, v
    just_left = fault.Party(3.9, 1.5, 0.15, 4.5, 1.8, 1.8, 1.0, True, lane="3", lane_before="2")
    assert fault.classify(ego, just_left).ego_at_fault


def test_lane_facts_name_the_lane_left_in_the_last_change():
    t = np.arange(0.0, 3.0, 0.05)
    d = np.minimum(0.0 + 2.0 * t, 3.5)  # from the lane (-2.5, 1.75] into (1.75, 5.25]
    f = fault.lane_facts(t, d, BOUNDS, 0.9)
    assert (f.lane, f.lane_before) == ("2", "1")


def test_a_leader_braking_hard_in_its_lane_is_never_at_fault():
    v = fault.classify(party(0, 0, speed=20.0), party(4.4, 0.0, speed=2.0))
    assert v.ego_at_fault and v.reason == "ego hit its leader"


# ------------------------------------------------------------------------------------------ side swipe
@laws
@given(st.floats(-1.5, 1.5), st.sampled_from([-1.0, 1.0]), st.floats(0.0, 3.0), st.floats(0.0, 3.0))
def test_a_side_swipe_blames_the_vehicle_moving_sideways_toward_the_other(d_lon, side, ego_in, other_in):
    """The other alongside at 1.7 m on ``side``; each moves toward the other at its speed."""
    ego = party(0, 0, lat_v=side * ego_in)
    other = party(d_lon, side * 1.7, lat_v=-side * other_in)
    v = fault.classify(ego, other)
    assert v.kind == "side"
    assert v.ego_at_fault == (ego_in > fault.LATERAL_SPEED_MPS and ego_in >= other_in)


def test_a_swerve_in_ahead_that_is_hit_from_behind_is_the_swerver_s_fault():
    """Swerving in while braking: still mid lane change when the ego's front meets its rear."""
    assert not fault.classify(party(0, 0), party(4.3, 0.9, lat_v=-1.2, changing=True)).ego_at_fault


# ------------------------------------------------------------------------------------------ head-on
def _head_on(ego_kw, other_kw, d_lat=0.3):
    return fault.classify(party(0, 0, **ego_kw), party(4.4, d_lat, yaw=math.pi, **other_kw))


@pytest.mark.parametrize("yaw_deg", [141.0, 160.0, 180.0, -150.0])
def test_opposite_headings_beyond_140_deg_are_head_on(yaw_deg):
    v = fault.classify(party(0, 0), party(4.4, 0.3, yaw=math.radians(yaw_deg)))
    assert v.kind == "head_on"
    assert fault.classify(party(0, 0), party(3.0, 2.0, yaw=math.radians(120.0))).kind == "crossing"


@laws
@given(st.booleans(), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0), st.floats(0.0, 30.0), st.floats(0.0, 30.0))
def test_head_on_the_one_outside_its_own_lanes_is_at_fault_whatever_else(ego_outside, e_lat, o_lat, e_v, o_v):
    v = _head_on({"outside": ego_outside, "lat_v": e_lat, "speed": e_v},
                 {"outside": not ego_outside, "lat_v": o_lat, "speed": o_v})
    assert v.kind == "head_on" and v.ego_at_fault == ego_outside
    assert "outside its direction's lanes" in v.reason
    # only one of them known: known outside decides; known inside does not
    assert _head_on({"outside": True}, {"outside": None}).ego_at_fault
    assert not _head_on({"outside": None}, {"outside": True}).ego_at_fault


@laws
@given(st.sampled_from([(False, False), (True, True), (None, None), (False, None)]), st.floats(0.0, 3.0),
       st.floats(0.0, 3.0))
def test_head_on_otherwise_the_one_moving_sideways_into_the_other_is_at_fault(outs, ego_in, other_in):
    """The other is left of the ego (d_lat > 0): toward it is +lateral for the ego, -lateral for it."""
    v = _head_on({"outside": outs[0], "lat_v": ego_in}, {"outside": outs[1], "lat_v": -other_in})
    if ego_in > fault.LATERAL_SPEED_MPS and ego_in >= other_in:
        assert v.ego_at_fault and "ego moved sideways" in v.reason
    elif other_in > fault.LATERAL_SPEED_MPS and other_in > ego_in:
        assert not v.ego_at_fault and "the other moved sideways" in v.reason
    else:
        assert "the faster drove into the other" in v.reason


def test_head_on_with_neither_leaving_its_lanes_nor_moving_sideways_blames_the_faster():
    assert _head_on({"speed": 15.0}, {"speed": 0.0}).ego_at_fault  # a car standing against the traffic
    assert not _head_on({"speed": 0.0}, {"speed": 15.0}).ego_at_fault


def test_head_on_right_of_way_at_a_junction_still_decides_first():
    v = fault.classify(party(0, 0, prio=True, outside=True), party(4.4, 0.3, yaw=math.pi, prio=False))
    assert v.kind == "head_on" and not v.ego_at_fault and "right of way" in v.reason


# ------------------------------------------------------------------------------------------ crossing
def test_crossing_follows_right_of_way_and_else_the_front_that_drove_in():
    ego, cross = party(0, 0, prio=True), party(3.0, 2.0, yaw=-math.pi / 2, prio=False)
    assert fault.classify(ego, cross).kind == "crossing" and not fault.classify(ego, cross).ego_at_fault
    assert fault.classify(party(0, 0, prio=False), party(3.0, 2.0, yaw=-math.pi / 2, prio=True)).ego_at_fault
    # equal rights: the ego's front into a pedestrian crossing ahead / a car into the ego's side
    assert fault.classify(party(0, 0), party(2.6, 0.0, yaw=math.pi / 2, length=0.6, width=0.6)).ego_at_fault
    assert not fault.classify(party(0, 0), party(0.5, 2.5, yaw=-math.pi / 2)).ego_at_fault


# ------------------------------------------------------------------------------------------ lane facts
BOUNDS = (-2.5, 1.75, 5.25)


def test_lane_facts_of_a_vehicle_that_never_changed_lane():
    t = np.arange(0.0, 3.0, 0.05)
    f = fault.lane_facts(t, np.full_like(t, 0.2), BOUNDS, 0.9)
    assert f == fault.LaneFacts(math.inf, False, 0.0, "1", None)
    assert fault.lane_facts([1.0], [0.0], BOUNDS, 0.9) == fault.LaneFacts(math.inf, False, 0.0, "1", None)


@laws
@given(st.floats(0.5, 3.0), st.floats(1.0, 4.0))
def test_lane_facts_of_a_cut_in_from_the_next_lane(speed, t_end):
    """d moves from 3.5 toward 0 at ``speed``: it crosses the lane line at 1.75 after 1.75 / speed s."""
    t = np.arange(0.0, t_end, 0.05)
    d = np.maximum(3.5 - speed * t, 0.0)
    f = fault.lane_facts(t, d, BOUNDS, 0.9)
    k = np.flatnonzero(d <= 1.75)  # a lane's interval is (right line, left line]
    if not len(k):
        assert f.since_lane_change_s == math.inf
    else:
        assert f.since_lane_change_s == pytest.approx(t[-1] - t[k[0]])
    if t[-1] >= fault.LATERAL_WINDOW_S and 3.5 - speed * t[-1] > 0.0:  # still on the ramp: exact rate
        assert f.lateral_speed_mps == pytest.approx(-speed, rel=1e-6)
    assert f.changing_lane == (abs(d[-1] - 1.75) < 0.9 and abs(f.lateral_speed_mps) > fault.LATERAL_SPEED_MPS)


def test_lane_facts_count_crossing_a_road_edge_as_a_lane_change():
    """A car pulling out of a lay-by beyond the right edge enters the road's first lane: a lane change."""
    t = np.arange(0.0, 2.0, 0.05)
    d = np.linspace(-3.0, -2.0, len(t))
    f = fault.lane_facts(t, d, BOUNDS, 0.9)
    assert f.since_lane_change_s < 2.0 and f.changing_lane


def test_lane_facts_reject_mismatched_histories():
    with pytest.raises(ValueError):
        fault.lane_facts([0.0, 1.0], [0.0], BOUNDS, 0.9)


def test_outside_lanes():
    assert fault.outside_lanes((-0.9, 0.9), (-2.5, 1.75)) is False
    assert fault.outside_lanes((1.0, 2.0), (-2.5, 1.75)) is True
    assert fault.outside_lanes((0.0, 1.9), (-2.5, 1.75)) is False, "within the tolerance"
    assert fault.outside_lanes((0.0, 1.9), None) is None


# ------------------------------------------------------------------------------------------ in the suite
def _two_lane(ego, vehicles, duration_s=6.0):
    return scenario.parse({"name": "fault_case", "title": "t", "dt_s": 0.05, "duration_s": duration_s,
                           "road": {"centerline": [[0.0, 0.0], [400.0, 0.0]], "left_m": 5.25, "right_m": -2.5,
                                    "lane_lines_m": [1.75]},
                           "ego": {"lane_offset_m": 0.0, "s_m": 20.0, "planner": {"desired_speed_mps": 15.0},
                                   **ego}, "vehicles": vehicles})


def _car(vid, **kw):
    return {"id": vid, "planner": {"desired_speed_mps": kw.get("speed_mps", 10.0)}, **kw}


def test_direction_lanes_are_the_lanes_each_direction_starts_in():
    sc = _two_lane({"speed_mps": 15.0}, [_car("onc", lane_offset_m=3.5, s_m=150.0, speed_mps=10.0,
                                              direction="oncoming")])
    assert closed_loop.direction_lanes(sc) == {"along": (-2.5, 1.75), "oncoming": (1.75, 5.25)}
    both = _two_lane({"speed_mps": 15.0}, [_car("a", lane_offset_m=3.5, s_m=80.0, speed_mps=10.0),
                                           _car("onc", lane_offset_m=3.5, s_m=150.0, speed_mps=10.0,
                                                direction="oncoming")])
    assert closed_loop.direction_lanes(both) == {"along": None, "oncoming": None}


def _only_collision(sc):
    r = closed_loop.run(sc, "off")
    assert r.metrics["collision"], "the case must collide"
    assert len(r.collisions) >= 1
    c = r.collisions[0]
    assert set(c) == {"t_s", "other", "part", "kind", "ego_at_fault", "reason"}
    assert (r.metrics["ego_at_fault"], r.metrics["fault_reason"], r.metrics["collision_kind"]) == (
        c["ego_at_fault"], c["reason"], c["kind"])
    assert r.summary()["collisions"] == r.collisions
    return c


def test_in_the_loop_rear_ending_a_stopped_car_is_the_ego_s_fault():
    c = _only_collision(_two_lane({"speed_mps": 15.0, "planner": {"desired_speed_mps": 15.0,
                                                                  "brake_limit_mps2": 1.0}},
                                  [_car("stopped", lane_offset_m=0.0, s_m=45.0, speed_mps=0.0)]))
    assert (c["kind"], c["ego_at_fault"], c["other"]) == ("rear_end_ego_behind", True, "stopped")


def test_in_the_loop_a_cut_in_braking_in_front_of_the_ego_is_not_the_ego_s_fault():
    c = _only_collision(_two_lane({"speed_mps": 15.0}, [_car(
        "cutter", lane_offset_m=3.5, s_m=27.0, speed_mps=15.0, planner={"desired_speed_mps": 15.0,
                                                                         "lookahead_time_s": 0.6},
        behaviour={"kind": "cut_in", "at_s": 0.2, "to_offset_m": 0.0, "duration_s": 1.5,
                   "accel_mps2": -5.0})]))
    assert not c["ego_at_fault"], c


def test_in_the_loop_a_blind_tailgater_hitting_the_ego_is_not_the_ego_s_fault():
    c = _only_collision(_two_lane({"speed_mps": 8.0, "planner": {"desired_speed_mps": 8.0}},
                                  [_car("tail", lane_offset_m=0.0, s_m=5.0, speed_mps=15.0)]))
    assert (c["kind"], c["ego_at_fault"]) == ("rear_end_ego_ahead", False)


def test_in_the_loop_the_ego_changing_lane_in_front_of_a_fast_follower_is_at_fault():
    c = _only_collision(_two_lane({"speed_mps": 12.0, "planner": {"desired_speed_mps": 12.0},
                                   "lane_change": {"at_s": 0.2, "to_offset_m": 3.5, "duration_s": 2.5}},
                                  [_car("fast", lane_offset_m=3.5, s_m=2.0, speed_mps=22.0)]))
    assert c["ego_at_fault"], c


def test_in_the_loop_the_ego_swerving_into_the_oncoming_lane_is_at_fault_head_on():
    c = _only_collision(_two_lane({"speed_mps": 12.0, "planner": {"desired_speed_mps": 12.0},
                                   "lane_change": {"at_s": 0.2, "to_offset_m": 3.5, "duration_s": 2.0}},
                                  [_car("onc", lane_offset_m=3.5, s_m=110.0, speed_mps=12.0,
                                        direction="oncoming")]))
    assert (c["kind"], c["ego_at_fault"]) == ("head_on", True), c
    assert "ego outside its direction's lanes" in c["reason"]


def test_in_the_loop_an_oncoming_car_swerving_into_the_ego_s_lane_is_at_fault_head_on():
    c = _only_collision(_two_lane({"speed_mps": 12.0, "planner": {"desired_speed_mps": 12.0}},
                                  [_car("onc", lane_offset_m=3.5, s_m=100.0, speed_mps=12.0,
                                        direction="oncoming", planner={"desired_speed_mps": 12.0,
                                                                       "lookahead_time_s": 0.6},
                                        behaviour={"kind": "cut_in", "at_s": 1.0, "to_offset_m": 0.0,
                                                   "duration_s": 1.5})]))
    assert (c["kind"], c["ego_at_fault"]) == ("head_on", False), c
    assert "the other outside its direction's lanes" in c["reason"]


@settings(max_examples=200, deadline=None)
@given(st.floats(-6.0, 6.0), st.floats(0.3, 1.2))
def test_a_body_straddles_a_line_iff_it_reaches_across_it(d_m, half_width_m):
    """The body half of a lane change (what the SUMO world asks of the ego, and lane_facts of everyone):
    the body ``d +- half_width`` reaches across one of the lines; inside its lane it does not."""
    lines = (-1.75, 1.75)
    across = any(d_m - half_width_m < b < d_m + half_width_m for b in lines)
    assert fault.straddles_line(d_m, half_width_m, lines) == across
    # lane_facts asks the same of the last sample: moving fast and straddling = changing lane
    t = np.array([0.0, 0.2])
    f = fault.lane_facts(t, np.array([d_m - 0.2, d_m]), lines, half_width_m)
    assert f.changing_lane == across


def test_an_ego_drifting_inside_its_lane_toward_the_line_is_not_changing_lanes():
    """SUMO seed 23: the ego's centre 0.74 m right of its lane's centre, moving right at 0.3 m/s; its body
    (1.8 m wide) ends 0.11 m short of the line at 1.75 m. Not a lane change, however fast it drifts."""
    assert not fault.straddles_line(-0.74, 0.9, (-1.75, 1.75))
    assert fault.straddles_line(-0.90, 0.9, (-1.75, 1.75))
