"""Fault injection: the figures of issue 10's targets, over real processes on the loopback router.

Each scenario starts its own fleet (hub, 2 perception bridges, the workers, the default ``sandbox_fleet``
10 vehicles in 2 processes), lets it drive, injects one fault and measures from the recorded states and
revised commands (the same recordings the tests in ``tests/test_faults.py`` assert on):

* ``pool-kill``: 2 workers in one pool, SIGKILL the one serving more vehicles: per victim vehicle, the
  time from the kill to its first command from the other worker; vehicles whose watchdog fired;
* ``shard-kill`` (the baseline, same run): 2 workers with static ``--shard i/2`` (what ``--workers 2``
  was before the pool), the same kill;
* ``pool-freeze``: 2 workers, SIGSTOP one for 1 s: takeover time, watchdogs, what it sent after SIGCONT;
* ``single-kill``: 1 worker killed: per vehicle, kill -> watchdog and kill -> standstill against the bound
  200 ms + v / 3 m/s^2 + 0.35 s (actuator lag and a state period), overlaps;
* ``hub-restart``: SIGKILL the hub, a new one on the same endpoint 1 s later: new hub up -> every vehicle
  served and the fleet moving again;
* ``bridge-kill``: the bridge of cam0+cam2 killed: share of commands to vehicles only those cameras saw
  that are stale-perception fallbacks;
* ``memory``: no fault: the vehicle processes' resident memory over 90 s of driving (MB/min, a
  least-squares slope over samples every 5 s);
* ``watchdog``: per vehicle timeout of ``--watchdog-ms`` (a list: one fleet each, in one run), 1 worker:
  false watchdog events (a state turning ``watchdog`` while the worker is alive) per minute over
  ``--drive-s`` of normal driving, then the worker killed: kill -> watchdog.

Every scenario also reports overlaps (any two vehicle rectangles) and applied revisions that were stale on
arrival (from the ``cmd_*`` fields of the states). Prints one line per scenario and the load average.

Usage: ``python benchmarks/bench_faults.py [--only pool-kill,hub-restart] [--repeat 1]``.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import zenoh  # noqa: E402

from revision_worker.pool import rendezvous_owner  # noqa: E402
from revisor import contract  # noqa: E402
from revisor.fleet_scenarios import load_scenario  # noqa: E402
from revisor.transport import client_config  # noqa: E402

# The helpers the fault tests use: the benchmark measures exactly what they assert.
from tests.conftest import Procs, Recorder, first_overlap, start_hub, wait_until  # noqa: E402
from vehicle_agents.agent import INPUT_STALE_S  # noqa: E402

IDS = [v.id for v in load_scenario("sandbox_fleet").vehicles]
SCENARIOS = ("pool-kill", "shard-kill", "pool-freeze", "single-kill", "hub-restart", "bridge-kill", "memory",
             "watchdog")
MEMORY_S = 90.0  # the memory row: RSS of the vehicle processes sampled over this long after the warm-up


class Fleet:
    def __init__(self, workers: int, shards: bool = False, vehicle_args: tuple[str, ...] = ()) -> None:
        self.procs = Procs(Path(tempfile.mkdtemp(prefix="bench-faults-")))
        self.hub, self.endpoint = start_hub(self.procs)
        self.session = zenoh.open(client_config(self.endpoint))
        self.states = Recorder(self.session, contract.ALL_STATES)
        self.revised = Recorder(self.session, contract.ALL_REVISED)
        c = ["--connect", self.endpoint]
        self.bridges = {n: self.procs.revisor(n, "perception", *c, "--cameras", cams, "--name", n)
                        for n, cams in (("bridge0", "cam0,cam2"), ("bridge1", "cam1,cam3"))}
        self.names = [f"w{i}" for i in range(workers)]
        self.shards = shards
        self.workers = {}
        for i, w in enumerate(self.names):
            shard = ["--shard", f"{i}/{workers}"] if shards else []
            self.workers[w] = self.procs.revisor(w, "worker", *c, "--name", w, *shard)
        common = ["vehicles", *c, "--scenario", "sandbox_fleet", *vehicle_args]
        self.vehicles = [self.procs.revisor("g0", *common, "--ids", ",".join(IDS[:5]), "--name", "g0"),
                         self.procs.revisor("g1", *common, "--ids", ",".join(IDS[5:]), "--name", "g1")]

    def served(self, after_t: float, worker: str | None = None) -> set[str]:
        return {k.split("/")[2] for t, k, m in self.revised.snapshot()
                if t > after_t and m["status"] != "fallback"
                and (worker is None or m.get("worker") == worker)}

    def warm(self, drive_s: float = 3.0) -> None:
        t0 = time.time()
        wait_until(lambda: set(IDS) <= self.served(t0), 90.0, "every vehicle served")
        # ... and every worker in the pool serving its share (a loaded box starts them seconds apart)
        wait_until(lambda: set(self.names) <= {m.get("worker") for t, _, m in self.revised.snapshot()
                                               if t > time.time() - 0.5}, 60.0, "every worker serving")
        time.sleep(drive_s)  # (longer than the 0.5 s hand-over of a late joiner)

    def owners(self, after_t: float) -> dict[str, str]:
        out = {}
        for t, k, m in self.revised.snapshot():
            if t > after_t:
                out[k.split("/")[2]] = m.get("worker")
        return out

    def first_from_other(self, vid: str, after_t: float, not_worker: str) -> float | None:
        for t, k, m in self.revised.snapshot():
            if t > after_t and k.split("/")[2] == vid and m.get("worker") != not_worker:
                return t - after_t
        return None

    def watchdogs(self, ids, t_a: float, t_b: float) -> set[str]:
        return {vid for vid, rows in self.states.by_vehicle().items() if vid in ids
                and any(m["watchdog"] for _, m in rows if t_a <= m["stamp_ns"] * 1e-9 <= t_b)}

    def checks(self) -> str:
        states = self.states.by_vehicle()
        hit = first_overlap(states)
        stale = sum(1 for rows in states.values() for _, m in rows
                    if m.get("cmd_status") in ("revised", "passthrough")
                    and m["cmd_rx_ns"] - min(m["cmd_frame_stamp_ns"], m["cmd_nominal_stamp_ns"])
                    > INPUT_STALE_S * 1e9)
        return f"overlaps {0 if hit is None else 1}, stale revisions applied {stale}"

    def close(self) -> None:
        self.session.close()
        self.procs.close()


def _ms(xs: list[float]) -> str:
    return f"median {statistics.median(xs) * 1e3:.0f} ms, max {max(xs) * 1e3:.0f} ms" if xs else "n/a"


def _kill_one(fleet: Fleet, freeze: bool) -> str:
    if fleet.shards:  # static: whoever served it last
        owners = fleet.owners(time.time() - 0.5)
    else:  # the pool's assignment (during a hand-over both answer: the last sender says nothing)
        owners = {v: rendezvous_owner(v, fleet.names) for v in IDS}
    victim = max(fleet.names, key=lambda w: sum(o == w for o in owners.values()))
    mine = [v for v, o in owners.items() if o == victim]
    t = time.time()
    Procs.kill_group(fleet.workers[victim], signal.SIGSTOP if freeze else signal.SIGKILL)
    time.sleep(1.0 if freeze else 2.0)
    if freeze:
        t_cont = time.time()
        Procs.kill_group(fleet.workers[victim], signal.SIGCONT)
        time.sleep(1.5)
    took = [fleet.first_from_other(v, t, victim) for v in mine]
    served = [x for x in took if x is not None]
    wd = fleet.watchdogs(mine, t + 0.05, t + 1.0)
    extra = ""
    if freeze:
        late = [(tt, m) for tt, _, m in fleet.revised.snapshot()
                if tt >= t_cont and m.get("worker") == victim]
        stale = sum(1 for tt, m in late if m["status"] != "fallback"
                    and tt - m["perception_stamp_ns"] * 1e-9 > INPUT_STALE_S)
        extra = (f"; after SIGCONT it sent {len(late)} commands, {stale} of them revisions on inputs "
                 f"older than {INPUT_STALE_S * 1e3:.0f} ms")
    return (f"{len(mine)} vehicles on {victim}; served again by the other: {len(served)}/{len(mine)} "
            f"({_ms(served)}); reached the watchdog: {len(wd)}/{len(mine)}{extra}")


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _memory(fleet: Fleet) -> str:
    t0 = time.monotonic()
    samples: list[tuple[float, list[float]]] = []
    while time.monotonic() - t0 < MEMORY_S:
        samples.append((time.monotonic() - t0, [_rss_mb(p.pid) for p in fleet.vehicles]))
        time.sleep(5.0)
    ts = [t / 60.0 for t, _ in samples]
    slopes = []
    for k in range(len(fleet.vehicles)):
        ys = [rss[k] for _, rss in samples]
        tm, ym = statistics.fmean(ts), statistics.fmean(ys)
        slopes.append(sum((t - tm) * (y - ym) for t, y in zip(ts, ys, strict=True))
                      / sum((t - tm) ** 2 for t in ts))
    first, last = samples[0][1], samples[-1][1]
    rss = ", ".join(f"{a:.1f} -> {b:.1f} MB" for a, b in zip(first, last, strict=True))
    return (f"vehicle processes RSS {rss} over {MEMORY_S:.0f} s: "
            + ", ".join(f"{s:+.2f} MB/min" for s in slopes))


def _kill_to_watchdog(fleet: Fleet) -> tuple[list[float], list[float], int]:
    """SIGKILL the only worker: per vehicle kill -> first state saying watchdog, kill -> standstill, and how
    many stood later than 200 ms + v / 3 m/s^2 + 0.35 s."""
    before = {v: rows[-1][1] for v, rows in fleet.states.by_vehicle().items()}
    t = time.time()
    Procs.kill_group(fleet.workers["w0"], signal.SIGKILL)
    time.sleep(2.5)
    wd, stop, late = [], [], 0
    for vid, rows in fleet.states.by_vehicle().items():
        after = [(m["stamp_ns"] * 1e-9 - t, m) for _, m in rows if m["stamp_ns"] * 1e-9 >= t]
        t_wd = next((dt for dt, m in after if m["watchdog"]), None)
        t_st = next((dt for dt, m in after if m["speed_mps"] == 0.0), None)
        if t_wd is not None:
            wd.append(t_wd)
        if t_st is not None:
            stop.append(t_st)
            late += t_st > 0.2 + before[vid]["speed_mps"] / 3.0 + 0.35
    return wd, stop, late


def _false_watchdogs(fleet: Fleet, drive_s: float) -> str:
    """Watchdog onsets (a state turning watchdog after one that did not) in ``drive_s`` of normal driving."""
    t0 = time.time()
    time.sleep(drive_s)
    onsets, hit = 0, set()
    for vid, rows in fleet.states.by_vehicle().items():
        prev = None
        for _, m in rows:
            if m["stamp_ns"] * 1e-9 < t0:
                continue
            if prev is not None and m["watchdog"] and not prev:
                onsets += 1
                hit.add(vid)
            prev = m["watchdog"]
    return (f"false watchdog events {onsets} in {drive_s:.0f} s ({onsets * 60 / drive_s:.1f}/min, "
            f"{len(hit)}/{len(IDS)} vehicles)")


def run(name: str, watchdog_ms: float | None = None, drive_s: float = 60.0) -> str:
    workers = {"single-kill": 1, "hub-restart": 2, "bridge-kill": 2, "watchdog": 1}.get(name, 2)
    vehicle_args = ("--watchdog-ms", f"{watchdog_ms:g}") if watchdog_ms is not None else ()
    fleet = Fleet(workers, shards=name == "shard-kill", vehicle_args=vehicle_args)
    try:
        fleet.warm()
        if name in ("pool-kill", "shard-kill"):
            out = _kill_one(fleet, freeze=False)
        elif name == "pool-freeze":
            out = _kill_one(fleet, freeze=True)
        elif name == "single-kill":
            wd, stop, late = _kill_to_watchdog(fleet)
            out = (f"kill -> watchdog {_ms(wd)}; kill -> standstill {_ms(stop)}; "
                   f"{len(stop)}/{len(IDS)} stopped, {late} later than 200 ms + v/3 + 0.35 s")
        elif name == "watchdog":
            false = _false_watchdogs(fleet, drive_s)
            wd, _, _ = _kill_to_watchdog(fleet)
            over = sum(x > (watchdog_ms or 200.0) * 1e-3 for x in wd)
            out = (f"timeout {watchdog_ms or 200.0:g} ms: {false}; kill -> watchdog {_ms(wd)}, "
                   f"{len(wd)}/{len(IDS)} fired, {over} later than the timeout")
        elif name == "hub-restart":
            t = time.time()
            Procs.kill_group(fleet.hub, signal.SIGKILL)
            time.sleep(1.0)
            new = fleet.procs.revisor("hub-again", "hub", "--listen", fleet.endpoint)
            fleet.procs.wait_line(new, "hub: listening on ", 20.0)
            t_new = time.time()

            def drives() -> bool:
                moving = {k.split("/")[2] for tt, k, m in fleet.states.snapshot()
                          if tt > t_new and m["speed_mps"] > 0.05}
                return set(IDS) <= fleet.served(t_new) and len(moving) >= len(IDS) - 2
            wait_until(drives, 30.0, "driving again")
            out = (f"hub down {t_new - t:.1f} s (kill -> new hub listening); new hub -> fleet served and "
                   f"driving again {time.time() - t_new:.2f} s")
        elif name == "memory":
            out = _memory(fleet)
        else:  # bridge-kill
            t = time.time()
            Procs.kill_group(fleet.bridges["bridge0"], signal.SIGKILL)
            time.sleep(2.5)
            states = fleet.states.by_vehicle()
            blind = fell = 0
            for tt, k, m in fleet.revised.snapshot():
                vid = k.split("/")[2]
                prev = [s for _, s in states.get(vid, []) if s["stamp_ns"] <= m["stamp_ns"]]  # by the stamps
                if tt > t + 0.5 and prev and prev[-1]["x_m"] < -1.5:
                    blind += 1
                    fell += m["status"] == "fallback" and "dropped" in (m.get("reason") or "")
            out = f"commands to vehicles only cam0/cam2 saw: {fell}/{blind} stale-perception fallbacks"
        return f"{name:12s} {out}; {fleet.checks()}; load {os.getloadavg()[0]:.1f}"
    finally:
        fleet.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--only", default=",".join(SCENARIOS[:-2]),
                   help=f"comma-separated, of {', '.join(SCENARIOS)} (default all but memory, watchdog)")
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--watchdog-ms", default="200",
                   help="watchdog scenario: vehicle timeouts, comma-separated (a fleet each; default 200)")
    p.add_argument("--drive-s", type=float, default=60.0,
                   help="the watchdog scenario's normal driving before the kill (default 60)")
    args = p.parse_args(argv)
    names = [n for n in args.only.split(",") if n]
    bad = [n for n in names if n not in SCENARIOS]
    if bad:
        p.error(f"unknown scenario(s) {bad}")
    print(f"bench_faults: {len(IDS)} vehicles (sandbox_fleet), load average {os.getloadavg()[0]:.1f}",
          flush=True)
    for _ in range(args.repeat):
        for name in names:
            if name == "watchdog":
                for ms in (float(x) for x in args.watchdog_ms.split(",") if x):
                    print(run(name, ms, args.drive_s), flush=True)
            else:
                print(run(name), flush=True)
    print(f"load average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
