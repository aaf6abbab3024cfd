"""A vehicle with a load (``sandbox_fleet``'s b2: 7.5 cm sticking out ahead) does not take the box the
cameras' grid makes of its own load for a leader: it drives at its desired speed (it stood still, its
planner braking at -3 m/s^2 for an "obstacle" 0.26 m ahead)."""

from __future__ import annotations

import math

import numpy as np

from revisor.fleet_scenarios import load_scenario
from vehicle_agents.agent import VehicleAgent
from vehicle_agents.planners import Neighbour


def _b2() -> VehicleAgent:
    sc = load_scenario("sandbox_fleet")
    return VehicleAgent(sc.vehicle("b2"), sc.road_map, 0.0)


def _ahead(a: VehicleAgent, lon_m: float) -> tuple[float, float]:
    c, s = math.cos(a.state.yaw_rad), math.sin(a.state.yaw_rad)
    return a.state.x_m + lon_m * c, a.state.y_m + lon_m * s


def test_the_own_load_is_recognised_and_a_real_leader_is_not() -> None:
    a = _b2()
    load_x, load_y = _ahead(a, 0.2625)  # the load's centre (0.225 .. 0.30 m ahead of the body centre)
    lead_x, lead_y = _ahead(a, 0.80)  # a car 0.8 m ahead
    body_x, body_y = _ahead(a, 0.0)
    own = a.own_rows(np.array([load_x, lead_x, body_x]), np.array([load_y, lead_y, body_y]))
    assert own.tolist() == [True, False, True]


def test_with_its_load_filtered_out_b2_drives_and_would_brake_for_it_otherwise() -> None:
    a = _b2()
    load = Neighbour(*_ahead(a, 0.2625), a.state.yaw_rad, 0.0, 0.075, 0.18)
    blind = a.nominal(0.1, [load])  # what the planner did with its own load among the neighbours
    a2 = _b2()
    clear = a2.nominal(0.1, [])
    assert blind[0] <= -1.0 < 0.0 < clear[0], (blind, clear)
