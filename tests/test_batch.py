"""Batched messages (revisor.batch): the codec on its own, then real processes over the real router.

The process test runs a hub router, a worker and a real ``revisor vehicles`` process (batched, the
default) and, from the test, a second batched "process" (group ``tb``) with one bad nominal item, one bad
state item and a malformed batch now and then, a per-vehicle vehicle ``solo`` (as an outside planner or a
single vehicle talks) and the fused scene. It checks that every vehicle of the real process applies the
worker's commands, which come back batched; that the bad items are rejected with a logged reason while
their siblings are served; and that ``solo`` is answered on its own key.
"""

from __future__ import annotations

import json
import threading
import time

import msgspec
import numpy as np
import pytest

from revisor import batch, contract, geometry, messages
from revisor.errors import InputError
from revisor.maps import load_map
from revisor.recording import Recorded, unbatched
from tests.conftest import Procs, Recorder, start_hub, wait_until

ROAD = load_map("mcct_sandbox").roads["loop"].path


def _state(vid: str, s_m: float, seq: int) -> bytes:
    x, y, yaw = ROAD.pose_at(s_m, -0.2)
    msg = {"x_m": x, "y_m": y, "yaw_rad": yaw, "speed_mps": 1.0, "length_m": 0.45, "width_m": 0.18,
           "wheelbase_m": 0.27,
           "limits": {"accel_min_mps2": -3.0, "accel_max_mps2": 1.5, "steer_max_rad": 0.5}}
    return contract.encode_json(contract.stamp(msg, seq, vid))


def _nominal(vid: str, seq: int, accel_mps2: float = 0.5) -> bytes:
    return contract.encode_json(contract.stamp({"accel_mps2": accel_mps2, "steer_rad": 0.0}, seq, vid))


# ------------------------------------------------------------------------------------------ the codec
def test_a_batch_carries_the_per_vehicle_messages_byte_for_byte():
    items = {f"v{i}": _state(f"v{i}", 1.0 + i, i) for i in range(5)}
    (payload,) = batch.encode(items, 7)
    good, bad = batch.split(payload)
    assert good == list(items.items()) and bad == []
    env = json.loads(payload)
    assert env["schema"] == 1 and env["seq"] == 7 and isinstance(env["stamp_ns"], int)
    assert batch.per_vehicle(contract.key_batch_states("g0"), payload) == [
        (contract.key_state(v), p) for v, p in items.items()]
    assert batch.kind_of(contract.key_batch_revised("g0")) == ("revised", "g0")
    assert batch.kind_of(contract.key_state("v0")) is None
    assert batch.per_vehicle(contract.key_state("v0"), payload) == []


def test_a_large_cycle_is_split_into_batches_below_the_cap():
    items = {f"v{i}": _state(f"v{i}", 0.01 * i, i) for i in range(1200)}
    payloads = batch.encode(items, 1)
    assert len(payloads) >= 2 and all(len(p) <= batch.MAX_BATCH_BYTES for p in payloads)
    got = [item for p in payloads for item in batch.split(p)[0]]
    assert got == list(items.items())


@pytest.mark.parametrize("payload", [
    b"{not json", b"[1, 2]", b'{"schema": 1, "items": [1, 2]}', b'{"schema": 2, "items": {}}',
    b'{"schema": 1}', b'{"schema": 1, "items": {"v0": {"x_m": 1}' + b"}" * 0, b"[" * 100_000,
    b'{"schema": 1, "items": {}, "pad": "' + b"x" * (batch.MAX_RX_BATCH_BYTES + 1) + b'"}',
])
def test_a_malformed_envelope_is_an_input_error_not_a_crash(payload):
    with pytest.raises(InputError):
        batch.split(payload)


def test_an_item_under_a_bad_id_is_rejected_alone():
    good = _nominal("v1", 1)
    payload = msgspec.json.encode({"schema": 1, "items": {
        "v1": msgspec.Raw(good), "a/b": msgspec.Raw(good), "*": msgspec.Raw(good), "": msgspec.Raw(good),
        "v2": {"accel_mps2": "fast"}}})
    items, bad = batch.split(payload)
    # The bad *message* of v2 is not judged here: its consumer's per-vehicle decoder rejects it.
    assert [v for v, _ in items] == ["v1", "v2"] and items[0][1] == good
    assert sorted(v for v, _ in bad) == ["", "*", "a/b"] and all("not a vehicle id" in r for _, r in bad)


def _revised(vid: str, seq: int, **over) -> bytes:
    body = {"accel_mps2": -0.5, "steer_rad": 0.01, "status": "passthrough", "barriers": [3.2, 5.1],
            "perception_stamp_ns": 1797347308757904067, "nominal": {"accel_mps2": 1.5, "steer_rad": 0.0},
            "worker": "w1", **over}
    return contract.encode_json(contract.stamp(body, seq, vid))


def _split_then_decode(payload: bytes) -> tuple[list, list]:
    """The reference: split, then each item through its per-vehicle decoder."""
    items, bad = batch.split(payload)
    out = []
    for vid, item in items:
        try:
            out.append((vid, messages.decode(item, messages.Revised)))
        except InputError as exc:
            out.append((vid, str(exc)))
    return out, bad


def _judged(items: list) -> list:
    return [(vid, str(m) if isinstance(m, InputError) else m) for vid, m in items]


def test_decoding_a_batch_at_once_equals_splitting_it_and_decoding_each_item():
    items = {f"v{i}": _revised(f"v{i}", i) for i in range(40)}
    (payload,) = batch.encode(items, 3)
    assert _judged(batch.decode_items(payload, messages.Revised)[0]) == _split_then_decode(payload)[0]
    # One bad item (a string for a number, a NaN's null, a second schema, deep nesting), bad ids: the bad
    # item is rejected alone with its own reason, its siblings decoded as ever.
    for bad_item in (_revised("v3", 3, accel_mps2="fast"), _revised("v3", 3, steer_rad=None),
                     _revised("v3", 3).replace(b'"schema":1', b'"schema":2'),
                     _revised("v3", 3).replace(b'"reason"', b'"x"').replace(b'"worker"', b'"reason":'
                                                                              + b"[" * 10 + b"]" * 10
                                                                              + b',"worker"')):
        mixed = {**items, "v3": bad_item, "a/b": items["v1"], "": items["v2"]}
        payload = msgspec.json.encode({"schema": 1, "stamp_ns": 5, "seq": 2,
                                       "items": {k: msgspec.Raw(v) for k, v in mixed.items()}})
        got, bad = batch.decode_items(payload, messages.Revised)
        want, want_bad = _split_then_decode(payload)
        assert _judged(got) == want and bad == want_bad
        assert isinstance(dict(got)["v3"], InputError) and sum(isinstance(m, InputError) for _, m in got) == 1
    deep = b'{"schema": 1, "items": {"v1": {"reason": ' + b"[" * 100_000 + b"]" * 100_000 + b"}}}"
    for malformed in (b"{not json", b'{"schema": 2, "items": {}}', b"[" * 100_000, deep):
        with pytest.raises(InputError):
            batch.split(malformed)
        with pytest.raises(InputError):
            batch.decode_items(malformed, messages.Revised)


def test_a_recording_of_batches_reads_as_per_vehicle_messages():
    items = {"v0": _state("v0", 1.0, 1), "v1": _state("v1", 2.0, 2)}
    recs = [Recorded(contract.key_batch_states("g0"), batch.encode(items, 1)[0], 10, 10),
            Recorded(contract.key_scene(), b"RVA1", 11, 11),
            Recorded(contract.key_batch_nominals("g0"), b"{junk", 12, 12)]
    out = list(unbatched(recs))
    assert [(r.key, r.payload, r.log_time_ns) for r in out] == [
        (contract.key_state("v0"), items["v0"], 10), (contract.key_state("v1"), items["v1"], 10),
        (contract.key_scene(), b"RVA1", 11)]


# ------------------------------------------------------------------------------------------ processes
class BatchDouble:
    """Group ``tb`` (batched: t1, t2 good; t3 a bad nominal item; t4 a bad state item), the per-vehicle
    vehicle ``solo`` and the scene, at 20 Hz; every tenth cycle a malformed batch and a bad id."""

    def __init__(self, session) -> None:
        self.session = session
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        while not self._stop.is_set():
            seq += 1
            states = {v: _state(v, s, seq) for v, s in (("t1", 2.0), ("t2", 6.0), ("t3", 10.0))}
            states["t4"] = states["t1"].replace(b'"speed_mps":1.0', b'"speed_mps":"fast"')
            nominals = {v: _nominal(v, seq) for v in ("t1", "t2", "t4")}
            nominals["t3"] = b'{"accel_mps2": 1e400, "steer_rad": 0.0}'
            for payload in batch.encode(states, seq):
                self.session.put(contract.key_batch_states("tb"), payload)
            for payload in batch.encode(nominals, seq):
                self.session.put(contract.key_batch_nominals("tb"), payload)
            if seq % 10 == 0:
                self.session.put(contract.key_batch_nominals("tb"), b'{"schema": 1, "items": [')
                self.session.put(contract.key_batch_states("tb"), msgspec.json.encode(
                    {"schema": 1, "items": {"x/y": msgspec.Raw(states["t1"])}}))
            self.session.put(contract.key_state("solo"), _state("solo", 14.0, seq))
            self.session.put(contract.key_nominal("solo"), _nominal("solo", seq))
            x, y, yaw = ROAD.pose_at(20.0, -0.2)
            row = [x, y, 0.45, 0.18, yaw, 0.0, 0.0, geometry.KIND_DETECTED]
            self.session.put(contract.key_scene(), contract.encode_array(
                np.array([row]), stamp_ns=time.time_ns(), seq=seq, labels=["car9"]))
            time.sleep(0.05)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)


class Raw:
    """Every payload on a key expression, by key."""

    def __init__(self, session, expr: str) -> None:
        self.by_key: dict[str, list[bytes]] = {}
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(expr, self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.by_key.setdefault(str(sample.key_expr), []).append(sample.payload.to_bytes())

    def items(self, key: str) -> dict[str, list[dict]]:
        """The batches on ``key`` as vehicle id -> the messages it got."""
        out: dict[str, list[dict]] = {}
        with self._lock:
            payloads = list(self.by_key.get(key, []))
        for p in payloads:
            for vid, item in batch.split(p)[0]:
                out.setdefault(vid, []).append(json.loads(item))
        return out

    def close(self) -> None:
        self._sub.undeclare()


def test_batches_from_a_vehicle_process_are_served_bad_items_alone_rejected_per_vehicle_keys_kept(
        procs: Procs, tmp_path):
    import zenoh

    from revisor.transport import client_config

    _, hub = start_hub(procs, "--no-fusion")  # the test publishes the scene
    worker = procs.revisor("worker", "worker", "--connect", hub, "--map", "mcct_sandbox", "--name", "wb")
    procs.wait_line(worker, "worker:")
    vehicles = procs.revisor("vehicles", "vehicles", "--connect", hub, "--ids", "v0,v1,v2", "--name", "tg")
    session = zenoh.open(client_config(hub))
    double = raw = states = per_vehicle = None
    try:
        raw = Raw(session, f"{contract.PREFIX}/**")
        states = Recorder(session, contract.ALL_STATES)
        per_vehicle = Raw(session, contract.ALL_REVISED)
        double = BatchDouble(session)
        real = ("v0", "v1", "v2")

        def served() -> bool:
            procs.check_alive()
            got = raw.items(contract.key_batch_revised("tg"))
            tb = raw.items(contract.key_batch_revised("tb"))
            return (all(got.get(v) for v in real)
                    and all(len(tb.get(v, [])) >= 10 for v in ("t1", "t2", "t3"))
                    and len(per_vehicle.by_key.get(contract.key_revised("solo"), [])) >= 10)

        wait_until(served, 60.0, "commands for the real process, group tb and solo")
        # The real process's vehicles apply the worker's commands (their states name it) ...
        applied = wait_until(lambda: {vid for _, _, m in states.snapshot() if m.get("cmd_worker") == "wb"
                                      for vid in [m["id"]]} >= set(real), 20.0, "every vehicle applying")
        assert applied and states.batched > 0  # ... and their states came batched
        # The batched vehicles are answered only in their group's batch, solo only on its own key.
        assert not [k for k in per_vehicle.by_key if contract.vehicle_id_of(k) != "solo"]
        tb = raw.items(contract.key_batch_revised("tb"))
        assert "solo" not in tb and "solo" not in raw.items(contract.key_batch_revised("tg"))
        assert {m["status"] for m in tb["t1"] + tb["t2"]} <= {"passthrough", "revised"}
        assert all(m["worker"] == "wb" and m["mode"] == "full" for m in tb["t1"])
        # The bad nominal item: its vehicle gets the fallback naming the reason; the bad state item's
        # vehicle gets nothing (no good state ever): both rejected alone, logged.
        assert all(m["status"] == "fallback" and "rejected nominal" in m["reason"] for m in tb["t3"])
        assert "t4" not in tb
        solo = [json.loads(p) for p in per_vehicle.by_key[contract.key_revised("solo")]]
        assert solo[-1]["id"] == "solo" and solo[-1]["status"] in ("passthrough", "revised")
        log = procs.log_of(worker)
        assert "rejected state of t4" in log and "rejected nominal of t3" in log
        assert "malformed batch" in log and "not a vehicle id" in log
        assert worker.poll() is None and vehicles.poll() is None
    finally:
        for r in (double, raw, states, per_vehicle):
            if r is not None:
                r.close()
        session.close()
