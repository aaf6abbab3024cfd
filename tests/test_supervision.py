"""`revisor up` supervises its children: a role that dies is started again (with back-off, logged), the hub
included, on the endpoint it really listened on; the pool of two workers covers for a dead one meanwhile.

One launcher (``revisor up --workers 2 --vehicles 4 --bridges 1 --no-dashboard`` on a free port): a worker
is SIGKILLed (the other serves its vehicles at once, none reaches its watchdog; the launcher restarts it),
then the hub (restarted on the same endpoint; every client reconnects by itself; the fleet drives again
within 5 s of the new hub). SIGTERM then leaves no process behind, the restarted ones included.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import zenoh

from revisor import contract
from revisor.transport import client_config
from tests.conftest import Procs, Recorder, wait_until
from tests.test_fleet_launcher import _children_of, _endpoint, _processes_with, _roles_ready, _up

HUB_BACK_S = 5.0


def _role_pids(launcher_pid: int, role: str) -> list[int]:
    out = []
    for pid in _children_of(launcher_pid):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if len(cmd) > 3 and cmd[3].decode() == role:
            out.append(pid)
    return out


def _moving_and_served(states: Recorder, revised: Recorder, after_t: float, ids: set[str]) -> bool:
    served = {k.split("/")[2] for t, k, m in revised.snapshot() if t > after_t and m["status"] != "fallback"}
    moving = {k.split("/")[2] for t, k, m in states.snapshot() if t > after_t and m["speed_mps"] > 0.05}
    return ids <= served and len(moving) >= len(ids) - 1


def test_up_restarts_a_dead_worker_and_the_hub_and_the_fleet_drives_on(procs: Procs) -> None:
    launcher = _up(procs, "--vehicles", "4", "--workers", "2", "--no-dashboard")
    endpoint = _endpoint(procs, launcher)
    procs.wait_line(launcher, "revisor up: endpoint ", 30.0)
    _roles_ready(procs, launcher)
    session = zenoh.open(client_config(endpoint))
    try:
        states = Recorder(session, contract.ALL_STATES)
        revised = Recorder(session, contract.ALL_REVISED)
        wait_until(lambda: len(revised.by_vehicle()) == 4, 30.0, "every vehicle served")
        ids = set(revised.by_vehicle())
        wait_until(lambda: _moving_and_served(states, revised, time.time() - 0.5, ids), 30.0, "driving")

        # a worker dies: the other covers, the launcher restarts it
        workers = _role_pids(launcher.pid, "worker")
        assert len(workers) == 2, workers
        t_kill = time.time()
        os.killpg(workers[0], signal.SIGKILL)
        wait_until(lambda: "worker restarted" in procs.log_of(launcher), 10.0, "the worker restarted")
        time.sleep(1.0)
        after = [m for t, _, m in states.snapshot() if t_kill + 0.05 <= m["stamp_ns"] * 1e-9 <= t_kill + 1.0]
        assert after and not any(m["watchdog"] for m in after), "a vehicle reached its watchdog"
        assert len(_role_pids(launcher.pid, "worker")) == 2

        # the hub dies: restarted on the same endpoint, the clients come back by themselves
        hub = _role_pids(launcher.pid, "hub")
        assert len(hub) == 1
        os.killpg(hub[0], signal.SIGKILL)
        wait_until(lambda: "hub restarted" in procs.log_of(launcher), 10.0, "the hub restarted")
        t_hub = time.time()
        wait_until(lambda: _moving_and_served(states, revised, t_hub, ids), 20.0, "the fleet driving again")
        back_s = time.time() - t_hub
        print(f"supervision: the fleet drove again {back_s:.2f} s after the launcher restarted the hub")
        assert back_s <= HUB_BACK_S
        assert "restarting in" in procs.log_of(launcher)
    finally:
        session.close()
    launcher.send_signal(signal.SIGTERM)
    assert launcher.wait(timeout=30) == 0
    wait_until(lambda: not _processes_with(endpoint), 5.0, fail=False)
    assert _processes_with(endpoint) == {}
