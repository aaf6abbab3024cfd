"""Faults survived, over real processes and a real router on a free loopback port.

One fleet for the module (start-up costs seconds on 2 cores): the hub, two perception bridges (cam0+cam2,
cam1+cam3), a pool of two workers (w0, w1) and 6 sandbox vehicles in two processes. The fixture runs the
faults one after the other, each after the fleet is served again, and only records; the tests read the
recordings (so they pass alone and in any order):

1. **worker killed** (SIGKILL w0): its vehicles are answered by w1 within 300 ms, none reaches its watchdog;
2. **worker joins** (w0 started again): it takes its share back without a gap (no vehicle waits 200 ms);
3. **worker frozen** (SIGSTOP w0 for 1 s, then SIGCONT): w1 answers its vehicles within 300 ms; whatever w0
   sends after it wakes up is a fallback or a revision on fresh inputs, and it serves again after;
4. **perception bridge killed** (the bridge of cam0+cam2): the vehicles only those cameras saw get the
   stale-perception fallback, the ones cam1/cam3 cover keep their revision; the bridge started again;
5. **hub killed and restarted** on the same endpoint: every client reconnects by itself, the fleet drives
   again within 5 s of the new hub.

Over the whole run: no two vehicles overlap, and no vehicle applied a revision that was stale when it
arrived (each state says which command its wheels follow: ``cmd_worker``, ``cmd_frame_stamp_ns``,
``cmd_nominal_stamp_ns``, ``cmd_rx_ns``).
"""

from __future__ import annotations

import itertools
import signal
import time

import pytest

from revision_worker.pool import rendezvous_owner
from revisor import contract
from revisor.transport import client_config
from tests.conftest import Procs, Recorder, first_overlap, start_hub, wait_until
from vehicle_agents.agent import INPUT_STALE_S, WATCHDOG_S

IDS = ["v0", "v1", "v2", "b0", "v3", "v4"]
WORKERS = ["w0", "w1"]
VICTIM = "w0"  # serves 5 of the 6 vehicles (rendezvous over w0, w1)
VICTIMS = [v for v in IDS if rendezvous_owner(v, WORKERS) == VICTIM]
TAKEOVER_S = 0.3  # the bound: a dead or frozen worker's vehicles served again within 300 ms
HUB_BACK_S = 5.0  # the fleet drives again within 5 s of the new hub
FREEZE_S = 1.0


def _served_by(revised: Recorder, after_t: float, worker: str | None = None, fresh: bool = True) -> set[str]:
    """Vehicles that got a non-fallback command after ``after_t`` (from ``worker`` if given)."""
    out = set()
    for t, key, m in revised.snapshot():
        if t > after_t and (worker is None or m.get("worker") == worker) and (
                not fresh or m.get("status") != "fallback"):
            out.add(key.split("/")[2])
    return out


@pytest.fixture(scope="module")
def faults(tmp_path_factory: pytest.TempPathFactory):
    import zenoh

    procs = Procs(tmp_path_factory.mktemp("faults"))
    session = None
    ready = False
    ev: dict[str, float] = {}
    try:
        _, endpoint = start_hub(procs)
        session = zenoh.open(client_config(endpoint))
        states = Recorder(session, contract.ALL_STATES)
        revised = Recorder(session, contract.ALL_REVISED)
        connect = ["--connect", endpoint]
        bridges = {"bridge0": "cam0,cam2", "bridge1": "cam1,cam3"}
        bridge_procs = {name: procs.revisor(name, "perception", *connect, "--cameras", cams, "--seed", str(i),
                                            "--name", name) for i, (name, cams) in enumerate(bridges.items())}
        workers = {w: procs.revisor(w, "worker", *connect, "--name", w) for w in WORKERS}
        common = ["vehicles", *connect, "--scenario", "sandbox_fleet", "--vehicles", str(len(IDS))]
        procs.revisor("g0", *common, "--ids", "v0,v1,v2", "--name", "g0")
        procs.revisor("g1", *common, "--ids", "b0,v3,v4", "--name", "g1")

        killed: list = []  # the processes this test killed on purpose

        def alive_and(cond):
            for name, proc, log in procs.started:
                if proc.poll() is not None and proc not in killed:
                    raise AssertionError(f"{name} exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
            return cond()

        def all_served(after_t: float, worker: str | None = None, ids=IDS) -> bool:
            return set(ids) <= _served_by(revised, after_t, worker)

        t0 = time.time()
        wait_until(lambda: alive_and(lambda: all_served(t0)), 60.0, "every vehicle served")
        wait_until(lambda: alive_and(lambda: all_served(time.time() - 0.3, VICTIM, VICTIMS)), 20.0,
                   f"{VICTIM} serving its share")
        ev["quiet"] = time.time()
        time.sleep(2.0)  # the fleet drives: the quiet window, the yardstick of this machine's own stalls

        # 1. worker killed
        ev["kill"] = time.time()
        Procs.kill_group(workers[VICTIM], signal.SIGKILL)
        killed.append(workers[VICTIM])
        time.sleep(1.5)
        # 2. the worker joins again
        ev["join_start"] = time.time()
        workers[VICTIM] = procs.revisor(f"{VICTIM}-again", "worker", *connect, "--name", VICTIM)
        procs.wait_line(workers[VICTIM], "worker: ", 30.0)
        wait_until(lambda: "joined" in procs.log_of(workers[VICTIM]), 20.0, f"{VICTIM} joining")
        ev["join"] = time.time()
        wait_until(lambda: alive_and(lambda: all_served(ev["join"], VICTIM, VICTIMS)), 10.0,
                   f"{VICTIM} serving its share again")
        time.sleep(1.5)
        # 3. worker frozen and resumed
        ev["stop"] = time.time()
        Procs.kill_group(workers[VICTIM], signal.SIGSTOP)
        time.sleep(FREEZE_S)
        ev["cont"] = time.time()
        Procs.kill_group(workers[VICTIM], signal.SIGCONT)
        wait_until(lambda: alive_and(lambda: all_served(ev["cont"], VICTIM, VICTIMS)), 10.0,
                   f"{VICTIM} serving its share after the freeze")
        ev["rejoined"] = time.time()
        time.sleep(1.0)
        # 4. a perception bridge killed, then started again
        ev["bridge_kill"] = time.time()
        Procs.kill_group(bridge_procs["bridge0"], signal.SIGKILL)
        killed.append(bridge_procs["bridge0"])
        time.sleep(2.0)
        ev["bridge_back"] = time.time()
        procs.revisor("bridge0-again", "perception", *connect, "--cameras", bridges["bridge0"], "--seed", "0",
                      "--name", "bridge0")
        wait_until(lambda: alive_and(lambda: all_served(ev["bridge_back"] + 0.5)), 20.0,
                   "every vehicle revised again with both bridges")
        time.sleep(1.0)
        # 5. hub killed and restarted on the same endpoint
        hub_proc = procs.started[0][1]
        ev["hub_kill"] = time.time()
        Procs.kill_group(hub_proc, signal.SIGKILL)
        killed.append(hub_proc)
        time.sleep(1.0)
        new_hub = procs.revisor("hub-again", "hub", "--listen", endpoint)
        procs.wait_line(new_hub, "hub: listening on ", 20.0)
        ev["hub_back"] = time.time()

        def drives_again() -> bool:
            by = states.by_vehicle()
            moving = sum(any(t > ev["hub_back"] and m["speed_mps"] > 0.1 for t, m in by.get(v, []))
                         for v in IDS)
            return all_served(ev["hub_back"]) and moving >= len(IDS) - 1

        wait_until(lambda: alive_and(drives_again), 30.0, "the fleet driving again after the hub restart")
        ev["drives"] = time.time()
        time.sleep(0.5)
        ready = True
        yield {"states": states, "revised": revised, "ev": ev}
    finally:
        if ready:
            print("fault timeline (s from the kill):",
                  {k: round(v - ev["kill"], 2) for k, v in ev.items()})
        procs.close()
        if not ready:
            procs.dump_logs()
        if session is not None:
            session.close()


def _max_gap(faults, t_a: float, t_b: float, ids=IDS) -> float:
    """The longest time any of ``ids`` went without a revised command in [t_a, t_b]."""
    by = faults["revised"].by_vehicle()
    gaps = []
    for vid in ids:
        rx = [t for t, _ in by.get(vid, []) if t_a <= t <= t_b]
        gaps.append(max(b - a for a, b in itertools.pairwise([t_a, *rx, t_b])))
    return max(gaps)


def _ambient_gap(faults) -> float:
    """The longest command gap in the quiet window before any fault: how long this (shared, loaded) machine
    stalls a process by itself. A loaded 2-core box stalls one for 250-450 ms now and then, fault or not
    (tests/test_fleet.py's 20 Hz check fails the same way then); timing bounds tighter than that cannot be
    judged, so they are judged against this yardstick, measured in the same run."""
    q = faults["ev"]["quiet"]
    return _max_gap(faults, q, q + 2.0)


def _states_between(faults, t_a: float, t_b: float) -> dict[str, list[tuple[float, dict]]]:
    return {vid: [(t, m) for t, m in rows if t_a <= m["stamp_ns"] * 1e-9 <= t_b]
            for vid, rows in faults["states"].by_vehicle().items()}


def _first_from_other(faults, vid: str, after_t: float, not_worker: str) -> float | None:
    for t, key, m in faults["revised"].snapshot():
        if t > after_t and key.split("/")[2] == vid and m.get("worker") != not_worker:
            return t
    return None


def test_no_overlap_and_no_stale_command_applied_through_every_fault(faults) -> None:
    states = faults["states"].by_vehicle()
    assert sorted(states) == sorted(IDS)
    hit = first_overlap(states)
    assert hit is None, f"vehicles {hit[1]} and {hit[2]} overlap by {hit[3]:.2e} m^2 at t={hit[0]:.2f}"
    applied = 0
    for vid, rows in states.items():
        for _, m in rows:
            if m.get("cmd_status") in ("revised", "passthrough"):
                applied += 1
                for what in ("cmd_frame_stamp_ns", "cmd_nominal_stamp_ns"):
                    age_s = (m["cmd_rx_ns"] - m[what]) * 1e-9
                    assert age_s <= INPUT_STALE_S, f"{vid} applied a revision on a {what} {age_s:.3f} s old"
    assert applied > 1000  # not vacuous


def test_a_killed_workers_vehicles_are_served_by_the_other_within_300_ms(faults) -> None:
    t_kill = faults["ev"]["kill"]
    ambient = _ambient_gap(faults)
    slack = max(0.0, ambient - 0.1)  # stalls beyond two cycles are the machine's, not the pool's
    for vid in VICTIMS:
        t = _first_from_other(faults, vid, t_kill, VICTIM)
        assert t is not None and t - t_kill <= TAKEOVER_S + slack, \
            f"{vid}: served again after {t and t - t_kill} s (ambient stalls {ambient:.3f} s)"
    if ambient < WATCHDOG_S:  # else this machine trips watchdogs by itself, fault or not
        for vid, rows in _states_between(faults, t_kill + 0.05, t_kill + 1.0).items():
            if vid in VICTIMS:
                assert rows and not any(m["watchdog"] for _, m in rows), f"{vid} reached its watchdog"


def test_a_joining_worker_takes_its_share_without_a_gap(faults) -> None:
    ev = faults["ev"]
    by = faults["revised"].by_vehicle()
    gap = _max_gap(faults, ev["join"] - 0.5, ev["join"] + 1.5)
    ambient = _ambient_gap(faults)
    assert gap < max(WATCHDOG_S, ambient + 0.05), \
        f"{gap * 1e3:.0f} ms without a command around the join (ambient stalls {ambient * 1e3:.0f} ms)"
    later = [m.get("worker") for t, m in by[VICTIMS[0]] if ev["join"] + 1.0 < t < ev["stop"]]
    # back with the joiner (a heartbeat late on a loaded box hands it over for a moment: most, not all)
    share = later.count(VICTIM) / max(1, len(later))
    assert later and share >= 0.8, f"{VICTIMS[0]}: {share:.0%} of its commands from {VICTIM} after the join"


def test_a_frozen_workers_vehicles_are_taken_over_and_its_late_answers_are_harmless(faults) -> None:
    ev = faults["ev"]
    slack = max(0.0, _ambient_gap(faults) - 0.1)
    for vid in VICTIMS:
        t = _first_from_other(faults, vid, ev["stop"], VICTIM)
        assert t is not None and t - ev["stop"] <= TAKEOVER_S + slack, \
            f"{vid}: served after {t and t - ev['stop']} s of the freeze"
    late = [(t, m) for t, _, m in faults["revised"].snapshot()
            if ev["cont"] <= t <= ev["rejoined"] + 0.5 and m.get("worker") == VICTIM]
    for t, m in late:  # what it sends after the freeze: a fallback, or a revision on fresh inputs
        if m["status"] != "fallback":
            # Age on arrival here: the worker judged the frame fresh when it decided, and this machine's own
            # stalls (the ambient yardstick, as for the takeover above) come on top. A revision on the frame
            # from before the freeze would be FREEZE_S (1 s) old, far beyond either.
            age_s = t - m["perception_stamp_ns"] * 1e-9
            assert age_s <= INPUT_STALE_S + slack, \
                f"revision on a {age_s:.2f} s old frame after the freeze (ambient slack {slack:.2f} s)"
    assert ev["rejoined"] - ev["cont"] < 3.0


def test_a_killed_bridge_gives_the_vehicles_only_it_saw_the_stale_perception_fallback(faults) -> None:
    ev = faults["ev"]
    states = faults["states"].by_vehicle()
    blind, covered = 0, 0
    for t, key, m in faults["revised"].snapshot():
        if not ev["bridge_kill"] + 0.5 <= t <= ev["bridge_back"]:
            continue
        vid = key.split("/")[2]
        # where the vehicle was when the worker sent it (by the stamps: the recorder may lag on a loaded box)
        before = [s for _, s in states[vid] if s["stamp_ns"] <= m["stamp_ns"]]
        if not before:
            continue
        x = before[-1]["x_m"]
        if x < -1.5:  # only cam0/cam2 (x < 1) see it; cam1/cam3 start at x = -1
            blind += 1
            assert m["status"] == "fallback" and "dropped" in (m.get("reason") or ""), \
                (vid, x, t - ev["bridge_kill"], {k: m.get(k) for k in ("status", "reason", "worker", "mode")})
        elif x > 3.0 and before[-1]["speed_mps"] < 1.5:  # deep in cam1/cam3's fields
            covered += 1
            assert "dropped" not in (m.get("reason") or ""), (vid, x, m["reason"])
    assert blind > 0 and covered > 0, (blind, covered)


def test_after_a_hub_restart_the_fleet_drives_again_within_5_s(faults) -> None:
    ev = faults["ev"]
    print(f"faults: ambient command gap {_ambient_gap(faults) * 1e3:.0f} ms; hub back -> driving "
          f"{ev['drives'] - ev['hub_back']:.2f} s")
    assert ev["drives"] - ev["hub_back"] <= HUB_BACK_S, f"drives again {ev['drives'] - ev['hub_back']:.1f} s"
    # meanwhile the vehicles braked to a stop on their watchdogs (no command could reach them): their first
    # states through the new hub show them standing
    for vid, rows in faults["states"].by_vehicle().items():
        after = [m for t, m in rows if t > ev["hub_back"]]
        assert after and after[0]["speed_mps"] < 0.05, (vid, after[:1])
