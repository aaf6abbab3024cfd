"""Closed loops on the one world loop (:func:`hub.world.run_world`): the nominal planner alone collides,
with the fleet's worker revising it does not.

The ego runs the lane follower of ``vehicle_agents.planners`` (IDM blind to cut-ins + pure pursuit) and
moves by ``vehicle_agents.dynamics``; each scripted obstacle is a constant-acceleration, constant-yaw-rate
point with a car's rectangle. Between them: the fleet's perception (noise-free boxes), fusion and worker
cycle (ego exclusion, obstacle selection, the road window of ``RoadWindows``, stale rules, fallback).
Contacts are checked on the true rectangles every step.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import pytest

from hub.world import Body, Contact, Perception, StepRecord, run_world, single_road_map
from revision_worker.requests import RoadWindows
from revisor.geometry import box_corners
from revisor.reference_path import ReferencePath
from vehicle_agents.dynamics import VehicleParams, VehicleState
from vehicle_agents.planners import IdmParams, LaneFollower, Neighbour

DT_S = 0.05
EGO = VehicleParams()


@dataclass
class Scripted:
    """An obstacle following a speed/lateral-offset script along a path (another lane or a cut-in)."""

    path: ReferencePath
    s_m: float
    speed_mps: float
    d_of_t: Callable[[float], float]
    accel_of_t: Callable[[float], float]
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


class ScriptWorld:
    """A :class:`hub.world.World`: one ego with a lane follower among scripted obstacles on one road.

    ``planner_sees``: whether the planner gets the obstacles as neighbours. The run ends at the first
    contact; a road departure is measured over the whole run (in every mode alike: an obstacles-only run
    stopped at the edge would compare its offset at the edge with the full run's whole run)."""

    def __init__(self, lane: ReferencePath, road: Mapping, obstacles: list[Scripted], ego: VehicleState,
                 planner: LaneFollower, *, planner_sees: bool = True) -> None:
        self.dt_s = DT_S
        self.path = ReferencePath(road["centerline"])
        self.left_m, self.right_m = road["left_m"], road["right_m"]
        self.roads = RoadWindows(single_road_map("road", self.path, self.left_m, self.right_m, EGO))
        self.obstacles, self.ego, self.planner = obstacles, ego, planner
        self.planner_sees = planner_sees
        self.collision: Contact | None = None

    def egos(self):
        return {"ego": EGO}

    def ego_state(self, vid):
        return self.ego

    def ego_extras(self, vid):
        return ()

    def bodies(self, t):
        e = self.ego
        out = [Body("ego", e.x_m, e.y_m, e.yaw_rad, e.speed_mps, EGO.length_m, EGO.width_m)]
        for i, o in enumerate(self.obstacles):
            x, y, yaw = o.pose(t)
            out.append(Body(f"o{i}", x, y, yaw, o.speed_mps, o.length_m, o.width_m))
        return out

    def on_contacts(self, contacts, t):
        if contacts and self.collision is None:
            self.collision = contacts[0]
        return bool(contacts)

    def finished(self, t):
        return False

    def nominal(self, vid, t, bodies):
        seen = [Neighbour(b.x_m, b.y_m, b.yaw_rad, b.speed_mps, b.length_m, b.width_m)
                for b in bodies if b.id != "ego"] if self.planner_sees else []
        return self.planner.command(self.ego, EGO, seen)

    def advance(self, ego_states, t):
        self.ego = ego_states["ego"]
        for o in self.obstacles:
            o.advance(t)

    def departure_m(self, vid):
        e = self.ego
        d = [self.path.project(x, y).d_m for x, y in box_corners(e.x_m, e.y_m, EGO.length_m, EGO.width_m,
                                                                 e.yaw_rad)]
        return max(max(d) - self.left_m, self.right_m - min(d), 0.0)


def simulate(mode, lane, road, obstacles, ego_speed_mps, ego_desired_mps, T_s, params=None):
    # An ACC-like backbone that never brakes harder than 3 m/s^2 and ignores cut-ins until they are in lane.
    planner = LaneFollower(lane=lane, idm=IdmParams(desired_speed_mps=ego_desired_mps, time_headway_s=0.8,
                                                    min_gap_m=1.0, max_decel_mps2=3.0))
    x, y, yaw = lane.pose_at(0.0)
    world = ScriptWorld(lane, road, obstacles, VehicleState(x, y, yaw, ego_speed_mps), planner)
    out = {"max_offset": 0.0, "min_h": math.inf, "departure": 0.0}

    def observe(rec: StepRecord) -> None:
        out["max_offset"] = max(out["max_offset"], abs(world.path.project(rec.state.x_m, rec.state.y_m).d_m))
        out["departure"] = max(out["departure"], rec.departure_m)
        if rec.body is not None and rec.body.get("min_h") is not None:
            out["min_h"] = min(out["min_h"], rec.body["min_h"])

    res = run_world(world, mode=mode, perception=Perception(), duration_s=T_s, observer=observe,
                    params=params)
    assert res.failures == [], res.failures
    return {"collision": world.collision is not None, "road_departure": out["departure"] > 1e-6,
            "t": res.simulated_s, "max_offset": out["max_offset"], "min_h": out["min_h"]}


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
    """A cut-in from the right: the paper's plain CBF-QP with obstacle rows only escapes sideways past
    the road edge, "full" avoids the collision too and stays inside the drivable area (eq. (road cons)).
    With the gatekeeper, obstacle rows only also stay inside (braking in lane is verified)."""
    obstacles_only = simulate("obstacles", *make(), ego_speed_mps=15.0, ego_desired_mps=15.0, T_s=8.0,
                              params={"gatekeeper": False})
    gated = simulate("obstacles", *make(), ego_speed_mps=15.0, ego_desired_mps=15.0, T_s=8.0)
    assert not gated["collision"] and not gated["road_departure"]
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
    # 3 m right of the centre: beyond the right edge; the planner is blind to the passing car.
    world = ScriptWorld(lane, road, [passing], VehicleState(0.0, -3.0, 0.0, 0.0), planner, planner_sees=False)
    statuses = set()

    def observe(rec: StepRecord) -> None:
        if rec.body is not None:
            statuses.add(rec.body["status"])

    res = run_world(world, mode="full", perception=Perception(), duration_s=15.0, observer=observe)
    ego = world.ego
    assert res.failures == [] and world.collision is None
    assert "fallback" in statuses  # it did start outside the road's safe set
    assert ego.speed_mps > 1.0 and ego.x_m > 10.0
    assert world.departure_m("ego") == 0.0  # all four corners back inside [-1.75, 1.75]
