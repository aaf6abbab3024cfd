"""A vehicle process steps, plans and describes all its vehicles in one vectorised pass
(:mod:`vehicle_agents.group`); every result must equal, bit for bit, what the agents compute one by one:
the projection on a path, the physics step, each vehicle's command and watchdog, the planners' nominals
(lane followers with and without leaders, disturbances, the other planner kinds), which scene rows are
the process's own vehicles, and the state messages. Pure: no network."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from revisor import contract
from revisor.fleet_scenarios import load_scenario
from revisor.maps import list_maps, load_map
from revisor.messages import Revised
from revisor.vehicle import VehicleParams
from vehicle_agents.agent import VehicleAgent
from vehicle_agents.dynamics import ParamsArrays, VehicleState, step, step_many
from vehicle_agents.group import AgentGroup, PlanError
from vehicle_agents.planners import Neighbour
from vehicle_agents.process import FleetProcess


def _same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


@pytest.mark.parametrize("name", list_maps())
def test_project_many_equals_project_on_every_lane(name: str) -> None:
    rng = np.random.default_rng(7)
    for lane in load_map(name).lanes.values():
        path = lane.path
        pts = path.points_m
        lo, hi = pts.min(axis=0) - 40.0, pts.max(axis=0) + 40.0
        xy = np.vstack([rng.uniform(lo, hi, (1500, 2)),  # on, near and far from the road
                        pts + rng.normal(0.0, 0.7, pts.shape), pts,  # on the vertices, exactly
                        [[1e7, -1e7], [pts[0, 0] - 500.0, pts[0, 1]], [pts[-1, 0] + 500.0, pts[-1, 1]]]])
        s, d, heading, kappa, seg = path.project_many(xy[:, 0], xy[:, 1])
        for k, (x, y) in enumerate(xy.tolist()):
            ref = path.project(x, y)
            assert (s[k], d[k], heading[k], kappa[k], seg[k]) == tuple(ref), (name, x, y)
    with pytest.raises(ValueError):
        path.project_many(np.array([0.0, np.nan]), np.array([0.0, 1.0]))
    assert all(len(v) == 0 for v in path.project_many(np.zeros(0), np.zeros(0)))


def test_step_many_equals_step_on_random_states() -> None:
    rng = np.random.default_rng(3)
    n = 4000
    kinds = [VehicleParams(), VehicleParams().scaled(0.1), VehicleParams(actuator_tau_s=0.0),
             VehicleParams(actuator_tau_s=0.3, speed_max_mps=5.0)]
    params = [kinds[i] for i in rng.integers(0, len(kinds), n)]
    speed = np.where(rng.random(n) < 0.3, rng.uniform(0.0, 0.05, n), rng.uniform(0.0, 45.0, n))
    speed[rng.random(n) < 0.1] = 0.0
    states = np.column_stack([rng.uniform(-1e3, 1e3, n), rng.uniform(-1e3, 1e3, n), rng.uniform(-7, 7, n),
                              speed, rng.uniform(-9, 4, n), rng.uniform(-0.6, 0.6, n)])
    accel, steer = rng.uniform(-12, 6, n), rng.uniform(-1, 1, n)
    accel[::97], steer[::89], accel[::83] = np.nan, np.inf, -np.inf  # never reach the wheels
    for dt_s in (0.02, 0.05, 1e-4, 0.3):
        out = step_many(states, ParamsArrays.of(params), accel, steer, dt_s)
        for i in range(n):
            ref = step(VehicleState(*states[i].tolist()), params[i], float(accel[i]), float(steer[i]), dt_s)
            assert out[i].tolist() == [ref.x_m, ref.y_m, ref.yaw_rad, ref.speed_mps, ref.accel_mps2,
                                       ref.steer_rad], (dt_s, i)


def _twins(scenario_name: str, n: int | None, seed: int) -> tuple[list[VehicleAgent], list[VehicleAgent]]:
    """Two identical sets of agents of a scenario, states shuffled about their start (same in both)."""
    sc = load_scenario(scenario_name, n)
    rng = np.random.default_rng(seed)
    one = [VehicleAgent(v, sc.road_map, 0.0) for v in sc.vehicles]
    for a in one:
        s = a.state
        a.state = VehicleState(s.x_m + rng.normal(0, 0.3), s.y_m + rng.normal(0, 0.3),
                               s.yaw_rad + rng.normal(0, 0.05), max(0.0, s.speed_mps + rng.normal(0, 2.0)),
                               rng.normal(0, 1.0), rng.normal(0, 0.05))
    return one, copy.deepcopy(one)


def _revised(a: VehicleAgent, rng: np.random.Generator, now_ns: int) -> Revised:
    return Revised(id=a.id, accel_mps2=float(rng.uniform(-4, 2)), steer_rad=float(rng.uniform(-0.3, 0.3)),
                   status="fallback", stamp_ns=now_ns, worker="w")


@pytest.mark.parametrize("scenario", ["bench_long", "sandbox_fleet", "full_size_fleet"])
def test_the_group_steps_every_vehicle_as_it_steps_itself(scenario: str) -> None:
    group_agents, alone = _twins(scenario, 60 if scenario == "bench_long" else None, 1)
    group = AgentGroup(group_agents)
    rng = np.random.default_rng(5)
    now = 100.0
    for tick in range(120):
        now += 0.02
        # Some vehicles get a command now and then, others never: the watchdog fires and clears.
        for k, (a, b) in enumerate(zip(group_agents, alone, strict=True)):
            if rng.random() < 0.3 and (k % 3 or tick < 40):
                cmd = _revised(a, rng, int(now * 1e9))
                assert a.on_revised(cmd, now, int(now * 1e9)) == b.on_revised(cmd, now, int(now * 1e9))
        dt = 0.0 if tick % 17 == 0 else float(rng.uniform(0.005, 0.06))
        paused = tick % 29 == 5
        group.step(now, dt, paused)
        for b in alone:
            b.step(now, dt, paused)
        for a, b in zip(group_agents, alone, strict=True):
            assert a.state == b.state and a.watchdog == b.watchdog and a.applied == b.applied, (tick, a.id)
            assert a.watchdog_deadline_s() == b.watchdog_deadline_s()
    assert any(a.watchdog for a in group_agents) and not all(a.watchdog for a in group_agents)


def _candidates(agents: list[VehicleAgent], scene: np.ndarray) -> np.ndarray:
    """``FleetProcess._candidates``' rows, built from the agents one by one (the reference)."""
    own = np.array([[a.state.x_m, a.state.y_m, a.params.length_m, a.params.width_m, a.state.yaw_rad,
                     a.state.speed_mps, i] for i, a in enumerate(agents)]).reshape(-1, 7)
    if not len(scene):
        return own
    return np.vstack([own, np.column_stack([scene[:, :5], np.hypot(scene[:, 5], scene[:, 6]),
                                            np.full(len(scene), -1.0)])])


@pytest.mark.parametrize(("scenario", "n"), [("bench_long", 200), ("bench_long", 12), ("sandbox_fleet", None),
                                             ("full_size_fleet", None)])
def test_the_groups_nominals_equal_each_vehicles_own(scenario: str, n: int | None) -> None:
    group_agents, alone = _twins(scenario, n, 2)
    mine = slice(0, min(50, len(group_agents)))
    group = AgentGroup(group_agents[mine])
    rng = np.random.default_rng(9)
    others = alone[mine.stop:]
    for cycle in range(12):
        now = 10.0 + 0.05 * cycle + (30.0 if cycle > 6 else 0.0)  # (the scripted disturbances start)
        if cycle in (3, 8):
            for a, b in zip(group_agents[mine][::4], alone[mine][::4], strict=True):
                kind = ("brake", "cut_in", "swerve")[cycle % 3]
                assert a.disturb(kind, now) == b.disturb(kind, now)
        # The scene: the other processes' vehicles, noisy, and ours as the cameras see them (own rows).
        seen = others + alone[mine]
        scene = np.array([[b.state.x_m + rng.normal(0, 0.1), b.state.y_m, b.params.length_m, b.params.width_m,
                           b.state.yaw_rad, b.state.speed_mps * math.cos(b.state.yaw_rad),
                           b.state.speed_mps * math.sin(b.state.yaw_rad), 0.0] for b in seen]).reshape(-1, 8)
        own_ref = np.zeros(len(scene), dtype=bool)
        for b in alone[mine]:
            own_ref |= b.own_rows(scene[:, 0], scene[:, 1])
        assert np.array_equal(group.own_rows(scene[:, 0], scene[:, 1]), own_ref)
        scene = scene[~own_ref]
        cand = _candidates(alone[mine], scene)
        assert np.array_equal(np.vstack([group.own_candidates(), cand[len(group.agents):]]), cand)
        got = group.nominals(now, cand, lambda i: pytest.fail("the vectorised pass fell back"))
        for i, b in enumerate(alone[mine]):
            want = b.nominal(now, FleetProcess._neighbours(b, i, cand))
            assert got[i] == want, (cycle, b.id, got[i], want)
            assert group.agents[i].nominal_cmd == b.nominal_cmd and group.agents[i].lane_id == b.lane_id
        # ... and they move on (the group by its arrays, the others one by one)
        group.step(now, 0.05)
        for b in alone:
            b.step(now, 0.05)
    assert any(b.disturbance is not None for b in alone[mine])


def test_a_planner_that_fails_fails_alone_and_falls_back_to_one_by_one() -> None:
    group_agents, alone = _twins("bench_long", 8, 4)
    for a in (group_agents[3], alone[3]):  # a vehicle whose state went non-finite: its planner raises
        a.state = VehicleState(math.nan, a.state.y_m, a.state.yaw_rad, a.state.speed_mps)
    group = AgentGroup(group_agents)
    cand = _candidates(alone, np.zeros((0, 8)))
    asked: list[int] = []

    def neighbours(i: int) -> list[Neighbour]:
        asked.append(i)
        return FleetProcess._neighbours(alone[i], i, cand)

    got = group.nominals(0.0, cand, neighbours)  # the batch cannot project it: each vehicle alone
    assert asked == list(range(8))
    for i, b in enumerate(alone):
        if i == 3:
            with pytest.raises(ValueError):
                b.nominal(0.0, FleetProcess._neighbours(b, i, cand))
            assert isinstance(got[i], PlanError) and isinstance(got[i].__cause__, ValueError)
        else:
            assert got[i] == b.nominal(0.0, FleetProcess._neighbours(b, i, cand))


def test_the_groups_state_messages_are_the_agents_byte_for_byte() -> None:
    group_agents, alone = _twins("sandbox_fleet", None, 6)  # (extras: a load, an open door)
    group = AgentGroup(group_agents)
    group.step(1.0, 0.02)
    for b in alone:
        b.step(1.0, 0.02)
    rows = group.states.tolist()
    for a, b, row in zip(group_agents, alone, rows, strict=True):
        for paused in (False, True):
            mine = contract.encode_json(a.state_message_of(*row, paused=paused))
            assert mine == contract.encode_json(b.state_message(paused)) == contract.encode_json(
                a.state_message(paused))
            assert type(row[0]) is float  # (msgspec's fast path: no numpy scalar in a message)


def test_an_agent_in_a_group_reads_and_writes_its_state_through_the_arrays() -> None:
    agents, _ = _twins("bench_long", 3, 8)
    group = AgentGroup(agents)
    s = agents[1].state
    agents[1].state = VehicleState(s.x_m, s.y_m, s.yaw_rad, 0.25)
    assert group.states[1, 3] == 0.25 and agents[1].state.speed_mps == 0.25
    agents[1].step(0.0, 0.02)  # stepped alone, in the group's arrays
    group.step(0.02, 0.02)
    assert agents[1].state == group.state_of(1) and type(agents[1].state.x_m) is float
