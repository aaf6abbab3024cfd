"""``revisor experiment sumo``: the paper's Table I (continuous traffic flow), with and without revision;
``revisor experiment encounters``: the falsification testbed of :mod:`hub.experiments.encounters`;
``revisor experiment replay``: recorded traffic (CommonRoad), :mod:`hub.experiments.replay`.

Each run ``i`` uses seed ``S + i`` for both arms (SUMO's demand, the scripted disturbances and the
perception misses draw from it), so the two arms face the same traffic until the ego's behaviour makes
them diverge. A run is an *accident run* if the ego touches any vehicle, an *at-fault run* if at least one
of those contacts is the ego's fault under :mod:`revisor.fault`. Everything is deterministic given
the seed.

    revisor experiment sumo --runs 10 --seed 1 --out docs/sumo/runs10
    revisor experiment sumo --runs 1 --duration-s 30 --json
    revisor experiment encounters --n 200 --seed 1 --out docs/encounters/n200
    revisor experiment replay --data ../shared/data/ngsim-commonroad --out docs/replay
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import sys
import tempfile
import time
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from revisor import fault

ARMS = (("without_revision", False), ("with_revision", True))


def _progress(total: int, desc: str):
    """tqdm on stderr when installed, else a plain carriage-return line."""
    try:
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, file=sys.stderr, unit="run", leave=True)
    except ImportError:
        return _PlainBar(total, desc)


class _PlainBar:
    def __init__(self, total: int, desc: str) -> None:
        self.total, self.desc, self.n, self.t0 = total, desc, 0, time.perf_counter()

    def update(self, k: int = 1) -> None:
        self.n += k
        print(f"\r{self.desc}: {self.n}/{self.total} runs ({time.perf_counter() - self.t0:.0f} s)",
              end="", file=sys.stderr, flush=True)

    def set_postfix_str(self, s: str) -> None:
        pass

    def close(self) -> None:
        print(file=sys.stderr)


def summarise(results: Iterable[Any]) -> dict[str, Any]:
    rs = list(results)
    n = max(len(rs), 1)
    return {
        "accident_runs": sum(r.accident for r in rs),
        "at_fault_runs": sum(r.at_fault for r in rs),
        "collisions": sum(len(r.collisions) for r in rs),
        "at_fault_collisions": sum(sum(c.ego_at_fault for c in r.collisions) for r in rs),
        "reached_goal_runs": sum(r.reached_goal for r in rs),
        "mean_distance_m": round(sum(r.distance_m for r in rs) / n, 1),
        "mean_sim_s": round(sum(r.sim_s for r in rs) / n, 1),
        "mean_offroad_s": round(sum(r.offroad_s for r in rs) / n, 2),
        "mean_standstill_s": round(sum(r.standstill_s for r in rs) / n, 2),
        "mean_held_standstill_s": round(sum(r.held_standstill_s for r in rs) / n, 2),
        "max_road_excursion_m": round(max((r.max_road_excursion_m for r in rs), default=0.0), 2),
        "revised_step_share": round(sum(r.revised_steps for r in rs) / max(sum(r.steps for r in rs), 1), 4),
        "fallback_step_share": round(sum(r.fallback_steps for r in rs) / max(sum(r.steps for r in rs), 1), 4),
        "revision_errors": sum(r.revision_errors for r in rs),
        "mean_wall_s": round(sum(r.wall_s for r in rs) / n, 2),
    }


def _noise_text(noise: dict[str, float] | None) -> str:
    if not noise or not (noise.get("pos_sigma_m") or noise.get("yaw_sigma_rad")):
        return "; exact detector poses"
    return (f"; detector noise {noise['pos_sigma_m']} m / {noise['yaw_sigma_rad']} rad (1 sigma)")


def markdown(doc: dict[str, Any]) -> str:
    n = doc["runs"]
    lines = [
        f"# SUMO continuous traffic flow: {n} runs, seeds {doc['seed']}..{doc['seed'] + n - 1}",
        "",
        f"Ego route {doc['route_length_m']:.0f} m (straight, curve, on-ramp merge, junction); "
        f"at most {doc['duration_s']:.0f} s of driving per run; step {doc['step_s']} s"
        + _noise_text(doc.get("detector_noise")) + ".",
        "",
        "| Method | Accident number | At-fault accident number | Reached goal | Collisions (at fault) "
        "| Mean distance [m] | Mean off-road [s] | Max road excursion [m] | Mean standstill (held) [s] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for key, label in (("without_revision", "w/o control revision"), ("with_revision", "w control revision")):
        s = doc[key]
        m = n - len(s.get("crashed_seeds", []))  # runs that finished (SUMO crashes are not counted)
        lines.append(
            f"| {label} | {s['accident_runs']}/{m} | {s['at_fault_runs']}/{m} | {s['reached_goal_runs']}/{m} "
            f"| {s['collisions']} ({s['at_fault_collisions']}) | {s['mean_distance_m']} "
            f"| {s['mean_offroad_s']} | {s['max_road_excursion_m']} "
            f"| {s.get('mean_standstill_s', 0.0)} ({s.get('mean_held_standstill_s', 0.0)}) |")
    lines += [
        "",
        "Paper (Table I): w/o revision 10/10 accidents, 3/10 at fault; with revision 4/10 and 0/10.",
        "",
        *[f"SUMO crashed (segfault) in {label} seeds {doc[key]['crashed_seeds']}: those runs are not counted."
          for key, label in (("without_revision", "the w/o arm's"), ("with_revision", "the revision arm's"))
          if doc[key].get("crashed_seeds")],
        "",
        f"Wall time {doc['wall_s']} s for {2 * n} runs. Code: commit "
        f"{(doc.get('provenance') or {}).get('commit')}, uncommitted: "
        f"{(doc.get('provenance') or {}).get('uncommitted')}.",
        "",
        "## Fault rule",
        "",
        (fault.__doc__ or "").split("\n\n", 1)[1].strip(),
        "",
        "## Collisions",
        "",
        "| Arm | Seed | t [s] | Edge | Kind | Ego at fault | Reason |",
        "|---|---|---|---|---|---|---|",
    ]
    for run in doc["per_run"]:
        arm = "with" if run["revision"] else "w/o"
        for c in run["collisions"]:
            lines.append(f"| {arm} | {run['seed']} | {c['t_s']} | {c['edge']} | {c['kind']} | "
                         f"{'yes' if c['ego_at_fault'] else 'no'} | {c['reason']} |")
    failures = [(run, f) for run in doc["per_run"] for f in run.get("failures", [])]
    lines += ["", "## Failed revisions", ""]
    if not failures:
        lines.append("None: every revision request was answered by the core (revised, passthrough or its "
                     "defined fallback).")
    else:
        lines += ["| Arm | Seed | t [s] | Reason | Request |", "|---|---|---|---|---|"]
        for run, f in failures:
            arm = "with" if run["revision"] else "w/o"
            lines.append(f"| {arm} | {run['seed']} | {f['t_s']} | {f['reason']} | {f['request_file']} |")
    return "\n".join(lines) + "\n"


def plot_network(net_file: Path, png: Path, trajectories: dict[str, list[list[float]]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import sumolib

    from hub.experiments.network import EGO_ROUTE

    net = sumolib.net.readNet(str(net_file), withInternal=True)
    fig, ax = plt.subplots(figsize=(7, 7))
    for edge in net.getEdges(withInternal=True):
        for lane in edge.getLanes():
            nxt = [c.getToLane().getEdge().getID() for c in lane.getOutgoing()] if edge.isSpecial() else []
            on_route = edge.getID() in EGO_ROUTE or any(e in EGO_ROUTE for e in nxt)
            xs, ys = zip(*lane.getShape(), strict=True)
            ax.plot(xs, ys, color="#f2c200" if on_route else "#999999", lw=4 if on_route else 2.5,
                    solid_capstyle="butt", zorder=1)
    colours = {"without_revision": "#d62728", "with_revision": "#1f77b4"}
    for name, xy in trajectories.items():
        if xy:
            xs, ys = zip(*xy, strict=True)
            ax.plot(xs, ys, color=colours.get(name, "k"), lw=1.2, label=f"ego, {name.replace('_', ' ')}",
                    zorder=3)
    for text, (x, y) in (("straight", (150, 12)), ("curve", (330, 60)), ("on-ramp", (520, 95)),
                         ("merge", (470, 230)), ("junction", (470, 450)), ("goal", (465, 640))):
        ax.annotate(text, (x, y), fontsize=9)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("Revisor SUMO network: ego route (yellow)")
    if any(trajectories.values()):
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def _route_length(net_file: Path) -> float:
    import sumolib

    from hub.experiments.network import EGO_ROUTE

    net = sumolib.net.readNet(str(net_file))
    return sum(net.getEdge(e).getLength() for e in EGO_ROUTE) + 20.0  # + the junction internals


def provenance() -> dict[str, Any]:
    """Commit of the tree and the modules with uncommitted changes that the results depend on."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "hub/experiments", "revision_worker",
                                "vehicle_agents", "perception_bridge"], cwd=root, capture_output=True,
                               text=True, check=True).stdout.split("\n")
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "uncommitted": None}
    return {"commit": head, "uncommitted": sorted(line[3:] for line in dirty if line.strip())}


def _run_isolated_task(task: tuple[Any, Path]) -> Any:
    from hub.experiments.sumo_run import run_isolated

    return run_isolated(*task)


def run_experiment(runs: int, seed: int, duration_s: float, step_s: float, work: Path,
                   show_progress: bool = True, failure_dir: Path | None = None, jobs: int = 1,
                   pos_sigma_m: float = 0.0, yaw_sigma_rad: float = 0.0) -> dict[str, Any]:
    """Both arms over ``runs`` seeds. A failed revision is listed in its run's ``failures`` with the
    request saved as JSON under ``failure_dir``. ``jobs`` runs at once (each in its own forked child,
    :func:`hub.experiments.sumo_run.run_isolated`; the results do not depend on it)."""

    from hub.experiments.network import build_network
    from hub.experiments.sumo_run import RunConfig

    prov = provenance()  # before the runs: the code that is imported is the code of now
    net = build_network(work)
    results: dict[str, list] = {k: [] for k, _ in ARMS}
    crashed: dict[str, list[int]] = {k: [] for k, _ in ARMS}
    bar = _progress(2 * runs, "sumo") if show_progress else None
    t0 = time.perf_counter()
    cfgs = [(key, RunConfig(seed=seed + i, revision=revision, duration_s=duration_s, step_s=step_s,
                            failure_dir=None if failure_dir is None else str(failure_dir),
                            pos_sigma_m=pos_sigma_m, yaw_sigma_rad=yaw_sigma_rad))
            for i in range(runs) for key, revision in ARMS]
    def run_dir(k: int) -> Path:  # each run its own routes file (written per run); the network is shared
        d = work / f"run{k:04d}"
        d.mkdir(exist_ok=True)
        if not (d / net.name).exists():
            (d / net.name).symlink_to(net)
        return d

    # A pool of forked workers, each forking its runs' SUMO children from its main thread (a fork from a
    # thread loses the child to libsumo); results come back in submission order.
    tasks = [(cfg, run_dir(k)) for k, (_, cfg) in enumerate(cfgs)]
    ctx = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(max(1, jobs), mp_context=ctx) as pool:  # workers may fork (not daemonic)
        for (key, cfg), result in zip(cfgs, pool.map(_run_isolated_task, tasks), strict=True):
            if result is None:
                crashed[key].append(cfg.seed)
                print(f"revisor experiment sumo: SUMO crashed in seed {cfg.seed} ({key}); run not counted",
                      file=sys.stderr)
            else:
                results[key].append(result)
            if bar is not None:
                w, r = results["without_revision"], results["with_revision"]
                bar.set_postfix_str(
                    f"accidents w/o {sum(x.accident for x in w)} with {sum(x.accident for x in r)} | "
                    f"at fault w/o {sum(x.at_fault for x in w)} with {sum(x.at_fault for x in r)}")
                bar.update(1)
    if bar is not None:
        bar.close()
    doc: dict[str, Any] = {
        "runs": runs, "seed": seed, "duration_s": duration_s, "step_s": step_s,
        "detector_noise": {"pos_sigma_m": pos_sigma_m, "yaw_sigma_rad": yaw_sigma_rad},
        "route_length_m": round(_route_length(net), 1), "wall_s": round(time.perf_counter() - t0, 1),
        "provenance": prov,
    }
    for key, _ in ARMS:
        doc[key] = summarise(results[key])
        doc[key]["crashed_seeds"] = crashed[key]
    doc["per_run"] = [r.to_json() for key, _ in ARMS for r in results[key]]
    doc["_trajectories"] = {key: results[key][0].trajectory_xy for key, _ in ARMS if results[key]}
    return doc


def _cmd_sumo(args: argparse.Namespace) -> int:
    try:
        import libsumo  # noqa: F401
    except ImportError as exc:
        print(f"revisor experiment sumo: SUMO is not installed ({exc}); "
              "pip install eclipse-sumo libsumo sumolib", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="revisor-sumo-") as tmp:
        work = Path(tmp)
        failure_dir = (Path(args.out) / "failures" if args.out is not None
                       else Path(tempfile.gettempdir()) / f"revisor-sumo-failures-{os.getpid()}")
        doc = run_experiment(args.runs, args.seed, args.duration_s, args.step_s, work,
                             show_progress=not args.no_progress, failure_dir=failure_dir,
                             jobs=args.jobs or os.cpu_count() or 1, pos_sigma_m=args.pos_noise_m,
                             yaw_sigma_rad=args.yaw_noise_rad)
        traj = doc.pop("_trajectories")
        if args.out is not None:
            out = Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
            (out / "results.json").write_text(json.dumps(doc, indent=1) + "\n")
            (out / "results.md").write_text(markdown(doc))
            plot_network(work / "revisor.net.xml", out / "network.png", traj)
    if args.json:
        print(json.dumps(doc))
    else:
        print(markdown(doc).split("\n## Fault rule", 1)[0])
    return 0


def _non_negative(text: str) -> float:
    v = float(text)
    if not (math.isfinite(v) and v >= 0.0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return v


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="revisor experiment", description="the paper's experiments")
    sub = parser.add_subparsers(dest="experiment", required=True)
    p = sub.add_parser("sumo", help="continuous traffic flow in SUMO (Table I), with and without revision")
    p.add_argument("--runs", type=int, default=10, help="runs per arm (default 10)")
    p.add_argument("--seed", type=int, default=1, help="seed of run 0; run i uses seed + i (default 1)")
    p.add_argument("--duration-s", type=float, default=120.0,
                   help="maximum ego driving time per run, s (default 120; the route takes ~70 s)")
    p.add_argument("--step-s", type=float, default=0.05, help="simulation step, s (default 0.05)")
    p.add_argument("--pos-noise-m", type=_non_negative, default=0.0,
                   help="detector position noise, 1 sigma per axis, m (default 0: exact poses)")
    p.add_argument("--yaw-noise-rad", type=_non_negative, default=0.0,
                   help="detector heading noise, 1 sigma, rad (default 0)")
    p.add_argument("--json", action="store_true", help="print the results as JSON on stdout")
    p.add_argument("--out", default=None, help="write results.json, results.md and network.png here")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--jobs", type=int, default=None,
                   help="runs at once, each a SUMO child (default: os.cpu_count()); the results do not "
                        "depend on it")
    e = sub.add_parser("encounters",
                       help="randomised short encounters (falsification), with and without revision")
    e.add_argument("--n", type=int, default=200,
                   help="kept encounters, split over the families (default 200)")
    e.add_argument("--seed", type=int, default=1, help="seed of the draws (default 1)")
    e.add_argument("--jobs", type=int, default=None, help="worker processes (default: os.cpu_count())")
    e.add_argument("--json", action="store_true", help="print the results as JSON on stdout")
    e.add_argument("--out", default=None,
                   help="write results.json, results.md and the worst cases as scenario files (worst/) here")
    e.add_argument("--worst", type=int, default=10, help="at most this many worst-case files (default 10)")
    e.add_argument("--families", nargs="+", metavar="FAMILY", default=None, help="only these families")
    e.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    e.add_argument("--pos-noise-m", type=_non_negative, default=0.0,
                   help="detector position noise of the arm with revision, 1 sigma per axis, m (default 0)")
    e.add_argument("--yaw-noise-rad", type=_non_negative, default=0.0,
                   help="detector heading noise, 1 sigma, rad (default 0)")
    e.add_argument("--miss-prob", type=_non_negative, default=0.0,
                   help="probability that the detector misses a vehicle in a frame (default 0)")
    e.add_argument("--off-loop", choices=("direct", "world"), default="direct",
                   help="the run without revision: the world driven directly (default; the same run, "
                        "checked by the tests) or through hub.closed_loop.run's idle perception and worker")
    r = sub.add_parser("replay", help="our ego in recorded traffic (CommonRoad scenarios, e.g. NGSIM), "
                       "with and without revision")
    r.add_argument("--data", required=True, help="a directory of CommonRoad XML files")
    r.add_argument("--scenarios", default="*.xml", help="file name glob within --data (default *.xml)")
    r.add_argument("--egos-per-scenario", type=int, default=3, help="egos per scenario (default 3)")
    r.add_argument("--seed", type=int, default=1, help="seed of the ego draw and the perception (default 1)")
    r.add_argument("--jobs", type=int, default=None, help="worker processes (default: min(cpu count, 2))")
    r.add_argument("--reactive", action=argparse.BooleanOptionalAction, default=True,
                   help="followers whose recording would drive into the ego switch to IDM (default on)")
    r.add_argument("--json", action="store_true", help="print the results as JSON on stdout")
    r.add_argument("--out", default=None, help="write results.json, results.md and plots here")
    r.add_argument("--plots", type=int, default=8, help="at most this many scenario plots (default 8)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    args = parser.parse_args(argv)
    if args.experiment == "replay":
        from hub.experiments.replay import command as replay_command

        if args.egos_per_scenario < 1 or args.seed < 0:
            parser.error("--egos-per-scenario must be >= 1 and --seed >= 0")
        if args.jobs is not None and args.jobs < 1:
            parser.error("--jobs must be >= 1")
        return replay_command(args)
    if args.experiment == "encounters":
        from hub.experiments.encounters import command

        if args.n < 0 or args.seed < 0:
            parser.error("--n and --seed must be >= 0")
        if args.jobs is not None and args.jobs < 1:
            parser.error("--jobs must be >= 1")
        return command(args)
    if args.runs < 0:
        parser.error("--runs must be >= 0")
    return _cmd_sumo(args)


if __name__ == "__main__":
    raise SystemExit(main())
