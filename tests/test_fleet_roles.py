"""The hub and the vehicle process on their own (no worker, no perception): real router, real processes.

The hub serves the map to late joiners and announces itself; its admin space reports the port it got.
A vehicle process with nobody revising holds still on its watchdog, publishes its states at the configured
rate, obeys pause / disturb on ``revisor/control/sim`` and survives garbage on its revised keys.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from revisor import contract
from revisor.map_client import map_from_message
from tests.conftest import Procs, Recorder, node_failed, start_hub, wait_until


@pytest.fixture(scope="module")
def shared_hub(tmp_path_factory: pytest.TempPathFactory):
    """One hub for the tests that only observe it (and the vehicles they start and stop themselves)."""
    import zenoh

    from revisor.transport import client_config

    procs = Procs(tmp_path_factory.mktemp("roles"))
    session = None
    try:
        endpoint = start_hub(procs)[1]
        session = zenoh.open(client_config(endpoint))
        yield {"procs": procs, "endpoint": endpoint, "session": session}
    finally:
        if session is not None:
            session.close()
        procs.close()


def test_hub_serves_the_map_and_its_liveliness_to_late_joiners(shared_hub) -> None:
    hub, zsession = shared_hub["endpoint"], shared_hub["session"]
    time.sleep(0.5)  # join late (not a wait for anything: the map must still be served half a second on)
    replies = [r.ok for r in zsession.get(contract.key_map(), timeout=3.0) if r.ok is not None]
    assert len(replies) == 1
    road_map = map_from_message(replies[0].payload.to_bytes())
    assert road_map.name == "mcct_sandbox" and {"inner", "outer", "ramp"} <= set(road_map.lanes)
    seen: list[str] = []
    sub = zsession.liveliness().declare_subscriber(contract.ALL_ALIVE, lambda s: seen.append(str(s.key_expr)),
                                                   history=True)
    wait_until(lambda: contract.key_alive("hub", "router") in seen, 0.5, fail=False)  # within the old 0.5 s
    assert contract.key_alive("hub", "router") in seen
    sub.undeclare()
    # The admin space reports the port the router really got (it was asked for port 0).
    routers = [json.loads(r.ok.payload.to_string()) for r in zsession.get("@/*/router", timeout=3.0)
               if r.ok is not None]
    assert any(hub in info.get("locators", []) for info in routers), routers


def _start_vehicles(procs: Procs, hub: str, zsession):
    states = Recorder(zsession, contract.ALL_STATES)
    proc = procs.revisor("vehicles", "vehicles", "--connect", hub, "--scenario", "sandbox_fleet",
                         "--vehicles", "3", "--state-hz", "50")
    procs.wait_line(proc, "vehicles: running ", 20.0)
    # Publishing steadily: a quarter of a second of states (at 50 Hz) from each of the three vehicles.
    wait_until(lambda: (by := states.by_vehicle()).keys() == {"v0", "v1", "v2"}
               and all(len(rows) >= 12 for rows in by.values()), 10.0, "states from v0, v1 and v2")
    return {"proc": proc, "states": states, "session": zsession, "procs": procs}


@pytest.fixture
def vehicles(procs: Procs, hub: str, zsession):
    """Its own hub (the test disturbs the vehicles: pause, resume)."""
    v = _start_vehicles(procs, hub, zsession)
    yield v
    v["states"].close()


@pytest.fixture
def vehicles_on_shared_hub(shared_hub, tmp_path: Path, request: pytest.FixtureRequest):
    procs = Procs(tmp_path)
    v = None
    try:
        v = _start_vehicles(procs, shared_hub["endpoint"], shared_hub["session"])
        yield v
    finally:
        if v is not None:
            v["states"].close()
        try:
            if node_failed(request.node):
                procs.dump_logs()
        finally:
            procs.close()


def test_without_a_worker_vehicles_hold_still_on_their_watchdog(vehicles_on_shared_hub) -> None:
    vehicles = vehicles_on_shared_hub
    t0 = time.time()
    time.sleep(2.0)  # the measured window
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

    def latest_all(pred) -> bool:
        by = vehicles["states"].by_vehicle()
        return len(by) == 3 and all(pred(rows[-1][1]) for rows in by.values())
    wait_until(lambda: latest_all(lambda m: m["paused"]), 0.5, fail=False)  # within the old 0.5 s
    t_paused = time.time()
    time.sleep(0.5)  # the measured window: paused all along
    assert vehicles["proc"].poll() is None, vehicles["procs"].log_of(vehicles["proc"])
    paused = [m for t, _, m in vehicles["states"].snapshot() if t >= t_paused]
    assert paused and all(m["paused"] for m in paused)
    s.put(contract.key_sim_control(), contract.encode_json({"command": "resume"}))
    wait_until(lambda: latest_all(lambda m: not m["paused"]), 0.5, fail=False)
    t_resumed = time.time()
    time.sleep(0.3)  # the measured window: resumed all along
    resumed = [m for t, _, m in vehicles["states"].snapshot() if t >= t_resumed]
    assert resumed and not any(m["paused"] for m in resumed)
    assert "rejected" in vehicles["procs"].log_of(vehicles["proc"])
