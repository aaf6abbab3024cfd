"""`revisor up --replay`: a CommonRoad recording played over Zenoh around an ego the worker revises.

Real processes (hub serving the scenario's lanelets as the map, perception bridge, worker, the replay
process) on a free loopback port, stopped by the launcher and, whatever happens, by the fixture."""

from __future__ import annotations

import signal
import sys
from pathlib import Path

import pytest

from tests.conftest import Procs, Recorder, wait_until

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ngsim-commonroad"
pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason=f"the NGSIM CommonRoad data set is not at {DATA}")


def test_up_replay_serves_real_lanes_replays_traffic_and_revises_the_ego(procs: Procs) -> None:
    import zenoh

    from revisor import contract
    from revisor.map_client import fetch_map
    from revisor.transport import client_config

    xml = DATA / "USA_US101-10_1_T-1.xml"
    launcher = procs.start("up", [sys.executable, "-m", "hub.cli", "up", "--replay", str(xml), "--ego", "500",
                                  "--listen", "tcp/127.0.0.1:0", "--bridges", "1", "--no-dashboard",
                                  "--loop", "--duration", "120"])
    endpoint = procs.wait_line(launcher, "revisor up: hub at ", 60.0).split()[4]
    procs.wait_line(launcher, "revisor up: endpoint ", 60.0)
    session = zenoh.open(client_config(endpoint))
    try:
        road_map = fetch_map(session)
        assert road_map.name == "USA_US101-10_1_T-1" and len(road_map.roads) == 12  # the real lanelets
        states = Recorder(session, contract.key_state("**"))
        revised = Recorder(session, contract.key_revised("ego"))

        def served() -> bool:
            procs.check_alive()
            return len(revised.snapshot()) >= 20 and len(states.by_vehicle()) >= 10
        wait_until(served, 60.0, "the ego's revised commands and the replayed vehicles' states")
        by = states.by_vehicle()
        roles = {vid: msgs[-1][1].get("role") for vid, msgs in by.items()}
        assert roles.pop("ego") == "ego"
        assert set(roles.values()) == {"replayed"} and len(roles) >= 10, roles
        assert "r500" not in roles  # the recorded vehicle the ego took over is not replayed
        cmds = [m for _, _, m in revised.snapshot()]
        assert {m["status"] for m in cmds} <= {"passthrough", "revised", "fallback"}
        assert all(m["id"] == "ego" and m["nominal"] is not None for m in cmds)
        # the ego applies them: its watchdog releases and it drives on the recorded road
        wait_until(lambda: any(not m.get("watchdog") and m["speed_mps"] > 1.0
                               for _, m in states.by_vehicle()["ego"]), 20.0, "the ego driving on revisions")
        states.close()
        revised.close()
    finally:
        session.close()
    launcher.send_signal(signal.SIGTERM)  # the launcher stops every process it started
    assert launcher.wait(timeout=30) == 0
    assert "stopped; no process left" in procs.log_of(launcher)
