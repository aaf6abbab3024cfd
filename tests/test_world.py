"""Laws of the one world loop (:mod:`hub.world`): failures are reported with their request, never driven
on with the nominal; contacts name the part hit; the ego is never its own obstacle."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import revision_worker.cycle as cycle_mod
from hub.world import Body, Perception, ego_state_of, perceive, run_world
from revision_worker.requests import obstacles_for
from tests.test_closed_loop_core import EGO, Scripted, ScriptWorld, straight
from vehicle_agents.dynamics import VehicleState
from vehicle_agents.planners import IdmParams, LaneFollower


def _world(obstacles):
    lane = straight()
    road = {"centerline": lane.points_m.tolist(), "left_m": 1.75, "right_m": -1.75}
    planner = LaneFollower(lane=lane, idm=IdmParams(desired_speed_mps=15.0))
    return ScriptWorld(lane, road, obstacles, VehicleState(0.0, 0.0, 0.0, 15.0), planner)


def test_a_revision_that_raises_is_a_failure_with_its_request_saved(tmp_path, monkeypatch):
    def boom(*_args, **_kw):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(cycle_mod, "revise_many", boom)
    monkeypatch.setattr(cycle_mod, "revise_parsed", boom)
    lane = straight()
    leader = Scripted(lane, s_m=30.0, speed_mps=10.0, d_of_t=lambda t: 0.0, accel_of_t=lambda t: 0.0)
    world = _world([leader])
    applied = []
    res = run_world(world, mode="full", perception=Perception(), duration_s=0.5, failure_dir=tmp_path,
                    observer=lambda rec: applied.append(rec))
    assert len(res.failures) == 10 and all("revision failed" in f.reason for f in res.failures)
    saved = json.loads(Path(res.failures[0].request_file).read_text())
    assert saved["request"]["ego"]["speed_mps"] == 15.0 and len(saved["request"]["obstacles"]) == 1
    driven = [r for r in applied if r.body is not None]
    assert driven and all(r.command[0] == EGO.accel_min_mps2 for r in driven), "braking, never the nominal"


def test_contacts_name_the_extra_that_was_hit():
    lane = straight()
    world = _world([])
    load = np.array([[-3.0, -0.3], [-5.0, -0.3], [-5.0, 0.3], [-3.0, 0.3]])  # sticks out of the rear
    truck = Body("truck", 10.0, 0.0, 0.0, 0.0, 4.5, 1.8, (load,), "load")

    class WithTruck(ScriptWorld):
        def bodies(self, t):
            return [*super().bodies(t), truck]

    w = WithTruck(lane, {"centerline": lane.points_m.tolist(), "left_m": 1.75, "right_m": -1.75}, [],
                  world.ego, world.planner)
    run_world(w, mode="off", perception=Perception(), duration_s=2.0)
    assert w.collision is not None and w.collision.part == "truck:load[0]"


def test_the_ego_is_in_the_scene_and_the_worker_takes_it_out():
    bodies = [Body("ego", 0.0, 0.0, 0.0, 10.0, 4.5, 1.8), Body("car", 20.0, 0.0, 0.0, 5.0, 4.5, 1.8)]
    scene, _rows, labels = perceive(bodies, {"ego": (0.0, 0.0)}, Perception(), 0, np.random.default_rng(0))
    assert labels == ["ego", "car"]
    ego = ego_state_of("ego", VehicleState(0.0, 0.0, 0.0, 10.0), EGO, (), 0)
    obs = obstacles_for(ego, scene, now_ns=0)
    assert obs.shape == (1, 7) and obs[0, 0] == 20.0
