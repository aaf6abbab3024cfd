"""Fuzz benchmark: the default fleet (``revisor up``, 10 vehicles) under ``--per-key`` junk messages per input
key, then: process deaths, fuzzed commands applied, RSS growth, log lines, the fleet still served.

Measured in one run on this machine: RSS of every child of ``revisor up`` before, after a warm-up (the
first megabyte payloads grow zenoh's and the allocator's buffers once) and after the main run; the log
lines the fleet wrote during the main run; revised commands received per vehicle, and by whom
(``--vehicle-stats-dir``: ``applied_from``, the ``worker`` field of each applied command: the fuzzer's
carry ``"fuzz"``); the load average.

Usage: ``python benchmarks/bench_fuzz.py [--per-key 10000] [--rate 1000]``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh

from hub.fuzz import discover, run_fuzz
from revisor.transport import client_config

REPO = Path(__file__).resolve().parents[1]


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--per-key", type=int, default=10_000)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--port", type=int, default=17650)
    ap.add_argument("--baseline-s", type=float, default=30.0,
                    help="idle seconds before the fuzz: the fleet's own RSS growth (default 30)")
    ap.add_argument("--no-vehicle-stats", action="store_true",
                    help="run the vehicles without --stats-out (their timing samples grow by design)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-fuzz-"))
    log = open(tmp / "up.log", "w")  # noqa: SIM115
    ep = f"tcp/127.0.0.1:{args.port}"
    stats_args = [] if args.no_vehicle_stats else ["--vehicle-stats-dir", str(tmp)]
    up = subprocess.Popen([sys.executable, "-m", "hub.cli", "up", "--listen", ep, "--no-dashboard",
                           *stats_args], cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                          start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        time.sleep(12.0)
        kids = _children(up.pid)
        session = zenoh.open(client_config(ep))

        ids, cams = discover(session, 1.0)
        rss_start = {n: _rss_mb(p) for p, n in kids.items()}
        warm = run_fuzz(session, ids, cams, 5.0, args.rate, seed=1)
        time.sleep(1.0)
        rss_warm = {n: _rss_mb(p) for p, n in kids.items()}
        time.sleep(args.baseline_s)  # the fleet alone: its own growth, the baseline
        rss_base = {n: _rss_mb(p) for p, n in kids.items()}
        lines0 = len((tmp / "up.log").read_text(errors="replace").splitlines())
        seconds = args.per_key * 10 / args.rate  # 10 key families, round-robin
        load0 = os.getloadavg()
        report = run_fuzz(session, ids, cams, 2 * seconds, args.rate, seed=2, per_key=args.per_key)
        time.sleep(2.0)
        rss_end = {n: _rss_mb(p) for p, n in kids.items()}
        text = (tmp / "up.log").read_text(errors="replace")
        lines = len(text.splitlines()) - lines0
        alive = {n: Path(f"/proc/{p}").exists() for p, n in kids.items()}
        session.close()
    finally:
        up.send_signal(signal.SIGTERM)
        up.wait(timeout=30)
        log.close()
    stats = {}
    for f in tmp.glob("g*.json"):
        stats.update(json.loads(f.read_text()))
    applied = {vid: s.get("applied_from", {}) for vid, s in stats.items()}
    result = {
        "messages": report["messages"] + warm["messages"], "rate_hz": report["rate_hz"],
        "per_key_main_run": report["per_key"], "map_queries": report["map_queries"],
        "seconds": report["seconds"], "load_avg_before_after": [load0, os.getloadavg()],
        "processes_alive": alive, "process_deaths": sum(not a for a in alive.values()),
        "rss_mb_start": rss_start, "rss_mb_after_warmup": rss_warm, "rss_mb_end": rss_end,
        "rss_mb_after_baseline": rss_base,
        "rss_growth_mb_per_min_baseline": {
            n: round((rss_base[n] - rss_warm[n]) * 60 / max(args.baseline_s, 1), 1) for n in rss_end},
        "rss_growth_mb_per_min_fuzz": {n: round((rss_end[n] - rss_base[n]) * 60 / report["seconds"], 1)
                                       for n in rss_end},
        "log_lines_main_run": lines, "tracebacks": text.count("Traceback"),
        "fuzzed_commands_applied": sum(a.get("fuzz", 0) for a in applied.values()),
        "worker_commands_applied": {vid: sum(v for k, v in a.items() if k != "fuzz")
                                    for vid, a in applied.items()},
    }
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
