"""The hub and the vehicle process on their own (no worker, no perception): real router, real processes.

The hub serves the map to late joiners and announces itself; its admin space reports the port it got.
A vehicle process with nobody revising holds still on its watchdog, publishes its states at the configured
rate, obeys pause / disturb on ``revisor/control/sim`` and survives garbage on its revised keys.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from revisor import contract
from revisor.map_client import map_from_message
from tests.conftest import Procs, Recorder


def test_hub_serves_the_map_and_its_liveliness_to_late_joiners(hub: str, zsession) -> None:
    time.sleep(0.5)  # join late
    replies = [r.ok for r in zsession.get(contract.key_map(), timeout=3.0) if r.ok is not None]
    assert len(replies) == 1
    road_map = map_from_message(replies[0].payload.to_bytes())
    assert road_map.name == "mcct_sandbox" and {"inner", "outer", "ramp"} <= set(road_map.lanes)
    seen: list[str] = []
    sub = zsession.liveliness().declare_subscriber(contract.ALL_ALIVE, lambda s: seen.append(str(s.key_expr)),
                                                   history=True)
    time.sleep(0.5)
    assert contract.key_alive("hub", "router") in seen
    sub.undeclare()
    # The admin space reports the port the router really got (it was asked for port 0).
    routers = [json.loads(r.ok.payload.to_string()) for r in zsession.get("@/*/router", timeout=3.0)
               if r.ok is not None]
    assert any(hub in info.get("locators", []) for info in routers), routers


@pytest.fixture
def vehicles(procs: Procs, hub: str, zsession):
    states = Recorder(zsession, contract.ALL_STATES)
    proc = procs.revisor("vehicles", "vehicles", "--connect", hub, "--scenario", "sandbox_fleet",
                         "--vehicles", "3", "--state-hz", "50")
    procs.wait_line(proc, "vehicles: running ", 20.0)
    time.sleep(1.5)
    return {"proc": proc, "states": states, "session": zsession, "procs": procs}


def test_without_a_worker_vehicles_hold_still_on_their_watchdog(vehicles) -> None:
    t0 = time.time()
    time.sleep(2.0)
    by = vehicles["states"].by_vehicle()
    assert sorted(by) == ["v0", "v1", "v2"]
    for vid, rows in by.items():
        recent = [m for t, m in rows if t >= t0]
        assert 40 <= len(recent) / 2.0 <= 60, f"{vid}: {len(recent) / 2.0:.0f} states/s, expected 50"
        assert all(m["watchdog"] and m["speed_mps"] == 0.0 for m in recent), vid
        fields = {"x_m", "y_m", "yaw_rad", "speed_mps", "length_m", "width_m", "wheelbase_m", "accel_mps2",
                  "steer_rad", "watchdog", "paused", "planner", "id", "stamp_ns", "seq", "schema"}
        assert fields <= set(recent[0])


def test_vehicle_process_survives_garbage_and_obeys_sim_control(vehicles) -> None:
    s = vehicles["session"]
    for payload in (b"{oops", b"[]", b'{"accel_mps2": NaN, "steer_rad": 0}', b"\x00\xff"):
        s.put(contract.key_revised("v0"), payload)
        s.put(contract.key_sim_control(), payload)
    s.put(contract.key_scene(), b"RVA1garbage")
    s.put(contract.key_scene(), contract.encode_array(np.full((2, 8), np.nan), labels=["x", "y"]))
    s.put(contract.key_scene(), contract.encode_array(np.zeros((2, 8)), labels=7))
    s.put(contract.key_sim_control(), contract.encode_json({"command": "disturb", "vehicle": ["v0"]}))
    s.put(contract.key_sim_control(), contract.encode_json({"command": "warp"}))
    s.put(contract.key_sim_control(), contract.encode_json({"command": "disturb", "vehicle": "nobody",
                                                            "kind": "brake"}))
    s.put(contract.key_sim_control(), contract.encode_json({"command": "pause"}))
    time.sleep(0.5)
    t_paused = time.time()
    time.sleep(0.5)
    assert vehicles["proc"].poll() is None, vehicles["procs"].log_of(vehicles["proc"])
    paused = [m for t, _, m in vehicles["states"].snapshot() if t >= t_paused]
    assert paused and all(m["paused"] for m in paused)
    s.put(contract.key_sim_control(), contract.encode_json({"command": "resume"}))
    time.sleep(0.5)
    t_resumed = time.time()
    time.sleep(0.3)
    resumed = [m for t, _, m in vehicles["states"].snapshot() if t >= t_resumed]
    assert resumed and not any(m["paused"] for m in resumed)
    assert "rejected" in vehicles["procs"].log_of(vehicles["proc"])
