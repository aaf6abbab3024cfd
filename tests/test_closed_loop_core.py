"""Closed loops in-process (no network): the nominal planner alone collides, with revision it does not.

The ego runs the lane follower of ``vehicle_agents.planners`` (IDM blind to cut-ins + pure pursuit) and
moves by ``vehicle_agents.dynamics``; each scripted obstacle is a constant-acceleration, constant-yaw-rate
point with a car's rectangle. Collisions are checked with shapely on the true rectangles every step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from shapely.geometry import Polygon

from revision_worker import revise
from revisor.geometry import box_corners
from revisor.reference_path import ReferencePath
from vehicle_agents.dynamics import VehicleParams, VehicleState, step
from vehicle_agents.planners import IdmParams, LaneFollower, Neighbour

DT_S = 0.05
EGO = VehicleParams()


@dataclass
class Scripted:
    """An obstacle following a speed/lateral-offset script along a path (another lane or a cut-in)."""

    path: ReferencePath
    s_m: float
    speed_mps: float
    d_of_t: callable
    accel_of_t: callable
    length_m: float = 4.5
    width_m: float = 1.8

    def pose(self, t):
        x, y, heading = self.path.pose_at(self.s_m, self.d_of_t(t))
        eps = 1e-3
        d_rate = (self.d_of_t(t + eps) - self.d_of_t(t - eps)) / (2 * eps)
        yaw = heading + math.atan2(d_rate, max(self.speed_mps, 0.1))
        return x, y, yaw

    def advance(self, t):
        self.speed_mps = max(0.0, self.speed_mps + self.accel_of_t(t) * DT_S)
        self.s_m += self.speed_mps * DT_S


def simulate(mode, lane, road, obstacles, ego_speed_mps, ego_desired_mps, T_s):
    # An ACC-like backbone that never brakes harder than 3 m/s^2 and ignores cut-ins until they are in lane.
    planner = LaneFollower(lane=lane, idm=IdmParams(desired_speed_mps=ego_desired_mps, time_headway_s=0.8,
                                                    min_gap_m=1.0, max_decel_mps2=3.0))
    x, y, yaw = lane.pose_at(0.0)
    ego = VehicleState(x, y, yaw, ego_speed_mps)
    max_offset, min_h, t = 0.0, math.inf, 0.0
    road_path = ReferencePath(road["centerline"])
    while t < T_s:
        poses = [o.pose(t) for o in obstacles]
        rows = []
        for o, (ox, oy, oyaw) in zip(obstacles, poses, strict=True):
            rows.append({"x_m": ox, "y_m": oy, "yaw_rad": oyaw, "length_m": o.length_m, "width_m": o.width_m,
                         "vx_mps": o.speed_mps * math.cos(oyaw), "vy_mps": o.speed_mps * math.sin(oyaw)})
        neighbours = [Neighbour(r["x_m"], r["y_m"], r["yaw_rad"], o.speed_mps, o.length_m, o.width_m)
                      for r, o in zip(rows, obstacles, strict=True)]
        accel, steer = planner.command(ego, EGO, neighbours)
        ego_msg = {"x_m": ego.x_m, "y_m": ego.y_m, "yaw_rad": ego.yaw_rad, "speed_mps": ego.speed_mps,
                   "length_m": EGO.length_m, "width_m": EGO.width_m, "wheelbase_m": EGO.wheelbase_m}
        out = revise({"ego": ego_msg,
                      "nominal": {"accel_mps2": accel, "steer_rad": steer}, "obstacles": rows, "road": road,
                      "mode": mode})
        if out["min_h"] is not None:
            min_h = min(min_h, out["min_h"])
        ego = step(ego, EGO, out["accel_mps2"], out["steer_rad"], DT_S)
        for o in obstacles:
            o.advance(t)
        t += DT_S
        me = Polygon(box_corners(ego.x_m, ego.y_m, EGO.length_m, EGO.width_m, ego.yaw_rad))
        for o in obstacles:
            ox, oy, oyaw = o.pose(t)
            if me.intersects(Polygon(box_corners(ox, oy, o.length_m, o.width_m, oyaw))):
                return {"collision": True, "t": t, "max_offset": max_offset, "min_h": min_h}
        pr = road_path.project(ego.x_m, ego.y_m)
        corners = [road_path.project(cx, cy).d_m for cx, cy in box_corners(ego.x_m, ego.y_m, EGO.length_m,
                                                                           EGO.width_m, ego.yaw_rad)]
        max_offset = max(max_offset, abs(pr.d_m))
        if max(corners) > road["left_m"] + 1e-6 or min(corners) < road["right_m"] - 1e-6:
            road_departure = True
            return {"collision": False, "road_departure": road_departure, "t": t, "max_offset": max_offset,
                    "min_h": min_h}
    return {"collision": False, "road_departure": False, "max_offset": max_offset, "min_h": min_h}


def straight(length_m=600.0):
    return ReferencePath(np.c_[np.linspace(0, length_m, 601), np.zeros(601)])


def leader_brakes():
    lane = straight()
    leader = Scripted(lane, s_m=25.0, speed_mps=15.0, d_of_t=lambda t: 0.0,
                      accel_of_t=lambda t: -8.0 if t > 2.0 else 0.0)
    road = {"centerline": lane.points_m.tolist(), "left_m": 1.75, "right_m": -1.75}
    return lane, road, [leader]


def cut_in_from_right():
    lane = straight()
    # Starts in the right lane 3.5 m over, slightly ahead and slower, then cuts in over 1.5 s.
    cutter = Scripted(lane, s_m=20.0, speed_mps=11.0,
                      d_of_t=lambda t: -3.5 + 3.5 * min(max((t - 1.0) / 1.5, 0.0), 1.0),
                      accel_of_t=lambda t: -3.0 if t > 1.0 else 0.0)
    road = {"centerline": lane.points_m.tolist(), "left_m": 5.25, "right_m": -5.25}
    return lane, road, [cutter]


def stopped_on_curve():
    radius = 60.0
    th = np.linspace(0, math.pi, 800)
    lane = ReferencePath(np.c_[radius * np.sin(th), radius - radius * np.cos(th)])
    stopped = Scripted(lane, s_m=42.0, speed_mps=0.0, d_of_t=lambda t: 0.0, accel_of_t=lambda t: 0.0)
    road = {"centerline": lane.points_m.tolist(), "left_m": 1.75, "right_m": -1.75}
    return lane, road, [stopped]


@pytest.mark.parametrize("make", [leader_brakes, cut_in_from_right, stopped_on_curve])
def test_nominal_collides_revision_does_not(make):
    res_off = simulate("off", *make(), ego_speed_mps=15.0, ego_desired_mps=15.0, T_s=8.0)
    assert res_off["collision"], "the scenario must be dangerous for the nominal planner alone"
    res_full = simulate("full", *make(), ego_speed_mps=15.0, ego_desired_mps=15.0, T_s=8.0)
    assert not res_full["collision"]
    assert not res_full["road_departure"]


def _cut_in_edge_left():
    """The same cut-in with the road's left edge close: the escape room is one metre and a bit."""
    lane, road, obs = cut_in_from_right()
    return lane, {**road, "left_m": 2.6, "right_m": -5.25}, obs


@pytest.mark.parametrize("make", [cut_in_from_right, _cut_in_edge_left])
def test_road_rows_keep_the_ego_inside_the_road(make):
    """A cut-in from the right: "obstacles" escapes sideways past the road edge, "full" avoids the
    collision too and stays inside the drivable area (eq. (road cons))."""
    obstacles_only = simulate("obstacles", *make(), ego_speed_mps=15.0, ego_desired_mps=15.0, T_s=8.0)
    full = simulate("full", *make(), ego_speed_mps=15.0, ego_desired_mps=15.0, T_s=8.0)
    assert not obstacles_only["collision"] and not full["collision"]
    assert obstacles_only["road_departure"]
    assert not full["road_departure"]
    assert full["max_offset"] <= obstacles_only["max_offset"] + 1e-9


def test_stopped_off_the_road_drives_back_instead_of_standing_still():
    """Regression (SUMO experiment): an ego at standstill beyond the road edge, with traffic passing on
    the road, once got "full braking" forever (the violated road row is infeasible at v = 0, where the
    wheel has no authority). The softened road rows must let it drive back onto the road."""
    lane = straight()
    road = {"centerline": lane.points_m.tolist(), "left_m": 1.75, "right_m": -1.75}
    passing = Scripted(lane, s_m=-20.0, speed_mps=8.0, d_of_t=lambda t: 3.5, accel_of_t=lambda t: 0.0)
    planner = LaneFollower(lane=lane, idm=IdmParams(desired_speed_mps=5.0))
    ego = VehicleState(0.0, -3.0, 0.0, 0.0)  # 3 m right of the centre: beyond the right edge
    path = ReferencePath(road["centerline"])
    statuses, t = set(), 0.0
    while t < 15.0:
        ox, oy, oyaw = passing.pose(t)
        obstacle = {"x_m": ox, "y_m": oy, "yaw_rad": oyaw, "length_m": 4.5, "width_m": 1.8,
                    "vx_mps": passing.speed_mps, "vy_mps": 0.0}
        accel, steer = planner.command(ego, EGO, [])
        pose = {"x_m": ego.x_m, "y_m": ego.y_m, "yaw_rad": ego.yaw_rad, "speed_mps": ego.speed_mps}
        out = revise({"ego": {**pose, "length_m": 4.5, "width_m": 1.8, "wheelbase_m": 2.7},
                      "nominal": {"accel_mps2": accel, "steer_rad": steer}, "obstacles": [obstacle],
                      "road": road, "mode": "full"})
        statuses.add(out["status"])
        ego = step(ego, EGO, out["accel_mps2"], out["steer_rad"], DT_S)
        passing.advance(t)
        t += DT_S
    corners = [path.project(x, y).d_m for x, y in box_corners(ego.x_m, ego.y_m, 4.5, 1.8, ego.yaw_rad)]
    assert "fallback" in statuses  # it did start outside the road's safe set
    assert ego.speed_mps > 1.0 and ego.x_m > 10.0
    assert min(corners) >= -1.75 - 1e-6 and max(corners) <= 1.75 + 1e-6
