"""Recorded traffic (CommonRoad / NGSIM): import, takeover, reactive followers, a replay with and without
revision, and the experiment command. Reads the shared data set (``../shared/data/ngsim-commonroad`` seen
from the repository's root); skipped with the reason if it is not there."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from revisor.geometry import box_corners, rectangles_overlap

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ngsim-commonroad"
pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason=f"the NGSIM CommonRoad data set is not at {DATA}")

US101 = "USA_US101-10_1_T-1.xml"  # 12 lanelets (5 lanes + an on-ramp, then 6), 44 recorded vehicles, 8 s


@pytest.fixture(scope="module")
def scenario():
    from revisor.commonroad import load_scenario

    return load_scenario(DATA / US101)


def test_import_lanes_vehicles_and_a_recorded_pose(scenario):
    from revisor.maps import parse_map

    assert scenario.name == "USA_US101-10_1_T-1"
    assert scenario.dt_s == pytest.approx(0.1)
    assert len(scenario.lanelets) == 12
    assert len(scenario.vehicles) == 44
    assert scenario.duration_s == pytest.approx(8.0)
    v = scenario.vehicles["500"]  # the file: 6.096 x 2.5603 m; step 1 (88.4554, -92.8887), step 2 below
    assert (v.length_m, v.width_m) == (pytest.approx(6.096), pytest.approx(2.5603))
    x, y, yaw, _ = v.pose_at(0.2)
    assert (x, y, yaw) == (pytest.approx(89.4917), pytest.approx(-93.7869), pytest.approx(-0.71431))
    x, y, _, _ = v.pose_at(0.15)  # our step is finer than the recording's: linear between steps 1 and 2
    assert (x, y) == (pytest.approx(0.5 * (88.4554 + 89.4917)), pytest.approx(0.5 * (-92.8887 - 93.7869)))
    # The lanes as a map of ours: every lanelet a road and a lane; the worker's road at a recorded
    # vehicle has the drivable area around it with left > 0 > right, spanning the lanes (~ 20 m).
    m = parse_map(scenario.map_data(), scenario.name)
    assert len(m.roads) == len(m.lanes) == 12
    road = m.road_request(x, y)
    d = road["centerline"].project(x, y).d_m
    assert road["left_m"] > 0.0 > road["right_m"]
    assert road["right_m"] < d < road["left_m"]
    assert 18.0 < road["left_m"] - road["right_m"] < 30.0
    # adjacency (right to left): five lanes beside the on-ramp (lanelet 4), then six where it joins (30)
    from hub.experiments.replay import _carriageway

    assert _carriageway(scenario, 18) == [8, 11, 14, 42, 18]
    assert _carriageway(scenario, 16) == [30, 7, 10, 13, 40, 16]


def test_unreadable_file_is_a_clear_error(tmp_path):
    from revisor.commonroad import load_scenario
    from revisor.errors import InputError

    bad = tmp_path / "bad.xml"
    bad.write_text("<commonRoad><oops", encoding="utf-8")
    with pytest.raises(InputError, match="not a readable CommonRoad scenario"):
        load_scenario(bad)
    with pytest.raises(InputError, match="no such CommonRoad file"):
        load_scenario(tmp_path / "missing.xml")


def test_takeover_removes_the_ego_and_starts_at_its_first_state(scenario):
    from hub.experiments.replay import MIN_PRESENCE, ReplayWorld, select_egos

    egos = select_egos(scenario, 3, seed=1)
    assert len(egos) == 3 == len(set(egos))
    assert egos == select_egos(scenario, 3, seed=1)  # deterministic
    for ego in egos:
        rec = scenario.vehicles[ego]
        assert rec.t1_s - rec.t0_s >= MIN_PRESENCE * scenario.duration_s
    w = ReplayWorld(DATA / US101, egos[0])
    rec = scenario.vehicles[egos[0]]
    x, y, yaw, v = rec.pose_at(rec.t0_s)
    assert (w.ego.x_m, w.ego.y_m, w.ego.yaw_rad, w.ego.speed_mps) == (x, y, yaw, v)
    ids = [b.id for b in w.bodies(0.0)]
    assert ids[0] == "ego" and egos[0] not in ids  # the recorded vehicle is gone, our ego replaces it
    assert len(ids) == 1 + sum(r.present(rec.t0_s) for vid, r in scenario.vehicles.items() if vid != egos[0])
    # the nominal drives faster than the recorded vehicle ever did
    assert w.planner.idm.desired_speed_mps > float(np.max(rec.speed_mps))


def _hits_from_behind(scenario, ego: str, reactive: bool) -> tuple[int, int]:
    """A standing ego at the recorded vehicle's first pose: (contacts, switches) over the recording."""
    from vehicle_agents.replay import EgoView, ReplayTraffic

    rec = scenario.vehicles[ego]
    x, y, yaw, _ = rec.pose_at(rec.t0_s)
    me = EgoView("ego", x, y, yaw, 0.0, rec.length_m, rec.width_m)
    mine = box_corners(x, y, rec.length_m, rec.width_m, yaw)
    traffic = ReplayTraffic(scenario, [ego], reactive=reactive, t_start_s=rec.t0_s)
    traffic.note_appearances([me])
    hit: set[str] = set()
    t = rec.t0_s
    while t < scenario.duration_s:
        for r in traffic.vehicles():
            if rectangles_overlap(mine, box_corners(r.x_m, r.y_m, r.length_m, r.width_m, r.yaw_rad)):
                hit.add(r.id)
        t = round(t + 0.05, 6)
        traffic.advance(t, [me])
    return len(hit), len(traffic.switches)


def test_reactive_followers_do_not_drive_through_a_standing_ego(scenario):
    from hub.experiments.replay import select_egos

    ego = select_egos(scenario, 3, seed=1)[0]
    blind_hits, blind_switches = _hits_from_behind(scenario, ego, reactive=False)
    hits, switches = _hits_from_behind(scenario, ego, reactive=True)
    assert blind_hits >= 1 and blind_switches == 0  # the recording cannot see our ego: it drives into it
    assert switches >= 1 and hits == 0  # the followers switched to IDM and stopped behind it


def test_one_replay_with_and_without_revision():
    from hub.experiments.replay import run_arm

    path = DATA / "USA_US101-14_1_T-1.xml"  # ego 54: one of the egos the experiment draws (seed 1)
    w, wo = (run_arm(path, "54", arm) for arm in ("with_revision", "without_revision"))
    assert wo["sum_abs_delta_accel"] == 0.0 and wo["revised_steps"] == 0  # the nominal passes unchanged
    assert w["revision_errors"] == 0 and w["revised_steps"] + w["fallbacks"] > 0
    assert w["path_xy"][0] == wo["path_xy"][0]  # both arms take over at the same recorded state
    # without revision this nominal rear-ends its leader (ego at fault); the revision prevents it
    assert wo["collision"] and wo["at_fault"], wo["collision_detail"]
    assert not w["at_fault"], w["collision_detail"]
    assert w["min_ttc_s"] is None or w["min_ttc_s"] > 0.5


def test_experiment_command_writes_table_json_and_plot(tmp_path, capsys):
    from hub.experiments.cli import main

    out = tmp_path / "replay"
    rc = main(["replay", "--data", str(DATA), "--scenarios", "USA_US101-1_1_*", "--egos-per-scenario", "3",
               "--jobs", "1", "--no-progress", "--json", "--out", str(out)])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    # USA_US101-1_1_T-1 holds two recorded vehicles; USA_US101-1_1_S-1 only initial states (skipped)
    assert (doc["scenarios"], doc["scenarios_with_egos"], doc["egos"]) == (2, 1, 2)
    for arm in ("with_revision", "without_revision"):
        assert doc[arm]["runs"] == 2
        assert not math.isnan(doc["timing"]["wall_s"])
    md = (out / "results.md").read_text(encoding="utf-8")
    assert "| w control revision |" in md and "| w/o control revision |" in md
    assert "USA_US101-1_1_S-1: no recorded vehicle present" in md
    assert (out / "USA_US101-1_1_T-1.png").stat().st_size > 10_000
    assert main(["replay", "--data", str(tmp_path / "nope")]) == 2
