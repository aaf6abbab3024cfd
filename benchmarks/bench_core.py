"""Benchmark of the revision core (not a test): prints figures and ratios measured in one run.

- ``revise`` (validation + rows + solve) for one vehicle with 0, 8 and 32 obstacles plus a curved road,
  once with an unsafe nominal (a revising call) and once with a safe one (passthrough);
- the same request without the gatekeeper's backup check (``params.gatekeeper = false``): the check's cost;
- the bare PIQP ``update`` + ``solve`` of exactly the same QP (the floor ``revise`` is measured against);
- the same QP through cvxpy with parameters (what a researcher would write), if cvxpy is installed;
- ``revise_many`` on frames of 100 vehicles against the batch of an older git revision (``--baseline``,
  loaded beside today's core), ``revise`` one by one, and the bare PIQP solves the frame needs (counted);
- ``perception_bridge.supplement`` on the 500 x 500 working-size grid against a direct scipy-linkage
  clustering baseline (``benchmarks/bench_supplement.py``).

Methods are interleaved round-robin so that load from other processes hits them alike, and timed by this
thread's CPU time (``--clock wall`` for perf_counter): on the shared, loaded machines this runs on, wall
time mostly measures the other processes. Still, read the ratios, not the absolute microseconds.

Run: ``make bench`` or ``.venv/bin/python benchmarks/bench_core.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import piqp

from revision_worker import qp as qp_module
from revision_worker import revise, revise_many
from revision_worker.core import assemble, revise_parsed
from revision_worker.request import parse_request

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_supplement

RADIUS_M = 150.0


def curved_road() -> dict:
    th = np.linspace(-0.3, 1.2, 120)
    centerline = np.c_[RADIUS_M * np.sin(th), RADIUS_M - RADIUS_M * np.cos(th)].tolist()
    return {"centerline": centerline, "left_m": 5.25, "right_m": -1.75}


def scene(n_obstacles: int, unsafe: bool, seed: int = 3, lead_m: float = 16.0) -> dict:
    """Ego at 12 m/s on a left curve; obstacles around it. ``unsafe``: a slow car ``lead_m`` ahead and a
    full-throttle nominal, so the QP must revise (at 16 m the gatekeeper rejects the QP's answer and the
    fallback stages run; at 19.5 m it verifies it: status ``revised``); else the nominal is gentle and the
    cars are far."""
    rng = np.random.default_rng(seed)
    obstacles = []
    for k in range(n_obstacles):
        if unsafe:
            lon, lat = (lead_m, 0.0) if k == 0 else (rng.uniform(-25, 40), rng.choice([-3.5, 3.5, 7.0]))
        else:
            lon, lat = rng.uniform(60, 150), rng.choice([3.5, 7.0])
        obstacles.append({"x_m": float(lon), "y_m": float(lat + lon**2 / (2 * RADIUS_M)), "yaw_rad": 0.0,
                          "length_m": 4.5, "width_m": 1.8, "vx_mps": 6.0 if k == 0 else 9.0, "vy_mps": 0.0})
    return {
        "ego": {"x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.0, "speed_mps": 12.0, "length_m": 4.5, "width_m": 1.8,
                "wheelbase_m": 2.7},
        # Revising with no obstacle: the nominal steers hard toward the road's edge.
        "nominal": {"accel_mps2": 2.5 if unsafe else 0.2,
                    "steer_rad": (0.35 if n_obstacles == 0 else 0.02) if unsafe else 0.02},
        "obstacles": obstacles,
        "road": curved_road(),
        "mode": "full",
    }


def _baseline_revise_many(rev: str) -> Callable | None:
    """``revise_many`` of ``revision_worker/batch.py`` at git revision ``rev``, loaded beside today's core
    (so it runs the same decisions through the old plumbing); None if git or the revision is missing."""
    if not rev:
        return None
    import importlib.util
    import subprocess
    import tempfile
    try:
        src = subprocess.run(["git", "show", f"{rev}:revision_worker/batch.py"],
                             cwd=Path(__file__).parents[1], capture_output=True, check=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    path = Path(tempfile.mkdtemp(prefix="bench_core_")) / "baseline_batch.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("baseline_batch", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.revise_many


def same_qp(request: dict):
    """The QP ``revise`` builds for this request (G, b, bounds, u0, Q)."""
    return assemble(parse_request(request)).qp


def bare_piqp(qp) -> Callable[[], None]:
    """PIQP dense, set up once, then update + solve per call: what revise does underneath."""
    solver = piqp.DenseSolver()
    solver.settings.verbose = False
    P = np.asfortranarray(np.diag([2 * qp.q_diag[0], 2 * qp.q_diag[1]]))
    c = -2.0 * np.asarray(qp.q_diag) * qp.u0
    G = np.asfortranarray(qp.G)
    solver.setup(P=P, c=c, G=G, h_u=qp.b, x_l=qp.u_min, x_u=qp.u_max)

    def run() -> None:
        solver.update(c=c, G=G, h_u=qp.b, x_l=qp.u_min, x_u=qp.u_max)
        solver.solve()
    return run


def cvxpy_qp(qp) -> Callable[[], None] | None:
    try:
        import cvxpy as cp
    except ImportError:
        return None
    u = cp.Variable(2)
    u0 = cp.Parameter(2, value=qp.u0)
    G = cp.Parameter(qp.G.shape, value=qp.G)
    b = cp.Parameter(qp.b.shape, value=qp.b)
    cost = qp.q_diag[0] * cp.square(u[0] - u0[0]) + qp.q_diag[1] * cp.square(u[1] - u0[1])
    prob = cp.Problem(cp.Minimize(cost), [G @ u <= b, u >= qp.u_min, u <= qp.u_max])
    solver = cp.PIQP if "PIQP" in cp.installed_solvers() else None

    def run() -> None:
        prob.solve(solver=solver)
    return run


CLOCK = time.thread_time  # --clock cpu (default): this thread's CPU time; --clock wall: perf_counter


def interleaved(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, np.ndarray]:
    for fn in fns.values():  # warm-up: solver setup, caches
        for _ in range(20):
            fn()
    times = {k: np.empty(repeats) for k in fns}
    clock = CLOCK
    for i in range(repeats):
        for k, fn in fns.items():
            t0 = clock()
            fn()
            times[k][i] = clock() - t0
    return {k: v * 1e6 for k, v in times.items()}


def fmt(us: np.ndarray) -> str:
    return f"{np.median(us):8.1f} {np.percentile(us, 99):8.1f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3000)
    ap.add_argument("--baseline", default="e01d204",
                    help="git revision whose revision_worker/batch.py is the baseline batch ('' for none)")
    ap.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                    help="cpu: this thread's CPU time (default; on a loaded machine wall time mostly "
                         "measures the other processes); wall: perf_counter")
    args = ap.parse_args(argv)
    global CLOCK
    CLOCK = time.thread_time if args.clock == "cpu" else time.perf_counter
    print(f"# clock: {args.clock}; load average {os.getloadavg()[0]:.1f}")
    rows = []
    print(f"# revise vs the same QP (µs, median p99; {args.repeats} interleaved calls each)")
    print(f"{'case':<22} {'revise':>17} {'no check':>17} {'bare PIQP':>17} {'cvxpy':>17}  revise/PIQP "
          " revise/no-check  rows status")
    cases = [(n, unsafe, 16.0) for n in (0, 8, 32) for unsafe in (True, False)]
    cases.insert(2, (8, True, 19.5))  # revised: the QP's answer verified (one solve, no fallback)
    for n, unsafe, lead_m in cases:
        req = scene(n, unsafe, lead_m=lead_m)
        out = revise(req)
        qp = same_qp(req)
        plain = {**req, "params": {"gatekeeper": False}}  # the paper's CBF-QP without the backup check
        fns: dict[str, Callable[[], object]] = {"revise": lambda req=req: revise(req),
                                                "plain": lambda plain=plain: revise(plain)}
        piqp_fn = bare_piqp(qp) if qp.G.shape[0] else None
        if piqp_fn is not None:
            fns["piqp"] = piqp_fn
        cvx = cvxpy_qp(qp) if qp.G.shape[0] else None
        if cvx is not None:
            fns["cvxpy"] = cvx
        t = interleaved(fns, args.repeats if cvx is None else min(args.repeats, 400))
        ratio = np.median(t["revise"]) / np.median(t["piqp"]) if "piqp" in t else math.nan
        name = f"{n:2d} obstacles {('revising' if lead_m == 16.0 else 'revised') if unsafe else 'safe'}"
        check = np.median(t["revise"]) / np.median(t["plain"])
        piqp_cell = fmt(t["piqp"]) if "piqp" in t else " " * 17
        print(f"{name:<22} {fmt(t['revise'])} {fmt(t['plain'])} {piqp_cell} "
              f"{fmt(t['cvxpy']) if 'cvxpy' in t else ' ' * 17}  {ratio:11.2f}  {check:15.2f}  "
              f"{qp.G.shape[0]:4d} {out['status']}")
        rows.append((name, t, ratio, out["status"], qp.G.shape[0], check))

    # The fleet path: one revise_many per frame, against the batch of git revision --baseline (its
    # batch.py loaded beside today's core: the same decisions, the old plumbing) and the bare PIQP solves
    # the frame needs (counted in revision_worker.qp, each costed at the bare update+solve measured above).
    old_many = _baseline_revise_many(args.baseline)
    bare_us = float(np.median(next(t for name, t, *_ in rows if name.startswith(" 8 obstacles rev"))["piqp"]))
    print(f"\n# revise_many: a frame of 100 vehicles, each its own scene (µs per vehicle, median of frames); "
          f"baseline batch: {args.baseline}")
    batch_rows = []
    for n, share in ((8, 4), (32, 4), (8, 0)):
        reqs = [scene(n, unsafe=(share > 0 and k % share == 0), seed=k) for k in range(100)]
        inputs = [parse_request(r) for r in reqs]
        c0 = qp_module.SOLVE_COUNT[0]
        statuses = [o["status"] for o in revise_many(inputs)]
        solves = qp_module.SOLVE_COUNT[0] - c0
        fns = {"many": lambda inputs=inputs: revise_many(inputs),
               "loop": lambda inputs=inputs: [revise_parsed(x) for x in inputs]}
        if old_many is not None:
            fns["old"] = lambda inputs=inputs: old_many(inputs)
        t = interleaved(fns, max(args.repeats // 60, 20))
        per = {k: np.median(v) / len(reqs) for k, v in t.items()}
        per["piqp"] = solves * bare_us / len(reqs)
        kinds = ", ".join(f"{statuses.count(k)} {k}" for k in ("passthrough", "revised", "fallback")
                          if statuses.count(k))
        old_cell = f"baseline batch {per['old']:6.1f}  " if "old" in per else ""
        print(f"{n:2d} obstacles ({kinds}; {solves} PIQP solves): revise_many {per['many']:6.1f}  {old_cell}"
              f"revise loop {per['loop']:6.1f}  bare PIQP of those solves {per['piqp']:6.1f}  "
              f"many/PIQP {per['many'] / per['piqp'] if per['piqp'] else math.nan:.2f}")
        batch_rows.append((n, per, kinds, solves))

    boxes, grid = bench_supplement.build_scene()
    res, origin = bench_supplement.RES_M, bench_supplement.ORIGIN_XY_M
    from perception_bridge import supplement
    t = interleaved({"supplement": lambda: supplement(boxes, grid, res, origin),
                     "scipy": lambda: bench_supplement.baseline(boxes, grid)}, 200)
    print("\n# supplement on 500 x 500 cells, 20 vehicles + irregular extras (µs, median p99)")
    print(f"supplement {fmt(t['supplement'])}   scipy-linkage baseline {fmt(t['scipy'])}   "
          f"speed-up {np.median(t['scipy']) / np.median(t['supplement']):.1f}x")

    print("\n# markdown")
    print("| case | revise median / p99 (µs) | without the backup check (µs) | bare PIQP update+solve (µs) | "
          "cvxpy (µs) | revise / PIQP | revise / without check | QP rows | status |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, tt, ratio, status, nrows, check in rows:
        def cell(k, tt=tt):
            return f"{np.median(tt[k]):.0f} / {np.percentile(tt[k], 99):.0f}" if k in tt else "—"
        print(f"| {name} | {cell('revise')} | {cell('plain')} | {cell('piqp')} | {cell('cvxpy')} | "
              f"{'—' if math.isnan(ratio) else f'{ratio:.2f}'} | {check:.2f} | {nrows} | {status} |")
    for n, per, kinds, solves in batch_rows:
        ratio = f"{per['many'] / per['piqp']:.2f}" if per["piqp"] else "— (no solve)"
        base = f"{per['old']:.0f}" if "old" in per else "—"
        print(f"| revise_many, 100 vehicles × {n} obstacles ({kinds}; {solves} solves), per vehicle | "
              f"{per['many']:.0f} (baseline batch {base}, one by one {per['loop']:.0f}) | | "
              f"{per['piqp']:.0f} | | "
              f"{ratio} | | | |")
    sup = t["supplement"]
    print(f"| supplement 500×500 | {np.median(sup):.0f} / {np.percentile(sup, 99):.0f}"
          f" | | scipy linkage {np.median(t['scipy']):.0f} | | "
          f"{np.median(t['supplement']) / np.median(t['scipy']):.2f} of baseline | | | |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
