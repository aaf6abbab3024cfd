"""Summarise py-spy raw profiles (``bench_fleet.py --profile DIR``) into per-role, per-stage CPU figures.

Each file holds collapsed stacks (``frame;frame;... count``, root first) of one process, sampled at
``--rate`` Hz over ``--seconds``. A sample is charged to the *innermost* stage whose pattern matches one of
its frames (so a PIQP solve inside a fallback counts as "solve", the fallback's own Python as "decide"),
else to "other python". Native threads without Python frames (zenoh's Rust runtime) are not sampled: the
difference between the process's CPU (``bench_fleet``'s ``cores``) and the sampled total is theirs.

py-spy (``--nonblocking``) also samples threads that wait in native code (zenoh's callbacks, condition
variables) as if busy; stacks whose innermost frame is such a wait are dropped, and with ``--fleet-json``
(``bench_fleet.py --json``) each stage's share of the remaining samples is scaled to the role's measured CPU
(``/proc``), which is what the table reports. Without it, the sampled seconds are shown as they are.

Prints, per role: cores and microseconds per vehicle per cycle (``cores / (vehicles * 20 Hz)``) for every
stage, then the top leaf functions.

Usage: ``python benchmarks/profile_summary.py DIR --vehicles 200 [--fleet-json FILE] [--rate 100]``.
"""

from __future__ import annotations

import argparse
import collections
import re
from pathlib import Path

# (stage, regex on a frame "function (file:line)"), checked innermost frame first.
STAGES: dict[str, list[tuple[str, str]]] = {
    "worker": [
        ("solve", r"\bsolve \(revision_worker/qp\.py"),
        ("gatekeeper check", r"gatekeeper_kernel\.py|\bcheck \(revision_worker/core\.py|_Gate"),
        ("publish (put)", r"\bput \(|_publisher \("),
        ("encode", r"encode_json|\bstamp \(revisor/contract|_body \("),
        ("rows (barrier, road, QP assembly)", r"barrier\.py|road\.py|build_qp|road_terms_of|class_k_gains"
                                              r"|reference_path\.py|_satisfied|_active"),
        ("decide (passthrough test, fallbacks)", r"revision_worker/core\.py"),
        ("revise_many batching", r"revision_worker/batch\.py"),
        ("request building", r"obstacles_for_all|build_input|build_request|_request \(|road_for|_plan \("
                             r"|requests\.py"),
        ("decode", r"_intake|parse_state|parse_nominal|parse_scene|decode_array|messages\.py"),
        ("worker loop", r"revision_worker/(process|cycle)\.py"),
    ],
    "hub": [
        ("publish (put)", r"\bput \("),
        ("encode", r"encode_array"),
        ("tracking", r"hub/tracking\.py"),
        ("fusion", r"hub/fusion\.py"),
        ("decode", r"decode_array|offer_payloads|fusion_policy\.py|messages\.py"),
        ("fusion loop", r"fusion_service\.py"),
    ],
    "perception": [
        ("publish (put)", r"\bput \("),
        ("encode", r"encode_array|encode_json"),
        ("supplement (grid -> boxes)", r"supplement|conversion\.py"),
        ("rasterise grid", r"grid|raster"),
        ("decode states", r"decode|parse|messages\.py"),
        ("camera", r"perception_bridge/"),
    ],
    "vehicles": [
        ("publish (put)", r"\bput \("),
        ("encode (state and nominal messages)", r"encode_json|encode\b|stamp \(|state_message"),
        ("decode", r"decode|messages\.py|loads"),
        ("planner", r"planner|idm|pursuit|_publish_nominal|nominals|_lane_commands|\bnear \(|own_rows"
                    r"|_scene_rows|_candidates|_neighbours|project|poses_at|leaders_many|steer_toward"),
        ("vehicle sim", r"vehicle_agents/"),
    ],
}
# Stacks charged to a stage whatever their innermost frame (checked first, on every frame).
WHOLE: dict[str, list[tuple[str, str]]] = {
    # --stats-out's JSON dump when the process exits (at the window's end): the benchmark's, not the fleet's
    "vehicles": [("stats dump at exit (benchmark only)", r"^dump \(json/__init__\.py")],
}
_FRAME = re.compile(r"^(.*) (\d+)$")
# Innermost frames that are waits, not work (sampled as active by a non-blocking py-spy).
_IDLE = re.compile(r"^(Thread\.run|Condition\.wait|Event\.wait|wait|_wait_for_tstate_lock|select|sleep)"
                   r" \(")


_REPO = Path(__file__).resolve().parents[1]
_LOC = re.compile(r"\(([\w/.]+\.py):(\d+)\)$")


def _is_put(frame: str) -> bool:
    """Whether the innermost Python frame is a line calling a zenoh ``put`` (native, so py-spy shows the
    calling line as the leaf)."""
    m = _LOC.search(frame)
    if not m:
        return False
    try:
        line = (_REPO / m.group(1)).read_text().splitlines()[int(m.group(2)) - 1]
    except (OSError, IndexError):
        return False
    return ".put(" in line


def summarise(path: Path, role: str) -> tuple[collections.Counter, collections.Counter, int]:
    stages = [(name, re.compile(rx)) for name, rx in STAGES.get(role, [])]
    wholes = [(name, re.compile(rx)) for name, rx in WHOLE.get(role, [])]
    per_stage: collections.Counter = collections.Counter()
    leaves: collections.Counter = collections.Counter()
    total = 0
    for line in path.read_text(errors="replace").splitlines():
        m = _FRAME.match(line.strip())
        if not m:
            continue
        stack, count = m.group(1).split(";"), int(m.group(2))
        # py-spy puts the thread ("thread (0x...)" / "process ...") first; Python frames follow, root first.
        frames = [f for f in stack if " (" in f and not f.startswith(("process ", "thread "))]
        if not frames or _IDLE.match(frames[-1]):
            continue
        total += count
        leaves[frames[-1]] += count
        stage = "other python"
        whole = next((name for name, rx in wholes if any(rx.search(f) for f in frames)), None)
        if whole is not None:
            per_stage[whole] += count
            continue
        if _is_put(frames[-1]):
            per_stage["publish (put)"] += count
            continue
        for f in reversed(frames):
            hit = next((name for name, rx in stages if rx.search(f)), None)
            if hit is not None:
                stage = hit
                break
        per_stage[stage] += count
    return per_stage, leaves, total


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir")
    ap.add_argument("--vehicles", type=int, default=200)
    ap.add_argument("--rate", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--top", type=int, default=8)
    ap.add_argument("--fleet-json", default="", help="bench_fleet.py --json output of the same run")
    args = ap.parse_args(argv)
    by_role: dict[str, list[Path]] = collections.defaultdict(list)
    for f in sorted(Path(args.dir).glob("*.txt")):
        by_role[f.stem.split("-")[1]].append(f)
    cycles = args.vehicles * 20.0  # vehicle-cycles per second at 20 Hz
    measured: dict[str, float] = {}
    if args.fleet_json:
        import json
        runs = json.loads(Path(args.fleet_json).read_text())
        run = next(r for r in runs if r["vehicles"] == args.vehicles)
        measured = run["cores"]
    for role, files in by_role.items():
        per_stage: collections.Counter = collections.Counter()
        leaves: collections.Counter = collections.Counter()
        total = 0
        for f in files:
            s, lv, t = summarise(f, role)
            per_stage.update(s)
            leaves.update(lv)
            total += t
        norm = args.rate * args.seconds  # samples per second of one busy thread over the window
        label = f"sampled Python {total / norm:.2f} cores"
        if role in measured and total:
            norm = total / measured[role]  # shares of the measured CPU
            label = f"measured {measured[role]:.2f} cores (/proc), split by py-spy's busy samples"
        print(f"\n## {role} ({len(files)} process(es)): {label}")
        print("| stage | cores | µs per vehicle per cycle |")
        print("|---|---|---|")
        for name, n in per_stage.most_common():
            cores = n / norm
            print(f"| {name} | {cores:.3f} | {cores * 1e6 / cycles:.1f} |")
        print(f"top leaf functions ({role}):")
        for name, n in leaves.most_common(args.top):
            print(f"  {n / norm:6.3f} cores  {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
