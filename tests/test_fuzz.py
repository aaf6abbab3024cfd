"""`revisor fuzz` against a real fleet (hub, one perception bridge, worker, five vehicles, real router):
afterwards every process is alive, no vehicle applied a fuzzed command, the fleet is still served, memory
did not grow and the logs stayed bounded. The long run (>= 10 000 messages per key) is
``benchmarks/bench_fuzz.py``; this one is a few seconds."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

from hub.fuzz import run_fuzz
from revisor import contract
from tests.conftest import Procs, Recorder, wait_until

IDS = ["v0", "v1", "v2", "b0", "v3"]
FUZZ_S = 6.0
RATE_HZ = 600.0


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return 0.0


def _served(rec: Recorder, since_s: float) -> set[str]:
    return {key.split("/")[2] for t, key, msg in rec.snapshot()
            if t >= since_s and msg.get("worker") != "fuzz"}


def test_fuzzing_every_key_kills_nothing_applies_nothing_and_stays_bounded(procs: Procs, hub: str,
                                                                          zsession, tmp_path: Path):
    stats = tmp_path / "vehicles.json"
    roles = {
        "perception": procs.revisor("perception", "perception", "--connect", hub, "--seed", "1"),
        "worker": procs.revisor("worker", "worker", "--connect", hub),
        "vehicles": procs.revisor("vehicles", "vehicles", "--connect", hub, "--ids", ",".join(IDS),
                                  "--stats-out", str(stats)),
    }
    hub_proc = procs.started[0][1]
    roles["hub"] = hub_proc
    revised = Recorder(zsession, contract.ALL_REVISED)
    try:
        wait_until(lambda: (procs.check_alive(), _served(revised, 0.0) >= set(IDS))[1], 60.0,
                   "every vehicle served before fuzzing")
        cams = ["cam0", "cam1", "cam2", "cam3"]
        rss_start = {r: _rss_mb(p.pid) for r, p in roles.items()}
        # A warm-up: the first payloads grow the allocator's and zenoh's buffers once (a few MB). Growth is
        # measured after it: a leak grows with every message, a plateau does not. (Before zenoh's shared
        # memory was turned off, each process also mapped the fuzzer's 16 MiB segments, +17 MB per segment
        # seen, reached or not within a short run: revisor/transport.py, benchmarks/bench_fuzz.py.)
        run_fuzz(zsession, IDS, cams, 3.0, RATE_HZ, seed=2)
        time.sleep(1.0)
        rss0 = {r: _rss_mb(p.pid) for r, p in roles.items()}
        lines0 = {r: len(procs.log_of(p).splitlines()) for r, p in roles.items()}
        # The main run with megabyte payloads too: the clients' zenoh drops them while reassembling (above
        # RX_MAX_MESSAGE_BYTES), the hub's router carries them to nobody who keeps them.
        report = run_fuzz(zsession, IDS, cams, FUZZ_S, RATE_HZ, seed=3)
        t_end = time.time()
        procs.check_alive()  # 0 process deaths
        # Still served after the flood: fresh revised commands for every vehicle.
        wait_until(lambda: _served(revised, t_end + 0.5) >= set(IDS), 10.0, "every vehicle served after")
        time.sleep(1.0)
        rss1 = {r: _rss_mb(p.pid) for r, p in roles.items()}
        lines = {r: len(procs.log_of(p).splitlines()) - lines0[r] for r, p in roles.items()}
        procs.check_alive()
        print("fuzz report", json.dumps({k: report[k] for k in ("messages", "rate_hz", "per_key")}))
        print("rss MB start/after warm-up/after", rss_start, rss0, rss1, "log lines during", lines)
        assert report["messages"] >= 0.8 * FUZZ_S * RATE_HZ
        assert min(report["per_key"].values()) >= 0.08 * FUZZ_S * RATE_HZ
        for role in roles:
            assert rss1[role] - rss0[role] < 10.0, f"{role} grew {rss1[role] - rss0[role]:.1f} MB"
            assert lines[role] <= 80, f"{role} logged {lines[role]} lines during the fuzz"
            assert "Traceback" not in procs.log_of(roles[role])
    finally:
        revised.close()
    proc = roles["vehicles"]
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=10)
    per_vehicle = json.loads(stats.read_text())
    applied = {vid: s["applied_from"] for vid, s in per_vehicle.items()}
    assert all("fuzz" not in a for a in applied.values()), applied  # 0 fuzzed commands applied
    assert all(sum(a.values()) > 0 for a in applied.values()), applied  # the worker's were
