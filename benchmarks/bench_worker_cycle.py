"""The worker's cycle replayed on real fleet frames (not a test): where a cycle's time goes, old vs new core.

Input: a recording of ``bench_fleet.py --record FILE`` (every state, nominal and scene payload of the
measured window with its arrival time). The recording is replayed in arrival order into a
:class:`revision_worker.cycle.WorkerCycle`, exactly as ``revisor worker`` does it (decode as messages
arrive, one :meth:`~revision_worker.cycle.WorkerCycle.step` per scene at the scene's arrival time), then:

* per stage, the microseconds per vehicle per cycle: decode (states, nominals, scene), the cycle's request
  building, the core (``revise_many``), the JSON encode of the bodies (``contract.encode_json``);
* the core alone on every replayed frame: the batch (``revise_many``) against the reference (``revise``
  one vehicle at a time, the path every single-vehicle caller takes), interleaved, with the number of PIQP
  solves each frame needs and what those solves cost bare; and that both give the same commands.

Usage: ``python benchmarks/bench_worker_cycle.py FILE [--shards 1] [--repeats 5] [--profile OUT.prof]``.
"""

from __future__ import annotations

import argparse
import os
import pickle
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from revision_worker import qp as qp_module  # noqa: E402
from revision_worker import revise_many  # noqa: E402
from revision_worker.core import revise_parsed  # noqa: E402
from revision_worker.cycle import WorkerCycle  # noqa: E402
from revision_worker.requests import RoadWindows, parse_nominal, parse_scene, parse_state  # noqa: E402
from revisor import contract  # noqa: E402
from revisor.maps import load_map  # noqa: E402


class Replay:
    """The recording fed into one WorkerCycle; ``frames`` collects each step's core inputs."""

    def __init__(self, items: list, shard: tuple[int, int] = (0, 1)) -> None:
        self.items = items
        self.cycle = WorkerCycle(RoadWindows(load_map("long_loop")), shard=shard)
        self.t_decode = 0.0
        self.t_step = 0.0
        self.t_encode = 0.0
        self.served = 0
        self.cycles = 0

    def run(self) -> None:
        cyc = self.cycle
        for kind, key, payload, rx_ns in self.items:
            t0 = time.perf_counter()
            if kind == "scene":
                arr, header = contract.decode_array(payload)
                cyc.set_scene(parse_scene(arr, header), rx_ns)
            else:
                vid = contract.vehicle_id_of(key)
                if not cyc.mine(vid):
                    continue
                if kind == "state":
                    cyc.set_state(vid, parse_state(payload, vid), rx_ns)
                else:
                    cyc.set_nominal(vid, parse_nominal(payload, vid), rx_ns)
            t1 = time.perf_counter()
            self.t_decode += t1 - t0
            if kind != "scene":
                continue
            out = cyc.step(rx_ns)
            t2 = time.perf_counter()
            for vid, body in out:
                contract.encode_json(contract.stamp(body, 1, vid))
            t3 = time.perf_counter()
            self.t_step += t2 - t1
            self.t_encode += t3 - t2
            self.served += len(out)
            self.cycles += 1


def _frames(items: list) -> list[list]:
    """The core's inputs of every replayed cycle (the RevisionInputs ``step`` hands to ``revise_many``)."""
    captured: list[list] = []
    import revision_worker.cycle as cycle_module

    real = cycle_module.revise_many

    def spy(inputs):
        captured.append(list(inputs))
        return real(inputs)
    cycle_module.revise_many = spy
    try:
        Replay(items).run()
    finally:
        cycle_module.revise_many = real
    return captured


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recording")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--profile", default="", help="cProfile the replay into this file")
    args = ap.parse_args(argv)
    items = pickle.loads(Path(args.recording).read_bytes())
    print(f"# {len(items)} messages, {sum(k == 'scene' for k, *_ in items)} scenes; load average "
          f"{os.getloadavg()[0]:.2f}")
    Replay(items[:2000]).run()  # warm-up: kernel load, solver setup
    if args.profile:
        import cProfile
        rp = Replay(items)
        cProfile.runctx("rp.run()", globals(), locals(), args.profile)
    rp = Replay(items)
    rp.run()
    n = max(rp.served, 1)
    print(f"replay: {rp.cycles} cycles, {rp.served / max(rp.cycles, 1):.0f} commands per cycle; µs per "
          f"vehicle per cycle: decode {rp.t_decode * 1e6 / n:.1f}, step (requests + core) "
          f"{rp.t_step * 1e6 / n:.1f}, encode {rp.t_encode * 1e6 / n:.1f}")

    frames = [f for f in _frames(items) if f]
    vehicles = sum(len(f) for f in frames)
    # Same commands from the batch and the reference, then timing, interleaved per frame.
    mismatches = 0
    for f in frames:
        for a, b in zip(revise_many(f), [revise_parsed(x) for x in f], strict=True):
            if a != b:
                mismatches += 1
    counter = qp_module.SOLVE_COUNT
    solves = 0
    t_many = t_ref = 0.0
    for _ in range(args.repeats):
        for f in frames:
            c0 = counter[0]
            t0 = time.perf_counter()
            revise_many(f)
            t1 = time.perf_counter()
            solves += counter[0] - c0
            [revise_parsed(x) for x in f]
            t2 = time.perf_counter()
            t_many += t1 - t0
            t_ref += t2 - t1
    per = vehicles * args.repeats
    print(f"core on {len(frames)} frames ({vehicles / len(frames):.0f} vehicles each): revise_many "
          f"{t_many * 1e6 / per:.1f} µs per vehicle, revise one by one {t_ref * 1e6 / per:.1f} "
          f"(ratio {t_ref / t_many:.2f}x); PIQP solves per frame {solves / args.repeats / len(frames):.1f}; "
          f"responses differing from the reference: {mismatches}; load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
