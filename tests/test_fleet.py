"""The fleet as real processes over a real router: hub, perception, worker, two vehicle processes.

One fleet per module (startup costs seconds on 2 cores): the default sandbox scenario with 6 vehicles in two
processes (one of them a background vehicle that brakes hard at t = 8 s). The tests read the published
states and revised commands, in this order: no overlap, revised rate, then the worker is killed and every
vehicle must brake to a stop on its watchdog.
"""

from __future__ import annotations

import importlib.util
import itertools
import math
import signal
import time

import pytest

from revisor import contract
from revisor.transport import client_config
from tests.conftest import Procs, Recorder, first_overlap, start_hub
from vehicle_agents.agent import WATCHDOG_S

pytestmark = pytest.mark.skipif(importlib.util.find_spec("revision_worker.process") is None,
                                reason="revision_worker/process.py has not landed yet")

RUN_S = 14.0
VEHICLES = 6


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory):
    import zenoh

    procs = Procs(tmp_path_factory.mktemp("fleet"))
    try:
        _, endpoint = start_hub(procs)
        session = zenoh.open(client_config(endpoint))
        states = Recorder(session, contract.ALL_STATES)
        revised = Recorder(session, contract.ALL_REVISED)
        connect = ["--connect", endpoint]
        procs.revisor("perception", "perception", *connect, "--seed", "1", "--name", "bridge0")
        worker = procs.revisor("worker", "worker", *connect)
        common = ["vehicles", *connect, "--scenario", "sandbox_fleet", "--vehicles", str(VEHICLES)]
        procs.revisor("vehicles", *common, "--ids", "v0,v1,v2", "--name", "g0")
        procs.revisor("vehicles", *common, "--ids", "b0,v3,v4", "--name", "g1")
        t0 = time.time()
        time.sleep(RUN_S)
        yield {"procs": procs, "states": states, "revised": revised, "worker": worker, "t0": t0}
    finally:
        procs.close()
        with_logs = any(p.poll() not in (0, None, -15, -9) for _, p, _ in procs.started)
        if with_logs:
            procs.dump_logs()


def test_fleet_moves_and_no_two_vehicles_ever_overlap(fleet) -> None:
    states = fleet["states"].by_vehicle()
    assert sorted(states) == sorted(["v0", "v1", "v2", "b0", "v3", "v4"])
    hit = first_overlap(states)
    assert hit is None, f"vehicles {hit[1]} and {hit[2]} overlap by {hit[3]:.2e} m^2 at t={hit[0]:.2f}"
    # Not vacuous: every vehicle really drove (the brake disturbance included).
    for vid, rows in states.items():
        xs = [(m["x_m"], m["y_m"]) for _, m in rows]
        travelled = sum(math.dist(a, b) for a, b in itertools.pairwise(xs))
        assert travelled > 3.0, f"{vid} travelled only {travelled:.2f} m"


def test_every_vehicle_receives_revised_commands_at_20_hz(fleet) -> None:
    t0 = fleet["t0"]
    window = (t0 + 6.0, t0 + RUN_S - 0.5)
    by_vehicle = fleet["revised"].by_vehicle()
    for vid in ["v0", "v1", "v2", "b0", "v3", "v4"]:
        rx = [t for t, _ in by_vehicle.get(vid, []) if window[0] <= t <= window[1]]
        rate = len(rx) / (window[1] - window[0])
        assert rate >= 16.0, f"{vid}: {rate:.1f} revised commands/s, expected ~20"
        # Steady: 99 % of the gaps within two periods. (A single scheduling stall of a few hundred ms can
        # happen on a loaded 2-core machine; the watchdog then brakes, which is the point of it.)
        gaps = sorted(b - a for a, b in itertools.pairwise(rx))
        p99 = gaps[int(0.99 * (len(gaps) - 1))]
        assert p99 < 2 * 0.05 + 0.01, f"{vid}: p99 gap {p99 * 1e3:.0f} ms"
    # The vehicles (practically) never fell back on their watchdog once the worker was serving them.
    for vid, rows in fleet["states"].by_vehicle().items():
        late = [m for t, m in rows if window[0] <= t <= window[1]]
        tripped = sum(m["watchdog"] for m in late)
        assert late and tripped <= 0.02 * len(late), f"{vid}: watchdog in {tripped} of {len(late)} states"


def test_killing_the_worker_makes_every_vehicle_brake_to_a_stop(fleet) -> None:
    states = fleet["states"]
    before = {vid: rows[-1][1] for vid, rows in states.by_vehicle().items()}
    assert sum(m["speed_mps"] > 0.2 for m in before.values()) >= 4, "the fleet should be moving"
    t_kill = time.time()
    Procs.kill_group(fleet["worker"], signal.SIGKILL)
    time.sleep(2.5)
    for vid, rows in states.by_vehicle().items():
        after = [(m["stamp_ns"] * 1e-9, m) for _, m in rows if m["stamp_ns"] * 1e-9 >= t_kill]
        assert after, vid
        v_kill = before[vid]["speed_mps"]
        t_wd = next((t for t, m in after if m["watchdog"]), None)
        assert t_wd is not None and t_wd - t_kill <= WATCHDOG_S + 0.1, f"{vid}: watchdog at {t_wd}"
        # Full braking from v_kill, plus the actuator lag, plus one state period of slack.
        bound_s = WATCHDOG_S + v_kill / 3.0 + 0.35
        t_stop = next((t for t, m in after if m["speed_mps"] == 0.0), None)
        assert t_stop is not None and t_stop - t_kill <= bound_s, \
            f"{vid}: from {v_kill:.2f} m/s stopped after {None if t_stop is None else t_stop - t_kill} s"
        assert all(m["speed_mps"] == 0.0 for t, m in after if t > t_stop), f"{vid} moved again"
