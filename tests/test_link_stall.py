"""A link that stalls: one vehicle process talks to the router through our own TCP proxy
(:mod:`hub.experiments.proxy`), which delays, blackholes and cuts its traffic on command.

The fleet: hub, one perception bridge, one worker, vehicles g0 (v0, v1, v2) connected directly and g1 (b0,
v3, v4) through the proxy. Faults, one after the other, each after g1 drives again:

1. **delay 400 ms** both ways: g1's commands arrive older than its 200 ms watchdog and its states reach the
   worker stale: the vehicles refuse the late commands and brake on their watchdogs; nothing stale is
   applied; when the delay ends they drive again;
2. **blackhole 1 s** (bytes thrown away mid-stream): the same, and the session on top recovers by itself;
3. **cut** (every connection closed, new ones refused for 0.5 s): the client reconnects by itself.

Each: no overlap between vehicles, no applied command stale on arrival, g1 back to driving within its bound.
"""

from __future__ import annotations

import time

import pytest

from hub.experiments.proxy import LinkProxy
from revisor import contract
from revisor.transport import client_config
from tests.conftest import Procs, Recorder, first_overlap, start_hub, wait_until
from vehicle_agents.agent import INPUT_STALE_S, WATCHDOG_S

DIRECT = ["v0", "v1", "v2"]
PROXIED = ["b0", "v3", "v4"]
IDS = DIRECT + PROXIED
DELAY_MS = 400.0
# Back to driving after the fault ends: the delay's queue drains at once; a blackhole garbles the stream,
# so the session may need its lease (2 s) to notice and a reconnect; a cut needs a reconnect (<= 0.5 s
# retry, after the 0.5 s refusal).
RECOVER_S = {"delay": 1.5, "blackhole": 4.5, "cut": 3.0}


@pytest.fixture(scope="module")
def stalls(tmp_path_factory: pytest.TempPathFactory):
    import zenoh

    procs = Procs(tmp_path_factory.mktemp("stall"))
    session = proxy = None
    ready = False
    ev: dict[str, float] = {}
    try:
        _, endpoint = start_hub(procs)
        proxy = LinkProxy(endpoint.split("/", 1)[1])
        session = zenoh.open(client_config(endpoint))
        states = Recorder(session, contract.ALL_STATES)
        revised = Recorder(session, contract.ALL_REVISED)
        procs.revisor("perception", "perception", "--connect", endpoint, "--seed", "1")
        procs.revisor("worker", "worker", "--connect", endpoint, "--name", "w0")
        common = ["vehicles", "--scenario", "sandbox_fleet", "--vehicles", str(len(IDS))]
        procs.revisor("g0", *common, "--connect", endpoint, "--ids", ",".join(DIRECT), "--name", "g0")
        procs.revisor("g1", *common, "--connect", proxy.endpoint, "--ids", ",".join(PROXIED), "--name", "g1")

        def alive_and(cond):
            procs.check_alive()
            return cond()

        def g1_drives(after_t: float) -> bool:
            """Every proxied vehicle got a revision and published a state without the watchdog, after t."""
            served = {k.split("/")[2] for t, k, m in revised.snapshot()
                      if t > after_t and m["status"] != "fallback"}
            # By the vehicle's own stamp, not the arrival here: on a loaded box states sent before a cut
            # can reach this observer after it, and once made a cut look "back" within 50 ms.
            free = {k.split("/")[2] for _, k, m in states.snapshot()
                    if m["stamp_ns"] * 1e-9 > after_t and not m["watchdog"]}
            return set(PROXIED) <= served & free

        wait_until(lambda: alive_and(lambda: g1_drives(time.time() - 0.5)), 60.0, "the fleet driving")
        ev["quiet"] = time.time()
        time.sleep(1.5)  # the quiet window: the command rate this (shared, loaded) machine gives by itself
        for fault in ("delay", "blackhole", "cut"):
            ev[f"{fault}_start"] = time.time()
            if fault == "delay":
                proxy.set("delay", DELAY_MS)
                time.sleep(1.5)
                proxy.set("pass")
            elif fault == "blackhole":
                proxy.set("blackhole")
                time.sleep(1.0)
                proxy.set("pass")
            else:
                proxy.cut(refuse_s=0.5)
            ev[f"{fault}_end"] = time.time()
            t_end = ev[f"{fault}_end"]
            wait_until(lambda t_end=t_end: alive_and(lambda: g1_drives(t_end)), 20.0,
                       f"g1 driving after {fault}")
            ev[f"{fault}_back"] = time.time()
            time.sleep(1.0)
        ready = True
        yield {"states": states, "revised": revised, "ev": ev, "proxy": proxy}
    finally:
        if ready:
            print("link stall timeline (s):", {k: round(v - ev["delay_start"], 2) for k, v in ev.items()})
            by = revised.by_vehicle()
            for k in ("delay", "blackhole", "cut"):
                t0 = ev[f"{k}_start"]
                t1 = max(ev[f"{k}_end"], t0 + 1.0)
                rates = [len([t for t, _ in by[v] if t0 <= t <= t1]) / (t1 - t0) for v in DIRECT]
                print(f"  {k}: direct vehicles {min(rates):.1f} commands/s; back to driving "
                      f"{ev[f'{k}_back'] - ev[f'{k}_end']:.2f} s after it ended")
        procs.close()
        if not ready:
            procs.dump_logs()
        if proxy is not None:
            proxy.close()
        if session is not None:
            session.close()


def test_no_overlap_and_nothing_stale_applied_through_the_stalls(stalls) -> None:
    states = stalls["states"].by_vehicle()
    hit = first_overlap(states)
    assert hit is None, f"vehicles {hit[1]} and {hit[2]} overlap by {hit[3]:.2e} m^2 at t={hit[0]:.2f}"
    for vid, rows in states.items():
        for _, m in rows:
            if m.get("cmd_status") in ("revised", "passthrough"):
                for what in ("cmd_frame_stamp_ns", "cmd_nominal_stamp_ns"):
                    age_s = (m["cmd_rx_ns"] - m[what]) * 1e-9
                    assert age_s <= INPUT_STALE_S, f"{vid} applied a revision on a {what} {age_s:.3f} s old"


@pytest.mark.parametrize("fault", ["delay", "blackhole", "cut"])
def test_the_stalled_vehicles_brake_on_their_watchdog_and_drive_again(stalls, fault: str) -> None:
    ev = stalls["ev"]
    t0, t1, t_back = ev[f"{fault}_start"], ev[f"{fault}_end"], ev[f"{fault}_back"]
    by = stalls["states"].by_vehicle()
    for vid in PROXIED:
        # Stamped by the vehicle's own clock (a blackhole loses the states sent meanwhile; the first ones
        # through again still say it): no command reached it for longer than the watchdog time.
        during = [m for _, m in by[vid] if t0 + WATCHDOG_S + 0.1 <= m["stamp_ns"] * 1e-9 <= t_back]
        assert during and any(m["watchdog"] for m in during), f"{vid}: no watchdog during the {fault}"
    assert t_back - t1 <= RECOVER_S[fault], f"{fault}: back after {t_back - t1:.2f} s"
    # the directly connected vehicles were served throughout, at the rate of the quiet window (on a loaded
    # box that rate itself can drop: 250-450 ms stalls of a process happen, fault or not)
    rev = stalls["revised"].by_vehicle()
    t1 = max(t1, t0 + 1.0)
    q0 = ev["quiet"]
    for vid in DIRECT:
        rate = len([t for t, _ in rev[vid] if t0 <= t <= t1]) / (t1 - t0)
        quiet = len([t for t, _ in rev[vid] if q0 <= t <= q0 + 1.5]) / 1.5
        assert rate >= 0.4 * quiet, f"{vid}: {rate:.1f} commands/s during the {fault}, {quiet:.1f} before"
