"""`revisor up --secure` over real processes and a real router: anonymous and wrong-password clients are
refused; every wrong-role put (a revised command, the control keys, another vehicle's state, another
vehicle's nominal, a map queryable) delivers 0 messages; the secure fleet still drives (revised commands
arrive); and `--listen` beyond loopback without --secure refuses to start."""

from __future__ import annotations

import contextlib
import itertools
import json
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from revisor import contract
from tests.conftest import REPO, Procs, wait_until

ATTEMPTS = 40  # puts per forbidden key and credential


def _open(path: Path | None, endpoint: str, user: str | None = None, password: str | None = None,
          timeout_ms: int = 1500, tls: dict | None = None) -> zenoh.Session:
    if path is not None:
        cfg = zenoh.Config.from_file(str(path))
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"client"')
        cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        if tls is not None:
            cfg.insert_json5("transport/link/tls", json.dumps(tls))
        if user is not None:
            cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
            cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    cfg.insert_json5("connect/timeout_ms", str(timeout_ms))
    cfg.insert_json5("connect/exit_on_failure", "true")
    return zenoh.open(cfg)


class Seen:
    """Every sample under revisor/** that an observer with the operator's credential receives."""

    def __init__(self, session: zenoh.Session) -> None:
        self.samples: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(f"{contract.PREFIX}/**", self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def marked(self, mark: bytes) -> list[str]:
        with self._lock:
            return [k for k, p in self.samples if mark in p]

    def arrived_keys(self) -> set[str]:
        with self._lock:
            return {k for k, _ in self.samples}


@pytest.mark.parametrize("tls", [False, True], ids=["usrpwd", "mtls"])
def test_the_secure_fleet_drives_and_refuses_every_wrong_role(procs: Procs, tmp_path: Path, tls: bool):
    secrets = tmp_path / "secrets"
    up = procs.revisor("up", "up", "--secure", "--secrets", str(secrets), "--listen", "tcp/127.0.0.1:0",
                       "--no-dashboard", "--vehicles", "4", "--bridges", "1", *(["--tls"] if tls else []))
    endpoint = procs.wait_line(up, "revisor up: endpoint ", 60.0).split()[3]
    assert endpoint.startswith("tls/" if tls else "tcp/")
    files = sorted(p.name for p in secrets.iterdir())
    for name in ("router.json5", "users.txt", "dashboard.json5", "worker.json5", "perception.json5",
                 "vehicles-g0.json5", "hub.json5"):
        assert name in files, files
        assert stat.S_IMODE((secrets / name).stat().st_mode) == 0o600
    users = dict(line.split(":", 1) for line in (secrets / "users.txt").read_text().split())

    # Anonymous and wrong-password clients never get a session (with TLS: not even with the CA).
    tls_ca = {"root_ca_certificate": str(secrets / "tls" / "ca.pem")} if tls else None
    with pytest.raises(zenoh.ZError):
        _open(None, endpoint, tls=tls_ca).close()
    with pytest.raises(zenoh.ZError):
        _open(None, endpoint, "worker", users["worker"] + "x", tls=tls_ca).close()
    if tls:  # the right password but no client certificate
        with pytest.raises(zenoh.ZError):
            _open(None, endpoint, "worker", users["worker"], tls=tls_ca).close()

    observer = _open(secrets / "dashboard.json5", endpoint, timeout_ms=10_000)
    seen = Seen(observer)
    sessions = [observer]
    try:
        # The secure fleet drives: every vehicle gets revised commands from the worker.
        def served() -> bool:
            procs.check_alive()
            want = {contract.key_revised(v) for v in ("v0", "v1", "v2", "b0")}
            return want <= seen.arrived_keys()
        wait_until(served, 90.0, "revised commands for every vehicle of the secure fleet")

        # Every forbidden put, from each credential that must not make it (valid envelopes, marked).
        mark = b"ATTACK"
        now = time.time_ns()
        revised = json.dumps({"id": "v0", "stamp_ns": now, "seq": 1, "schema": 1, "accel_mps2": 1.5,
                              "steer_rad": 0.5, "status": "revised", "worker": "ATTACK"}).encode()
        state = json.dumps({"id": "v1", "stamp_ns": now, "seq": 1, "schema": 1, "x_m": 1.0, "y_m": 1.0,
                            "yaw_rad": 0.0, "speed_mps": 0.0, "length_m": 0.45, "width_m": 0.18,
                            "wheelbase_m": 0.27, "role": "ATTACK"}).encode()
        nominal = json.dumps({"id": "v1", "stamp_ns": now, "seq": 1, "schema": 1, "accel_mps2": 1.5,
                              "steer_rad": 0.5, "planner": "ATTACK"}).encode()
        attempts = {
            "vehicles-g0": [(contract.key_revised("v0"), revised), (contract.key_sim_control(),
                            b'{"command": "pause", "id": "ATTACK"}'), (contract.key_worker_mode(),
                            b'{"mode": "off", "id": "ATTACK"}'), (contract.key_state("fz1"), state),
                            (contract.key_scene(), b"ATTACK")],
            "perception": [(contract.key_revised("v0"), revised), (contract.key_state("v1"), state),
                           (contract.key_nominal("v1"), nominal)],
            "worker": [(contract.key_state("v1"), state), (contract.key_nominal("v1"), nominal),
                       (contract.key_sim_control(), b'{"command": "pause", "id": "ATTACK"}'),
                       (contract.key_worker_mode(), b'{"mode": "off", "id": "ATTACK"}')],
            "dashboard": [(contract.key_revised("v0"), revised), (contract.key_state("v1"), state),
                          (contract.key_nominal("v1"), nominal)],
        }
        counts: dict[str, int] = {}
        for user, puts in attempts.items():
            s = _open(secrets / f"{user}.json5", endpoint, timeout_ms=10_000)
            sessions.append(s)
            if user != "dashboard":  # (the observer itself is the dashboard credential)
                queryable = s.declare_queryable(contract.key_map(), lambda q: q.reply(contract.key_map(),
                                                                                       b"ATTACK"))
            for _ in range(ATTEMPTS):
                for key, payload in puts:
                    s.put(key, payload)
                    counts[key] = counts.get(key, 0) + 1
                time.sleep(0.01)
        # A positive control on the same path: the operator may put on control/sim (a harmless resume).
        observer.put(contract.key_sim_control(), b'{"command": "resume", "id": "OPERATOR"}')
        wait_until(lambda: seen.marked(b"OPERATOR"), 5.0, "the operator's own control message")
        time.sleep(0.5)
        leaked = seen.marked(mark)
        print("forbidden puts per key:", counts, "delivered:", len(leaked))
        assert leaked == [], leaked
        # Nobody but the hub answers on revisor/map.
        replies = [r.ok.payload.to_bytes() for r in observer.get(contract.key_map(), timeout=3.0) if r.ok]
        assert len(replies) == 1 and b"ATTACK" not in replies[0]
        del queryable
        # ... and the fleet is still served.
        t = time.time()
        before = len(seen.samples)
        wait_until(lambda: len(seen.samples) > before + 50, 10.0, "traffic after the attempts")
        assert time.time() - t < 10.0
    finally:
        for s in sessions:
            with contextlib.suppress(Exception):
                s.close()


def test_listening_beyond_loopback_without_secure_refuses_to_start():
    out = subprocess.run([sys.executable, "-m", "hub.cli", "up", "--listen", "tcp/0.0.0.0:0", "--duration",
                          "1"], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "--secure" in out.stderr


def test_an_outside_planner_drives_its_own_vehicle_with_its_credential_and_nothing_else(procs: Procs,
                                                                                       tmp_path: Path):
    """The example planner with `--config DIR/planner-ext0.json5` drives ext0 (its nominals revised and
    applied); the same credential's nominals for another vehicle and its revised commands deliver 0."""
    secrets = tmp_path / "secrets"
    up = procs.revisor("up", "up", "--secure", "--secrets", str(secrets), "--listen", "tcp/127.0.0.1:0",
                       "--no-dashboard", "--scenario", "external_demo", "--external", "ext0", "--bridges",
                       "1")
    endpoint = procs.wait_line(up, "revisor up: endpoint ", 60.0).split()[3]
    cfg = secrets / "planner-ext0.json5"
    assert stat.S_IMODE(cfg.stat().st_mode) == 0o600
    observer = _open(secrets / "dashboard.json5", endpoint, timeout_ms=10_000)
    seen = Seen(observer)
    attacker = _open(cfg, endpoint, timeout_ms=10_000)
    try:
        # The worker first (its start-up takes seconds on a loaded box): then the planner's window counts.
        wait_until(lambda: (procs.check_alive(), contract.key_revised("v0") in seen.arrived_keys())[1], 90.0,
                   "the worker serving the built-in vehicles")
        planner = procs.start("planner", [sys.executable, "examples/external_planner.py", "--id", "ext0",
                                          "--config", str(cfg), "--duration", "8", "--quiet"])
        now = time.time_ns()
        for i in range(ATTEMPTS):
            attacker.put(contract.key_nominal("v0"), json.dumps(
                {"id": "v0", "stamp_ns": now, "seq": i, "schema": 1, "accel_mps2": 1.0, "steer_rad": 0.3,
                 "planner": "ATTACK"}).encode())
            attacker.put(contract.key_revised("ext0"), json.dumps(
                {"id": "ext0", "stamp_ns": now, "seq": i, "schema": 1, "accel_mps2": 1.0, "steer_rad": 0.3,
                 "status": "revised", "worker": "ATTACK"}).encode())
            time.sleep(0.01)
        planner.wait(timeout=60)
        summary = json.loads(procs.wait_line(planner, "summary ", 5.0).split(" ", 1)[1])
        print("planner summary", summary)
        assert summary["nominal_sent"] > 0 and summary["revised_received"] > 0
        assert seen.marked(b"ATTACK") == []
        assert contract.key_nominal("ext0") in seen.arrived_keys()  # its own nominals did go through
    finally:
        attacker.close()
        observer.close()


def _child_pid(parent: int, *argv_has: str) -> int:
    """The PID of ``parent``'s child process whose command line holds every one of ``argv_has``."""
    for task in Path(f"/proc/{parent}/task").iterdir():
        for child in (task / "children").read_text().split():
            argv = Path(f"/proc/{child}/cmdline").read_bytes().decode(errors="replace").split("\0")
            if all(a in argv for a in argv_has):
                return int(child)
    raise AssertionError(f"no child of {parent} with {argv_has}")


def test_a_secure_pool_forms_and_the_other_worker_takes_over_a_killed_one(procs: Procs, tmp_path: Path):
    """`--secure --workers 2`: the workers' heartbeats and liveliness tokens pass the ACL (each vehicle is
    served by its rendezvous owner only, so each worker saw the other), and after a SIGKILL of the one
    serving more vehicles the other serves them within 300 ms (+ this machine's own stalls, measured in
    the same run as in tests/test_faults.py)."""
    import os
    import signal

    from revision_worker.pool import rendezvous_owner
    from tests.conftest import Recorder

    ids, workers = ["v0", "v1", "v2", "b0"], ["w0", "w1"]
    owner = {v: rendezvous_owner(v, workers) for v in ids}
    victim = max(workers, key=lambda w: sum(o == w for o in owner.values()))
    other = next(w for w in workers if w != victim)
    secrets = tmp_path / "secrets"
    up = procs.revisor("up", "up", "--secure", "--secrets", str(secrets), "--listen", "tcp/127.0.0.1:0",
                       "--no-dashboard", "--vehicles", str(len(ids)), "--bridges", "1", "--workers", "2",
                       "--no-restart")
    endpoint = procs.wait_line(up, "revisor up: endpoint ", 60.0).split()[3]
    observer = _open(secrets / "dashboard.json5", endpoint, timeout_ms=10_000)
    try:
        revised = Recorder(observer, contract.ALL_REVISED)

        def senders(t_a: float, t_b: float) -> dict[str, set[str]]:
            out: dict[str, set[str]] = {v: set() for v in ids}
            for t, key, m in revised.snapshot():
                if t_a < t <= t_b and m.get("status") != "fallback":
                    out.setdefault(key.split("/")[2], set()).add(m.get("worker"))
            return out

        def pool_formed() -> bool:
            procs.check_alive()
            now = time.time()
            return all(s == {owner[v]} for v, s in senders(now - 0.5, now).items())
        wait_until(pool_formed, 90.0, "each vehicle served by its rendezvous owner only")
        t_quiet = time.time()
        time.sleep(1.5)
        by = revised.by_vehicle()
        ambient = max(b - a for v in ids for a, b in itertools.pairwise(
            [t_quiet, *[t for t, _ in by.get(v, []) if t_quiet <= t], time.time()]))
        t_kill = time.time()
        os.kill(_child_pid(up.pid, "worker", "--name", victim), signal.SIGKILL)
        time.sleep(1.5)
        slack = max(0.0, ambient - 0.1)
        took = {vid: next((t - t_kill for t, key, m in revised.snapshot() if t > t_kill
                           and key.split("/")[2] == vid and m.get("worker") == other), None)
                for vid in ids if owner[vid] == victim}
        print(f"secure pool: {victim} killed, {other} served its vehicles after {took} s "
              f"(ambient stalls {ambient:.3f} s)")
        for vid, t in took.items():
            assert t is not None and t <= 0.3 + slack, f"{vid}: served by {other} after {t} s"
    finally:
        observer.close()
