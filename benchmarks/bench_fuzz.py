"""Fuzz benchmark: the default fleet (``revisor up``, 10 vehicles) under ``--per-key`` junk messages per input
key, then: process deaths, fuzzed commands applied, RSS growth, log lines, the fleet still served.

Two fleets in one run, one after the other under the same fuzz load (same seeds, rate and count): first
with zenoh's own transport defaults (``REVISOR_ZENOH_DEFAULT_LIMITS=1``: shared memory on, a 1 GiB
receive cap: the baseline), then with Revisor's (shared memory off, receive caps just above the largest
legitimate message: ``revisor.transport.RX_MAX_*``). For each, measured on this machine: RSS of every child
of ``revisor up`` (and its anonymous / shared-memory parts) before, after a warm-up (the first megabyte
payloads grow zenoh's and the allocator's buffers once), after an idle baseline (the fleet's own growth)
and every 10 s of the main run (growth per minute over the run and over its last half: a plateau or a
leak); the log lines the fleet wrote during the main run; revised commands received per vehicle, and by
whom (``--vehicle-stats-dir``: ``applied_from``, the ``worker`` field of each applied command: the
fuzzer's carry ``"fuzz"``); the load average.

Usage: ``python benchmarks/bench_fuzz.py [--per-key 11000] [--rate 1000] [--variants baseline,limits]``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from hub.fuzz import discover, run_fuzz
from revisor.transport import ZENOH_DEFAULT_LIMITS_ENV, client_config

REPO = Path(__file__).resolve().parents[1]


def _rss_mb(pid: int, field: str = "VmRSS") -> float:
    """``field`` of /proc/PID/status in MB (VmRSS, RssAnon, RssShmem); 0 for a dead process."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return round(int(line.split()[1]) / 1024.0, 1)
    except OSError:
        pass
    return 0.0


def _children(pid: int) -> dict[int, str]:
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            argv = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
            role = argv[3].decode() if len(argv) > 3 else "?"
            name = next((argv[i + 1].decode() for i, a in enumerate(argv[:-1]) if a == b"--name"), "")
            out[int(child)] = f"{role}:{name}" if name else role
    return out


def _per_min(a: dict[str, float], b: dict[str, float], seconds: float) -> dict[str, float]:
    return {n: round((b[n] - a[n]) * 60 / max(seconds, 1e-9), 1) for n in b}


def run_fleet(args: argparse.Namespace, variant: str, port: int) -> dict:
    """One fleet under the fuzz: ``variant`` "baseline" (zenoh's defaults) or "limits" (Revisor's)."""
    tmp = Path(tempfile.mkdtemp(prefix=f"bench-fuzz-{variant}-"))
    log = open(tmp / "up.log", "w")  # noqa: SIM115
    ep = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop(ZENOH_DEFAULT_LIMITS_ENV, None)
    if variant == "baseline":
        env[ZENOH_DEFAULT_LIMITS_ENV] = "1"
    stats_args = [] if args.no_vehicle_stats else ["--vehicle-stats-dir", str(tmp)]
    up = subprocess.Popen([sys.executable, "-m", "hub.cli", "up", "--listen", ep, "--no-dashboard",
                           *stats_args], cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                          start_new_session=True, env=env)
    series: list[tuple[float, dict[str, float]]] = []
    try:
        time.sleep(12.0)
        kids = _children(up.pid)

        def rss() -> dict[str, float]:
            return {n: _rss_mb(p) for p, n in kids.items()}

        # The fuzzer is the same in both variants and keeps zenoh's shared memory on, as a hostile sender
        # on the host would: the fleet's own settings must hold against it.
        fuzz_cfg = client_config(ep)
        fuzz_cfg.insert_json5("transport/shared_memory/enabled", "true")
        session = zenoh.open(fuzz_cfg)
        ids, cams = discover(session, 1.0)
        rss_start = rss()
        warm = run_fuzz(session, ids, cams, 5.0, args.rate, seed=1)
        time.sleep(1.0)
        rss_warm = rss()
        time.sleep(args.baseline_s)  # the fleet alone: its own growth, the baseline
        rss_base = rss()
        lines0 = len((tmp / "up.log").read_text(errors="replace").splitlines())
        seconds = args.per_key * 10 / args.rate  # 10 key families, round-robin
        load0 = os.getloadavg()
        done = threading.Event()

        def sample() -> None:  # RSS every 10 s of the main run
            t0 = time.monotonic()
            while not done.wait(10.0):
                series.append((round(time.monotonic() - t0, 1), rss()))

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        report = run_fuzz(session, ids, cams, 2 * seconds, args.rate, seed=2, per_key=args.per_key)
        done.set()
        sampler.join()
        time.sleep(2.0)
        rss_end = rss()
        anon_end = {n: _rss_mb(p, "RssAnon") for p, n in kids.items()}
        shm_end = {n: _rss_mb(p, "RssShmem") for p, n in kids.items()}
        text = (tmp / "up.log").read_text(errors="replace")
        lines = len(text.splitlines()) - lines0
        alive = {n: Path(f"/proc/{p}").exists() for p, n in kids.items()}
        session.close()
        load1 = os.getloadavg()
    finally:
        up.send_signal(signal.SIGTERM)
        up.wait(timeout=30)
        log.close()
    stats = {}
    for f in tmp.glob("g*.json"):
        stats.update(json.loads(f.read_text()))
    applied = {vid: s.get("applied_from", {}) for vid, s in stats.items()}
    half = [(t, r) for t, r in series if t >= report["seconds"] / 2] or series[-1:]
    return {
        "variant": variant, "messages": report["messages"] + warm["messages"], "rate_hz": report["rate_hz"],
        "per_key_main_run": report["per_key"], "min_per_key_main_run": min(report["per_key"].values()),
        "map_queries": report["map_queries"], "seconds": report["seconds"],
        "load_avg_before_after": [load0, load1],
        "processes_alive": alive, "process_deaths": sum(not a for a in alive.values()),
        "rss_mb_start": rss_start, "rss_mb_after_warmup": rss_warm, "rss_mb_after_baseline": rss_base,
        "rss_mb_end": rss_end, "rss_anon_mb_end": anon_end, "rss_shmem_mb_end": shm_end,
        "rss_mb_series_main_run": series,
        "rss_growth_mb_per_min_idle": _per_min(rss_warm, rss_base, args.baseline_s),
        "rss_growth_mb_per_min_fuzz": _per_min(rss_base, rss_end, report["seconds"]),
        "rss_growth_mb_per_min_fuzz_last_half": (
            _per_min(half[0][1], rss_end, report["seconds"] + 2.0 - half[0][0]) if half else {}),
        "log_lines_main_run": lines, "tracebacks": text.count("Traceback"),
        "fuzzed_commands_applied": sum(a.get("fuzz", 0) for a in applied.values()),
        "worker_commands_applied": {vid: sum(v for k, v in a.items() if k != "fuzz")
                                    for vid, a in applied.items()},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--per-key", type=int, default=11_000,
                    help="messages per key family in the main run (default 11 000: the target 10 000 + 10%%)")
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--port", type=int, default=17650)
    ap.add_argument("--baseline-s", type=float, default=30.0,
                    help="idle seconds before the fuzz: the fleet's own RSS growth (default 30)")
    ap.add_argument("--variants", default="baseline,limits",
                    help="fleets to run, in order: baseline (zenoh's defaults), limits (Revisor's)")
    ap.add_argument("--no-vehicle-stats", action="store_true",
                    help="run the vehicles without --stats-out (their timing samples grow by design)")
    args = ap.parse_args()
    results = []
    for i, variant in enumerate(v for v in args.variants.split(",") if v):
        if variant not in ("baseline", "limits"):
            ap.error(f"unknown variant {variant!r}")
        results.append(run_fleet(args, variant, args.port + i))
        print(json.dumps(results[-1], indent=1), flush=True)
    print("summary (MB/min over the main run / its last half; vehicles, worker, hub):")
    for r in results:
        g, h = r["rss_growth_mb_per_min_fuzz"], r["rss_growth_mb_per_min_fuzz_last_half"]
        print(f"  {r['variant']:8s} min per key {r['min_per_key_main_run']}, deaths {r['process_deaths']}, "
              f"fuzzed applied {r['fuzzed_commands_applied']}, log lines {r['log_lines_main_run']}, load "
              f"{r['load_avg_before_after'][0][0]:.1f}->{r['load_avg_before_after'][1][0]:.1f}: "
              + ", ".join(f"{n} {g[n]}/{h.get(n)}" for n in g))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
