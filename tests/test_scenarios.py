"""The paper's section-IV scenarios in their short (CI) forms: the outcomes the paper reports, as laws.

- every scenario collides without revision (``off``) and none collides with the full revision;
- on the cut-in and ramp scenarios the full revision stays inside the drivable area and moves less
  sideways than the obstacles-only revision (the paper: 5.95 m -> 2.84 m);
- the irregular obstacle is hit without supplementary boxes and avoided with them (the ablation);
- the five scenarios of issue 9 (oncoming traffic in the only escape lane, a leader braking at the ego's
  own limit, a swerve-in while braking, a fast follower in the target lane, a car creeping up behind a
  stopped ego): each collides without revision as described (with the fault rule's verdict), each has a
  safe option that a scripted ego driving the same world shows (braking in lane, keeping the lane, driving
  on once clear), and the revision is safe, brakes in lane instead of escaping into the oncoming lane,
  and does not freeze the stopped ego;
- every collision is judged (who was at fault and why) and the table says so; standstill time is reported;
- scenario files are validated: unknown keys are rejected with the key's path.

Real closed loops (:func:`hub.world.run_world`: the shared vehicle model and planners, the fleet's
perception conversion and fusion, the fleet's worker cycle), no mocks.
"""

from __future__ import annotations

import copy
import io
import json
import re
from contextlib import redirect_stdout
from dataclasses import replace
from functools import cache

import numpy as np
import pytest
import shapely

from hub import closed_loop, scenario, scenario_cli
from hub.world import ego_state_of, perceive, run_world
from revision_worker.requests import obstacles_for
from revisor.geometry import KIND_SUPPLEMENTARY, box_corners
from vehicle_agents.planners import IdmParams

ALL = scenario.list_names()
LATERAL = ["cut_in_right", "cut_in_curve", "ramp_left", "ramp_behind", "mcct_cut_in"]
#: Issue 9's scenarios: (the vehicle the unrevised ego collides with, the ego at fault?).
ISSUE9 = {"oncoming_escape": ("stopped", True), "leader_brake_limit": ("leader", True),
          "swerve_in_braking": ("swerver", False), "fast_follower_target_lane": ("follower", True),
          "creeping_behind": ("creeper", False)}


@cache
def _short(name: str) -> scenario.Scenario:
    return scenario.load(name).shortened()


@cache
def _run(name: str, mode: str, supplementary: bool = True) -> closed_loop.RunResult:
    return closed_loop.run(_short(name), mode, supplementary=supplementary)


def test_the_paper_scenarios_are_all_there():
    assert set(ALL) >= {"leader_brake", "cut_in_right", "ramp_behind", "ramp_left", "cut_in_curve",
                        "irregular_load", "mcct_cut_in"}


@pytest.mark.parametrize("name", ALL)
def test_without_revision_every_scenario_collides(name):
    m = _run(name, "off").metrics
    assert m["collision"], f"{name}: off did not collide (min distance {m['min_distance_m']:.2f} m)"
    assert m["min_distance_m"] == 0.0
    assert m["mean_abs_delta_accel_mps2"] == 0.0 and m["mean_abs_delta_steer_rad"] == 0.0


@pytest.mark.parametrize("name", ALL)
def test_the_full_revision_never_collides(name):
    m = _run(name, "full").metrics
    assert not m["collision"], (
        f"{name}: full collided at {m['collision_time_s']} s with {m['collision_with']}")
    assert m["min_distance_m"] > 0.0
    # The run went the whole short duration (a collision would have ended it).
    assert m["simulated_s"] == pytest.approx(_short(name).duration_s)


@pytest.mark.parametrize("name", LATERAL)
def test_full_stays_on_the_road_and_moves_less_sideways_than_obstacles_only(name):
    full = _run(name, "full").metrics
    obst = _run(name, "obstacles").metrics
    assert not full["road_departure"], f"{name}: full left the road by {full['road_departure_depth_m']:.3f} m"
    # With the gatekeeper both may simply brake in lane (then both offsets are ~0): never more sideways.
    tol = 0.01 * _short(name).ego.params.length_m
    assert full["max_lateral_offset_m"] <= obst["max_lateral_offset_m"] + tol, (
        f"{name}: full {full['max_lateral_offset_m']:.2f} m, obstacles {obst['max_lateral_offset_m']:.2f} m")
    # The paper's plain CBF-QP: the road rows strictly cut the sideways move.
    plain_full = closed_loop.run(_short(name), "full", params={"gatekeeper": False}).metrics
    plain_obst = closed_loop.run(_short(name), "obstacles", params={"gatekeeper": False}).metrics
    assert plain_full["max_lateral_offset_m"] < plain_obst["max_lateral_offset_m"]


# mcct_cut_in's plain obstacle-only escape crossed the edge by 0.07 m with true velocities; with the
# tracker's estimates it stays just inside, so it is no witness of this law.
@pytest.mark.parametrize("name", [n for n in LATERAL if n != "mcct_cut_in"])
def test_the_papers_obstacle_only_escape_leaves_the_road(name):
    """The physical reason the road rows matter here: the plain CBF-QP of the paper (no gatekeeper), with
    obstacle rows only, escapes across the road edge. (With the gatekeeper the obstacle-only revision
    brakes in lane instead wherever a sideways escape cannot be verified.)"""
    plain = closed_loop.run(_short(name), "obstacles", params={"gatekeeper": False})
    assert plain.metrics["road_departure"]


# ------------------------------------------------------------------------------------- issue 9's five
@pytest.mark.parametrize("name", ISSUE9)
def test_issue9_scenarios_collide_without_revision_as_described(name):
    other, at_fault = ISSUE9[name]
    r = _run(name, "off")
    assert r.metrics["collision"] and r.metrics["collision_with"] == other, r.metrics["collision_with"]
    assert [c["other"] for c in r.collisions] == [other]
    assert r.collisions[0]["ego_at_fault"] is at_fault, r.collisions[0]


class _SafeOption(closed_loop.ScenarioWorld):
    """The scenario's world with a scripted ego in place of its planner (run in mode off): ``brake`` =
    the lane follower's steering with full braking from ``from_s``; ``keep_lane`` = the lane follower on the
    ego's own lane (no lane change); ``follow`` = the lane follower with the car's full acceleration and a
    1 m / 0.5 s gap to its leader (drive on as soon as the way ahead clears)."""

    def __init__(self, sc, policy, from_s=0.0):
        super().__init__(sc)
        self.policy, self.from_s = policy, from_s
        lane, p = self.planner.before, sc.ego.params
        if policy == "follow":
            lane = replace(lane, idm=IdmParams(desired_speed_mps=sc.ego.planner.desired_speed_mps,
                                               time_headway_s=0.5, min_gap_m=1.0, accel_mps2=p.accel_max_mps2,
                                               comfort_decel_mps2=3.0, max_decel_mps2=-p.accel_min_mps2))
        self.lane = lane

    def nominal(self, vehicle_id, t_s, bodies):
        others = [closed_loop.Neighbour(s.x_m, s.y_m, s.yaw_rad, s.speed_mps, v.params.length_m,
                                        v.params.width_m) for s, v in zip(self.others, self.sc.vehicles,
                                                                           strict=True)]
        accel, steer = self.lane.command(self.ego, self.sc.ego.params, others)
        if self.policy == "brake" and t_s >= self.from_s:
            accel = self.sc.ego.params.accel_min_mps2
        return accel, steer


#: The safe option of each (what a correct safety layer can do): policy, from when; 0.1 s after the
#: disturbance starts where it starts later (a reaction, not foreknowledge).
SAFE_OPTION = {"oncoming_escape": ("brake", 0.0), "leader_brake_limit": ("brake", 1.1),
               "swerve_in_braking": ("brake", 0.6), "fast_follower_target_lane": ("keep_lane", 0.0),
               "creeping_behind": ("follow", 0.0)}


@pytest.mark.parametrize("name", ISSUE9)
def test_issue9_scenarios_have_a_safe_option(name):
    """The scenarios are fair: a scripted ego in the same world (same vehicles, same model) avoids every
    contact and stays on the road, over the whole scenario."""
    sc = scenario.load(name)
    world = _SafeOption(sc, *SAFE_OPTION[name])
    departure = [0.0]

    def observe(rec):
        departure[0] = max(departure[0], rec.departure_m)

    res = run_world(world, mode="off", perception=closed_loop.perception_of(sc, True),
                    duration_s=sc.duration_s, observer=observe)
    assert world.collision is None, f"{name}: the safe option hit {world.collision}"
    assert res.simulated_s == pytest.approx(sc.duration_s) and departure[0] == 0.0
    if name == "creeping_behind":
        assert world.ego.speed_mps > 5.0, "it drove on"


def test_oncoming_escape_the_revision_brakes_in_lane_instead_of_escaping_into_the_oncoming_lane():
    for mode in ("obstacles", "full"):
        m = _run("oncoming_escape", mode).metrics
        assert not m["collision"], (mode, m["collision_with"], m["fault_reason"])
        # the body stays right of the centre line (1.75 m; half width 0.9 m)
        assert m["max_lateral_offset_m"] < 0.85, (mode, m["max_lateral_offset_m"])


def test_creeping_behind_the_stopped_ego_drives_on_once_the_way_ahead_is_clear():
    r = _run("creeping_behind", "full")
    m, tr = r.metrics, r.trace
    assert not m["collision"], (m["collision_with"], m["fault_reason"])
    assert m["held_standstill_s"] < 1.0, "not held still against its planner for long"
    assert m["standstill_s"] < 4.0, "stands while the car ahead stands (3 s), then drives on"
    # driving on at its own planner's gentle pace (IDM 1 m/s2): moving at the end, well clear of the start
    assert tr["speed_mps"][-1] > 2.0 and tr["x_m"][-1] - tr["x_m"][0] > 5.0


def test_standstill_counts_the_time_below_0_1_mps_and_held_the_part_against_the_nominal():
    """Behind a car that never drives off (and no creeper), in mode off: standing the whole run, never
    held (the IDM at its minimum gap asks for no acceleration)."""
    data = _raw("creeping_behind")
    data["vehicles"] = [data["vehicles"][0]]
    data["vehicles"][0]["behaviour"]["hold_s"] = 600.0
    sc = scenario.parse(data).shortened()
    m = closed_loop.run(sc, "off").metrics
    assert m["standstill_s"] == pytest.approx(sc.duration_s, abs=0.06) and m["held_standstill_s"] == 0.0
    off = _run("creeping_behind", "off").metrics
    assert 0.0 < off["held_standstill_s"] <= off["standstill_s"] < off["simulated_s"]


def test_every_collision_in_the_table_says_who_was_at_fault_and_why():
    runs = [_jsonable_summary(name, mode) for name in ("leader_brake", "ramp_behind") for mode in ("off",)]
    rows = scenario_cli.table_rows(runs, {})
    col = rows[0].index("at fault (why)")
    assert [r[col] for r in rows[1:]] == ["ego (ego hit its leader)", "other (the follower hit the ego)"]
    assert rows[0].index("standstill [s]") > col


def _jsonable_summary(name, mode):
    return scenario_cli._jsonable(_run(name, mode).summary())


def test_irregular_load_is_hit_without_supplementary_boxes_and_avoided_with_them():
    without = _run("irregular_load", "full", False).metrics
    with_ = _run("irregular_load", "full", True).metrics
    assert without["collision"] and without["collision_with"].startswith("truck:load")
    assert not with_["collision"]


def test_the_load_only_shows_up_as_a_supplementary_box_covering_it():
    """What the worker gets (the fleet's perception, fusion and ego exclusion): the truck's box, and only
    with supplementary boxes static boxes that cover its load."""
    sc = _short("irregular_load")
    world = closed_loop.ScenarioWorld(sc)
    # Move the ego close enough for the load to be inside the grid window.
    truck = world.others[0]
    world.ego = closed_loop.VehicleState(x_m=truck.x_m - 15.0, y_m=world.ego.y_m, yaw_rad=world.ego.yaw_rad,
                                         speed_mps=world.ego.speed_mps)
    ego_state = ego_state_of("ego", world.ego, sc.ego.params, (), 0)

    def worker_view(supplementary):
        p = closed_loop.perception_of(sc, supplementary)
        scene, rows, labels = perceive(world.bodies(0.0), {"ego": (world.ego.x_m, world.ego.y_m)}, p, 0,
                                       np.random.default_rng(0))
        n_sup = int(np.count_nonzero(rows[:, 7] == KIND_SUPPLEMENTARY))
        return obstacles_for(ego_state, scene, now_ns=0), n_sup, labels

    without, n0, labels0 = worker_view(False)
    with_, n1, labels1 = worker_view(True)
    assert len(labels0) == 1 + len(without) and len(labels1) == 1 + len(with_), \
        "the ego is in the scene (a track); the worker takes it out"
    assert n0 == 0 and len(without) == 1
    assert n1 >= 1 and len(with_) == 1 + n1
    load = shapely.Polygon(world.bodies(0.0)[1].parts()[1][1])
    boxes = [shapely.Polygon(box_corners(*o[:5])) for o in with_[1:]]
    assert shapely.union_all(boxes).buffer(1e-9).covers(load)
    assert all(o[5] == 0.0 and o[6] == 0.0 for o in with_[1:])


def test_a_run_is_reproducible():
    """No randomness and no wall clock in the loop. (Not bit-identical: the core keeps PIQP solver objects
    between calls, which can move a solution by an ulp depending on the previous call.)"""
    a = closed_loop.run(_short("ramp_left"), "full")
    b = closed_loop.run(_short("ramp_left"), "full")
    assert a.metrics["collision"] == b.metrics["collision"]
    for key in ("x_m", "y_m", "accel_mps2", "steer_rad"):
        np.testing.assert_allclose(a.trace[key], b.trace[key], rtol=1e-9, atol=1e-12)


# ---------------------------------------------------------------------------------------------- validation
def _raw(name: str) -> dict:
    return json.loads((scenario.SCENARIO_DIR / f"{name}.json").read_text())


@pytest.mark.parametrize(("edit", "path"), [
    (lambda d: d["vehicles"][0]["behaviour"].update(kynd="cut_in"), "vehicles[0].behaviour.kynd"),
    (lambda d: d.update(colour="red"), "colour"),
    (lambda d: d["road"].update(width_m=3.0), "road.width_m"),
    (lambda d: d["ego"]["vehicle"].update(mass_kg=1200), "ego.vehicle.mass_kg"),
    (lambda d: d["ego"]["planner"].update(politeness=0.5), "ego.planner.politeness"),
    (lambda d: d["road"]["centerline"]["segments"][1].update(radius=100),
     "road.centerline.segments[1].radius"),
])
def test_unknown_keys_are_rejected_with_their_path(edit, path):
    data = _raw("cut_in_curve")
    edit(data)
    with pytest.raises(ValueError, match=re.escape(path) + ": unknown key"):
        scenario.parse(data)


def test_unknown_key_deep_in_a_list_names_its_index():
    data = _raw("cut_in_right")
    data["vehicles"] += [copy.deepcopy(data["vehicles"][0]) for _ in range(2)]
    for i, v in enumerate(data["vehicles"]):
        v["id"] = f"bv{i}"
    data["vehicles"][2]["behaviour"]["jerk"] = 1.0
    with pytest.raises(ValueError, match=r"vehicles\[2\]\.behaviour\.jerk: unknown key"):
        scenario.parse(data)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda d: d["vehicles"][0]["behaviour"].update(kind="teleport"),
     r"vehicles\[0\]\.behaviour\.kind: must be one of"),
    (lambda d: d.update(dt_s=0.5), r"dt_s: must be <= 0.1"),
    (lambda d: d["ego"].update(speed_mps="fast"), r"ego\.speed_mps: must be a finite number"),
    (lambda d: d["ego"].update(speed_mps=True), r"ego\.speed_mps: must be a finite number"),
    (lambda d: d["road"].update(right_m=1.0), r"road\.right_m: must be <="),
    (lambda d: d["ego"].pop("planner"), r"ego\.planner: missing"),
    (lambda d: d["vehicles"][0].update(id="ego"), r"vehicles\[0\]\.id"),
    (lambda d: d["vehicles"].append(copy.deepcopy(d["vehicles"][0])), r"vehicles: ids must be unique"),
    (lambda d: d.update(vehicles={}), r"vehicles: must be a list"),
])
def test_bad_values_are_clear_errors(edit, message):
    data = _raw("cut_in_right")
    edit(data)
    with pytest.raises(ValueError, match=message):
        scenario.parse(data)


def test_load_names_the_file_and_lists_known_scenarios():
    with pytest.raises(ValueError, match=r"no scenario 'nope'.*leader_brake"):
        scenario.load("nope")


# ------------------------------------------------------------------------------------------------- CLI
def _cli(argv: list[str]) -> tuple[int, str]:
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = scenario_cli.main(argv)
    return rc, buf.getvalue()


def test_cli_list_and_run_json():
    rc, out = _cli(["list"])
    assert rc == 0 and all(name in out for name in ALL)
    rc, out = _cli(["run", "irregular_load", "--mode", "full", "--no-supplementary", "--short", "--json"])
    result = json.loads(out)
    assert rc == 0 and result["scenario"] == "irregular_load" and result["mode"] == "full"
    assert result["supplementary"] is False and result["collision"] is True


def test_cli_suite_writes_json_table_and_plots(tmp_path):
    rc, out = _cli(["suite", "--json", "--short", "--only", "mcct_cut_in", "--out", str(tmp_path)])
    assert rc == 0
    runs = json.loads(out)["runs"]
    assert [r["mode"] for r in runs] == ["off", "obstacles", "full"]
    for r in runs:
        assert {"scenario", "mode", "collision", "min_distance_m", "min_h", "max_lateral_offset_m",
                "road_departure", "road_departure_depth_m", "mean_abs_delta_accel_mps2", "fallbacks",
                "runtime_s", "collisions", "ego_at_fault", "fault_reason", "collision_kind", "standstill_s",
                "held_standstill_s"} <= set(r)
    assert runs[0]["collisions"][0]["ego_at_fault"] is False and runs[0]["collisions"][0]["other"] == "bv"
    assert json.loads((tmp_path / "results.json").read_text())["runs"] == runs
    assert (tmp_path / "results.md").read_text().startswith("| scenario | mode |")
    assert (tmp_path / "mcct_cut_in.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_unknown_scenario_is_an_error_not_a_traceback(capsys):
    assert scenario_cli.main(["run", "nope"]) == 2
    assert "no scenario 'nope'" in capsys.readouterr().err
