"""Record & replay over real processes: `revisor record` a short fleet run, `revisor play` it into the router
(real time and 4x: the messages bit for bit, the timing as recorded), and `revisor worker --replay` twice on
the recording (the same revised commands, bit for bit)."""

from __future__ import annotations

import collections
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

from revisor import contract
from revisor.recording import read_recording, unbatched
from tests.conftest import REPO, Procs, Recorder, wait_until

IDS = ["v0", "v1", "v2", "b0", "v3"]
RECORD_S = 3.0
GROUP = "grp-v0"  # the vehicle process's default name (its batch keys)


class RawRecorder:
    """Every sample's (arrival s, key, payload bytes) on ``expr``."""

    def __init__(self, session, expr: str) -> None:
        self.samples: list[tuple[float, str, bytes]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(expr, self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.samples.append((time.monotonic(), str(sample.key_expr), sample.payload.to_bytes()))

    def close(self) -> None:
        self._sub.undeclare()


def _run(*args: str, timeout_s: float = 60.0) -> str:
    out = subprocess.run([sys.executable, "-m", "hub.cli", *args], cwd=REPO, capture_output=True, text=True,
                         timeout=timeout_s)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def _messages(path: Path, key: str | None = None) -> list[bytes]:
    return [r.payload for r in read_recording(path) if key is None or r.key == key]


def test_record_play_and_a_deterministic_worker_replay(procs: Procs, hub: str, zsession, tmp_path: Path):
    roles = [procs.revisor("perception", "perception", "--connect", hub, "--seed", "1"),
             procs.revisor("worker", "worker", "--connect", hub),
             procs.revisor("vehicles", "vehicles", "--connect", hub, "--ids", ",".join(IDS))]
    revised = Recorder(zsession, contract.ALL_REVISED)
    try:
        wait_until(lambda: (procs.check_alive(), {k.split("/")[2] for _, k, _ in revised.snapshot()}
                            >= set(IDS))[1], 60.0, "every vehicle served")
    finally:
        revised.close()
    rec = tmp_path / "run.mcap"
    out = _run("record", "--connect", hub, "--out", str(rec), "--seconds", str(RECORD_S))
    assert "messages on" in out
    for p in roles:  # the fleet stops; the router stays for the playback
        procs.kill_group(p)
        p.wait(timeout=10)

    records = list(read_recording(rec))
    # The vehicle process batches its states and nominals, the worker its commands (revisor.batch): counted
    # per vehicle, as the consumers take them.
    by_key = collections.Counter(r.key for r in unbatched(records))
    assert by_key[contract.key_batch_states(GROUP)] == 0 and collections.Counter(
        r.key for r in records)[contract.key_batch_states(GROUP)] >= 0.7 * 50 * RECORD_S
    span_s = (records[-1].log_time_ns - records[0].log_time_ns) * 1e-9
    assert by_key[contract.key_map()] == 1
    for vid in IDS:
        assert by_key[contract.key_state(vid)] >= 0.7 * 50 * RECORD_S  # 50 Hz
        assert by_key[contract.key_nominal(vid)] >= 0.7 * 20 * RECORD_S
        assert by_key[contract.key_revised(vid)] >= 0.5 * 20 * RECORD_S
    assert by_key[contract.key_scene()] >= 0.5 * 20 * RECORD_S
    assert by_key[contract.key_boxes("cam0")] >= 0.5 * 20 * RECORD_S
    print("recorded", len(records), "messages on", len(by_key), "keys over", round(span_s, 2), "s")

    # Play back into the router: every batch of the vehicles' states and commands and every scene, bit for
    # bit, in order, with the recorded timing (real time), then 4x faster.
    keys = [contract.key_batch_states(GROUP), contract.key_scene(), contract.key_batch_revised(GROUP)]
    for speed, tol in ((1.0, 0.1), (4.0, 0.15)):
        raw = RawRecorder(zsession, f"{contract.PREFIX}/**")
        try:
            time.sleep(0.3)
            t0 = time.monotonic()
            out = _run("play", str(rec), "--connect", hub, "--speed", str(speed))
            elapsed = time.monotonic() - t0
            time.sleep(0.3)
        finally:
            raw.close()
        got = raw.samples
        assert f"play: {len(records)} messages" in out, out
        for key in keys:
            assert _messages(rec, key), key
            assert [p for _, k, p in got if k == key] == _messages(rec, key), key
        play_span = got[-1][0] - got[0][0]
        print(f"speed {speed}: {len(got)} messages in {play_span:.2f} s (recorded {span_s:.2f} s), "
              f"process {elapsed:.2f} s")
        assert abs(play_span - span_s / speed) <= tol * span_s / speed + 0.15

    # The worker's cycle on the recording, twice: the same commands, bit for bit.
    outs = [tmp_path / "replay1.mcap", tmp_path / "replay2.mcap"]
    for o in outs:
        line = _run("worker", "--replay", str(rec), "--out", str(o))
        assert "replayed" in line
    a, b = (_messages(o) for o in outs)
    assert a == b and len(a) >= 0.5 * 20 * RECORD_S * len(IDS)
    replayed = [json.loads(p) for p in a]
    assert {m["id"] for m in replayed} == set(IDS)
    # How many live commands the replay reproduced exactly (same vehicle, nominal and scene, same command).
    live = {(m["id"], m.get("nominal_seq"), m.get("scene_seq")): (m["accel_mps2"], m["steer_rad"])
            for m in (json.loads(p) for r in unbatched(records) if r.key.endswith("/cmd/revised")
                      for p in [r.payload])}
    again = {(m["id"], m.get("nominal_seq"), m.get("scene_seq")): (m["accel_mps2"], m["steer_rad"])
             for m in replayed}
    both = live.keys() & again.keys()
    same = sum(live[k] == again[k] for k in both)
    print(f"live commands {len(live)}, replayed {len(again)}, same inputs {len(both)}, identical {same}")
    assert both and same / len(both) >= 0.5
