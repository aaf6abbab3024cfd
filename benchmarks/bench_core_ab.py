"""``bench_core.py``'s cases for two source trees in ONE process, interleaved call by call (not a test).

Two ``bench_core.py`` runs minutes apart differ by 20-50 % on the shared, loaded machine; here both trees'
``revisor`` and ``revision_worker`` are loaded side by side (``bench_worker_ab.Tree``: each tree's modules
swapped into ``sys.modules`` while it runs) and every measurement alternates old, new, old, new, ... on the
same requests, so the load hits both alike (a burst of calls per swap, the first one untimed: the swap
leaves the caches cold). Per case: ``revise`` and ``revise`` without the backup check
(``params.gatekeeper = false``) of each tree, thread CPU time, median; for the frames of 100 vehicles:
``revise_many`` of each tree and the PIQP solves it needs; and whether both trees' responses are identical
(JSON, bit for bit).

Usage: ``python benchmarks/bench_core_ab.py OLD_TREE NEW_TREE [--repeats 600]`` (a tree is a checkout,
e.g. a ``git worktree`` of the old commit).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_core  # the cases: bench_core.scene, the same requests for both trees
from bench_worker_ab import Tree

_BURST = 5  # calls timed per tree swap


def _timed(fn, clock=time.thread_time_ns) -> float:
    t0 = clock()
    fn()
    return (clock() - t0) / 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--repeats", type=int, default=600)
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    trees = {"old": Tree(args.old), "new": Tree(args.new)}
    print(f"# old {trees['old'].root}, new {trees['new'].root}; thread CPU time, medians; load average "
          f"{os.getloadavg()[0]:.2f}")
    cases = [(n, unsafe, 16.0) for n in (0, 8, 32) for unsafe in (True, False)]
    cases.insert(2, (8, True, 19.5))
    rows = []
    print("| case | status | revise old / new (µs) | new/old | without the check old / new (µs) | "
          "check's cost old / new (revise / without) | identical |")
    print("|---|---|---|---|---|---|---|")
    for n, unsafe, lead_m in cases:
        req = bench_core.scene(n, unsafe, lead_m=lead_m)
        plain = {**req, "params": {"gatekeeper": False}}
        fns = {}
        outs = {}
        for name, tree in trees.items():
            with tree:
                rw = tree.modules["revision_worker"]
                outs[name] = json.dumps(rw.revise(req))
                fns[(name, "revise")] = (tree, lambda rw=rw, req=req: rw.revise(req))
                fns[(name, "plain")] = (tree, lambda rw=rw, plain=plain: rw.revise(plain))
        t = {k: [] for k in fns}
        for _ in range(20):  # warm-up
            for tree, fn in fns.values():
                with tree:
                    fn()
        for _ in range(max(args.repeats // _BURST, 1)):
            for k, (tree, fn) in fns.items():
                with tree:
                    fn()  # the first call after the swap finds cold caches: not timed
                    t[k] += [_timed(fn) for _ in range(_BURST)]
        med = {k: statistics.median(v) for k, v in t.items()}
        status = json.loads(outs["new"])["status"]
        name = f"{n:2d} obstacles {('revising' if lead_m == 16.0 else 'revised') if unsafe else 'safe'}"
        r_old, r_new = med[("old", "revise")], med[("new", "revise")]
        p_old, p_new = med[("old", "plain")], med[("new", "plain")]
        same = outs["old"] == outs["new"]
        print(f"| {name} | {status} | {r_old:.0f} / {r_new:.0f} | {r_new / r_old:.2f} | {p_old:.0f} / "
              f"{p_new:.0f} | {r_old / p_old:.2f} / {r_new / p_new:.2f} | {same} |")
        rows.append({"case": name, "status": status, "revise": [r_old, r_new], "plain": [p_old, p_new],
                     "identical": same})
    print()
    print("| frame of 100 vehicles | revise_many old / new (µs per vehicle) | new/old | PIQP solves | "
          "identical |")
    print("|---|---|---|---|---|")
    for n, share in ((8, 4), (32, 4), (8, 0)):
        reqs = [bench_core.scene(n, unsafe=(share > 0 and k % share == 0), seed=k) for k in range(100)]
        fns, outs, solves = {}, {}, {}
        for name, tree in trees.items():
            with tree:
                rw = tree.modules["revision_worker"]
                inputs = [tree.modules["revision_worker.request"].parse_request(r) for r in reqs]
                counter = tree.modules["revision_worker.qp"].SOLVE_COUNT
                c0 = counter[0]
                outs[name] = json.dumps(rw.revise_many(inputs))
                solves[name] = counter[0] - c0
                fns[name] = (tree, lambda rw=rw, inputs=inputs: rw.revise_many(inputs))
        t = {k: [] for k in fns}
        for _ in range(3):
            for tree, fn in fns.values():
                with tree:
                    fn()
        for _ in range(max(args.repeats // 20, 10)):
            for k, (tree, fn) in fns.items():
                with tree:
                    fn()
                    t[k] += [_timed(fn) / len(reqs) for _ in range(2)]
        med = {k: statistics.median(v) for k, v in t.items()}
        kinds = json.loads(outs["new"])
        counts = {s: sum(o["status"] == s for o in kinds) for s in ("passthrough", "revised", "fallback")}
        mix = ", ".join(f"{c} {s}" for s, c in counts.items() if c)
        same = outs["old"] == outs["new"]
        print(f"| {n} obstacles ({mix}) | {med['old']:.1f} / {med['new']:.1f} | "
              f"{med['new'] / med['old']:.2f} | {solves['old']} / {solves['new']} | {same} |")
        rows.append({"frame": f"{n} obstacles ({mix})", "many": [med["old"], med["new"]],
                     "solves": [solves["old"], solves["new"]], "identical": same})
    print(f"\n# load average at the end {os.getloadavg()[0]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
