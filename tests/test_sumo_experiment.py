"""The SUMO traffic-flow experiment (paper Table I): fault rule laws and one short closed-loop run per arm."""

from __future__ import annotations

import json
import math

import pytest

from revisor import fault


def _party(x, y, yaw=0.0, lat_v=0.0, since=math.inf, changing=False, prio=None, length=4.5, width=1.8):
    return fault.Party(x, y, yaw, length, width, lat_v, since, changing, prio)


# ------------------------------------------------------------------ fault rule (no SUMO needed)
def test_ego_rear_ending_a_leader_is_at_fault():
    v = fault.classify(_party(0, 0), _party(4.4, 0.2))
    assert v.kind == "rear_end_ego_behind" and v.ego_at_fault


def test_rear_ending_a_leader_that_just_cut_in_is_not_at_fault():
    assert not fault.classify(_party(0, 0), _party(4.4, 0.2, since=1.5)).ego_at_fault
    assert not fault.classify(_party(0, 0), _party(4.4, 0.2, changing=True)).ego_at_fault
    assert fault.classify(_party(0, 0), _party(4.4, 0.2, since=2.5)).ego_at_fault


def test_being_rear_ended_is_not_at_fault_unless_the_ego_cut_in():
    assert not fault.classify(_party(0, 0), _party(-4.4, 0.0)).ego_at_fault
    assert fault.classify(_party(0, 0, since=1.0), _party(-4.4, 0.0)).ego_at_fault


def test_side_contact_blames_the_vehicle_moving_sideways():
    # other on the ego's left, moving right toward it
    assert not fault.classify(_party(0, 0), _party(0.5, 1.7, lat_v=-1.5)).ego_at_fault
    # ego moving left into the other
    assert fault.classify(_party(0, 0, lat_v=1.0), _party(0.5, 1.7)).ego_at_fault


def test_crossing_contact_follows_right_of_way():
    ego, cross = _party(0, 0, prio=True), _party(3.0, 2.0, yaw=-math.pi / 2, prio=False)
    assert fault.classify(ego, cross).kind == "crossing"
    assert not fault.classify(ego, cross).ego_at_fault
    ego_minor, cross_major = _party(0, 0, prio=False), _party(3.0, 2.0, yaw=-math.pi / 2, prio=True)
    assert fault.classify(ego_minor, cross_major).ego_at_fault


# ------------------------------------------------------------------ one short SUMO run, both arms
def test_short_sumo_run_both_arms(capsys):
    pytest.importorskip("libsumo", reason="SUMO (libsumo) is not installed")
    pytest.importorskip("sumolib", reason="SUMO (sumolib) is not installed")
    from hub.experiments.cli import main

    # seed 8: the scripted aggressive traffic hits the unrevised ego within the first 30 s
    assert main(["sumo", "--runs", "1", "--seed", "8", "--duration-s", "30", "--json", "--no-progress"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["runs"] == 1
    keys = {"accident_runs", "at_fault_runs", "collisions", "at_fault_collisions", "reached_goal_runs",
            "mean_distance_m", "revised_step_share", "fallback_step_share", "mean_offroad_s"}
    for arm in ("with_revision", "without_revision"):
        assert keys <= set(doc[arm]), arm
    runs = {r["revision"]: r for r in doc["per_run"]}
    for r in runs.values():
        assert r["distance_m"] > 200.0, "the ego drove along the route"
        assert r["revision_errors"] == 0 and r["failures"] == [], r["failures"]
    without, with_ = doc["without_revision"], doc["with_revision"]
    assert without["accident_runs"] == 1, "aggressive traffic produces an ego conflict without revision"
    assert runs[True]["revised_steps"] + runs[True]["fallback_steps"] > 0, "the revision acted"
    assert with_["at_fault_runs"] == 0
    assert with_["accident_runs"] <= without["accident_runs"]


def test_fixed_seed_is_deterministic():
    pytest.importorskip("libsumo", reason="SUMO (libsumo) is not installed")
    from hub.experiments.sumo_run import RunConfig, run_once

    a = run_once(RunConfig(seed=3, revision=False, duration_s=10.0))
    b = run_once(RunConfig(seed=3, revision=False, duration_s=10.0))
    assert a.to_json() == {**b.to_json(), "wall_s": a.wall_s}


def test_a_released_cut_in_changes_lanes_on_its_own_again(monkeypatch):
    """A cut-in is forced with SUMO's lane changing off; when its disturbance is released the driver gets
    SUMO's default lane-change mode back (left off, a car pushed into a lane that ends stood at its end for
    the rest of the run, and the ego behind it)."""
    pytest.importorskip("libsumo", reason="SUMO (libsumo) is not installed")
    import hub.experiments.sumo_run as sr

    modes: list[int] = []
    forced: list[int] = []
    original = sr.SumoWorld._disturb

    def spy(self, t: float, ego_lane: str) -> None:
        due = [(item[1], item[2][0]) for item in self._pending if item[0] <= t]
        original(self, t, ego_lane)
        alive = set(self.ls.vehicle.getIDList())
        for action, vid in due:
            if vid in alive and action in ("change", "release"):
                (forced if action == "change" else modes).append(self.ls.vehicle.getLaneChangeMode(vid))

    monkeypatch.setattr(sr.SumoWorld, "_disturb", spy)
    sr.run_once(sr.RunConfig(seed=8, revision=False, duration_s=30.0))
    assert forced and set(forced) == {0}, forced  # forced in with lane changing off ...
    assert modes and set(modes) == {sr.SUMO_DEFAULT_LANE_CHANGE_MODE}, modes  # ... and given it back


def test_the_detector_noise_option_reaches_the_boxes_the_tracker_gets(monkeypatch):
    """``--pos-noise-m`` / ``--yaw-noise-rad``: the SUMO world's detector boxes are off the truth by that
    much (the published Table I keeps exact poses)."""
    pytest.importorskip("libsumo", reason="SUMO (libsumo) is not installed")
    import numpy as np

    import hub.experiments.sumo_run as sr
    import hub.world as world

    errors: list[tuple[float, float, float]] = []
    original = world._detect

    def spy(bodies, centres, p, rng):
        rows, truth = original(bodies, centres, p, rng)
        by_id = {b.id: b for b in bodies}
        for row, vid in zip(rows, truth, strict=True):
            b = by_id[vid]
            errors.append((row[0] - b.x_m, row[1] - b.y_m, math.remainder(row[4] - b.yaw_rad, math.tau)))
        return rows, truth

    monkeypatch.setattr(world, "_detect", spy)
    sr.run_once(sr.RunConfig(seed=3, revision=False, duration_s=8.0, pos_sigma_m=0.1, yaw_sigma_rad=0.02))
    e = np.asarray(errors)
    assert len(e) > 200
    assert np.std(e[:, 0]) == pytest.approx(0.1, rel=0.2) and np.std(e[:, 1]) == pytest.approx(0.1, rel=0.2)
    assert np.std(e[:, 2]) == pytest.approx(0.02, rel=0.2)
