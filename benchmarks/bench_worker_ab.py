"""The worker's cycle of two source trees on the same recording in ONE process, interleaved (not a test).

On the shared, loaded machine two runs of ``bench_worker_cycle.py`` minutes apart differ by 20-40 %: the
load changes under them. Here both trees' ``revisor`` and ``revision_worker`` are imported side by side
(each tree's modules are swapped into ``sys.modules`` while it runs, so every function sees its own
tree), and the measurements alternate between them:

* the stage split of ``bench_worker_cycle.py`` (each tree's own copy of the script), one full replay per
  tree per round, ``--rounds`` rounds: the median per stage;
* ``revise_many`` on every replayed frame, old tree and new tree frame by frame (thread CPU time), with
  the PIQP solves each frame needs and whether both trees' responses are identical (bit for bit, as
  JSON).

Usage: ``python benchmarks/bench_worker_ab.py OLD_TREE NEW_TREE RECORDING [--rounds 3] [--repeats 3]``
(a tree is a checkout, e.g. a ``git worktree`` of the old commit; RECORDING from
``bench_fleet.py --record``).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import pickle
import statistics
import sys
import time
from pathlib import Path

_OURS = ("revisor", "revision_worker", "bench_worker_cycle")


def _ours(name: str) -> bool:
    return name.split(".")[0] in _OURS


class Tree:
    """One source tree's modules, loaded once and swapped into ``sys.modules`` while in use."""

    def __init__(self, root: str) -> None:
        self.root = str(Path(root).resolve())
        self._drop()
        sys.path.insert(0, self.root)
        try:
            spec = importlib.util.spec_from_file_location(
                "bench_worker_cycle", Path(self.root) / "benchmarks" / "bench_worker_cycle.py")
            self.bench = importlib.util.module_from_spec(spec)
            sys.modules["bench_worker_cycle"] = self.bench
            spec.loader.exec_module(self.bench)
            import revision_worker.batch
            import revision_worker.cycle
            import revision_worker.gatekeeper_kernel
            import revision_worker.qp  # noqa: F401
        finally:
            while self.root in sys.path:
                sys.path.remove(self.root)
        self.modules = {k: v for k, v in sys.modules.items() if _ours(k)}
        self._drop()

    @staticmethod
    def _drop() -> None:
        for k in [k for k in sys.modules if _ours(k)]:
            del sys.modules[k]

    def __enter__(self) -> Tree:
        self._drop()
        sys.modules.update(self.modules)
        return self

    def __exit__(self, *exc: object) -> None:
        self._drop()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("recording")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    items = pickle.loads(Path(args.recording).read_bytes())
    trees = {"old": Tree(args.old), "new": Tree(args.new)}
    print(f"# {len(items)} messages; old {trees['old'].root}, new {trees['new'].root}; load average "
          f"{os.getloadavg()[0]:.2f}")
    frames, stages = {}, {k: [] for k in trees}
    for name, tree in trees.items():
        with tree:
            tree.bench.Replay(items[:2000]).run()  # warm-up: kernel load, solver setup
            frames[name] = [f for f in tree.bench._frames(items) if f]
    for _ in range(args.rounds):
        for name, tree in trees.items():
            with tree:
                sec, rp = tree.bench.stage_split(items)
                n = max(rp.served, 1)
                stages[name].append({k: v * 1e6 / n for k, v in sec.items()})
    names = list(dict.fromkeys(k for name in trees for r in stages[name] for k in r))
    med = {name: {k: statistics.median(r.get(k, 0.0) for r in stages[name]) for k in names}
           for name in trees}
    print(f"| stage (µs CPU per vehicle per cycle, median of {args.rounds} interleaved replays) "
          "| old | new |")
    print("|---|---|---|")
    for k in names:
        print(f"| {k} | {med['old'][k]:.1f} | {med['new'][k]:.1f} |")
    tot = {name: sum(med[name].values()) for name in trees}
    print(f"| **total** | **{tot['old']:.1f}** | **{tot['new']:.1f}** |")

    # revise_many frame by frame, the two trees alternating; same responses?
    same = 0
    n_frames = min(len(frames["old"]), len(frames["new"]))
    for i in range(n_frames):
        outs = []
        for name, tree in trees.items():
            with tree:
                outs.append(json.dumps(tree.modules["revision_worker"].revise_many(frames[name][i])))
        same += outs[0] == outs[1]
    t = {k: 0.0 for k in trees}
    solves = {k: 0 for k in trees}
    vehicles = sum(len(f) for f in frames["new"][:n_frames]) * args.repeats
    for _ in range(args.repeats):
        for i in range(n_frames):
            for name, tree in trees.items():
                with tree:
                    many = tree.modules["revision_worker"].revise_many
                    counter = getattr(tree.modules["revision_worker.qp"], "SOLVE_COUNT", [0])
                    c0 = counter[0]
                    t0 = time.thread_time()
                    many(frames[name][i])
                    t[name] += time.thread_time() - t0
                    solves[name] += counter[0] - c0
    per = {k: v * 1e6 / vehicles for k, v in t.items()}
    print(f"revise_many, {n_frames} frames of {vehicles / args.repeats / n_frames:.0f} vehicles, old and new "
          f"alternating frame by frame: old {per['old']:.1f}, new {per['new']:.1f} µs per vehicle "
          f"(new/old {per['new'] / per['old']:.2f}); PIQP solves per frame "
          f"{solves['new'] / args.repeats / n_frames:.1f}"
          f"; frames with identical responses: {same} of {n_frames}; load average {os.getloadavg()[0]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"stages_us": med, "many_us": per, "same_frames": same,
                                               "frames": n_frames, "load": os.getloadavg()[0]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
