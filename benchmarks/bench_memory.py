"""Memory of every role over a long fleet run (not a test): RSS at start and every ``--every`` seconds.

The fleet of ``bench_fleet.py`` (hub, one perception bridge, worker(s), vehicle processes of 50;
``bench_long`` on ``long_loop``, 1 m grid cells). RSS per role (MB; the largest process of a role) from
``/proc``, after ``--warmup`` s and then every ``--every`` s until ``--duration`` s; growth = last - first.

Usage: ``python benchmarks/bench_memory.py [--vehicles 200] [--duration 600] [--every 60]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_fleet import Group, _proc_rss_mb  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=200)
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--every", type=float, default=60.0)
    ap.add_argument("--warmup", type=float, default=10.0)
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args(argv)
    from revisor.fleet_scenarios import load_scenario

    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="bench_mem_") as tmp:
        group = Group(Path(tmp))
        try:
            hub = group.start("hub", "hub", "--listen", "tcp/127.0.0.1:0", "--map", "long_loop")
            endpoint = group.wait_line(hub, "hub: listening on ").split()[3]
            connect = ["--connect", endpoint]
            group.start("perception", "perception", *connect, "--resolution-m", "1.0", "--miss-prob", "0",
                        "--cameras", "cam0,cam1,cam2,cam3", "--name", "bridge0")
            for i in range(args.workers):
                group.start("worker", "worker", *connect, "--shard", f"{i}/{args.workers}")
            ids = [v.id for v in load_scenario("bench_long", vehicles=args.vehicles).vehicles]
            for g, start in enumerate(range(0, args.vehicles, 50)):
                group.start("vehicles", "vehicles", *connect, "--scenario", "bench_long", "--vehicles",
                            str(args.vehicles), "--ids", ",".join(ids[start:start + 50]), "--name", f"g{g}",
                            "--state-hz", "20")
            t0 = time.monotonic()
            time.sleep(args.warmup)
            while True:
                rss: dict[str, float] = {}
                for name, p, _ in group.procs:
                    rss[name] = max(rss.get(name, 0.0), _proc_rss_mb(p.pid))
                rows.append({"t_s": round(time.monotonic() - t0), **{k: round(v, 1) for k, v in rss.items()}})
                print(json.dumps(rows[-1]), flush=True)
                if time.monotonic() - t0 + args.every > args.duration:
                    break
                time.sleep(args.every)
        finally:
            group.close()
    roles = [k for k in rows[0] if k != "t_s"]
    print(f"\n| role | RSS at {rows[0]['t_s']} s (MB) | at {rows[-1]['t_s']} s | growth | load avg "
          f"{os.getloadavg()[0]:.1f} |")
    print("|---|---|---|---|---|")
    for k in roles:
        print(f"| {k} | {rows[0][k]:.0f} | {rows[-1][k]:.0f} | {rows[-1][k] - rows[0][k]:+.1f} | |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
