"""The revision worker as a real process behind the real hub router on a free loopback port.

The test plays the rest of the fleet: it publishes two vehicles' states and nominal commands and the fused
scene at 20 Hz, and listens to the revised commands and the worker's status.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict

import numpy as np
import pytest
import zenoh

from revisor import contract, geometry
from revisor.maps import load_map
from revisor.transport import client_config

ROAD = load_map("mcct_sandbox").roads["loop"].path
LANE_D_M = -0.2  # the outer lane's centre
ACCEL_MIN = -3.0  # the sandbox vehicle's full braking


def _start(args: list[str], ready: str, timeout_s: float = 20.0) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, "-m", "hub.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    deadline = time.monotonic() + timeout_s
    lines = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if line.startswith(ready):
            # Keep draining the pipe so the process never blocks on a full stdout.
            threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()
            return proc, line
    _kill(proc)
    raise RuntimeError(f"{args[0]} did not start: {''.join(lines)}")


def _kill(proc: subprocess.Popen) -> None:
    """SIGTERM the process group, SIGKILL it if it lingers (also after the leader exited)."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGTERM)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=5)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=5)


def _pose(s_m: float) -> tuple[float, float, float]:
    return ROAD.pose_at(s_m, LANE_D_M)


class FleetDouble:
    """States, nominals and the scene of a tiny fleet, published at 20 Hz from the test."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.publish_scene = True
        self.vehicles = {"v1": 2.0, "v2": 23.0, "v3": 12.0}  # arc lengths; v3 sends bad nominals
        self.nominal = {"v1": (1.5, 0.0), "v2": (0.5, 0.0)}
        self.obstacle_s = 2.8  # a stopped car 0.35 m ahead of v1 (bumper to bumper)
        self.state_skew_ns: dict[str, int] = {}  # a vehicle whose clock runs ahead (+) or behind (-)
        self.scene_skew_ns = 0  # the hub's clock
        self.revised: dict[str, list[tuple[int, dict]]] = defaultdict(list)
        self.status: list[dict] = []
        self._stop = threading.Event()
        self._subs = [session.declare_subscriber(contract.ALL_REVISED, self._on_revised),
                      session.declare_subscriber(contract.key_worker_status(), self._on_status)]
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._seq = 0
        self._thread.start()

    def _on_revised(self, sample: zenoh.Sample) -> None:
        msg = contract.decode_json(sample.payload.to_bytes())
        self.revised[contract.vehicle_id_of(str(sample.key_expr))].append((time.monotonic_ns(), msg))

    def _on_status(self, sample: zenoh.Sample) -> None:
        self.status.append(contract.decode_json(sample.payload.to_bytes()))

    def _run(self) -> None:
        while not self._stop.is_set():
            self._seq += 1
            for vid, s in self.vehicles.items():
                x, y, yaw = _pose(s)
                state = {"x_m": x, "y_m": y, "yaw_rad": yaw, "speed_mps": 1.0, "length_m": 0.45,
                         "width_m": 0.18, "wheelbase_m": 0.27,
                         "limits": {"accel_min_mps2": ACCEL_MIN, "accel_max_mps2": 1.5,
                                    "steer_max_rad": 0.5}}
                msg = contract.stamp(state, self._seq, vid)
                msg["stamp_ns"] += self.state_skew_ns.get(vid, 0)
                self.session.put(contract.key_state(vid), contract.encode_json(msg))
            for vid, (a, d) in self.nominal.items():
                msg = contract.stamp({"accel_mps2": a, "steer_rad": d}, self._seq, vid)
                self.session.put(contract.key_nominal(vid), contract.encode_json(msg))
            if self.publish_scene:
                rows, labels = [], []
                for vid, s in self.vehicles.items():  # every vehicle is in the scene, labelled
                    x, y, yaw = _pose(s)
                    rows.append([x, y, 0.45, 0.18, yaw, math.cos(yaw), math.sin(yaw), geometry.KIND_DETECTED])
                    labels.append(vid)
                x, y, yaw = _pose(self.obstacle_s)
                rows.append([x, y, 0.45, 0.18, yaw, 0.0, 0.0, geometry.KIND_DETECTED])
                labels.append("car9")
                self.session.put(contract.key_scene(), contract.encode_array(
                    np.array(rows), stamp_ns=time.time_ns() + self.scene_skew_ns, seq=self._seq,
                    labels=labels))
            time.sleep(0.05)

    def since(self, vid: str, t0_ns: int) -> list[dict]:
        return [m for t, m in list(self.revised[vid]) if t >= t0_ns]

    def wait_for(self, vid: str, pred, timeout_s: float = 5.0) -> dict:
        t0 = time.monotonic_ns()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for m in self.since(vid, t0):
                if pred(m):
                    return m
            time.sleep(0.02)
        last = self.revised[vid][-1][1] if self.revised[vid] else None
        raise AssertionError(f"no matching revised command for {vid} within {timeout_s} s; last: {last}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for s in self._subs:
            s.undeclare()


@pytest.fixture(scope="module")
def fleet():
    procs = []
    session = None
    double = None
    try:
        hub, line = _start(["hub", "--listen", "tcp/127.0.0.1:0", "--no-fusion"], "hub: listening on")
        procs.append(hub)
        endpoint = line.split("listening on ")[1].split()[0]
        worker, _ = _start(["worker", "--connect", endpoint, "--map", "mcct_sandbox"], "worker:")
        procs.append(worker)
        session = zenoh.open(client_config(endpoint))
        double = FleetDouble(session)
        double.worker = worker
        yield double
    finally:
        if double is not None:
            double.close()
        if session is not None:
            session.close()
        for p in reversed(procs):
            _kill(p)


def test_a_nominal_is_answered_with_a_revised_command(fleet):
    m1 = fleet.wait_for("v1", lambda m: m["status"] in ("revised", "fallback"))
    # Full throttle toward a stopped car 0.35 m ahead is not what the wheels get.
    assert m1["accel_mps2"] < 0.0
    assert m1["nominal"] == {"accel_mps2": 1.5, "steer_rad": 0.0}
    assert m1["mode"] == "full" and m1["id"] == "v1" and m1["schema"] == contract.SCHEMA_VERSION
    assert isinstance(m1["solve_us"], float) and m1["solve_us"] > 0
    assert isinstance(m1["perception_stamp_ns"], int) and isinstance(m1["nominal_seq"], int)
    assert len(m1["barriers"]) >= 1 and len(m1["road_barriers"]) == 2
    # v2 is alone on its stretch of road: its safe nominal passes unchanged.
    m2 = fleet.wait_for("v2", lambda m: True)
    assert m2["status"] == "passthrough" and m2["accel_mps2"] == 0.5 and m2["steer_rad"] == 0.0
    # The own box (labelled v2) is never v2's obstacle: v1, v3 and car9 are far, nothing is near zero.
    assert all(h > 0.5 for h in m2["barriers"])


def test_commands_arrive_once_per_scene_frame(fleet):
    t0 = time.monotonic_ns()
    time.sleep(2.0)
    n = len(fleet.since("v2", t0))
    assert 30 <= n <= 50, n  # 20 Hz scenes for 2 s


def test_malformed_and_nan_nominals_are_rejected_while_others_are_served(fleet):
    t0 = time.monotonic_ns()
    session = fleet.session
    bad = [b"{not json", b"[1, 2]", b'{"accel_mps2": NaN, "steer_rad": 0.0}', b'{"accel_mps2": 1.0}',
           b'{"accel_mps2": "fast", "steer_rad": 0.0}', b'{"accel_mps2": 1e400, "steer_rad": 0}']
    for _ in range(3):
        for payload in bad:
            session.put(contract.key_nominal("v3"), payload)
            time.sleep(0.03)
    session.put(contract.key_state("v4"), b'{"x_m": NaN}')  # a bad state of a vehicle with no nominal
    session.put(contract.key_scene(), b"RVA1 garbage")  # a bad scene between good ones
    session.put(contract.key_nominal("ghost"), contract.encode_json(
        contract.stamp({"accel_mps2": 1.0, "steer_rad": 0.0}, 1, "ghost")))  # no state: unknown vehicle
    m3 = fleet.wait_for("v3", lambda m: "rejected nominal" in (m.get("reason") or ""))
    assert m3["status"] == "fallback" and m3["accel_mps2"] == ACCEL_MIN
    time.sleep(0.5)
    assert fleet.worker.poll() is None, "the worker died on bad input"
    # v1 and v2 were served all along, at the scene rate.
    assert len(fleet.since("v2", t0)) >= 15
    assert fleet.since("v1", t0)[-1]["status"] in ("revised", "fallback")
    assert not fleet.revised.get("ghost")
    assert fleet.status and fleet.status[-1]["rejected"] >= len(bad)


def test_mode_switches_at_run_time_and_is_observable(fleet):
    session = fleet.session
    try:
        session.put(contract.key_worker_mode(), contract.encode_json({"mode": "off"}))
        m1 = fleet.wait_for("v1", lambda m: m["mode"] == "off")
        # Off: the unrevised baseline, full throttle passes; the barriers are still reported.
        assert m1["status"] == "passthrough" and m1["accel_mps2"] == 1.5
        assert m1["barriers"] and m1["min_h"] < 1.0
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and fleet.status[-1]["mode"] != "off":
            time.sleep(0.05)
        assert fleet.status[-1]["mode"] == "off"
        session.put(contract.key_worker_mode(), contract.encode_json({"mode": "sideways"}))  # rejected
        session.put(contract.key_worker_mode(), contract.encode_json({"mode": "obstacles"}))
        m1 = fleet.wait_for("v1", lambda m: m["mode"] == "obstacles")
        assert m1["accel_mps2"] < 0.0 and m1["road_barriers"] is not None
    finally:
        session.put(contract.key_worker_mode(), contract.encode_json({"mode": "full"}))
    fleet.wait_for("v1", lambda m: m["mode"] == "full")


def test_stale_perception_gives_the_fallback(fleet):
    fleet.wait_for("v2", lambda m: m["status"] == "passthrough")
    fleet.publish_scene = False
    try:
        t_stop = time.monotonic()
        m2 = fleet.wait_for("v2", lambda m: m["status"] == "fallback", timeout_s=3.0)
        elapsed = time.monotonic() - t_stop
        assert m2["reason"].startswith("stale perception")
        assert m2["accel_mps2"] == ACCEL_MIN  # maximum braking, steering along the road
        assert abs(m2["steer_rad"]) < 0.5
        assert 0.15 <= elapsed <= 0.6, elapsed  # 200 ms threshold + at most a cycle or two
    finally:
        fleet.publish_scene = True
    fleet.wait_for("v2", lambda m: m["status"] == "passthrough")


@pytest.mark.parametrize(("skew_ms", "reason"), [(500, "clock skew"), (-300, "stale ego state"), (30, None)])
def test_a_vehicle_clock_ahead_or_behind_gives_the_fallback_within_tolerance_it_does_not(fleet, skew_ms,
                                                                                         reason):
    """Stamps are judged on the worker's clock: older than 200 ms is stale, more than 50 ms ahead is not
    believed (clock skew); a skew within the tolerance changes nothing."""
    fleet.wait_for("v2", lambda m: m["status"] == "passthrough")
    fleet.state_skew_ns["v2"] = int(skew_ms * 1e6)
    try:
        time.sleep(0.3)
        if reason is None:
            m = fleet.wait_for("v2", lambda m: True)
            assert m["status"] == "passthrough", m["reason"]
        else:
            m = fleet.wait_for("v2", lambda m: m["status"] == "fallback")
            assert reason in m["reason"] and m["accel_mps2"] == ACCEL_MIN
    finally:
        fleet.state_skew_ns.clear()
    fleet.wait_for("v2", lambda m: m["status"] == "passthrough")


def test_a_scene_stamped_ahead_is_not_believed(fleet):
    fleet.wait_for("v2", lambda m: m["status"] == "passthrough")
    fleet.scene_skew_ns = int(1e9)
    try:
        m = fleet.wait_for("v2", lambda m: m["status"] == "fallback")
        assert "stale perception (clock skew" in m["reason"]
    finally:
        fleet.scene_skew_ns = 0
    fleet.wait_for("v2", lambda m: m["status"] == "passthrough")
