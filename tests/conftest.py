"""Shared fixtures for tests with real processes: a real hub on a free loopback port, process-group cleanup.

* :class:`Procs` starts ``revisor ROLE ...`` (or any argv) as subprocesses, each in its own session/process
  group, with stdout+stderr to a log file; at teardown every group gets SIGTERM, then SIGKILL — also when
  the test failed. The logs are printed on failure (pytest shows captured stdout).
* ``hub`` starts ``revisor hub --listen tcp/127.0.0.1:0`` and returns the endpoint it really listens on.
* ``zsession`` is a zenoh client session connected to that hub.
* :class:`Recorder` keeps every sample of a key expression (decoded JSON) with its arrival time.
* :func:`wait_until` polls a condition against a deadline: tests wait for events (a log line, a message, a
  liveliness token), never for a fixed time; fixed durations are left only where a test measures a window.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from revisor.geometry import box_corners

REPO = Path(__file__).resolve().parents[1]


def wait_until(predicate, timeout_s: float, what: str = "the condition", step_s: float = 0.05,
               fail: bool = True):
    """Poll ``predicate()`` until it returns something truthy and return that; after ``timeout_s`` raise an
    AssertionError naming ``what`` (or, with ``fail=False``, return the last value and let the test's own
    assertions say what is wrong)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value or time.monotonic() >= deadline:
            break
        time.sleep(step_s)
    if not value and fail:
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
    return value


class Procs:
    """Subprocesses in their own process groups, all stopped by :meth:`close`."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.started: list[tuple[str, subprocess.Popen, Path]] = []

    def start(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> subprocess.Popen:
        log = self.log_dir / f"{name}-{len(self.started)}.log"
        fh = open(log, "w")  # noqa: SIM115 - owned by the child for its lifetime
        proc = subprocess.Popen(argv, cwd=REPO, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True,
                                env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
        fh.close()
        self.started.append((name, proc, log))
        return proc

    def revisor(self, name: str, *args: str) -> subprocess.Popen:
        return self.start(name, [sys.executable, "-m", "hub.cli", *args])

    def log_of(self, proc: subprocess.Popen) -> str:
        for _, p, log in self.started:
            if p is proc:
                return log.read_text(errors="replace")
        return ""

    def wait_line(self, proc: subprocess.Popen, prefix: str, timeout_s: float = 20.0) -> str:
        """The first line of the process's log starting with ``prefix`` (fails on timeout or exit)."""
        deadline = time.monotonic() + timeout_s
        while True:
            exited = proc.poll() is not None  # read before the log: a line written just before exit counts
            for line in self.log_of(proc).splitlines():
                if line.startswith(prefix):
                    return line
            if exited:
                raise AssertionError(f"process exited ({proc.returncode}) before {prefix!r}:\n"
                                     f"{self.log_of(proc)}")
            if time.monotonic() >= deadline:
                raise AssertionError(f"no {prefix!r} line within {timeout_s} s:\n{self.log_of(proc)}")
            time.sleep(0.05)

    def check_alive(self) -> None:
        """Fail at once (with the log) if any started process has exited: no waiting out a deadline for a
        fleet that can no longer get there."""
        for name, proc, log in self.started:
            if proc.poll() is not None:
                raise AssertionError(f"{name} (pid {proc.pid}) exited with {proc.returncode}:\n"
                                     f"{log.read_text(errors='replace')[-4000:]}")

    @staticmethod
    def kill_group(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)

    def close(self) -> None:
        for _, proc, _ in self.started:
            self.kill_group(proc, signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for _, proc, _ in self.started:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        for _, proc, _ in self.started:
            self.kill_group(proc, signal.SIGKILL)  # the leader and anything left in its group
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=3.0)

    def dump_logs(self) -> None:
        for name, proc, log in self.started:
            print(f"----- {name} (pid {proc.pid}, rc {proc.poll()}) -----")
            print(log.read_text(errors="replace")[-4000:])


def start_hub(procs: Procs, *extra: str) -> tuple[subprocess.Popen, str]:
    proc = procs.revisor("hub", "hub", "--listen", "tcp/127.0.0.1:0", *extra)
    line = procs.wait_line(proc, "hub: listening on ", 20.0)
    return proc, line.split()[3]


def node_failed(node) -> bool:
    """Whether the setup or the call of this test failed (for teardowns that print the logs then)."""
    return any(getattr(getattr(node, f"rep_{when}", None), "failed", False) for when in ("setup", "call"))


@pytest.fixture
def procs(tmp_path: Path, request: pytest.FixtureRequest):
    p = Procs(tmp_path)
    try:
        yield p
    finally:
        try:
            if node_failed(request.node):
                p.dump_logs()
        finally:
            p.close()


@pytest.fixture
def hub(procs: Procs) -> str:
    return start_hub(procs)[1]


@pytest.fixture
def zsession(hub: str):
    import zenoh

    from revisor.transport import client_config

    s = zenoh.open(client_config(hub))
    try:
        yield s
    finally:
        s.close()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    setattr(item, f"rep_{rep.when}", rep)


class Recorder:
    """Every JSON sample on ``key_expr``: ``(rx_time_s, key, msg)``; malformed payloads are counted.

    A per-vehicle key expression (``revisor/vehicle/*/state``, ``.../v0/cmd/revised``, ...) also gets the
    batches of that kind (``revisor/fleet/*/...``, :mod:`revisor.batch`): each item is recorded as if it
    had come on its vehicle's own key, so a test sees the fleet's messages whichever way they travel
    (``batched`` counts the items that came in batches)."""

    def __init__(self, session, key_expr: str) -> None:
        import zenoh

        from revisor import batch

        self.samples: list[tuple[float, str, dict]] = []
        self.malformed = 0
        self.batched = 0
        self._lock = threading.Lock()
        self._want = zenoh.KeyExpr(key_expr)
        self._subs = [session.declare_subscriber(key_expr, self._on)]
        for key_of, batch_key_of in batch.KINDS.values():
            if self._want.intersects(zenoh.KeyExpr(key_of("*"))):
                self._subs.append(session.declare_subscriber(batch_key_of("*"), self._on_batch))

    def _on_batch(self, sample) -> None:
        import zenoh

        from revisor import batch

        try:
            items = batch.per_vehicle(str(sample.key_expr), sample.payload.to_bytes())
        except ValueError:
            self.malformed += 1
            return
        for key, payload in items:
            if self._want.intersects(zenoh.KeyExpr(key)):
                self._add(key, payload, batched=True)

    def _on(self, sample) -> None:
        self._add(str(sample.key_expr), sample.payload.to_bytes())

    def _add(self, key: str, payload: bytes, batched: bool = False) -> None:
        t = time.time()
        try:
            msg = json.loads(payload)
        except (ValueError, RecursionError):  # (a fuzzed key: junk is expected there)
            self.malformed += 1
            return
        if not isinstance(msg, dict):
            self.malformed += 1
            return
        with self._lock:
            self.samples.append((t, key, msg))
            self.batched += batched

    def snapshot(self) -> list[tuple[float, str, dict]]:
        with self._lock:
            return list(self.samples)

    def by_vehicle(self) -> dict[str, list[tuple[float, dict]]]:
        out: dict[str, list[tuple[float, dict]]] = {}
        for t, key, msg in self.snapshot():
            out.setdefault(key.split("/")[2], []).append((t, msg))
        return out

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def first_overlap(states: dict[str, list[tuple[float, dict]]], step_s: float = 0.02,
                  max_age_s: float = 0.1) -> tuple[float, str, str, float] | None:
    """The first moment two vehicle rectangles overlap (positive area), from recorded state messages.

    The fleet's states arrive at different instants; at every ``step_s`` each vehicle is taken at its latest
    state (by ``stamp_ns``) not older than ``max_age_s``. Returns ``(t, id_a, id_b, area_m2)`` or None.
    """
    import numpy as np
    import shapely

    tracks = {}
    for vid, rows in states.items():
        rows = sorted(rows, key=lambda r: r[1]["stamp_ns"])
        ts = np.array([r[1]["stamp_ns"] * 1e-9 for r in rows])
        polys = shapely.polygons([box_corners(m["x_m"], m["y_m"], m["length_m"], m["width_m"], m["yaw_rad"])
                                  for _, m in rows])
        tracks[vid] = (ts, polys)
    if len(tracks) < 2:
        return None
    t0 = max(ts[0] for ts, _ in tracks.values())
    t1 = min(ts[-1] for ts, _ in tracks.values())
    ids = sorted(tracks)
    for t in np.arange(t0, t1, step_s):
        current = []
        for vid in ids:
            ts, polys = tracks[vid]
            i = int(np.searchsorted(ts, t, side="right")) - 1
            if i >= 0 and t - ts[i] <= max_age_s:
                current.append((vid, polys[i]))
        for a in range(len(current)):
            for b in range(a + 1, len(current)):
                pa, pb = current[a][1], current[b][1]
                if shapely.intersects(pa, pb):
                    area = float(shapely.area(shapely.intersection(pa, pb)))
                    if area > 1e-9:
                        return float(t), current[a][0], current[b][0], area
    return None
