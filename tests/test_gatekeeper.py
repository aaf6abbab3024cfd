"""The gatekeeper (backup check) and the never-more-aggressive fallback, as laws on the pure core."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from revision_worker import revise
from revision_worker.gatekeeper import GatekeeperParams, ego_rollout, horizon_steps, obstacle_sets, verify
from revision_worker.request import parse_request
from revisor.reference_path import ReferencePath

STRAIGHT = [[-200.0, 0.0], [400.0, 0.0]]
# Two-lane road, ego lane centred at 0, the adjacent (oncoming) lane at +3.5.
ROAD = {"centerline": STRAIGHT, "left_m": 5.25, "right_m": -1.75}
PRM = GatekeeperParams()
NO_SIDE = GatekeeperParams(side_followers_absolved=False)


def ego(speed: float = 15.0, **kw: float) -> dict:
    e = {"x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.0, "speed_mps": speed, "length_m": 4.5, "width_m": 1.8,
         "wheelbase_m": 2.7}
    e.update(kw)
    return e


def car(x: float, y: float, vx: float = 0.0, vy: float = 0.0, yaw: float = 0.0, **motion: float) -> dict:
    return {"x_m": x, "y_m": y, "yaw_rad": yaw, "length_m": 4.5, "width_m": 1.8, "vx_mps": vx, "vy_mps": vy,
            **motion}


def check(req: dict, accel: float, steer_rad: float, drive_off: bool = False, prm: GatekeeperParams = PRM
          ) -> bool:
    """The numpy reference's verdict on one candidate (``drive_off``: with the inputs of the rules that
    judge the candidate's own motion, drive-off and side followers, as the core passes them)."""
    inp = parse_request({"nominal": {"accel_mps2": 0.0, "steer_rad": 0.0}, **req})
    path = inp.road.path if inp.road is not None else None
    a_min = inp.limits.accel_min_mps2
    steps = horizon_steps(float(inp.ego[3]), a_min, prm)
    lanes = inp.road.lane_lines_m if inp.road is not None else ()
    sets = obstacle_sets(inp.ego, inp.obstacles, a_min, path, prm, steps, lane_lines_m=lanes)
    tan = np.array([math.tan(steer_rad)])
    roll = ego_rollout(inp.ego, np.array([accel]), tan, a_min, path, prm, steps)
    return bool(verify(inp.ego, roll, sets, prm, *((a_min, tan) if drive_off else ())).verified[0])


def test_braking_behind_a_stopped_car_is_verified_only_with_room():
    far = {"ego": ego(15.0), "obstacles": [car(40.0, 0.0)], "road": ROAD}
    near = {"ego": ego(15.0), "obstacles": [car(18.0, 0.0)], "road": ROAD}
    assert check(far, -6.0, 0.0)  # stops in ~19 m + hold: 40 m is room enough
    assert not check(near, -6.0, 0.0)
    assert not check(far, 1.0, 0.0) or check(far, -6.0, 0.0)  # consistent: braking is never worse here


def test_a_sideways_escape_into_oncoming_traffic_is_not_verified():
    """A stopped car ahead, a car coming the other way in the adjacent lane: the move into that lane is
    refused, braking in lane is verified, and ``revise`` brakes in lane."""
    req = {"ego": ego(15.0), "road": ROAD, "nominal": {"accel_mps2": 0.0, "steer_rad": 0.0},
           "obstacles": [car(32.0, 0.0), car(70.0, 3.5, vx=-15.0, yaw=math.pi)]}
    assert check(req, -6.0, 0.0)
    # Held for a moment, a sideways command is still recoverable by braking; once the ego is on its way
    # over (1.5 m out, heading into the other lane), braking there is no longer safe: refused.
    drifting = {**req, "ego": ego(15.0, y_m=1.5, yaw_rad=0.2)}
    assert not check(drifting, -1.0, 0.15)
    assert not check(drifting, -6.0, 0.0)
    # Closed loop (kinematic bicycle, 20 Hz): the blind nominal coasts on; the revision stops in lane.
    x, y, yaw, v, x_on = 0.0, 0.0, 0.0, 15.0, 70.0
    for _ in range(100):
        out = revise({**req, "ego": ego(v, x_m=x, y_m=y, yaw_rad=yaw),
                      "obstacles": [car(32.0, 0.0), car(x_on, 3.5, vx=-15.0, yaw=math.pi)]})
        a, steer = out["accel_mps2"], out["steer_rad"]
        x += v * math.cos(yaw) * 0.05
        y += v * math.sin(yaw) * 0.05
        yaw += v * math.tan(steer) / 2.7 * 0.05
        v = max(v + a * 0.05, 0.0)
        x_on -= 15.0 * 0.05
        assert x + 2.25 < 32.0 - 2.25  # never reaches the stopped car
        assert y + 0.9 < 3.5 - 0.9 or abs(x - x_on) > 4.5  # never meets the oncoming car
    assert v == 0.0 and y + 0.9 < 1.75 + 0.3  # stopped, (nearly) in its own lane


def test_an_oncoming_car_on_a_curve_stays_in_its_lane():
    """Predicted along the road: an oncoming car in its own lane on a curve is no conflict for an ego that
    keeps its lane, though a straight-line prediction would cross the ego's path."""
    th = np.linspace(-0.2, 1.2, 200)
    r = 120.0
    pts = np.c_[r * np.sin(th), r - r * np.cos(th)]
    path = ReferencePath(pts)
    s0 = path.project(0.0, 0.0).s_m
    x_o, y_o, h_o = path.pose_at(s0 + 45.0, 3.5)
    road = {"centerline": pts.tolist(), "left_m": 5.25, "right_m": -1.75}
    v = 12.0
    req = {"ego": ego(12.0), "road": road,
           "obstacles": [car(x_o, y_o, vx=-v * math.cos(h_o), vy=-v * math.sin(h_o), yaw=h_o + math.pi)]}
    kappa = 1.0 / r
    assert check(req, 0.0, math.atan(2.7 * kappa))


def test_a_follower_in_the_ego_lane_is_not_the_egos_concern():
    """A car creeping up behind a stopped ego does not block driving on when the way ahead is clear."""
    req = {"ego": ego(0.0), "road": ROAD, "nominal": {"accel_mps2": 1.0, "steer_rad": 0.0},
           "obstacles": [car(-5.5, 0.0, vx=1.0)]}
    assert check(req, 1.0, 0.0)
    out = revise(req)
    assert out["accel_mps2"] >= 1.0 - 1e-9  # drives on


def test_a_lane_change_in_front_of_a_fast_follower_is_not_verified():
    req = {"ego": ego(15.0), "road": ROAD, "nominal": {"accel_mps2": 0.0, "steer_rad": 0.12},
           "obstacles": [car(-12.0, 3.5, vx=25.0)]}
    assert check(req, 0.0, 0.0)  # staying in lane is fine
    # Part-way over (its body 0.4 m into the target lane): refused, whatever the ego does there.
    over = {**req, "ego": ego(15.0, y_m=1.25, yaw_rad=0.08)}
    assert not check(over, 0.0, 0.12)
    # A closed loop of the worker's own revision never gets that far: it stops steering over.
    y, yaw, v = 0.0, 0.0, 15.0
    for _ in range(60):  # 3 s at 20 Hz, the follower held where it is relative to the ego
        out = revise({**req, "ego": ego(v, y_m=y, yaw_rad=yaw),
                      "obstacles": [car(-12.0, 3.5, vx=25.0)]})
        steer = out["steer_rad"]
        yaw += v * math.tan(steer) / 2.7 * 0.05
        y += v * math.sin(yaw) * 0.05
    assert y + 0.9 < 1.75 + 0.2  # the ego's left side stays (nearly) behind the lane line


def test_a_braking_leader_is_anticipated():
    """The leader's estimated deceleration (the tracker's ax) and the braking bound: following at 0.15 s
    behind a leader that may brake at the ego's own limit is not verified (equal braking, a 0.25 s late
    start: ~5 m are lost); at a 2 s gap it is."""
    close = {"ego": ego(20.0), "road": ROAD, "obstacles": [car(4.5 + 3.0, 0.0, vx=20.0)]}
    far = {"ego": ego(20.0), "road": ROAD, "obstacles": [car(4.5 + 40.0, 0.0, vx=20.0)]}
    assert not check(close, 0.0, 0.0)
    assert check(far, 0.0, 0.0)
    braking = {"ego": ego(20.0), "road": ROAD,
               "obstacles": [car(4.5 + 40.0, 0.0, vx=20.0, ax_mps2=-9.0, ay_mps2=0.0, v_sigma_mps=0.0,
                                 a_sigma_mps2=0.0)]}
    assert not check(braking, 1.0, 0.0) or check(far, 1.0, 0.0)


@settings(max_examples=150, deadline=None)
@given(st.floats(0.0, 25.0), st.floats(-6.0, 3.0), st.floats(-0.4, 0.4),
       st.lists(st.tuples(st.floats(-30.0, 60.0), st.floats(-6.0, 6.0), st.floats(-20.0, 20.0),
                          st.floats(-3.0, 3.0)), min_size=1, max_size=4))
def test_no_fallback_is_more_aggressive_than_the_nominal_or_braking(speed, a0, steer0, others):
    """Whatever the scene: a fallback never has more throttle than the nominal (or full braking, when the
    nominal brakes harder), and never steers further toward a risky obstacle ahead than the nominal or the
    braking steer (straight on this road)."""
    req = {"ego": ego(speed), "road": ROAD, "nominal": {"accel_mps2": a0, "steer_rad": steer0},
           "obstacles": [car(x, y, vx=vx, vy=vy) for x, y, vx, vy in others
                         if math.hypot(x, y) > 5.0]}
    if not req["obstacles"]:
        return
    out = revise(req)
    if out["status"] != "fallback":
        return
    assert out["accel_mps2"] <= max(a0, -6.0) + 1e-9
    lo, hi = min(steer0, 0.0), max(steer0, 0.0)
    ahead_left = any(o["x_m"] > 0 and o["y_m"] > 0 for o in req["obstacles"])
    ahead_right = any(o["x_m"] > 0 and o["y_m"] < 0 for o in req["obstacles"])
    steer = out["steer_rad"]
    if ahead_left and not ahead_right:
        assert steer <= hi + 1e-6
    if ahead_right and not ahead_left:
        assert steer >= lo - 1e-6


def _waiting_beside(dx_m: float, steer_rad: float = 0.0) -> dict:
    """A stopped ego, a car creeping at 0.08 m/s in the next lane 0.49 m beside it (its lateral drift eats
    the clearance within a second), ``dx_m`` ahead (negative: behind); the nominal drives off."""
    return {"ego": ego(0.0, length_m=4.6, width_m=1.9, wheelbase_m=2.8),
            "nominal": {"accel_mps2": 2.0, "steer_rad": steer_rad},
            "obstacles": [car(dx_m, 2.34, vx=0.08, v_sigma_mps=0.034, a_sigma_mps2=0.84)],
            "road": {**ROAD, "right_m": -1.75}, "limits": {"accel_min_mps2": -8.0}, "mode": "full"}


def _verified(req: dict, drive_off: bool, prm: GatekeeperParams = PRM) -> bool:
    """:func:`check` of the request's own nominal."""
    return check(req, req["nominal"]["accel_mps2"], req["nominal"]["steer_rad"], drive_off, prm)


def test_a_standing_ego_may_drive_off_from_a_car_waiting_behind_beside_it():
    """SUMO seed 22: a car waiting close behind-beside a stopped ego froze it for 19 s with the way ahead
    clear (only a *standing* rollout was absolved of what would reach it where it stands). Driving straight
    away from it is no worse than standing: verified, and the nominal passes."""
    req = _waiting_beside(-4.75)
    assert not _verified(req, drive_off=False)  # the freeze, without the rule
    assert _verified(req, drive_off=True)
    out = revise(req)
    assert out["status"] == "passthrough" and out["accel_mps2"] == 2.0


def test_driving_off_does_not_absolve_what_is_ahead_or_a_swing_toward_it():
    # the same car ahead-beside: driving alongside it is the ego's own doing
    assert not _verified(_waiting_beside(4.75), drive_off=True)
    # steering right swings the ego's rear left, into the car behind-beside it (judged by the drive-off
    # rule alone: the side-follower rule absolves the car, wholly behind in the next lane, while the body's
    # reach toward it grows by less than its tolerance); steering left, toward it, is a lane change in front
    # of it, however slowly the ego moves sideways (SUMO seeds 37, 76)
    assert not _verified(_waiting_beside(-4.75, steer_rad=-0.3), drive_off=True, prm=NO_SIDE)
    assert not _verified(_waiting_beside(-4.75, steer_rad=0.3), drive_off=True)
    assert not _verified(_waiting_beside(-4.75, steer_rad=0.3), drive_off=True, prm=NO_SIDE)
    # an ego still moving cannot stand where it is: the rule is off
    moving = _waiting_beside(-4.75)
    moving["ego"]["speed_mps"] = 2.0
    assert _verified(moving, drive_off=True) == _verified(moving, drive_off=False)


def test_a_car_behind_in_the_next_lane_does_not_block_braking_in_lane():
    """SUMO: in dense traffic a car wholly behind in the next lane, drifting toward the ego's lane, made even
    full braking in lane unverifiable (its predicted lane change swept over the braking ego): 60 % of the
    steps where nothing verified and the ego braked at its limit. Whatever it does to reach the ego from
    there is its own move; moving over toward it is still refused."""
    req = {"ego": ego(15.0), "road": ROAD, "obstacles": [car(-8.0, 3.5, vx=22.0, vy=-0.6)]}
    assert not check(req, -6.0, 0.0, drive_off=True, prm=NO_SIDE)  # without the rule
    assert check(req, -6.0, 0.0, drive_off=True)
    assert check(req, 0.0, 0.0, drive_off=True)  # holding speed in lane too
    # a lane change toward it (wheel 0.1 rad) is not absolved
    assert not check(req, 0.0, 0.1, drive_off=True)
    # nor is a car alongside (its front beside the ego): only one wholly behind is a side follower
    beside = {"ego": ego(15.0), "road": ROAD, "obstacles": [car(-2.0, 3.5, vx=22.0, vy=-0.6)]}
    assert check(beside, -6.0, 0.0, drive_off=True) == check(beside, -6.0, 0.0, drive_off=True, prm=NO_SIDE)


def test_steering_on_toward_a_half_overlapped_follower_is_not_absolved():
    """SUMO seeds 1, 6: the ego had crossed into the next lane at a crawl; the fast follower there now
    overlapped it sideways, 0.6-1 m off its line, so it was left out as "a follower in the ego's lane", and
    the nominal steering on toward it was verified: rear-ended within 2 s of the lane change, at fault. A
    follower off the ego's line is judged per candidate (a side follower); one right behind still is not."""
    old = GatekeeperParams(follower_offset_ratio=math.inf)
    for y in (-0.6, -1.0):
        req = {"ego": ego(8.0), "road": ROAD, "obstacles": [car(-8.0, y, vx=18.0)]}
        assert check(req, 3.0, -0.06, drive_off=True, prm=old)  # the hole
        assert not check(req, 3.0, -0.06, drive_off=True)
        assert check(req, 3.0, 0.0, drive_off=True) and check(req, -6.0, 0.0, drive_off=True)
    behind = {"ego": ego(8.0), "road": ROAD, "obstacles": [car(-8.0, -0.3, vx=18.0)]}
    assert check(behind, 3.0, -0.06, drive_off=True)  # right behind: any sideways move leaves its path


def test_a_crawl_into_the_next_lane_is_not_absolved_by_standing():
    """SUMO seed 45: the ego crept at 0.3 m/s into the next lane at full lock while a car came up there at
    15 m/s. Each step's rollout stops within the step and "standing where it is now would be hit too"
    absolved it, so the crawl went on, one small verified step at a time, into the car's path (at fault).
    Standing now absolves only a stop no deeper in the set than the ego is now (``standing_no_deeper``);
    ``standing_toward_counts`` (off: it cost liveness in SUMO, see its comment) closes it too. Braking
    straight and steering back into the lane still verify."""
    old = GatekeeperParams(standing_no_deeper=False)
    toward = GatekeeperParams(standing_no_deeper=False, standing_toward_counts=True)
    for x in (-10.0, -20.0):
        req = {"ego": ego(0.3, y_m=1.2, yaw_rad=0.3, steer_rad=0.3), "road": ROAD,
               "limits": {"accel_min_mps2": -8.0}, "obstacles": [car(x, 3.5, vx=15.0)]}
        assert check(req, 3.0, 0.32, drive_off=True, prm=old)  # the hole
        for prm in (PRM, toward):
            assert not check(req, 3.0, 0.32, drive_off=True, prm=prm)
            assert check(req, -8.0, 0.0, drive_off=True, prm=prm)
            assert check(req, 0.0, -0.1, drive_off=True, prm=prm)
        assert not check(req, -8.0, 0.3, drive_off=True, prm=toward)  # braking with the wheel still toward it


def test_creeping_into_a_truck_passing_alongside_is_not_absolved_by_standing():
    """SUMO seed 91: at 0.4 m/s, the wheel at 0.2 rad turning to 0.32 toward a 10 m truck passing at
    14.5 m/s 2.45 m to the left, within the clearance. Every rollout stood within 0.2 m of where it began
    and its overlap with the truck's set was absolved ("standing where it is now would overlap too"): the
    ego accelerated on, one verified step at a time, into the truck's side (at fault). A stop deeper in
    the set than the ego is now is its own doing: not verified; braking with the wheel straight still is."""
    old = GatekeeperParams(standing_no_deeper=False)
    truck = {**car(1.25, 2.45, vx=14.5, v_sigma_mps=0.1), "length_m": 10.0, "width_m": 2.5}
    req = {"ego": ego(0.4, length_m=4.6, width_m=1.9, wheelbase_m=2.8, steer_rad=0.2), "road": ROAD,
           "limits": {"accel_min_mps2": -8.0}, "obstacles": [truck]}
    assert check(req, 3.0, 0.32, drive_off=True, prm=old)  # the hole
    assert not check(req, 3.0, 0.32, drive_off=True)
    assert check(req, -8.0, 0.0, drive_off=True)


def _least_gap_m(accel_now: float | None, speed: float = 20.0) -> float:
    """The smallest gap to a car stopped ahead at which full braking is verified (0.25 m resolution)."""
    for gap in np.arange(10.0, 60.0, 0.25):
        e = ego(speed) if accel_now is None else ego(speed, accel_mps2=accel_now)
        req = {"ego": e, "road": ROAD, "limits": {"accel_min_mps2": -8.0},
               "obstacles": [car(float(gap) + 4.5, 0.0)]}
        if check(req, -8.0, 0.0):
            return float(gap)
    raise AssertionError("never verified")


def test_braking_starts_from_the_actual_acceleration():
    """Encounters crossing #32: a cruising ego told to brake does not decelerate at its limit from the first
    instant; the actuator lag costs about speed x lag of stopping distance. With the actual acceleration
    reported (``ego.accel_mps2``) the hold reaches the candidate's through the lag: a cruising ego needs
    more room than one already braking at its limit, which needs what the check assumed before."""
    unknown, cruising, braking = _least_gap_m(None), _least_gap_m(0.0), _least_gap_m(-8.0)
    lag = PRM.lag_s
    assert cruising - unknown >= 0.5 * 20.0 * lag  # ~ speed x lag (less the hold's mean: about 1-2 m)
    assert braking == unknown
    off = GatekeeperParams(accel_from_actual=False)
    req = {"ego": ego(20.0, accel_mps2=0.0), "road": ROAD, "limits": {"accel_min_mps2": -8.0},
           "obstacles": [car(unknown + 4.5, 0.0)]}
    assert check(req, -8.0, 0.0, prm=off) and not check(req, -8.0, 0.0)


def test_passing_a_pedestrian_beats_braking_into_their_path():
    """Encounters crossing #59 (seed 1) at 0.35 s: a pedestrian 35 m ahead walks toward the ego's lane;
    full braking would arrive at their crossing point just as they do, holding speed passes before they
    reach the lane. Nothing verifies with the clearance; of the two without it, only passing touches no
    predicted motion, so that is sent (it was full braking into the pedestrian: at fault)."""
    ped = {"x_m": 82.94, "y_m": -4.34, "yaw_rad": 1.426, "length_m": 0.6, "width_m": 0.6, "vx_mps": 0.23,
           "vy_mps": 1.576, "v_sigma_mps": 0.034, "a_sigma_mps2": 0.82}
    req = {"ego": ego(22.43, x_m=47.87, steer_rad=0.0), "nominal": {"accel_mps2": 0.07, "steer_rad": 0.0},
           "obstacles": [ped], "road": {"centerline": [[0.0, 0.0], [250.0, 0.0]], "left_m": 9.19,
                                        "right_m": -2.72}, "mode": "full"}
    out = revise(req)
    assert out["accel_mps2"] == 0.07 and "touches no predicted motion" in out["reason"], out

    def contact(accel: float) -> bool:  # the true straight-line walk against the ego's open-loop motion
        for t in np.arange(0.0, 4.0, 0.01):
            speed_t = min(t, 22.43 / -accel) if accel < 0 else t
            x = 47.87 + 22.43 * speed_t + 0.5 * accel * speed_t ** 2
            px, py = 82.94 + 0.23 * t, -4.34 + 1.576 * t
            if abs(px - x) < 0.5 * (4.5 + 0.6) and abs(py) < 0.5 * (1.8 + 0.6):
                return True
        return False

    assert contact(-6.0) and not contact(0.07)


def test_passing_a_crossing_cyclist_on_its_estimated_motion_beats_braking_into_it():
    """Encounters crossing #249 (seed 1) at 0.5 s: a cyclist 36 m ahead crosses toward the ego's lane at
    3.7 m/s; nothing verifies against the motion sets, even without the clearance (their spread is wider
    than the passing margin). On the cyclist's estimated motion the nominal (easing off, held through the
    horizon) keeps the clearance while full braking would stop in its path: the nominal is sent (it was
    full braking into the cyclist: at fault)."""
    cyclist = {"x_m": 77.13, "y_m": 13.40, "yaw_rad": -1.109, "length_m": 1.8, "width_m": 0.7,
               "vx_mps": 1.651, "vy_mps": -3.319, "v_sigma_mps": 0.105, "a_sigma_mps2": 4.06}
    follower = {**car(10.28, 3.5, vx=20.29), "v_sigma_mps": 0.105, "a_sigma_mps2": 4.06}
    leader = {**car(103.11, 3.5, vx=19.56), "v_sigma_mps": 0.105, "a_sigma_mps2": 4.06}
    req = {"ego": ego(22.22, x_m=41.11, y_m=3.5, steer_rad=0.0, accel_mps2=-2.36),
           "nominal": {"accel_mps2": -0.97, "steer_rad": 0.0}, "obstacles": [cyclist, follower, leader],
           "road": {"centerline": [[0.0, 0.0], [290.0, 0.0]], "left_m": 9.47, "right_m": -2.613},
           "limits": {"accel_min_mps2": -6.0}, "mode": "full"}
    out = revise(req)
    assert out["accel_mps2"] == -0.97 and "estimated motion" in out["reason"], out

    def contact(accel: float) -> bool:  # the cyclist's straight-line ride against the ego's open-loop motion
        for t in np.arange(0.0, 5.0, 0.01):
            t_m = min(t, 22.22 / -accel)
            x = 41.11 + 22.22 * t_m + 0.5 * accel * t_m ** 2
            px, py = 77.13 + 1.651 * t, 13.40 - 3.319 * t
            if abs(px - x) < 0.5 * (4.5 + 1.8) and abs(py - 3.5) < 0.5 * (1.8 + 1.8):
                return True
        return False

    assert contact(-6.0) and not contact(-0.97)


def _crossing_32(cyclist: dict, x_m: float = 40.0) -> dict:
    """Encounters crossing #32 (seed 1): the ego at 17.87 m/s, a cyclist 27.6 m ahead and 7.9 m to the
    right crossing toward the ego's lane (3.56 m/s at 72 deg); the nominal holds the speed."""
    return {"ego": ego(17.87, x_m=x_m, y_m=3.5, steer_rad=0.0, accel_mps2=0.0),
            "nominal": {"accel_mps2": 0.0, "steer_rad": 0.0}, "obstacles": [cyclist],
            "road": {"centerline": [[0.0, 0.0], [220.0, 0.0]], "left_m": 6.14, "right_m": -2.323},
            "limits": {"accel_min_mps2": -6.0}, "mode": "full"}


def _cyclist(x_m: float, y_m: float, vx: float, vy: float, v_sigma: float) -> dict:
    return {"x_m": x_m, "y_m": y_m, "yaw_rad": 1.265, "length_m": 1.8, "width_m": 0.7, "vx_mps": vx,
            "vy_mps": vy, "v_sigma_mps": v_sigma, "a_sigma_mps2": 4.0}


def test_a_new_track_without_a_velocity_gets_the_nominal_for_its_first_frame_not_full_braking():
    """Crossing #32 at t = 0: the cyclist's track is one frame old, its velocity unknown (the tracker's
    prior sigma, 20 m/s), so its motion sets cover everything and nothing verifies. Full braking on that
    guess lost the pass in front of it (one frame of -6 m/s^2 through the lag; the ego then stopped in
    its path, at fault). Standing where it is seen, it leaves the nominal verified: the nominal is sent for
    this frame."""
    new = _cyclist(67.584, -4.359, 0.0, 0.0, 20.0)
    out = revise(_crossing_32(new))
    assert out["accel_mps2"] == 0.0 and "no velocity measured yet" in out["reason"], out
    # A new track that blocks the nominal even standing still gets the braking: a car first seen standing
    # 20 m ahead in the ego's lane.
    blocking = {**car(60.0, 3.5), "v_sigma_mps": 20.0, "a_sigma_mps2": 4.0}
    out = revise({**_crossing_32(new), "obstacles": [blocking]})
    assert out["accel_mps2"] == -6.0 and "no velocity measured yet" not in out["reason"], out
    # One frame later the velocity is measured: the rule has nothing to say.
    known = _cyclist(67.637, -4.189, 1.072, 3.389, 0.105)
    out = revise(_crossing_32(known, x_m=40.894))
    assert "no velocity measured yet" not in out["reason"], out


def test_passing_that_touches_no_estimated_motion_beats_braking_that_does_without_the_clearance():
    """Crossing #32 at 0.05 s (the velocity now measured): holding the speed passes the cyclist by
    centimetres and no option short of more throttle than the nominal passes by more; full braking stops
    in its path. Neither keeps the clearance, nothing verifies: the one touching nobody's estimated
    motion is sent (with the clearance demanded of passing too, the ego braked into the cyclist, at fault,
    where without revision it had not touched it). The whole encounter, in the world:
    tests/test_encounters.py."""
    req = _crossing_32(_cyclist(67.637, -4.189, 1.072, 3.389, 0.105), x_m=40.894)
    out = revise(req)
    assert out["accel_mps2"] == 0.0 and "estimated motion" in out["reason"], out


def test_braking_keeps_the_nominal_wheel_on_a_road_that_is_not_the_egos_lane():
    """At an intersection the road lookup (by position) can hand the ego a connector it is not taking
    (recorded Peachtree traffic: a right-turn connector 31-44 deg off an ego going straight; the braking
    wheel "following the road" was full lock to the right, 1.4 m off the drivable area). A road more than
    ``aligned_rad`` off the ego's heading is not its lane: braking keeps the nominal's wheel. On a road it
    is aligned with, the braking wheel still follows the road."""
    blocked = [car(9.0, 0.0)]  # a stopped car 9 m ahead of an ego at 10 m/s: nothing verifies
    heading = math.radians(-35.0)  # a connector turning away to the right
    connector = {"centerline": [[-20.0 * math.cos(heading), -20.0 * math.sin(heading)],
                                [20.0 * math.cos(heading), 20.0 * math.sin(heading)]],
                 "left_m": 3.0, "right_m": -3.0}
    base = {"ego": ego(10.0), "obstacles": blocked, "nominal": {"accel_mps2": 0.0, "steer_rad": 0.05},
            "limits": {"accel_min_mps2": -6.0}, "mode": "full"}
    out = revise({**base, "road": connector})
    assert out["accel_mps2"] == -6.0 and out["steer_rad"] == pytest.approx(0.05), out
    # The same connector turned only 10 deg: the ego's lane, its wheel follows it (turning right).
    heading = math.radians(-10.0)
    aligned = {**connector, "centerline": [[-20.0 * math.cos(heading), -20.0 * math.sin(heading)],
                                           [20.0 * math.cos(heading), 20.0 * math.sin(heading)]]}
    out = revise({**base, "road": aligned})
    assert out["accel_mps2"] == -6.0 and out["steer_rad"] < -0.1, out



def test_a_follower_in_the_lane_is_judged_across_the_road_and_straightening_is_no_move_toward_it():
    """Encounters crossing #1253: the ego had swerved right, its heading 0.17-0.23 rad off its lane, a car
    following 20 m behind in that lane (braking gently). Across the ego's own heading that car sat metres to
    the ego's right; and braking with the wheel that turns the ego back along the road counted as turning
    toward it. Braking in lane was refused (before: every wheel in scene B, the straightening one in scene
    A) and the ego went on into a pedestrian. The responsibility rule now reads offsets across the road,
    and the straightening wheel is no move toward the follower; a wheel beyond it still is."""
    follower = car(-20.0, 0.0, vx=17.9, ax_mps2=-2.7, v_sigma_mps=0.03, a_sigma_mps2=0.8)
    for yaw, y, wheel in ((-0.234, -1.24, -0.029), (-0.173, -0.46, -0.076)):  # scenes A, B (t 0.55, 0.35 s)
        req = {"ego": ego(18.7, y_m=y, yaw_rad=yaw, steer_rad=wheel), "road": ROAD, "obstacles": [follower]}
        for straightening_or_less in (-yaw, 0.0, wheel):
            assert check(req, -6.0, straightening_or_less, drive_off=True), (yaw, straightening_or_less)
        assert not check(req, -6.0, -yaw + 0.1, drive_off=True)  # beyond it: turning in front of the car


def test_the_horizon_runs_standing_time_past_an_oncoming_cars_arrival():
    """With oncoming traffic the check runs until ``standing_s`` after the farthest oncoming car could have
    reached the ego (capped): its motion set keeps widening after its front has passed, and a horizon that
    ended at the arrival moved earlier step by step as the ego closed in, so a conflict just beyond it
    surfaced only once the ego stood in the oncoming lane (encounters oncoming_escape #77)."""
    inp = parse_request({"ego": ego(12.0), "road": ROAD, "nominal": {"accel_mps2": 0.0, "steer_rad": 0.0},
                         "obstacles": [car(120.0, 3.5, vx=-20.0, yaw=math.pi)]})
    a_min = inp.limits.accel_min_mps2
    alone = horizon_steps(12.0, a_min, PRM) * PRM.dt_s
    steps = horizon_steps(12.0, a_min, PRM, inp.ego, inp.obstacles, inp.road.path)
    arrival_s = math.hypot(120.0, 3.5) / 20.0
    assert steps * PRM.dt_s >= arrival_s + PRM.standing_s > alone
    assert steps * PRM.dt_s <= arrival_s + PRM.standing_s + PRM.dt_s
    far = parse_request({"ego": ego(12.0), "road": ROAD, "nominal": {"accel_mps2": 0.0, "steer_rad": 0.0},
                         "obstacles": [car(400.0, 3.5, vx=-20.0, yaw=math.pi)]})
    assert horizon_steps(12.0, a_min, PRM, far.ego, far.obstacles, far.road.path) * PRM.dt_s \
        == pytest.approx(PRM.max_horizon_s)


def test_the_drive_through_follows_the_road_and_does_not_arc_round_a_stopped_car():
    """The drive-through (the nominal's acceleration kept through the horizon, no braking) follows the
    road after the hold, as the backup does. Its wheel held for the whole horizon was one arc: a slight
    left wheel "passed" a stopped car 30 m ahead in the ego's lane by curving round it into the next
    lane, and that was sent instead of braking (encounters oncoming_escape #1202, on a curve)."""
    from revision_worker import core

    for tan_steer in (0.0, 0.02, 0.03):
        inp = parse_request({"ego": ego(15.0), "road": ROAD, "obstacles": [car(30.0, 0.0)],
                             "nominal": {"accel_mps2": -3.5, "steer_rad": math.atan(tan_steer)}})
        gate = core._Gate(inp, core.road_terms_of(inp))
        assert gate.ok(-6.0, 0.0)  # braking stops short of it
        assert not gate.ok_through(-3.5, tan_steer)  # -3.5 m/s^2 kept does not
        assert not gate.ok_through(-3.5, tan_steer, contact_only=True)


def test_a_car_following_in_the_egos_own_lane_is_a_follower_however_far_off_its_line():
    """SUMO seed 99: a lane change stopped half done left the ego 1.1 m right of its lane's centre, a car
    following in that lane behind it. Read by offset alone that car was a side follower, and the way back
    to the lane's centre a move toward it, as if cutting in front of it: not verified. With the road's lane
    lines it is the follower in the ego's own lane, and going back is no cut-in. A car in the next lane
    behind is still one the ego must not move toward."""
    lanes = {**ROAD, "lane_lines_m": [1.75]}
    same = {"ego": ego(10.0, y_m=-1.1), "road": lanes, "obstacles": [car(-9.0, 0.0, vx=14.0)]}
    assert not check({**same, "road": ROAD}, 0.0, 0.1, drive_off=True)  # offsets alone: a cut-in
    assert check(same, 0.0, 0.1, drive_off=True)
    other = {"ego": ego(10.0, y_m=1.0), "road": lanes, "obstacles": [car(-9.0, 3.5, vx=14.0)]}
    assert not check(other, 0.0, 0.1, drive_off=True)  # toward a follower in the next lane


@settings(max_examples=60, deadline=None)
@given(d0=st.floats(0.9, 1.6), speed=st.floats(6.0, 25.0), target=st.sampled_from([0.0, 3.5]))
def test_the_backup_returns_a_straddling_ego_to_its_lane_centre(d0, speed, target):
    """With a return offset (``core.backup_return_d_m``) the backup brakes toward that lane's centre: it
    ends no farther from the centre than it started, and nearer than the backup kept at its offset, which
    ends where it started (both braking to a stop on a straight road)."""
    e = np.array([0.0, d0, 0.0, speed, 4.5, 1.8, 2.7])
    path = ReferencePath(np.array(STRAIGHT))
    steps = horizon_steps(speed, -6.0, PRM)
    a, t = np.array([-6.0]), np.array([0.0])
    back = ego_rollout(e, a, t, -6.0, path, PRM, steps, 0.5, target)
    kept = ego_rollout(e, a, t, -6.0, path, PRM, steps, 0.5)
    end_back, end_kept = d0 + back.lateral_m[0, -1], d0 + kept.lateral_m[0, -1]
    assert abs(end_kept - d0) < 1e-6
    assert abs(end_back - target) < abs(d0 - target) - 0.05
    assert np.all(back.speed_mps[0, -5:] == 0.0)  # it still stops


def _least_verified_gap_m(obstacle_motion: dict) -> float:
    """The nearest stopped car ahead (m, centre) behind which full braking from 15 m/s verifies."""
    for x in np.arange(15.0, 60.0, 0.25):
        if check({"ego": ego(15.0), "obstacles": [car(float(x), 0.0, **obstacle_motion)], "road": ROAD},
                 -6.0, 0.0):
            return float(x)
    return math.inf


@settings(max_examples=30, deadline=None)
@given(st.floats(0.0, 2.0 * math.pi), st.floats(0.0, 0.95), st.sampled_from([0.1, 0.3, 0.6]))
def test_a_standing_cars_velocity_noise_does_not_point_its_set_at_the_ego(angle, share, v_sigma):
    """A stopped car seen by a noisy camera: its tracked velocity is noise, ``share`` of 2 sigma in any
    direction ``angle``. Braking in lane behind it needs no more room than behind the same car tracked
    exactly: its set is not pointed backwards at the ego (or sideways) by the noise's direction. (With the
    direction read from the noise, a backwards estimate needed ~2 m more at 0.3 m/s sigma; in the
    encounters with a noisy detector the ego then escaped sideways off the road.)"""
    exact = _least_verified_gap_m({"v_sigma_mps": v_sigma, "a_sigma_mps2": 1.0, "ax_mps2": 0.0,
                                   "ay_mps2": 0.0})
    v = share * 2.0 * v_sigma
    noisy = _least_verified_gap_m({"vx_mps": v * math.cos(angle), "vy_mps": v * math.sin(angle),
                                   "v_sigma_mps": v_sigma, "a_sigma_mps2": 1.0, "ax_mps2": 0.0,
                                   "ay_mps2": 0.0})
    assert noisy <= exact + 0.25


def test_a_car_really_backing_toward_the_ego_still_counts():
    """Beyond its noise a velocity is a motion: a car reversing at 1.5 m/s (sigma 0.3) toward the ego needs
    more room behind it than a standing one."""
    motion = {"v_sigma_mps": 0.3, "a_sigma_mps2": 1.0, "ax_mps2": 0.0, "ay_mps2": 0.0}
    assert _least_verified_gap_m({**motion, "vx_mps": -1.5}) > _least_verified_gap_m(motion) + 2.0
