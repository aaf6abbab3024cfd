"""`revisor up` leaves no process behind: after --duration, after SIGTERM, after its own SIGKILL (PDEATHSIG),
and it reports a dead child.

Processes are found by the hub endpoint in their command line (the launcher passes ``--connect EP`` to
every role, and the hub listens on a port chosen at run time, so nothing else on the machine matches).
"""

from __future__ import annotations

import os
import signal
import socket
import sys
from pathlib import Path

from tests.conftest import Procs, wait_until


def _processes_with(text: str) -> dict[int, str]:
    """pid -> command line of every live (non-zombie) process whose command line contains ``text``."""
    found = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if text in cmd and state != "Z":
            found[int(d.name)] = cmd
    return found


def _children_of(pid: int) -> set[int]:
    """Live (non-zombie) processes whose parent is ``pid``."""
    out = set()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.add(int(d.name))
    return out


def _alive(pids: set[int]) -> set[int]:
    left = set()
    for pid in pids:
        try:
            if (Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]) != "Z":
                left.add(pid)
        except OSError:
            pass
    return left


def _endpoint(procs: Procs, launcher) -> str:
    line = procs.wait_line(launcher, "revisor up: hub at ", 30.0)
    return line.split()[4]


READY = ("perception: ", "worker: ", "vehicles: running ")  # what each role prints once it runs


def _roles_ready(procs: Procs, launcher, timeout_s: float = 30.0, fail: bool = True) -> bool:
    """Wait until every role the launcher started has said it is running (their stdout is the launcher's)."""
    def ready() -> bool:
        lines = procs.log_of(launcher).splitlines()
        return all(any(line.startswith(p) for line in lines) for p in READY)
    return wait_until(ready, timeout_s, "every role to report it is running", fail=fail)


def _gone(endpoint: str, children: set[int]) -> bool:
    return _processes_with(endpoint) == {} and _alive(children) == set()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _up(procs: Procs, *extra: str):
    return procs.start("up", [sys.executable, "-m", "hub.cli", "up", "--listen", "tcp/127.0.0.1:0",
                              "--vehicles", "3", "--bridges", "1", *extra])


def test_up_with_duration_stops_everything(procs: Procs) -> None:
    launcher = _up(procs, "--duration", "5", "--no-dashboard")
    endpoint = _endpoint(procs, launcher)
    procs.wait_line(launcher, "revisor up: endpoint ", 30.0)
    # The roles running (not only started), but well inside the 5 s: a loaded machine may take longer.
    _roles_ready(procs, launcher, 3.0, fail=False)
    running = _processes_with(endpoint)
    children = _children_of(launcher.pid)  # hub, bridge, worker, vehicles
    assert len(running) >= 2 and len(children) >= 4, (running, children)
    assert launcher.wait(timeout=40) == 0
    assert "stopped; no process left" in procs.log_of(launcher)
    wait_until(lambda: _gone(endpoint, children), 0.3, fail=False)  # (within the 0.3 s it used to sleep)
    assert _processes_with(endpoint) == {} and _alive(children) == set()


def test_up_sigterm_stops_everything_and_reports_a_dead_child(procs: Procs) -> None:
    port = _free_port()
    launcher = _up(procs, "--dashboard-port", str(port))
    endpoint = _endpoint(procs, launcher)
    procs.wait_line(launcher, "revisor up: endpoint ", 30.0)
    _roles_ready(procs, launcher)
    running = _processes_with(endpoint)
    children = _children_of(launcher.pid)
    vehicles = [pid for pid, cmd in running.items() if " vehicles " in cmd]
    assert vehicles, running
    os.killpg(vehicles[0], signal.SIGKILL)  # a child dying on its own is logged, the rest keeps running
    procs.wait_line(launcher, "revisor up: vehicles", 5.0)
    wait_until(lambda: "exited unexpectedly" in procs.log_of(launcher), 5.0, fail=False)
    assert "exited unexpectedly" in procs.log_of(launcher)
    launcher.send_signal(signal.SIGTERM)
    assert launcher.wait(timeout=30) == 0
    wait_until(lambda: _gone(endpoint, children), 0.3, fail=False)  # (within the 0.3 s it used to sleep)
    left = _processes_with(endpoint)
    assert left == {} and _alive(children) == set(), left
    for pid in running:
        assert not Path(f"/proc/{pid}").exists() or "Z" in Path(f"/proc/{pid}/stat").read_text()


def test_a_killed_launcher_takes_its_children_with_it(procs: Procs) -> None:
    launcher = _up(procs, "--no-dashboard")
    endpoint = _endpoint(procs, launcher)
    procs.wait_line(launcher, "revisor up: endpoint ", 30.0)
    _roles_ready(procs, launcher)
    children = _children_of(launcher.pid)  # the hub too (its command line has port 0, not the endpoint)
    assert len(children) >= 4 and set(_processes_with(endpoint)) <= children
    launcher.kill()  # SIGKILL: no chance to stop anything itself; PDEATHSIG must do it
    launcher.wait(timeout=5)
    wait_until(lambda: not _alive(children), 5.0, fail=False)
    assert _alive(children) == set()
    assert _processes_with(endpoint) == {}
