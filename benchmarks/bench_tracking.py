"""Benchmark of the hub's tracker (:mod:`hub.tracking`): accuracy against ground truth and cost per frame
(not a test; the laws are in ``tests/test_tracking.py``, whose scripted manoeuvres this reuses).

Accuracy: a braking leader (15 m/s, -6 m/s^2 from t = 2 s to a stop, and a car alongside) and a cut-in
(a car from the adjacent lane moving over 2 s while braking at -2 m/s^2, and a car ahead), each seen at
20 Hz by a detector with 5 cm position noise (full size; 5 mm in the 1:10 sandbox, Froude-scaled
manoeuvres), 0.01 rad yaw noise and 5 % misses, over ``--seeds`` seeds: RMSE of the velocity and
acceleration estimates (after each object's first 0.5 s, full-size time), id switches, and the latency
until the reported deceleration of the braking leader reaches half of the true one.

Cost: ``--objects`` cars on a multi-lane road at 20 Hz (noise and misses as above), microseconds per
``Tracker.update`` (the whole frame: prediction, gating, association, update, births and deaths, output).

Run: ``.venv/bin/python benchmarks/bench_tracking.py [--seeds N] [--frames N] [--json]``
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from hub.tracking import Tracker, TrackerParams
from tests.test_tracking import braking_leader, cut_in, rmse, run

DT = 0.05


def accuracy(seeds: int) -> dict[str, dict[str, float]]:
    out = {}
    for scale in (1.0, 0.1):
        for name, script in (("braking_leader", braking_leader), ("cut_in", cut_in)):
            dv, da, switches = [], [], 0
            for seed in range(seeds):
                v, a, s, _ = run(script, scale=scale, seed=seed)
                dv.append(v)
                da.append(a)
                switches += s
            out[f"{name}@{scale:g}"] = {"v_rmse_mps": rmse(np.concatenate(dv)),
                                        "a_rmse_mps2": rmse(np.concatenate(da)), "id_switches": switches}
    return out


def braking_latency(seeds: int) -> dict[str, float]:
    """Seconds from the leader's braking onset (-6 m/s^2) until the tracker reports below -3 m/s^2."""
    lat = []
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        tr = Tracker(TrackerParams.for_scale(1.0))
        for k in range(90):
            t = k * DT
            x = braking_leader(t)["lead"][0]
            rows, _ = tr.update(np.array([[x + rng.normal(0, 0.05), rng.normal(0, 0.05), 4.5, 1.8, 0.0, 0.0,
                                           0.0, 0.0]]), t)
            if t > 2.0 and rows[0, 8] < -3.0:
                lat.append(t - 2.0)
                break
    return {"mean_s": float(np.mean(lat)), "max_s": float(np.max(lat)), "runs": len(lat)}


def cost(n_objects: int, frames: int, seed: int = 0) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    lanes = 4
    x0 = np.arange(n_objects) // lanes * 12.0
    y0 = (np.arange(n_objects) % lanes) * 3.5
    speed = rng.uniform(8.0, 20.0, n_objects)
    tr = Tracker(TrackerParams.for_scale(1.0))
    us = []
    for k in range(frames):
        t = k * DT
        hit = rng.random(n_objects) >= 0.05
        z = np.zeros((int(hit.sum()), 8))
        z[:, 0] = (x0 + speed * t)[hit] + rng.normal(0, 0.05, len(z))
        z[:, 1] = y0[hit] + rng.normal(0, 0.05, len(z))
        z[:, 2:4] = (4.5, 1.8)
        t0 = time.perf_counter_ns()
        tr.update(z, t)
        us.append((time.perf_counter_ns() - t0) / 1e3)
    a = np.array(us[10:])
    return {"objects": n_objects, "mean_us": float(a.mean()), "p50_us": float(np.median(a)),
            "p99_us": float(np.percentile(a, 99)), "tracks_at_end": len(tr)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    result = {"accuracy": accuracy(args.seeds), "braking_latency": braking_latency(args.seeds),
              "cost": [cost(n, args.frames) for n in (5, 20, 50)]}
    if args.json:
        print(json.dumps(result, indent=1))
        return 0
    print("accuracy (5 cm noise full size / 5 mm sandbox, 5 % misses, 20 Hz):")
    for key, r in result["accuracy"].items():
        print(f"  {key:20s} v RMSE {r['v_rmse_mps']:.3f} m/s  a RMSE {r['a_rmse_mps2']:.2f} m/s^2  "
              f"id switches {r['id_switches']}")
    b = result["braking_latency"]
    print(f"braking leader -6 m/s^2: reported below -3 m/s^2 after {b['mean_s']:.2f} s mean, "
          f"{b['max_s']:.2f} s max ({b['runs']} runs)")
    for c in result["cost"]:
        print(f"cost {c['objects']:3d} objects: {c['mean_us']:.0f} us/frame mean, {c['p50_us']:.0f} p50, "
              f"{c['p99_us']:.0f} p99 ({c['tracks_at_end']} tracks)")
    if not math.isfinite(b["mean_s"]):
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
