"""CPU of one simulated-vehicle process per piece of its work, in process (no router, no other role).

One ``revisor vehicles`` process's :class:`vehicle_agents.process.FleetProcess` on an in-memory bus
(``tests/membus.py``), ``--per-process`` vehicles (default 50) of ``bench_long`` at ``--vehicles`` (200),
the fused scene holding every vehicle of the fleet (as the cameras see them), every piece timed in thread
CPU time over ``--repeats`` calls:

* **nominal**: one planner cycle (``_publish_nominal``: scene decode, own rows, candidates, every planner,
  the nominals' encode and the batch put on the bus);
* **states**: one state publish (``_publish_states``: messages, encode, batch);
* **physics**: one physics tick of all vehicles (commands, watchdog, the vehicle model);
* **revised intake**: one worker batch of revised commands for all of them (decode, the agents' checks).

Per vehicle and 20 Hz cycle (``--state-hz`` 20 as the fleet benchmark, physics 50 Hz): nominal + states +
intake + 2.5 physics ticks. ``--tree DIR`` runs another source tree's code (e.g. main's, for an A/B back
to back: the script works with the code before and after ``vehicle_agents.group``).

Usage: ``python benchmarks/bench_vehicles.py [--vehicles 200] [--per-process 50] [--repeats 300]
[--tree DIR]``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
_TREE = sys.argv[sys.argv.index("--tree") + 1] if "--tree" in sys.argv[:-1] else str(REPO)
sys.path.insert(0, _TREE)  # (before the imports below: the tree whose code is measured)

from revisor import batch, contract  # noqa: E402
from revisor.fleet_scenarios import load_scenario  # noqa: E402
from tests.membus import MemBus, Sample  # noqa: E402
from vehicle_agents.agent import VehicleAgent  # noqa: E402
from vehicle_agents.process import FleetProcess  # noqa: E402


class _Liveliness:
    class _Token:
        def undeclare(self) -> None:
            pass

    def declare_token(self, *args: object) -> _Token:
        return self._Token()


def _thread_us(fn, repeats: int) -> float:
    fn()  # (warm)
    t0 = time.thread_time()
    for _ in range(repeats):
        fn()
    return (time.thread_time() - t0) / repeats * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=200)
    ap.add_argument("--per-process", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=300)
    ap.add_argument("--json", default="")
    ap.add_argument("--tree", default=str(REPO), help="source tree whose code is measured")
    args = ap.parse_args(argv)
    import numpy as np

    sc = load_scenario("bench_long", vehicles=args.vehicles)
    ids = [v.id for v in sc.vehicles][:args.per_process]
    bus = MemBus()
    bus.liveliness = _Liveliness  # type: ignore[attr-defined]
    fp = FleetProcess(bus, sc, ids, "g0", state_hz=20.0)
    everyone = [VehicleAgent(v, sc.road_map, 0.0) for v in sc.vehicles]
    rows = np.array([[a.state.x_m, a.state.y_m, a.params.length_m, a.params.width_m, a.state.yaw_rad,
                      a.state.speed_mps * math.cos(a.state.yaw_rad),
                      a.state.speed_mps * math.sin(a.state.yaw_rad), 0.0] for a in everyone])
    scene = contract.encode_array(rows, labels=[f"t{i}" for i in range(len(rows))], stamp_ns=time.time_ns())
    n = len(ids)

    def nominal() -> None:
        fp._scene = (scene, time.monotonic())
        fp._publish_nominal(time.monotonic())

    group = getattr(fp, "group", None)

    def physics() -> None:
        now = time.monotonic()
        if group is not None:
            group.step(now, 0.02, False)
        else:
            for agent in fp.agents.values():
                agent.step(now, 0.02, False)

    def intake() -> None:
        now_ns = time.time_ns()
        items = {}
        for i, vid in enumerate(ids):
            body = {"accel_mps2": -0.3125, "steer_rad": 0.0141, "status": "passthrough", "reason": None,
                    "barriers": [3.2, 5.1, 7.7], "road_barriers": [0.5, 1.2], "min_h": 3.2, "active": [],
                    "mode": "full", "solve_us": 0.0, "perception_stamp_ns": now_ns, "scene_seq": 5,
                    "nominal_seq": 7, "nominal_stamp_ns": now_ns,
                    "nominal": {"accel_mps2": 1.5, "steer_rad": 0.0}, "worker": "w1"}
            items[vid] = contract.encode_json(contract.stamp(body, i + 1, vid))
        (payload,) = batch.encode(items, 1)
        t0 = time.thread_time()
        fp._on_batch(Sample(contract.key_batch_revised("g0"), payload))
        fp._take_revised()
        intake.cpu_s += time.thread_time() - t0  # type: ignore[attr-defined]

    intake.cpu_s = 0.0  # type: ignore[attr-defined]
    res = {"tree": args.tree, "vehicles_in_process": n, "scene_rows": len(rows)}
    res["nominal_us"] = _thread_us(nominal, args.repeats) / n
    res["states_us"] = _thread_us(fp._publish_states, args.repeats) / n
    res["physics_tick_us"] = _thread_us(physics, args.repeats) / n
    intake()
    intake.cpu_s = 0.0  # type: ignore[attr-defined]
    for _ in range(args.repeats):
        intake()
    res["revised_intake_us"] = intake.cpu_s / args.repeats * 1e6 / n  # type: ignore[attr-defined]
    res["per_vehicle_cycle_us"] = (res["nominal_us"] + res["states_us"] + res["revised_intake_us"]
                                   + 2.5 * res["physics_tick_us"])
    accepted = sum(s.applied_from.get("w1", 0) for s in fp.stats.values())
    res["revised_applied"] = accepted
    print(json.dumps({k: round(v, 2) if isinstance(v, float) else v for k, v in res.items()}))
    if args.json:
        Path(args.json).write_text(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
