"""Laws of the one world loop (:mod:`hub.world`): failures are reported with their request, never driven
on with the nominal; contacts name the part hit; the ego is never its own obstacle."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import revision_worker.cycle as cycle_mod
from hub.world import Body, Perception, ego_state_of, perceive, perception_tracker, run_world
from perception_bridge.camera import DetectorNoise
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
    """The cameras give no ids: the scene's rows are tracks, and the worker recognises the ego by its
    footprint."""
    bodies = [Body("ego", 0.0, 0.0, 0.0, 10.0, 4.5, 1.8), Body("car", 20.0, 0.0, 0.0, 5.0, 4.5, 1.8)]
    scene, rows, labels = perceive(bodies, {"ego": (0.0, 0.0)}, Perception(), 0, np.random.default_rng(0))
    assert labels == ["t1", "t2"] and rows.shape == (2, 12)
    assert (rows[:, 5:7] == 0.0).all() and (rows[:, 10] > 5.0).all(), "one frame: velocity unknown"
    ego = ego_state_of("ego", VehicleState(0.0, 0.0, 0.0, 10.0), EGO, (), 0)
    obs = obstacles_for(ego, scene, now_ns=0)
    assert obs.shape == (1, 11) and obs[0, 0] == 20.0


def test_the_world_loop_tracks_velocity_and_never_shows_the_ego_itself():
    """Noisy detector with misses: the run's one tracker gives the leader's velocity within a few frames,
    keeps one track id for it, and the ego never gets its own body as an obstacle."""
    noisy = Perception(noise=DetectorNoise(pos_sigma_m=0.05, yaw_sigma_rad=0.01, miss_prob=0.1), seed=3)
    records = []
    run_world(_world([]), mode="full", perception=noisy, duration_s=2.0, observer=records.append)
    driven = [r for r in records if r.body is not None]
    assert len(driven) == 40
    assert all(abs(r.command[0] - r.nominal[0]) < 1e-6 for r in driven), "alone on the road: the nominal"
    tracker = perception_tracker(noisy, 4.5)
    rng = np.random.default_rng(5)
    ids, errors = [], []
    for k in range(40):
        t = 0.05 * k
        bodies = [Body("ego", 15.0 * t, 0.0, 0.0, 15.0, 4.5, 1.8),
                  Body("car", 30.0 + 10.0 * t, 0.0, 0.0, 10.0, 4.5, 1.8)]
        scene, rows, labels = perceive(bodies, {"ego": (15.0 * t, 0.0)}, noisy, round(t * 1e9), rng, k,
                                       tracker)
        ego = ego_state_of("ego", VehicleState(15.0 * t, 0.0, 0.0, 15.0), EGO, (), round(t * 1e9))
        obs = obstacles_for(ego, scene, now_ns=round(t * 1e9))
        assert not (np.abs(obs[:, 0] - 15.0 * t) < 2.0).any(), "the ego is never its own obstacle"
        car = np.flatnonzero(np.abs(rows[:, 0] - (30.0 + 10.0 * t)) < 1.0)
        if len(car) == 0 and len(ids) < 2:
            continue  # missed before its track was confirmed (two detections)
        assert len(car) == 1, f"frame {k}: the leader is in the scene (a miss coasts)"
        ids.append(labels[car[0]])
        if len(ids) >= 4:
            errors.append(np.hypot(rows[car[0], 5] - 10.0, rows[car[0], 6]))
            assert rows[car[0], 10] < 3.0, "the velocity is known after a few frames"
    assert len(set(ids)) == 1, f"one track for the leader, got {sorted(set(ids))}"
    assert float(np.sqrt(np.mean(np.square(errors)))) < 1.0
