"""Laws of the fleet's pure parts: maps, scenarios, the vehicle agent (no network, no processes)."""

from __future__ import annotations

import copy
import json
import math
import time

import pytest
from shapely.geometry import Polygon

from revisor.errors import InputError
from revisor.fleet_scenarios import SCENARIOS_DIR, _resolve, list_scenarios, load_scenario
from revisor.geometry import box_corners
from revisor.maps import MAPS_DIR, list_maps, load_map, parse_map
from vehicle_agents.agent import WATCHDOG_S, VehicleAgent


def _fresh(cmd: tuple[float, float]) -> dict:
    return {"accel_mps2": cmd[0], "steer_rad": cmd[1], "status": "passthrough", "stamp_ns": time.time_ns()}


# ------------------------------------------------------------------ maps
@pytest.mark.parametrize("name", list_maps())
def test_every_map_file_loads_and_its_lanes_lie_on_its_roads(name: str) -> None:
    m = load_map(name)
    assert {"inner", "outer"} <= set(m.lanes)
    for lane in m.lanes.values():
        for x, y in lane.path.points_m[::5]:
            road, _, d = m.road_at(float(x), float(y))
            left, right = road.offsets_at(road.path.project(float(x), float(y)).s_m)
            assert right - 1e-6 <= d <= left + 1e-6, (name, lane.id, x, y)


def test_sandbox_dimensions_are_mini_vehicle_scale() -> None:
    m = load_map("mcct_sandbox")
    assert m.scale == 0.1 and m.lane_width_m == pytest.approx(0.4)
    assert m.vehicle.length_m == pytest.approx(0.45) and m.vehicle.width_m == pytest.approx(0.18)
    assert len(m.cameras) == 4
    full = load_map("full_size_loop")
    assert full.lane_width_m == pytest.approx(10 * m.lane_width_m)


def test_virtual_boundary_narrows_the_right_side_and_merge_widens_it() -> None:
    m = load_map("mcct_sandbox")
    top = m.road_request(0.0, 2.7)  # outer lane, middle of the top straight
    plain = m.road_request(5.0, 0.0)  # a curve
    merge = m.road_request(1.0, -3.1)  # the acceleration lane
    assert top["right_m"] == pytest.approx(-0.3) and plain["right_m"] == pytest.approx(-0.4)
    assert merge["right_m"] == pytest.approx(-0.8) and merge["road_id"] == "loop"
    assert m.road_request(-4.4, -3.9)["road_id"] == "ramp"
    # A vehicle centred in the outer lane still fits inside the virtual boundary.
    assert -0.2 - 0.5 * m.vehicle.width_m >= top["right_m"]


def test_map_unknown_key_is_rejected_with_its_path() -> None:
    data = json.loads((MAPS_DIR / "mcct_sandbox.json").read_text())
    bad = copy.deepcopy(data)
    bad["roads"][0]["zones"][1]["rigth_m"] = -0.2
    with pytest.raises(InputError, match=r"roads\[0\]\.zones\[1\]\.rigth_m: unknown key"):
        parse_map(bad)
    bad = copy.deepcopy(data)
    bad["lanes"][0]["polyline"][3] = [float("nan"), 0.0]
    with pytest.raises(InputError, match=r"lanes\[0\]\.polyline\[3\]"):
        parse_map(bad)
    bad = copy.deepcopy(data)
    bad["vehicle"]["accel_min_mps2"] = 1.0
    with pytest.raises(InputError, match=r"vehicle\.accel_min_mps2"):
        parse_map(bad)


def test_lane_lines_reach_the_request_inside_the_drivable_band_only() -> None:
    """The loop's lane line (offset 0 between its two lanes) is in every request on it; the ramp has
    one lane and none. A line outside the band or out of order is rejected with its path."""
    m = load_map("mcct_sandbox")
    assert m.road_request(5.0, 0.0)["lane_lines_m"] == (0.0,)
    assert m.road_request(-4.4, -3.9)["lane_lines_m"] == ()
    data = json.loads((MAPS_DIR / "mcct_sandbox.json").read_text())
    bad = copy.deepcopy(data)
    bad["roads"][0]["lane_lines_m"] = [0.5]  # beyond left_m 0.4
    with pytest.raises(InputError, match=r"roads\[0\]\.lane_lines_m\[0\]: 0.5 is not between"):
        parse_map(bad)
    bad["roads"][0]["lane_lines_m"] = [0.1, -0.1]
    with pytest.raises(InputError, match=r"roads\[0\]\.lane_lines_m\[1\]: -0.1 does not increase"):
        parse_map(bad)


# ------------------------------------------------------------------ scenarios
@pytest.mark.parametrize("name", list_scenarios())
def test_every_scenario_loads(name: str) -> None:
    sc = load_scenario(name, vehicles=None if name != "bench_long" else 20)
    assert sc.vehicles
    assert len({v.id for v in sc.vehicles}) == len(sc.vehicles)  # ids are unique


def test_scenario_unknown_key_is_rejected_with_its_path() -> None:
    raw = json.loads((SCENARIOS_DIR / "sandbox_fleet.json").read_text())
    raw["vehicles"][3]["disturbances"][0]["duraton_s"] = 2.0
    with pytest.raises(InputError, match=r"vehicles\[3\]\.disturbances\[0\]\.duraton_s: unknown key"):
        _resolve(raw, None, ())
    raw = json.loads((SCENARIOS_DIR / "sandbox_fleet.json").read_text())
    raw["vehicles"][0]["lane"] = "middle"
    with pytest.raises(InputError, match=r"vehicles\[0\]\.lane"):
        _resolve(raw, None, ())


def test_generated_fleet_is_deterministic_and_starts_without_overlap() -> None:
    a = load_scenario("sandbox_fleet", vehicles=24, external=["ext0"])
    b = load_scenario("sandbox_fleet", vehicles=24, external=["ext0"])
    assert [(v.id, v.lane, v.s_m) for v in a.vehicles] == [(v.id, v.lane, v.s_m) for v in b.vehicles]
    assert len(a.vehicles) == 25 and a.vehicle("ext0").external
    p = a.road_map.vehicle
    polys = []
    for v in a.vehicles:
        x, y, yaw = a.road_map.lanes[v.lane].path.pose_at(v.s_m)
        polys.append(Polygon(box_corners(x, y, p.length_m, p.width_m, yaw)))
    for i in range(len(polys)):
        for j in range(i + 1, len(polys)):
            assert not polys[i].intersects(polys[j]), (a.vehicles[i].id, a.vehicles[j].id)
    with pytest.raises(InputError, match="no room"):
        load_scenario("sandbox_fleet", vehicles=500)


def test_external_flag_turns_a_listed_vehicle_external() -> None:
    sc = load_scenario("sandbox_fleet", external=["v1"])
    assert sc.vehicle("v1").external and not sc.vehicle("v1").disturbances


# ------------------------------------------------------------------ agent
def _agent(vid: str = "v0", scenario: str = "sandbox_fleet") -> VehicleAgent:
    sc = load_scenario(scenario)
    return VehicleAgent(sc.vehicle(vid), sc.road_map, 0.0)


def test_agent_holds_still_until_a_revised_command_arrives() -> None:
    a = _agent()
    for k in range(50):
        a.nominal(k * 0.02, [])
        a.step(k * 0.02, 0.02)
    assert a.state.speed_mps == 0.0 and a.watchdog and a.state_message()["watchdog"] is True


def test_watchdog_brakes_to_a_stop_after_200_ms_without_revised_commands() -> None:
    a = _agent()
    t = 0.0
    for _ in range(200):  # 4 s driving on fresh revised commands = its own nominal
        t += 0.02
        a.on_revised(_fresh(a.nominal(t, [])), t)
        a.step(t, 0.02)
    assert a.state.speed_mps > 0.5 and not a.watchdog
    t_last = t
    while t < t_last + WATCHDOG_S - 0.03:
        t += 0.02
        a.step(t, 0.02)
    assert not a.watchdog
    v0 = a.state.speed_mps
    t += 0.04
    a.step(t, 0.02)
    assert a.watchdog
    stop_bound_s = v0 / -a.params.accel_min_mps2 + 4 * a.params.actuator_tau_s
    t_stop = None
    while t < t_last + 3.0:
        t += 0.02
        a.step(t, 0.02)
        if a.state.speed_mps == 0.0 and t_stop is None:
            t_stop = t
    assert t_stop is not None and t_stop - t_last <= WATCHDOG_S + stop_bound_s + 0.05


@pytest.mark.parametrize("bad", [
    {"accel_mps2": float("nan"), "steer_rad": 0.0},
    {"accel_mps2": "fast", "steer_rad": 0.0},
    {"steer_rad": 0.0},
    {"accel_mps2": 1.0, "steer_rad": 0.0, "id": "someone_else"},
])
def test_bad_revised_commands_are_rejected(bad: dict) -> None:
    a = _agent()
    reason = a.on_revised({**bad, "stamp_ns": time.time_ns()}, 0.0)
    assert reason and a.revised is None


def test_stale_revised_command_is_rejected() -> None:
    a = _agent()
    old = {"accel_mps2": 1.0, "steer_rad": 0.0, "status": "revised", "stamp_ns": time.time_ns() - int(0.5e9)}
    assert "stale" in (a.on_revised(old, 0.0) or "")


def test_pause_freezes_motion() -> None:
    a = _agent()
    a.on_revised(_fresh((1.0, 0.0)), 0.0)
    a.step(0.01, 0.02, paused=True)
    assert a.state.speed_mps == 0.0 and a.state_message(paused=True)["paused"] is True


def test_disturbances_brake_cut_in_and_external_refusal() -> None:
    a = _agent("b1")  # inner lane
    a.state = type(a.state)(a.state.x_m, a.state.y_m, a.state.yaw_rad, 1.0)
    assert a.disturb("cut_in", 0.0) is None and a.lane_id == "outer"
    a.disturb("brake", 0.1)
    accel, _ = a.nominal(0.15, [])
    assert accel == pytest.approx(a.params.accel_min_mps2)
    assert a.disturb("teleport", 0.2)
    ext = VehicleAgent(load_scenario("external_demo", external=["ext0"]).vehicle("ext0"),
                       load_map("mcct_sandbox"), 0.0)
    assert ext.disturb("brake", 0.0) and ext.nominal(0.0, []) is None


def test_ramp_vehicle_continues_on_the_outer_lane() -> None:
    a = _agent("r0")
    t = 0.0
    for _ in range(int(20 / 0.02)):
        t += 0.02
        a.on_revised(_fresh(a.nominal(t, [])), t)
        a.step(t, 0.02)
    assert a.lane_id == "outer"
    pr = a.road_map.lanes["outer"].path.project(a.state.x_m, a.state.y_m)
    assert abs(pr.d_m) < 0.05 and math.isfinite(a.state.speed_mps)
