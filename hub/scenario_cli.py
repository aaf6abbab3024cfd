"""`revisor scenario`: list, run and tabulate the paper's section-IV scenarios, in-process.

Consumes the scenario files of :mod:`hub.scenario`; runs them with :func:`hub.closed_loop.run`; produces a
table on stdout (or JSON with ``--json``) and, for the suite, ``results.json``, ``results.md`` and one PNG per
scenario (trajectories on the road per mode, and the lateral offset over time per mode as in the paper's
figure) under ``--out``.

    revisor scenario list
    revisor scenario run NAME --mode off|obstacles|full [--json] [--no-supplementary] [--short]
    revisor scenario suite [--json] [--out DIR] [--short] [--only NAME ...]
    revisor scenario perturb NAME [--params JSON] [--json]   (how robust the outcome is)

The suite runs every scenario in every mode; a scenario with an occupancy grid is run once more in mode
``full`` without supplementary boxes (the paper's ablation of the perception conversion).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from hub import scenario as scenario_mod
from hub.closed_loop import RunResult, run
from revisor.contract import MODES
from revisor.geometry import box_corners

# Columns of the printed table: (header, metric key, format).
_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("collision", "collision", ""),
    ("at fault (why)", "ego_at_fault", ""),
    ("min dist [m]", "min_distance_m", ".2f"),
    ("min h", "min_h", ".3f"),
    ("max lat [m]", "max_lateral_offset_m", ".2f"),
    ("departure [m]", "road_departure_depth_m", ".2f"),
    ("mean|Δa| [m/s²]", "mean_abs_delta_accel_mps2", ".2f"),
    ("mean|Δδ| [rad]", "mean_abs_delta_steer_rad", ".3f"),
    ("standstill [s]", "standstill_s", ""),
    ("fallbacks", "fallbacks", "d"),
    ("ms/step", "revise_ms_mean", ".2f"),
)


def _cell(summary: dict[str, Any], key: str, fmt: str) -> str:
    value = summary.get(key)
    if key == "collision":
        if not value:
            return "no"
        return f"YES {summary['collision_time_s']:.2f} s ({summary['collision_with']})"
    if key == "ego_at_fault":  # who was at fault and why (the one rule, revisor.fault)
        if not summary.get("collision"):
            return "-"
        return f"{'ego' if value else 'other'} ({summary.get('fault_reason')})"
    if key == "standstill_s":  # total, and held: while the nominal asked to accelerate
        if value is None:
            return "-"
        return f"{value:.2f} (held {summary.get('held_standstill_s') or 0.0:.2f})"
    if value is None:
        return "-"
    return format(value, fmt)


def _mode_label(summary: dict[str, Any], has_grid: bool) -> str:
    if not has_grid:
        return summary["mode"]
    return f"{summary['mode']} ({'with' if summary['supplementary'] else 'no'} suppl.)"


def table_rows(summaries: list[dict[str, Any]], grids: dict[str, bool]) -> list[list[str]]:
    header = ["scenario", "mode"] + [c[0] for c in _COLUMNS]
    rows = [header]
    for s in summaries:
        rows.append([s["scenario"], _mode_label(s, grids.get(s["scenario"], False))]
                    + [_cell(s, key, fmt) for _, key, fmt in _COLUMNS])
    return rows


def format_table(rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def markdown_table(rows: list[list[str]]) -> str:
    def line(cells: list[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    rule = "|" + "|".join("---" for _ in rows[0]) + "|"
    return "\n".join([line(rows[0]), rule] + [line(r) for r in rows[1:]])


def _jsonable(summary: dict[str, Any]) -> dict[str, Any]:
    """Floats rounded so that committed results diff cleanly (timings still vary run to run)."""
    out = {}
    for k, v in summary.items():
        if isinstance(v, float):
            out[k] = round(v, 4) if math.isfinite(v) else None
        elif k == "collisions":
            out[k] = [_jsonable(c) for c in v]
        else:
            out[k] = v
    return out


# ----------------------------------------------------------------------------------------------------------
# Plots
# ----------------------------------------------------------------------------------------------------------

_MODE_STYLE = {
    ("off", True): ("tab:red", "off"),
    ("obstacles", True): ("tab:orange", "obstacles only"),
    ("full", True): ("tab:green", "full (obstacles + road)"),
    ("full", False): ("tab:purple", "full, no supplementary boxes"),
}


def plot_scenario(sc: scenario_mod.Scenario, results: list[RunResult], path: Path) -> None:
    """Two panels: the trajectories per mode on the road (Frenet frame of the road: arc length along,
    offset across, so curved roads read like straight ones), and the lateral offset over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.patches import Polygon

    from revisor.reference_path import ReferencePath

    road = ReferencePath(sc.road.centerline_m)

    def frenet(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pr = [road.project(float(x), float(y)) for x, y in xy]
        return np.array([p.s_m for p in pr]), np.array([p.d_m for p in pr])

    fig, (ax_road, ax_lat) = plt.subplots(2, 1, figsize=(10, 7), gridspec_kw={"height_ratios": [1.1, 1]})
    s_lo, s_hi = math.inf, -math.inf
    d_lo, d_hi = sc.road.right_m, sc.road.left_m
    for r in results:
        color, label = _MODE_STYLE[(r.mode, r.supplementary)]
        s, d = frenet(np.column_stack([r.trace["x_m"], r.trace["y_m"]]))
        s_lo, s_hi = min(s_lo, s.min()), max(s_hi, s.max())
        d_lo, d_hi = min(d_lo, d.min()), max(d_hi, d.max())
        ax_road.plot(s, d, color=color, lw=2, label=label)
        if r.metrics["collision"]:
            ax_road.plot(s[-1], d[-1], "x", color=color, ms=12, mew=3)
        ax_lat.plot(r.trace["t_s"], r.trace["lateral_offset_m"], color=color, lw=2,
                    label=f"{label}: max {r.metrics['max_lateral_offset_m']:.2f} m"
                          + (" (collision)" if r.metrics["collision"] else ""))
    longest = max(results, key=lambda r: len(r.trace["t_s"]))
    # The background vehicles at the moment the unrevised ego hit one (the threat), else at the end.
    off = next((r for r in results if r.mode == "off"), longest)
    k_show = len(off.trace["t_s"]) - 1
    for v in sc.vehicles:
        pose = longest.trace[f"pose:{v.id}"]
        s, d = frenet(pose[:, :2])
        s_lo, s_hi = min(s_lo, s.min()), max(s_hi, s.max())
        ax_road.plot(s, d, color="0.45", lw=1.2, ls="--")
        x, y, yaw = off.trace[f"pose:{v.id}"][k_show]
        parts = [(box_corners(x, y, v.params.length_m, v.params.width_m, yaw), "0.75", None)]
        for part in v.load:
            cx = x + math.cos(yaw) * part.x_m - math.sin(yaw) * part.y_m
            cy = y + math.sin(yaw) * part.x_m + math.cos(yaw) * part.y_m
            parts.append((box_corners(cx, cy, part.length_m, part.width_m, yaw), "tab:brown", "//"))
        for corners, face, hatch in parts:
            ps, pd = frenet(np.asarray(corners))
            ax_road.add_patch(Polygon(np.column_stack([ps, pd]), closed=True, facecolor=face, edgecolor="0.3",
                                      hatch=hatch, alpha=0.8))
        ax_road.annotate(f"{v.id} (t = {off.trace['t_s'][k_show]:.2f} s)", (s.min(), d[0]), fontsize=8,
                         color="0.3", xytext=(0, 6), textcoords="offset points")
    ax_road.axhline(sc.road.left_m, color="k", lw=1.5)
    ax_road.axhline(sc.road.right_m, color="k", lw=1.5)
    for line in sc.road.lane_lines_m:
        ax_road.axhline(line, color="0.6", lw=1, ls=(0, (6, 6)))
    pad = 0.15 * (sc.road.left_m - sc.road.right_m)
    ax_road.set_ylim(min(d_lo, sc.road.right_m - 2 * pad) - pad, max(d_hi, sc.road.left_m + 2 * pad) + pad)
    ax_road.set_xlim(s_lo - 2 * pad, s_hi + 2 * pad)
    ax_road.set_xlabel("arc length along the road s [m]")
    ax_road.set_ylabel("offset d [m] (left +)")
    ax_road.set_title(f"{sc.title}\nego per mode; drivable edges black, lane lines grey; background "
                      "vehicles dashed, drawn where the unrevised ego hit", fontsize=9)
    ax_road.legend(fontsize=8, loc="best")
    ax_lat.axhline(0.0, color="0.6", lw=1)
    ax_lat.set_xlabel("time [s]")
    ax_lat.set_ylabel("lateral offset from the ego's lane [m]")
    ax_lat.set_title("lateral offset during the revision", fontsize=10)
    ax_lat.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------------------
# Commands
# ----------------------------------------------------------------------------------------------------------


#: The paper's order (section IV-B scenes 1-4, the curve, the ablation, the MCCT check); others follow.
PAPER_ORDER = ("leader_brake", "cut_in_right", "ramp_behind", "ramp_left", "cut_in_curve", "irregular_load",
               "mcct_cut_in")


def ordered_names() -> list[str]:
    names = scenario_mod.list_names()
    return [n for n in PAPER_ORDER if n in names] + [n for n in names if n not in PAPER_ORDER]


def suite_runs(sc: scenario_mod.Scenario) -> list[tuple[str, bool]]:
    """(mode, supplementary) pairs the suite runs for one scenario."""
    runs = [(m, True) for m in MODES]
    if sc.grid is not None:
        runs.append(("full", False))
    return runs


def _cmd_list(_: argparse.Namespace) -> int:
    names = ordered_names()
    width = max((len(n) for n in names), default=0)
    for name in names:
        sc = scenario_mod.load(name)
        print(f"{name.ljust(width)}  {sc.title}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    sc = scenario_mod.load(args.name)
    if args.short:
        sc = sc.shortened()
    result = run(sc, args.mode, supplementary=not args.no_supplementary)
    summary = _jsonable(result.summary())
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_table(table_rows([summary], {sc.name: sc.grid is not None})))
    return 0


def run_suite(names: list[str], *, short: bool = False, out: Path | None = None,
              progress: bool = True) -> list[dict[str, Any]]:
    summaries: list[dict[str, Any]] = []
    for name in names:
        sc = scenario_mod.load(name)
        if short:
            sc = sc.shortened()
        results = []
        for mode, sup in suite_runs(sc):
            if progress:
                print(f"  {name} {mode}{'' if sup else ' (no supplementary)'} ...", file=sys.stderr)
            results.append(run(sc, mode, supplementary=sup))
        summaries += [_jsonable(r.summary()) for r in results]
        if out is not None:
            plot_scenario(sc, results, out / f"{name}.png")
    return summaries


def _cmd_suite(args: argparse.Namespace) -> int:
    names = args.only or ordered_names()
    out = Path(args.out) if args.out else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    summaries = run_suite(names, short=args.short, out=out, progress=not args.json)
    grids = {n: scenario_mod.load(n).grid is not None for n in names}
    rows = table_rows(summaries, grids)
    if out is not None:
        (out / "results.json").write_text(json.dumps({"runs": summaries}, indent=2) + "\n", encoding="utf-8")
        (out / "results.md").write_text(markdown_table(rows) + "\n", encoding="utf-8")
    if args.json:
        print(json.dumps({"runs": summaries}, indent=2))
    else:
        print(format_table(rows))
        if out is not None:
            print(f"\nwrote {out / 'results.json'}, {out / 'results.md'} and one PNG per scenario")
    return 0


# The perturbation grid of `revisor scenario perturb`: the first background vehicle's start (along the road)
# and speed, the start of its behaviour, and the ego's speed; lengths and speeds scaled for mini-vehicles.
_PERTURB = {"ds_m": (-1.0, 0.0, 1.0), "dv_mps": (-0.5, 0.0, 0.5), "dt_s": (-0.2, 0.0, 0.2),
            "dv_ego_mps": (-0.5, 0.0, 0.5)}


def perturbed(data: dict[str, Any], ds_m: float, dv_mps: float, dt_s: float, dv_ego_mps: float,
              scale: float) -> dict[str, Any]:
    d = json.loads(json.dumps(data))
    v = d["vehicles"][0]
    v["s_m"] = max(0.0, v["s_m"] + ds_m * scale)
    v["speed_mps"] = max(0.0, v["speed_mps"] + dv_mps * scale)
    if "at_s" in v.get("behaviour", {}):
        v["behaviour"]["at_s"] = max(0.0, v["behaviour"]["at_s"] + dt_s)
    d["ego"]["speed_mps"] = max(0.0, d["ego"]["speed_mps"] + dv_ego_mps * scale)
    return d


def _cmd_perturb(args: argparse.Namespace) -> int:
    """How robust a scenario's outcome is: the full revision over a grid of small perturbations, counted
    among the perturbations in which the unrevised ego collides (the others test nothing)."""
    import itertools

    scenario_mod.load(args.name)  # validates, and names the known scenarios if there is no such file
    path = scenario_mod.SCENARIO_DIR / f"{args.name}.json"
    base = json.loads(path.read_text(encoding="utf-8"))
    if args.params:
        base["revision"] = {"params": json.loads(args.params)}
    sc0 = scenario_mod.parse(base, where=path.name)
    scale = 0.1 if sc0.ego.params.length_m < 1.0 else 1.0
    counts = {"perturbations": 0, "off_collides": 0, "full_collides": 0, "full_leaves_road": 0,
              "full_lateral_not_below_obstacles": 0}
    if sc0.grid is not None:
        counts["full_without_supplementary_collides"] = 0
    for combo in itertools.product(*_PERTURB.values()):
        sc = scenario_mod.parse(perturbed(base, *combo, scale=scale), where=path.name)
        counts["perturbations"] += 1
        if not run(sc, "off").metrics["collision"]:
            continue
        counts["off_collides"] += 1
        full = run(sc, "full").metrics
        obst = run(sc, "obstacles").metrics
        counts["full_collides"] += full["collision"]
        counts["full_leaves_road"] += full["road_departure"]
        counts["full_lateral_not_below_obstacles"] += (
            full["max_lateral_offset_m"] >= obst["max_lateral_offset_m"])
        if sc.grid is not None:
            counts["full_without_supplementary_collides"] += run(sc, "full", supplementary=False).metrics[
                "collision"]
    result = {"scenario": args.name, "grid": {k: list(v) for k, v in _PERTURB.items()}, **counts}
    if args.params:
        result["params"] = json.loads(args.params)
    print(json.dumps(result, indent=2) if args.json else
          "\n".join(f"{k}: {v}" for k, v in result.items() if k != "grid"))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="revisor scenario", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list the scenario files").set_defaults(func=_cmd_list)
    p_run = sub.add_parser("run", help="run one scenario in one mode")
    p_run.add_argument("name")
    p_run.add_argument("--mode", choices=MODES, default="full")
    p_run.add_argument("--json", action="store_true", help="machine-readable result on stdout")
    p_run.add_argument("--no-supplementary", action="store_true",
                       help="leave out the supplementary boxes from the occupancy grid (ablation)")
    p_run.add_argument("--short", action="store_true", help="the short (CI) form of the scenario")
    p_run.set_defaults(func=_cmd_run)
    p_suite = sub.add_parser("suite", help="every scenario in every mode: table, JSON, plots")
    p_suite.add_argument("--json", action="store_true", help='{"runs": [...]} on stdout')
    p_suite.add_argument("--out", help="directory for results.json, results.md and the PNG plots")
    p_suite.add_argument("--short", action="store_true", help="the short (CI) forms")
    p_suite.add_argument("--only", nargs="+", metavar="NAME", help="only these scenarios")
    p_suite.set_defaults(func=_cmd_suite)
    p_pert = sub.add_parser("perturb", help="robustness: the full revision over 81 small perturbations")
    p_pert.add_argument("name")
    p_pert.add_argument("--params", help='revision params as JSON, e.g. \'{"alpha1": 2, "alpha2": 2}\'')
    p_pert.add_argument("--json", action="store_true")
    p_pert.set_defaults(func=_cmd_perturb)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    try:
        return int(args.func(args))
    except ValueError as exc:
        print(f"revisor scenario: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
