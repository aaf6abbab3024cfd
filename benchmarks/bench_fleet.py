"""Fleet benchmark: end-to-end latency and missed cycles for 10, 50, 100, 200 vehicles at 20 Hz.

One run per fleet size, all real processes on this machine over the loopback router:
hub (router + fusion) -> perception bridge (4 cameras) -> worker(s) -> vehicle processes (50 per process).
Scenario ``bench_long`` (full-size cars on the 2 x 1.8 km ``long_loop``, generated evenly), vehicle states at
20 Hz, grid resolution ``--resolution-m`` (default 1 m: the long loop at 0.2 m would be a 4.7 M-cell grid).

Measured at the vehicles (``revisor vehicles --stats-out``), after a warm-up:

* **e2e**: perception frame stamped (the camera frame's ``stamp_ns``, carried through the fused scene as its
  oldest frame and reported by the worker as ``perception_stamp_ns``) -> revised command received by the
  vehicle process; p50 / p99 over all vehicles and cycles;
* **nominal->revised**: the nominal's ``stamp_ns`` -> its revised command received;
* **missed cycles**: per vehicle, gaps between revised commands longer than 1.5 periods count
  ``round(gap / period) - 1`` missed cycles; reported as a share of the expected cycles;
* **floor**: the raw Zenoh hop (client -> router -> client, 400 B, 200 Hz) measured alongside under the same
  load, and the ratio e2e / floor;
* **CPU per role** (cores, from ``/proc/PID/stat`` over the measured window): hub (router + fusion),
  perception, worker(s), vehicles; the cloud side (hub + workers) separately, since on a real deployment the
  vehicles and cameras are elsewhere; RSS per role at the window's end;
* ``--profile DIR``: every role is also sampled by py-spy (``py-spy record --format raw``) over the window,
  and ``benchmarks/profile_summary.py DIR`` turns the stacks into the per-stage table of
  ``docs/performance.md``.

Usage: ``python benchmarks/bench_fleet.py [--sizes 10,50,100,200] [--measure 10] [--workers 1]``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from revisor.errors import InputError

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from revisor import batch, contract  # noqa: E402
from revisor.transport import client_config  # noqa: E402

PERIOD_S = 0.05
VEHICLES_PAST_WINDOW_S = 3.0


class Group:
    """Subprocesses in their own process groups, stopped (TERM, then KILL) by :meth:`close`."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: list[tuple[str, subprocess.Popen, Path]] = []

    def start(self, name: str, *args: str) -> subprocess.Popen:
        log = self.log_dir / f"{name}-{len(self.procs)}.log"
        with open(log, "w") as fh:
            p = subprocess.Popen([sys.executable, "-m", "hub.cli", *args], cwd=REPO, stdout=fh,
                                 stderr=subprocess.STDOUT, start_new_session=True,
                                 env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.procs.append((name, p, log))
        return p

    def wait_line(self, proc: subprocess.Popen, prefix: str, timeout_s: float = 30.0) -> str:
        log = next(lg for _, p, lg in self.procs if p is proc)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in log.read_text(errors="replace").splitlines():
                if line.startswith(prefix):
                    return line
            if proc.poll() is not None:
                break
            time.sleep(0.05)
        raise RuntimeError(f"no {prefix!r} from {proc.args}:\n{log.read_text(errors='replace')[-3000:]}")

    def close(self) -> None:
        for _, p, _ in self.procs:
            _killpg(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + 5.0
        for _, p, _ in self.procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            _killpg(p.pid, signal.SIGKILL)
            p.wait()


def _killpg(pgid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(pgid, sig)


class SceneProbe:
    """Where the e2e time goes before the worker: camera stamp -> fused scene published -> received here."""

    def __init__(self, session: zenoh.Session) -> None:
        self.fusion_ms: list[float] = []  # fused_ns - stamp_ns (cameras + fusion)
        self.arrive_ms: list[float] = []  # received - stamp_ns (the worker sees the scene about then)
        self.recording = False
        self._sub = session.declare_subscriber(contract.key_scene(), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        now = time.time_ns()
        if not self.recording:
            return
        try:
            _, header = contract.decode_array(sample.payload.to_bytes())
        except InputError:
            return
        stamp, fused = header.get("stamp_ns"), header.get("fused_ns")
        if isinstance(stamp, int):
            self.arrive_ms.append((now - stamp) * 1e-6)
            if isinstance(fused, int):
                self.fusion_ms.append((fused - stamp) * 1e-6)

    def close(self) -> None:
        self._sub.undeclare()


class Recorder:
    """With ``--record FILE``: every state, nominal and scene payload of the measured window with its arrival
    time, pickled for ``benchmarks/bench_worker_cycle.py`` (the worker's cycle replayed on real frames)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.items: list[tuple[str, str, bytes, int]] = []
        self.recording = False
        self._subs = [session.declare_subscriber(key, self._cb(kind)) for kind, key in
                      (("state", contract.ALL_STATES), ("nominal", contract.ALL_NOMINAL),
                       ("scene", contract.key_scene()), ("state", contract.ALL_BATCH_STATES),
                       ("nominal", contract.ALL_BATCH_NOMINAL))]

    def _cb(self, kind: str):
        def on(sample: zenoh.Sample) -> None:
            if self.recording:
                payload = bytes(sample.payload.to_bytes())
                key = str(sample.key_expr)
                now_ns = time.time_ns()
                # A vehicle process's batch (revisor.batch): recorded as the per-vehicle messages it carried.
                with contextlib.suppress(InputError):
                    for k, item in batch.per_vehicle(key, payload) or [(key, payload)]:
                        self.items.append((kind, k, item, now_ns))
        return on

    def close(self, path: str) -> None:
        for sub in self._subs:
            sub.undeclare()
        import pickle
        with open(path, "wb") as fh:
            pickle.dump(self.items, fh)


class HopProbe:
    """The floor: one-way latency of a 400 B message client -> router -> client, at ``rate_hz``."""

    def __init__(self, endpoint: str, rate_hz: float = 200.0) -> None:
        self.tx = zenoh.open(client_config(endpoint))
        self.rx = zenoh.open(client_config(endpoint))
        self.samples_ms: list[float] = []
        self.recording = False
        self._sub = self.rx.declare_subscriber("bench/hop", self._on)
        self._pub = self.tx.declare_publisher("bench/hop", congestion_control=zenoh.CongestionControl.DROP,
                                              priority=zenoh.Priority.REAL_TIME, express=True)
        self._stop = threading.Event()
        self._period = 1.0 / rate_hz
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _on(self, sample: zenoh.Sample) -> None:
        now = time.time_ns()
        if self.recording:
            sent = int(bytes(sample.payload.to_bytes())[:19])
            self.samples_ms.append((now - sent) * 1e-6)

    def _run(self) -> None:
        pad = b" " * 381
        while not self._stop.wait(self._period):
            self._pub.put(str(time.time_ns()).encode() + pad)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._sub.undeclare()
        self._pub.undeclare()
        self.tx.close()
        self.rx.close()


def _proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (threads included) from ``/proc``; 0 if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _proc_rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def run_size(n: int, args: argparse.Namespace, work: Path) -> dict:
    out = work / f"n{n}"
    out.mkdir()
    group = Group(out)
    probe = None
    scene_probe = None
    try:
        hub = group.start("hub", "hub", "--listen", "tcp/127.0.0.1:0", "--map", "long_loop")
        endpoint = group.wait_line(hub, "hub: listening on ").split()[3]
        connect = ["--connect", endpoint]
        cams = ["cam0", "cam1", "cam2", "cam3"]
        for b in range(args.bridges):
            group.start("perception", "perception", *connect, "--resolution-m", str(args.resolution_m),
                        "--seed", str(b), "--miss-prob", "0", "--cameras", ",".join(cams[b::args.bridges]),
                        "--name", f"bridge{b}")
        for i in range(args.workers):
            group.start("worker", "worker", *connect, "--shard", f"{i}/{args.workers}")
        from revisor.fleet_scenarios import load_scenario

        ids = [v.id for v in load_scenario("bench_long", vehicles=n).vehicles]
        # The vehicles run on past the window: at exit each writes its --stats-out JSON (0.1-0.25 s of CPU
        # per process at 200 vehicles), which could land inside the window (or py-spy's, which ends a
        # little after it) and counted as the vehicles' work. (Their latency samples then span a few
        # seconds more than the window: the same steady state.)
        total_s = args.warmup + args.measure + VEHICLES_PAST_WINDOW_S
        vehicle_procs = []
        for g, start in enumerate(range(0, n, args.per_process)):
            vehicle_procs.append(group.start(
                "vehicles", "vehicles", *connect, "--scenario", "bench_long", "--vehicles", str(n),
                "--ids", ",".join(ids[start:start + args.per_process]), "--name", f"g{g}",
                "--state-hz", "20", "--duration", str(total_s), "--stats-warmup", str(args.warmup),
                "--stats-out", str(out / f"g{g}.json")))
        probe = HopProbe(endpoint)
        scene_probe = SceneProbe(probe.rx)
        recorder = Recorder(probe.rx) if args.record else None
        time.sleep(args.warmup)
        probe.recording = scene_probe.recording = True
        if recorder is not None:
            recorder.recording = True
        roles = [(name, p.pid) for name, p, _ in group.procs]
        spies = _start_spies(roles, args, n) if args.profile else []
        cpu_a = {pid: _proc_cpu_s(pid) for _, pid in roles}
        t_a = time.monotonic()  # CLOCK_MONOTONIC is shared by all processes: compares with the vehicles' rx_s
        time.sleep(args.measure)
        t_b = time.monotonic()
        cpu_b = {pid: _proc_cpu_s(pid) for _, pid in roles}
        rss = {pid: _proc_rss_mb(pid) for _, pid in roles}
        probe.recording = scene_probe.recording = False
        if recorder is not None:
            recorder.recording = False
            recorder.close(args.record)
        for spy in spies:
            with contextlib.suppress(subprocess.TimeoutExpired):
                spy.wait(timeout=15)
        scene_probe.close()
        for p in vehicle_procs:
            p.wait(timeout=60)
        stats: dict[str, dict] = {}
        for g in range(len(vehicle_procs)):
            stats.update(json.loads((out / f"g{g}.json").read_text()))
    finally:
        if probe is not None:
            probe.close()
        group.close()
    e2e = [x for s in stats.values() for x in s["e2e_ms"]]
    nom = [x for s in stats.values() for x in s["nominal_to_revised_ms"]]
    expected = missed = 0
    received = 0
    for s in stats.values():
        rx = [t for t in s["rx_s"] if t_a <= t <= t_b]
        received += len(rx)
        expected += round((t_b - t_a) / PERIOD_S)
        # Silence at the window's edges counts too: the edges are part of the gaps.
        gaps = np.diff([t_a, *rx, t_b])
        long_gaps = gaps[gaps > 1.5 * PERIOD_S]
        missed += int(np.sum(np.maximum(np.round(long_gaps / PERIOD_S) - 1, 0)))
    floor = probe.samples_ms if probe else []
    cores: dict[str, float] = {}
    rss_mb: dict[str, float] = {}
    for name, pid in roles:
        cores[name] = cores.get(name, 0.0) + (cpu_b[pid] - cpu_a[pid]) / (t_b - t_a)
        rss_mb[name] = max(rss_mb.get(name, 0.0), rss[pid])
    res = {
        "vehicles": n, "workers": args.workers, "bridges": args.bridges,
        "load_avg_1min": os.getloadavg()[0],
        "e2e_p50_ms": _pct(e2e, 50), "e2e_p99_ms": _pct(e2e, 99), "e2e_max_ms": _pct(e2e, 100),
        "nominal_p50_ms": _pct(nom, 50), "nominal_p99_ms": _pct(nom, 99),
        "floor_p50_ms": _pct(floor, 50), "floor_p99_ms": _pct(floor, 99),
        "camera_to_fused_p50_ms": _pct(scene_probe.fusion_ms, 50),
        "camera_to_fused_p99_ms": _pct(scene_probe.fusion_ms, 99),
        "camera_to_scene_rx_p50_ms": _pct(scene_probe.arrive_ms, 50),
        "camera_to_scene_rx_p99_ms": _pct(scene_probe.arrive_ms, 99),
        "received_hz_per_vehicle": received / max(1, len(stats)) / (t_b - t_a),
        "scene_hz": len(scene_probe.arrive_ms) / (t_b - t_a),
        "missed_cycles": missed, "expected_cycles": expected,
        "missed_pct": 100.0 * missed / max(1, expected),
        "cores": {k: round(v, 3) for k, v in cores.items()},
        "cloud_cores": round(cores.get("hub", 0.0) + cores.get("worker", 0.0), 3),
        "rss_mb_max": {k: round(v, 1) for k, v in rss_mb.items()},
    }
    res["e2e_over_floor_p50"] = res["e2e_p50_ms"] / res["floor_p50_ms"] if floor else float("nan")
    res["e2e_over_floor_p99"] = res["e2e_p99_ms"] / res["floor_p99_ms"] if floor else float("nan")
    return res


def _start_spies(roles: list[tuple[str, int]], args: argparse.Namespace, n: int) -> list[subprocess.Popen]:
    """py-spy on every role for the measured window (raw collapsed stacks, one file per process)."""
    out = Path(args.profile)
    out.mkdir(parents=True, exist_ok=True)
    spy_bin = Path(sys.executable).with_name("py-spy")
    spies = []
    for k, (name, pid) in enumerate(roles):
        path = out / f"n{n}-{name}-{k}.txt"
        spies.append(subprocess.Popen(
            [str(spy_bin), "record", "--pid", str(pid), "--duration", str(int(args.measure)), "--rate",
             str(args.profile_rate), "--format", "raw", "--nonblocking", "--output", str(path)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    return spies


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="10,50,100,200")
    p.add_argument("--measure", type=float, default=10.0, help="seconds measured per size")
    p.add_argument("--warmup", type=float, default=6.0, help="seconds before measuring (start-up)")
    p.add_argument("--workers", type=int, default=1, help="worker shards (crc32(id) %% n)")
    p.add_argument("--per-process", type=int, default=50, help="vehicles per vehicle process")
    p.add_argument("--bridges", type=int, default=1, help="perception processes (the 4 cameras split)")
    p.add_argument("--resolution-m", type=float, default=1.0, help="perception grid cell side (m)")
    p.add_argument("--json", default="", help="also write the results here")
    p.add_argument("--record", default="", help="pickle the window's states, nominals, scenes here")
    p.add_argument("--profile", default="", help="py-spy every role into this directory (needs ptrace)")
    p.add_argument("--profile-rate", type=int, default=100, help="py-spy samples per second")
    args = p.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_fleet_") as tmp:
        for n in (int(x) for x in args.sizes.split(",")):
            r = run_size(n, args, Path(tmp))
            rows.append(r)
            print(json.dumps(r), flush=True)
    print()
    print("| vehicles | e2e p50 / p99 (ms) | camera->scene p50 / p99 (ms) | nominal->revised p50 / p99 (ms) "
          "| floor p50 / p99 (ms) | e2e/floor p50 / p99 | revised Hz/vehicle | missed cycles | load avg |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['vehicles']} | {r['e2e_p50_ms']:.1f} / {r['e2e_p99_ms']:.1f} "
              f"| {r['camera_to_scene_rx_p50_ms']:.1f} / {r['camera_to_scene_rx_p99_ms']:.1f} "
              f"| {r['nominal_p50_ms']:.1f} / {r['nominal_p99_ms']:.1f} "
              f"| {r['floor_p50_ms']:.2f} / {r['floor_p99_ms']:.2f} "
              f"| {r['e2e_over_floor_p50']:.0f}x / {r['e2e_over_floor_p99']:.0f}x "
              f"| {r['received_hz_per_vehicle']:.1f} | {r['missed_cycles']} / {r['expected_cycles']} "
              f"({r['missed_pct']:.1f} %) | {r['load_avg_1min']:.1f} |")
    print()
    print("| vehicles | workers | hub | perception | worker(s) | vehicles | cloud (hub + workers) | "
          "RSS MB hub / worker / perception / vehicles |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        c, m = r["cores"], r["rss_mb_max"]
        print(f"| {r['vehicles']} | {r['workers']} | {c.get('hub', 0):.2f} | {c.get('perception', 0):.2f} "
              f"| {c.get('worker', 0):.2f} | {c.get('vehicles', 0):.2f} | {r['cloud_cores']:.2f} "
              f"| {m.get('hub', 0):.0f} / {m.get('worker', 0):.0f} / {m.get('perception', 0):.0f} / "
              f"{m.get('vehicles', 0):.0f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
