"""The encounter testbed (`revisor experiment encounters`): deterministic draws, the contact-free-policy
filter checked against the world loop itself, and the command's JSON and worst-case scenario files."""

from __future__ import annotations

import json

import pytest

from hub import scenario as scenario_mod
from hub.closed_loop import run
from hub.experiments import encounters as enc
from hub.experiments.cli import main
from hub.world import Perception, run_world

FAMILIES = list(enc.FAMILIES)


def test_draws_are_deterministic_and_valid_scenarios():
    for fam in FAMILIES:
        for k in range(3):
            a, b = enc.encounter(7, fam, k), enc.encounter(7, fam, k)
            assert a == b
            sc = scenario_mod.parse(a, where=a["name"])
            assert 1 <= len(sc.vehicles) <= 4
            assert 5.0 <= sc.duration_s <= 8.0 and sc.dt_s == enc.DT_S
            assert sc.grid is None  # detector-only perception
        assert enc.encounter(7, fam, 0) != enc.encounter(7, fam, 1)
        assert enc.encounter(7, fam, 0) != enc.encounter(8, fam, 0)
    # Curved and straight roads both occur.
    kinds = {isinstance(enc.encounter(1, "cut_in", k)["road"]["centerline"], dict) for k in range(12)}
    assert kinds == {True, False}


def _world_loop_outcome(sc: scenario_mod.Scenario, policy: str) -> tuple[bool, float]:
    """(contact-free, max departure) of an open-loop policy run under hub.world.run_world in mode off."""
    world = enc.OracleWorld(sc, policy)
    depth = [0.0]

    def observe(rec) -> None:
        depth[0] = max(depth[0], rec.departure_m)

    res = run_world(world, mode="off", perception=Perception(), duration_s=sc.duration_s, observer=observe)
    return not res.contacts, depth[0]


def test_every_kept_encounter_has_a_contact_free_policy_in_the_world_loop():
    """The filter's direct loop against the world loop (perception, fusion, worker in mode off): the
    policy that passed is contact-free there too, and a rejected draw fails every policy there as well."""
    rejected_checked = False
    for fam in FAMILIES:
        kept = 0
        for k in range(12):
            f = enc.filter_draw(5, fam, k)
            sc = scenario_mod.parse(enc.encounter(5, fam, k))
            if f["kept"]:
                free, depth = _world_loop_outcome(sc, f["passed"])
                assert free and depth == 0.0, (fam, k, f)
                kept += 1
            elif not rejected_checked:
                for pol in enc.POLICIES:
                    free, depth = _world_loop_outcome(sc, pol)
                    assert not free or depth > 0.0, (fam, k, pol)
                rejected_checked = True
            if kept == 1:
                break
        assert kept == 1, f"{fam}: no kept draw in 12"


def test_direct_off_arm_is_the_world_loop_off_run():
    """--off-loop direct (the default) gives the same run as hub.closed_loop.run in mode off."""
    collided = 0
    for fam in FAMILIES:
        for k in range(2):
            sc = scenario_mod.parse(enc.encounter(2, fam, k))
            world, direct = enc.run_summary(sc, "off"), enc.run_off_direct(sc)
            world.pop("cpu_s"), direct.pop("cpu_s")
            assert direct == world, (fam, k)
            collided += world["collision"]
    assert collided >= 3  # the comparison covers collisions and their verdicts too


def test_command_json_worst_cases_and_jobs_invariance(tmp_path, capsys):
    argv = ["encounters", "--n", "6", "--seed", "3", "--json", "--no-progress",
            "--families", "cut_in", "swerve_brake", "oncoming_escape"]
    assert main([*argv, "--jobs", "1", "--out", str(tmp_path)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["runs"] == 6 and doc["seed"] == 3
    for arm in ("with_revision", "without_revision"):
        for key in ("collisions", "at_fault_collisions", "road_departures", "standstill_runs",
                    "min_distance_m", "mean_abs_delta_accel_mps2", "mean_abs_delta_steer_rad",
                    "fallback_share"):
            assert key in doc[arm], (arm, key)
    assert doc["without_revision"]["mean_abs_delta_accel_mps2"] == 0.0  # off passes the nominal
    assert {f: s["kept"] for f, s in doc["families"].items()} == {"cut_in": 2, "swerve_brake": 2,
                                                                  "oncoming_escape": 2}
    assert doc["drawn"] == 6 + doc["rejected"]
    files = doc["worst_case_files"]
    assert len(files) == 6
    for path in files:
        sc = scenario_mod.load(path)
        assert sc.name.startswith("enc_")
    assert (tmp_path / "results.md").read_text().startswith("# Encounters: 6 kept")
    # The worst case replays as recorded (the same world loop, the same outcome).
    first = enc.worst_cases(doc)[0]
    replay = run(scenario_mod.load(files[0]), "full").metrics
    assert replay["collision"] == first["with_revision"]["collision"]
    assert replay["min_distance_m"] == pytest.approx(first["with_revision"]["min_distance_m"], abs=1e-3)
    # The same seed gives the same encounters and results with two worker processes.
    assert main([*argv, "--jobs", "2"]) == 0
    doc2 = json.loads(capsys.readouterr().out)
    assert doc2["encounters"] == doc["encounters"]
    for arm in ("with_revision", "without_revision"):
        assert doc2[arm] == doc[arm]


def test_a_crossing_cyclist_the_nominal_passes_is_passed_not_braked_into():
    """Crossing #32 of seed 1: a cyclist crosses 27.6 m ahead of the ego at 17.87 m/s. Without revision the
    nominal passes in front of it (by centimetres); full braking stops in its path and the ego is at fault.
    With revision it was at fault too: it braked on the cyclist's first frame (its velocity not yet
    measured), which lost the pass, and on the estimated motion it demanded the clearance of passing that
    no option short of more throttle than the nominal had. Now it passes (tests/test_gatekeeper.py has both
    decisions on their own)."""
    sc = scenario_mod.parse(enc.encounter(1, "crossing", 32))
    assert enc.oracle(sc, ("brake",))[0].event == "contact:cyclist"
    assert not enc.run_off_direct(sc)["collision"]
    res = run(sc, "full")
    assert enc.judge(res) is None and not res.collisions


def test_a_stopped_car_ahead_with_oncoming_traffic_is_braked_for_in_lane_not_swerved_around():
    """Oncoming_escape #77 of seed 1: a car coming to a stop 25 m ahead of the ego at 13.8 m/s on a curve,
    a car at 22 m/s ~110 m off in the only escape lane. The QP's answer swerved toward that lane (the
    ellipse's rows wanted more than braking), the backup check verified it step by step, and the ego ended
    standing 0.7 m into the oncoming lane, hit head-on. Braking with the nominal's wheel, which the check
    verifies, is what is sent now: the ego stops in its lane, without contact."""
    sc = scenario_mod.parse(enc.encounter(1, "oncoming_escape", 77))
    assert enc.oracle(sc, ("brake",))[0].ok
    res = run(sc, "full")
    assert not res.collisions
    half_lane, half_width = 1.75, 0.9
    assert res.metrics["max_lateral_offset_m"] < half_lane - half_width  # the body never left its lane


def test_the_drive_through_does_not_pass_a_stopped_car_on_a_curve():
    """Oncoming_escape #1202 of seed 1: a stopped car 44 m ahead of the ego at 21 m/s on a curve. Nothing
    verified for a few frames, and the drive-through (the nominal's -3.5 m/s^2 kept through the horizon),
    its wheel held as one arc, "stayed clear" by curving round the stopped car: sent instead of braking,
    the ego ran into it. The drive-through follows the road now, and the ego stops short."""
    sc = scenario_mod.parse(enc.encounter(1, "oncoming_escape", 1202))
    assert enc.oracle(sc, ("brake",))[0].ok
    assert not run(sc, "full").collisions


def test_a_noisy_detector_reaches_the_arm_with_revision_and_its_worst_case_files(tmp_path, capsys):
    """``--pos-noise-m`` / ``--yaw-noise-rad`` / ``--miss-prob``: the arm with revision sees the encounter
    through that detector (the scenario file's ``perception.detector``, seeded per encounter), the worst
    cases replay with it, and the arm without revision is the same run as with exact detections."""
    import numpy as np

    import hub.world as world

    data = enc.with_detector(enc.encounter(3, "cut_in", 0), {"pos_sigma_m": 0.2, "yaw_sigma_rad": 0.0,
                                                              "miss_prob": 0.3})
    sc = scenario_mod.parse(data)
    assert (sc.detector.pos_sigma_m, sc.detector.miss_prob) == (0.2, 0.3)
    errors, seen, truth_n = [], [0], [0]
    original = world._detect

    def spy(bodies, centres, p, rng):
        rows, ids = original(bodies, centres, p, rng)
        by_id = {b.id: b for b in bodies}
        truth_n[0] += len(bodies)
        seen[0] += len(rows)
        errors.extend(row[0] - by_id[i].x_m for row, i in zip(rows, ids, strict=True))
        return rows, ids

    world._detect = spy
    try:
        run(sc, "full")
    finally:
        world._detect = original
    assert np.std(errors) == pytest.approx(0.2, rel=0.25)
    assert 0.55 < seen[0] / truth_n[0] < 0.85  # 30 % missed
    argv = ["encounters", "--n", "3", "--seed", "3", "--json", "--no-progress", "--jobs", "1",
            "--families", "cut_in", "hard_brake", "crossing"]
    assert main([*argv, "--pos-noise-m", "0.05", "--miss-prob", "0.05", "--out", str(tmp_path)]) == 0
    noisy = json.loads(capsys.readouterr().out)
    assert noisy["detector"]["pos_sigma_m"] == 0.05
    assert scenario_mod.load(noisy["worst_case_files"][0]).detector.pos_sigma_m == 0.05
    assert main(argv) == 0
    exact = json.loads(capsys.readouterr().out)
    assert exact["detector"] == {} and exact["without_revision"] == noisy["without_revision"]


def test_with_a_noisy_detector_a_stopped_car_ahead_is_braked_for_in_lane_not_escaped_off_the_road():
    """oncoming_escape #0 (seed 1) seen through a 5 cm / 0.01 rad / 2 % detector: braking in lane is
    verified on most steps but not on all, as the noisy sets flicker at their margin. On those steps the
    sideways escape with the road rows softened (fallback stage (d)) used to go out, 0.15-0.2 m toward the
    edge each time, and the ego ended 1.3 m off its lane's centre with its body over the road's edge. No
    escape may leave the road: the ego stays in its lane and touches nobody."""
    noise = {"pos_sigma_m": 0.05, "yaw_sigma_rad": 0.01, "miss_prob": 0.02}
    sc = scenario_mod.parse(enc.with_detector(enc.encounter(1, "oncoming_escape", 0), noise))
    m = run(sc, "full").metrics
    assert not m["collision"] and not m["road_departure"], m
    assert m["max_lateral_offset_m"] < 0.5, m
