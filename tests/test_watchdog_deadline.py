"""The vehicle's watchdog fires at its deadline, not on the next physics tick after it.

A real `revisor vehicles` process (one vehicle, physics and states at 7 Hz: 143 ms ticks) on a real hub
gets fallback commands from this test at 50 Hz for 1 s, then none. The first state saying ``watchdog``
must be stamped within 200 ms (the timeout) + a small allowance of the arrival of the last command it
applied (``cmd_rx_ns``). Checked only on the tick, it would come two ticks (286 ms) after that arrival.
"""

from __future__ import annotations

import time

import zenoh

from revisor import contract
from revisor.transport import client_config
from tests.conftest import Procs, Recorder, start_hub, wait_until
from vehicle_agents.agent import WATCHDOG_S

TICK_HZ = 7.0  # 143 ms: the watchdog deadline (200 ms) falls between the 2nd tick (286 ms) and the 1st
ALLOWANCE_S = 0.06  # scheduling on a loaded CI box; still well below 2 ticks - 200 ms = 86 ms


def test_the_watchdog_fires_at_its_deadline_between_physics_ticks(procs: Procs) -> None:
    _, endpoint = start_hub(procs)
    procs.revisor("vehicles", "vehicles", "--connect", endpoint, "--scenario", "sandbox_fleet", "--ids", "v0",
                  "--physics-hz", str(TICK_HZ), "--state-hz", str(TICK_HZ))
    session = zenoh.open(client_config(endpoint))
    try:
        states = Recorder(session, contract.key_state("v0"))
        wait_until(lambda: len(states.snapshot()) >= 2, 30.0, "v0's states")
        pub = session.declare_publisher(contract.key_revised("v0"))
        t_end = time.monotonic() + 1.0
        seq = 0
        while time.monotonic() < t_end:  # fallbacks: always applied, whatever the inputs
            seq += 1
            pub.put(contract.encode_json(contract.stamp(
                {"accel_mps2": -0.5, "steer_rad": 0.0, "status": "fallback", "worker": "test"}, seq, "v0")))
            time.sleep(0.02)
        t_stop_ns = time.time_ns()
        wait_until(lambda: any(m["watchdog"] and m["stamp_ns"] > t_stop_ns for _, _, m in states.snapshot()),
                   5.0, "the watchdog")
        rows = [m for _, _, m in states.snapshot()]
        first = next(i for i, m in enumerate(rows) if m["watchdog"] and m["stamp_ns"] > t_stop_ns)
        last_rx_ns = max(m["cmd_rx_ns"] for m in rows[:first] if m.get("cmd_rx_ns"))
        late_s = (rows[first]["stamp_ns"] - last_rx_ns) * 1e-9
        assert WATCHDOG_S <= late_s <= WATCHDOG_S + ALLOWANCE_S, f"watchdog {late_s * 1e3:.0f} ms after"
    finally:
        session.close()
