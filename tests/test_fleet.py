"""The fleet as real processes over a real router: hub, perception, worker, two vehicle processes.

One fleet per module (startup costs seconds on 2 cores), one experiment run by the fixture and only observed
by the tests (so they pass alone and in any order): the default sandbox scenario with 6 vehicles in two
processes (one of them a background vehicle that brakes hard at t = 8 s). The fleet drives until the worker
has served every vehicle for the measuring window and the brake is over; then the fixture kills the worker
and records the fleet braking to a stop on its watchdog, and stops the fleet. The tests read the published
states and revised commands: no overlap and the revised rate while the worker ran, every vehicle's
watchdog stop after it was killed.
"""

from __future__ import annotations

import itertools
import math
import signal
import time

import pytest

from revisor import contract
from revisor.transport import client_config
from tests.conftest import Procs, Recorder, first_overlap, start_hub, wait_until
from vehicle_agents.agent import WATCHDOG_S

WINDOW_S = 7.5  # revised rate and watchdog share measured over this window ...
SETTLE_S = 1.0  # ... starting at least this long after the worker first served every vehicle
BRAKE_AFTER_S = 2.0  # the fleet keeps driving this long after b0's scripted brake is over (followers react)
AFTER_KILL_S = 2.5  # what happens after the worker is killed is recorded for this long
IDS = ["v0", "v1", "v2", "b0", "v3", "v4"]
VEHICLES = len(IDS)


def _served(revised: Recorder) -> float | None:
    """The arrival time of the first revised command by which every vehicle had been served (or None)."""
    by = revised.by_vehicle()
    return max(by[vid][0][0] for vid in IDS) if all(by.get(vid) for vid in IDS) else None


def _brake_over(states: Recorder) -> float | None:
    """When b0 published its first state without the scripted brake after one with it (or None)."""
    braking = False
    for t, m in states.by_vehicle().get("b0", []):
        if m.get("disturbance") == "brake":
            braking = True
        elif braking:
            return t
    return None


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory):
    import zenoh

    procs = Procs(tmp_path_factory.mktemp("fleet"))
    session = None
    ready = False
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
        t_launch = time.time()

        def alive_and(cond):
            procs.check_alive()
            return cond()
        t_served = wait_until(lambda: alive_and(lambda: _served(revised)), 60.0, "every vehicle served")
        # Drive on until b0's brake (t = 8 s of its process) has been over for BRAKE_AFTER_S, so that the
        # disturbance and the followers' answer to it are part of the run, and at least until the measuring
        # window (the last WINDOW_S but half a second before the kill) lies SETTLE_S after every vehicle
        # was first served.
        wait_until(lambda: alive_and(lambda: (t := _brake_over(states)) is not None and time.time() >= max(
            t + BRAKE_AFTER_S, t_served + SETTLE_S + WINDOW_S + 0.5)), 60.0, "the run with b0's brake")
        t_kill = time.time()
        print(f"fleet: every vehicle served {t_served - t_launch:.1f} s after the launch, b0's brake over at "
              f"{_brake_over(states) - t_launch:.1f} s, worker killed at {t_kill - t_launch:.1f} s")
        Procs.kill_group(worker, signal.SIGKILL)
        time.sleep(AFTER_KILL_S)  # a measured window: the watchdog stops and that nobody moves again
        procs.close()
        window = (t_kill - 0.5 - WINDOW_S, t_kill - 0.5)
        ready = True
        yield {"states": states, "revised": revised, "window": window, "t_kill": t_kill}
    finally:
        procs.close()
        if not ready or any(p.poll() not in (0, None, -15, -9) for _, p, _ in procs.started):
            procs.dump_logs()
        if session is not None:
            session.close()


def _before_kill(fleet) -> dict[str, list[tuple[float, dict]]]:
    return {vid: [(t, m) for t, m in rows if t < fleet["t_kill"]]
            for vid, rows in fleet["states"].by_vehicle().items()}


def test_fleet_moves_and_no_two_vehicles_ever_overlap(fleet) -> None:
    states = _before_kill(fleet)
    assert sorted(states) == sorted(IDS)
    hit = first_overlap(states)
    assert hit is None, f"vehicles {hit[1]} and {hit[2]} overlap by {hit[3]:.2e} m^2 at t={hit[0]:.2f}"
    # Not vacuous: every vehicle really drove (the brake disturbance included).
    for vid, rows in states.items():
        xs = [(m["x_m"], m["y_m"]) for _, m in rows]
        travelled = sum(math.dist(a, b) for a, b in itertools.pairwise(xs))
        assert travelled > 3.0, f"{vid} travelled only {travelled:.2f} m"


def test_every_vehicle_receives_revised_commands_at_20_hz(fleet) -> None:
    window = fleet["window"]
    by_vehicle = fleet["revised"].by_vehicle()
    for vid in IDS:
        rx = [t for t, _ in by_vehicle.get(vid, []) if window[0] <= t <= window[1]]
        rate = len(rx) / (window[1] - window[0])
        assert rate >= 16.0, f"{vid}: {rate:.1f} revised commands/s, expected ~20"
        # Steady: 99 % of the gaps within two periods. (A single scheduling stall of a few hundred ms can
        # happen on a loaded 2-core machine; the watchdog then brakes, which is the point of it.)
        gaps = sorted(b - a for a, b in itertools.pairwise(rx))
        p99 = gaps[int(0.99 * (len(gaps) - 1))]
        assert p99 < 2 * 0.05 + 0.01, f"{vid}: p99 gap {p99 * 1e3:.0f} ms"
    # The vehicles (practically) never fell back on their watchdog once the worker was serving them.
    for vid, rows in _before_kill(fleet).items():
        late = [m for t, m in rows if window[0] <= t <= window[1]]
        tripped = sum(m["watchdog"] for m in late)
        assert late and tripped <= 0.02 * len(late), f"{vid}: watchdog in {tripped} of {len(late)} states"


def test_killing_the_worker_makes_every_vehicle_brake_to_a_stop(fleet) -> None:
    states = fleet["states"]
    before = {vid: rows[-1][1] for vid, rows in _before_kill(fleet).items()}
    assert sum(m["speed_mps"] > 0.2 for m in before.values()) >= 4, "the fleet should be moving"
    t_kill = fleet["t_kill"]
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
