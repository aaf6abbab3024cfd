"""Outside planners against the real fleet: bad nominal messages, and full throttle toward a stopped car.

Scenario ``external_demo`` with two external vehicles: ``ext0`` on the outer lane 5 m behind the broken-down
``stop0``, and ``ext1`` whose nominal key receives garbage; ``v0`` circles on the inner lane.
"""

from __future__ import annotations

import json
import math
import sys
import time

import pytest

from revisor import contract
from revisor.transport import client_config
from tests.conftest import Procs, Recorder, first_overlap, start_hub, wait_until


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory):
    import zenoh

    procs = Procs(tmp_path_factory.mktemp("external"))
    session = None
    ready = False
    try:
        _, endpoint = start_hub(procs)
        session = zenoh.open(client_config(endpoint))
        rec = {"states": Recorder(session, contract.ALL_STATES),
               "revised": Recorder(session, contract.ALL_REVISED)}
        connect = ["--connect", endpoint]
        procs.revisor("perception", "perception", *connect, "--seed", "2")
        worker = procs.revisor("worker", "worker", *connect)
        procs.revisor("vehicles", "vehicles", *connect, "--scenario", "external_demo", "--external", "ext0",
                      "--external", "ext1")
        # All roles up and the worker serving v0 / stop0 (steadily: half a second of commands each).
        wait_until(lambda: _up(procs, rec), 60.0, "the worker serving v0 and stop0, states from all four")
        ready = True
        yield {"procs": procs, "session": session, "endpoint": endpoint, "worker": worker, **rec}
    finally:
        procs.close()
        if not ready:
            procs.dump_logs()
        if session is not None:
            session.close()


def _up(procs: Procs, rec: dict[str, Recorder]) -> bool:
    procs.check_alive()
    revised, states = rec["revised"].by_vehicle(), rec["states"].by_vehicle()
    return (all(len(revised.get(vid, [])) >= 10 for vid in ("v0", "stop0"))
            and all(states.get(vid) for vid in ("v0", "stop0", "ext0", "ext1")))


def _rate(rec: Recorder, vid: str, t_from: float, t_to: float) -> float:
    return sum(1 for t, _ in rec.by_vehicle().get(vid, []) if t_from <= t <= t_to) / (t_to - t_from)


def test_malformed_and_nan_nominal_messages_are_rejected_while_others_are_served(fleet) -> None:
    pub = fleet["session"].declare_publisher(contract.key_nominal("ext1"))

    def stamped(fields: str, seq: int) -> bytes:
        envelope = f'"id": "ext1", "stamp_ns": {time.time_ns()}, "seq": {seq}, "schema": 1'
        return ("{" + fields + ", " + envelope + "}").encode()

    bad = [
        b"{not json",
        b"[1, 2, 3]",
        stamped('"accel_mps2": NaN, "steer_rad": 0.0', 1),  # Python's json would accept this literal
        stamped('"accel_mps2": 1e999, "steer_rad": 0.0', 2),  # parses as inf
        stamped('"accel_mps2": 0.5, "steer_rad": NaN', 3),
        stamped('"accel_mps2": "full", "steer_rad": 0.0', 4),
        stamped('"steer_rad": 0.0', 5),
        b"\xff\xfe\x00garbage",
    ]
    t_from = time.time()
    for k in range(60):  # 3 s of garbage at 20 Hz
        pub.put(bad[k % len(bad)])
        time.sleep(0.05)
    t_to = time.time()
    assert fleet["worker"].poll() is None, fleet["procs"].log_of(fleet["worker"])
    for vid in ("v0", "stop0"):
        assert _rate(fleet["revised"], vid, t_from + 0.5, t_to) >= 16.0, vid
    # Garbage never became a command: ext1 got nothing but fallbacks (or nothing) and stayed still.
    ext1 = [m for t, m in fleet["revised"].by_vehicle().get("ext1", []) if t_from <= t <= t_to + 0.3]
    assert all(m.get("status") == "fallback" for m in ext1), {m.get("status") for m in ext1}
    ext1_states = [m for t, m in fleet["states"].by_vehicle()["ext1"] if t_from <= t <= t_to]
    assert ext1_states and all(m["speed_mps"] == 0.0 for m in ext1_states)
    # And the worker still serves ext1 once its nominal is well-formed.
    t_ok = time.time()
    for seq in range(20):
        msg = contract.stamp({"accel_mps2": 0.0, "steer_rad": 0.0}, 100 + seq, "ext1")
        pub.put(contract.encode_json(msg))
        time.sleep(0.05)
    good = [m for t, m in fleet["revised"].by_vehicle().get("ext1", []) if t >= t_ok]
    assert len(good) >= 10 and all(math.isfinite(m["accel_mps2"]) for m in good)
    pub.undeclare()


def test_external_planner_full_throttle_toward_a_stopped_vehicle_is_revised_and_never_collides(fleet) -> None:
    procs: Procs = fleet["procs"]
    t_from = time.time()
    planner = procs.start("planner", [sys.executable, "examples/external_planner.py",
                                      "--connect", fleet["endpoint"], "--id", "ext0", "--duration", "9",
                                      "--quiet"])
    planner.wait(timeout=30)
    summary_line = procs.wait_line(planner, "summary ")
    summary = json.loads(summary_line.split(" ", 1)[1])
    states = {vid: [(t, m) for t, m in rows if t >= t_from]
              for vid, rows in fleet["states"].by_vehicle().items()}
    ext0 = [m for _, m in states["ext0"]]
    stop0 = states["stop0"][-1][1]
    travelled = ext0[-1]["x_m"] - ext0[0]["x_m"]
    assert travelled > 2.0, f"ext0 was not driven by its planner (moved {travelled:.2f} m)"
    assert summary["nominal_sent"] > 100 and summary["revised_received"] > 100
    assert summary["status"].get("revised", 0) + summary["status"].get("fallback", 0) > 0, summary
    assert summary["max_abs_change_mps2"] > 1.0, "full throttle was never cut back"
    hit = first_overlap({"ext0": states["ext0"], "stop0": states["stop0"], "v0": states["v0"]})
    assert hit is None, f"{hit[1]} and {hit[2]} collided at t={hit[0]:.2f}"
    # It really met stop0 (the revision may brake behind it or steer around it inside the drivable area).
    closest = min(math.dist((m["x_m"], m["y_m"]), (stop0["x_m"], stop0["y_m"])) for m in ext0)
    assert closest < 1.0, f"ext0 never came near stop0 (closest {closest:.2f} m)"
