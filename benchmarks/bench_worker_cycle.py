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

Times are this thread's CPU time (``time.thread_time``): on a shared, loaded machine wall time mostly
measures the other processes. The stages are timed by wrapping the functions that do them (a fraction of a
microsecond per call), so the same script measures an older tree too (run it with that tree's
``PYTHONPATH``): same recording, same stages.

Usage: ``python benchmarks/bench_worker_cycle.py FILE [--repeats 5] [--profile OUT.prof] [--json OUT]``.
"""

from __future__ import annotations

import argparse
import json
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
            t0 = time.thread_time()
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
            t1 = time.thread_time()
            self.t_decode += t1 - t0
            if kind != "scene":
                continue
            out = cyc.step(rx_ns)
            t2 = time.thread_time()
            for vid, body in out:
                contract.encode_json(contract.stamp(body, 1, vid))
            t3 = time.thread_time()
            self.t_step += t2 - t1
            self.t_encode += t3 - t2
            self.served += len(out)
            self.cycles += 1


class Stages:
    """CPU seconds spent inside a few functions, by wrapping them where the callers look them up."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._undo: list[tuple[object, str, object]] = []

    def wrap(self, owner: object, attr: str, stage: str) -> None:
        real = getattr(owner, attr, None)
        if real is None:
            return
        seconds = self.seconds
        seconds.setdefault(stage, 0.0)

        def timed(*a, **kw):
            t0 = time.thread_time()
            try:
                return real(*a, **kw)
            finally:
                seconds[stage] += time.thread_time() - t0
        setattr(owner, attr, timed)
        self._undo.append((owner, attr, real))

    def restore(self) -> None:
        for owner, attr, real in reversed(self._undo):
            setattr(owner, attr, real)
        self._undo.clear()


def stage_split(items: list) -> tuple[dict[str, float], Replay]:
    """One replay with the stages timed (nested stages are subtracted from the ones around them)."""
    import revision_worker.batch as batch
    import revision_worker.cycle as cycle_module
    import revision_worker.gatekeeper_kernel as kernel
    st = Stages()
    st.wrap(cycle_module, "obstacles_for_all", "request building: scene minus ego (obstacles_for_all)")
    st.wrap(WorkerCycle, "_request", "request building: road window + request (road_for)")
    st.wrap(WorkerCycle, "_roads_for", "request building: road window + request (road_for)")
    st.wrap(cycle_module, "build_input", "request building: core input (build_input)")
    st.wrap(cycle_module, "revise_many", "core total")
    st.wrap(batch, "road_terms_of", "rows: road (road_terms)")
    st.wrap(batch, "road_terms_many", "rows: road (road_terms)")
    st.wrap(batch, "barrier_state", "rows: barrier values (barrier_state)")
    st.wrap(batch, "constraint_rows", "rows: obstacle rows + gains")
    st.wrap(batch, "class_k_gains", "rows: obstacle rows + gains")
    st.wrap(kernel, "check", "gatekeeper check (numba kernel)")
    for name in ("check_keeping_sets", "check_sets"):  # core._Gate's entry points (newer trees)
        if hasattr(kernel, name):
            st.wrap(kernel, name, "gatekeeper check (numba kernel)")
    try:  # the passthrough candidates' checks, all in one call (newer trees)
        import revision_worker.gate_batch_kernel as gate_batch
        st.wrap(gate_batch, "check_each", "gatekeeper check (numba kernel)")
    except ImportError:
        pass
    st.wrap(qp_module.QpSolver, "solve", "solve (PIQP update + solve)")
    st.wrap(cycle_module.WorkerCycle, "_fallback", "stale/rejected fallbacks (fallback_command)")
    rp = Replay(items)
    try:
        rp.run()
    finally:
        st.restore()
    sec = dict(st.seconds)
    inner = [k for k in sec if k.startswith(("rows:", "gatekeeper", "solve"))]
    sec["core: decide, batching, passthrough test (rest of revise_many)"] = (
        sec.pop("core total") - sum(sec[k] for k in inner))
    sec["decode (states, nominals, scene)"] = rp.t_decode
    sec["encode (envelope + JSON)"] = rp.t_encode
    accounted = sum(v for k, v in sec.items() if not k.startswith(("decode", "encode")))
    sec["cycle: plan, telemetry, rest of step"] = rp.t_step - accounted
    return sec, rp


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
    ap.add_argument("--json", default="", help="also write the figures here")
    args = ap.parse_args(argv)
    items = pickle.loads(Path(args.recording).read_bytes())
    print(f"# {len(items)} messages, {sum(k == 'scene' for k, *_ in items)} scenes; load average "
          f"{os.getloadavg()[0]:.2f}")
    Replay(items[:2000]).run()  # warm-up: kernel load, solver setup
    if args.profile:
        import cProfile
        rp = Replay(items)
        cProfile.runctx("rp.run()", globals(), locals(), args.profile)
    sec, rp = stage_split(items)
    n = max(rp.served, 1)
    print("| stage | µs CPU per vehicle per cycle |")
    print("|---|---|")
    for k, v in sec.items():
        print(f"| {k} | {v * 1e6 / n:.1f} |")
    total = sum(sec.values())
    print(f"| **total** | **{total * 1e6 / n:.1f}** |")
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
    counter = getattr(qp_module, "SOLVE_COUNT", [0])
    solves = 0
    t_many = t_ref = 0.0
    for _ in range(args.repeats):
        for f in frames:
            c0 = counter[0]
            t0 = time.thread_time()
            revise_many(f)
            t1 = time.thread_time()
            solves += counter[0] - c0
            [revise_parsed(x) for x in f]
            t2 = time.thread_time()
            t_many += t1 - t0
            t_ref += t2 - t1
    per = vehicles * args.repeats
    print(f"core on {len(frames)} frames ({vehicles / len(frames):.0f} vehicles each): revise_many "
          f"{t_many * 1e6 / per:.1f} µs per vehicle, revise one by one {t_ref * 1e6 / per:.1f} "
          f"(ratio {t_ref / t_many:.2f}x); PIQP solves per frame {solves / args.repeats / len(frames):.1f}; "
          f"responses differing from the reference: {mismatches}; load average {os.getloadavg()[0]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"stages_us": {k: v * 1e6 / n for k, v in sec.items()},
                                               "many_us": t_many * 1e6 / per, "ref_us": t_ref * 1e6 / per,
                                               "solves_per_frame": solves / args.repeats / len(frames),
                                               "mismatches": mismatches, "load": os.getloadavg()[0]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
