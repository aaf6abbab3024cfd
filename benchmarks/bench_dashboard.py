"""The dashboard at fleet size (not a test): scene updates reaching a real browser, and its CPU per frame.

The fleet of ``bench_fleet.py`` (hub, one perception bridge, worker(s), vehicle processes; ``bench_long`` on
``long_loop``, 1 m grid cells) plus ``revisor dashboard``, and Debian's headless Chromium driven by
Playwright in the browser tests' configuration (software WebGL, ``tests/test_dashboard_browser.py``).
Measured over ``--measure`` seconds after the page is up: websocket frames per second received by the page
(the scene updates a user sees), the dashboard's own figures (display Hz, ms per frame, its render
thread's CPU ms per frame) and the dashboard process's CPU (cores, from ``/proc``), with the load average.

Usage: ``python benchmarks/bench_dashboard.py [--vehicles 200] [--measure 10] [--workers 1]``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_fleet import Group, _proc_cpu_s, _proc_rss_mb  # noqa: E402

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run",
        "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=200)
    ap.add_argument("--measure", type=float, default=10.0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--per-process", type=int, default=50)
    args = ap.parse_args(argv)
    from playwright.sync_api import sync_playwright

    from revisor.fleet_scenarios import load_scenario

    with tempfile.TemporaryDirectory(prefix="bench_dash_") as tmp:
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
            for g, start in enumerate(range(0, args.vehicles, args.per_process)):
                group.start("vehicles", "vehicles", *connect, "--scenario", "bench_long", "--vehicles",
                            str(args.vehicles), "--ids", ",".join(ids[start:start + args.per_process]),
                            "--name", f"g{g}", "--state-hz", "20")
            dash = group.start("dashboard", "dashboard", *connect, "--port", "0")
            url = group.wait_line(dash, "dashboard: http", 60.0).split()[1]
            chrome_tmp = tempfile.TemporaryDirectory(prefix="revisor-chromium-", ignore_cleanup_errors=True)
            with chrome_tmp as prof, sync_playwright() as p:
                ctx = p.chromium.launch_persistent_context(prof, executable_path=str(CHROMIUM), headless=True,
                                                           args=ARGS, viewport={"width": 1280, "height": 800})
                try:
                    pg = ctx.pages[0]
                    frames: list[float] = []
                    pg.on("websocket",
                          lambda ws: ws.on("framereceived", lambda _p: frames.append(time.time())))
                    pg.goto(url, wait_until="domcontentloaded")
                    pg.get_by_role("button", name="Pause").wait_for(timeout=60_000)
                    pg.wait_for_timeout(3000)  # settle
                    cpu0, t0 = _proc_cpu_s(dash.pid), time.time()
                    pg.wait_for_timeout(int(args.measure * 1000))
                    cpu1, t1 = _proc_cpu_s(dash.pid), time.time()
                    updates = sum(1 for t in frames if t0 <= t <= t1) / (t1 - t0)
                    text = pg.get_by_text(re.compile(r"\d+\.\d Hz, \d+\.\d ms/frame")).first.inner_text()
                finally:
                    ctx.close()
            res = {"vehicles": args.vehicles, "workers": args.workers,
                   "browser_updates_hz": round(updates, 1),
                   "dashboard_says": text, "dashboard_cores": round((cpu1 - cpu0) / (t1 - t0), 3),
                   "dashboard_cpu_ms_per_update": round((cpu1 - cpu0) * 1e3 / max(updates * (t1 - t0), 1), 2),
                   "dashboard_rss_mb": round(_proc_rss_mb(dash.pid), 1), "load_avg_1min": os.getloadavg()[0]}
            print(json.dumps(res))
        finally:
            group.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
