"""Regression tests for the kills of issue 10 ("Why": one malformed message kills a process), pure and fast.

Each test is one row of the issue: a 401-digit number in a revised command (OverflowError killed a vehicle
process and its watchdog), deeply nested JSON (RecursionError), two array messages on an invented camera
with a deeply nested header (the fusion stopped for good), a state with a huge ``x_m`` / reach on a made-up
id (both camera bridges blanked); plus the bounds that keep a fuzzed process from growing (the rejection
log, the worker's forgotten vehicles, the perception's state table).
"""

from __future__ import annotations

import logging
import struct
import time

import numpy as np
import pytest

from hub.fusion_policy import FusionPolicy
from hub.fusion_service import FusionService
from hub.fuzz_payloads import ARRAY_MUTATIONS, MUTATIONS, families
from perception_bridge.camera import DetectorNoise, render_frame
from perception_bridge.process import StateTable, cameras_for_map
from revision_worker.cycle import WorkerCycle
from revision_worker.requests import parse_scene
from revisor import contract, messages
from revisor.errors import InputError
from revisor.fleet_scenarios import load_scenario
from revisor.maps import load_map
from revisor.reject_log import RejectLog, cause_of
from tests.membus import MemBus
from tests.test_fusion_policy import _put_frame, _scenes, frame
from vehicle_agents.agent import VehicleAgent

DEEP = 100_000
KINDS = [messages.State, messages.Nominal, messages.Revised, messages.ModeCommand, messages.SimControl,
         messages.WorkerStatus]


def _state(vid: str = "v0", **over) -> dict:
    return {"id": vid, "stamp_ns": time.time_ns(), "seq": 1, "schema": 1, "x_m": 3.0, "y_m": 1.0,
            "yaw_rad": 0.0, "speed_mps": 0.5, "length_m": 0.45, "width_m": 0.18, "wheelbase_m": 0.27, **over}


def _raw(obj: dict, field: str, literal: str) -> bytes:
    return contract.encode_json({**obj, field: "@@"}).replace(b'"@@"', literal.encode())


def test_a_401_digit_number_in_a_revised_command_is_a_rejection_not_a_dead_vehicle():
    sc = load_scenario("sandbox_fleet")
    agent = VehicleAgent(sc.vehicle("v0"), sc.road_map, 0.0)
    base = {"id": "v0", "stamp_ns": time.time_ns(), "seq": 1, "schema": 1, "accel_mps2": 0.5,
            "steer_rad": 0.0, "status": "revised"}
    for field in ("accel_mps2", "steer_rad", "seq", "stamp_ns", "min_h"):
        for digits in ("9" * 401, "-" + "9" * 401, "9" * 401 + ".5"):
            reason = agent.on_revised(_raw(base, field, digits), 0.0)
            assert reason and field in reason
    assert agent.revised is None
    assert agent.command(0.0)[0] == agent.params.accel_min_mps2  # the watchdog still brakes
    assert agent.on_revised(contract.encode_json(base), 0.0) is None  # and a good command still applies


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.__name__)
@pytest.mark.parametrize("opener,closer", [("[", "]"), ('{"a":', "}")])
def test_deeply_nested_json_is_rejected_by_every_decoder(kind, opener, closer):
    payload = b'{"x": ' + (opener * DEEP + "1" + closer * DEEP).encode() + b"}"
    with pytest.raises(InputError, match=r"nested too deeply|Expected|JSON"):
        messages.decode(payload, kind)
    with pytest.raises(InputError):
        contract.decode_json(payload)


def _array(head: bytes, body: bytes = b"") -> bytes:
    return struct.pack("<4sH", b"RVA1", len(head)) + head + body


def test_array_headers_with_wrong_shapes_dtypes_lengths_or_nesting_are_input_errors():
    deep = b'{"schema":1,"dtype":"<f8","shape":[0],"x":' + b"[" * 30_000 + b"]" * 30_000 + b"}"
    bad = [deep, b'{"schema":1,"dtype":"O","shape":[1]}', b'{"schema":1,"dtype":"V0","shape":[1]}',
           b'{"schema":1,"dtype":"<M8[ns]","shape":[1]}', b'{"schema":1,"dtype":"<f8","shape":[-1,-8]}',
           b'{"schema":1,"dtype":"<f8","shape":[1.5]}', b'{"schema":1,"dtype":"<f8","shape":[' + b"9" * 401
           + b"]}", b'{"schema":1,"dtype":"<f8","shape":[3],"labels":["a"]}', b"[1,2]", b"\xff\xfe"]
    for head in bad:
        with pytest.raises(InputError):
            contract.decode_array(_array(head, bytes(8)))
    with pytest.raises(InputError, match="bytes >"):
        head = b'{"schema":1,"dtype":"|u1","shape":[1]}'
        contract.decode_array(_array(head, bytes(contract.MAX_ARRAY_BYTES)))


def test_every_fuzz_mutation_is_rejected_by_the_typed_decoders():
    """What the fuzzer sends to a real vehicle's key never decodes: any accepted one would be a hole."""
    import random

    rng = random.Random(7)
    from hub.fuzz_payloads import _template

    for kind_name, kind in (("state", messages.State), ("nominal", messages.Nominal),
                            ("revised", messages.Revised), ("mode", messages.ModeCommand),
                            ("sim", messages.SimControl)):
        for mutate in MUTATIONS.values():
            for _ in range(30):
                with pytest.raises(InputError):
                    messages.decode(mutate(rng, _template(kind_name, "v0"), kind_name), kind)
    policy = FusionPolicy(cameras=["cam0"])
    for name, mutate in ARRAY_MUTATIONS.items():
        for _ in range(30):
            boxes, _sup, scene = (mutate(rng, kind, "cam0") for kind in ("boxes", "supplementary", "scene"))
            if name in ("nan_rows", "bad_labels", "bad_stamps"):  # well-framed: the consumers reject them
                good_sup = contract.encode_array(np.zeros((0, 5)), seq=1, stamp_ns=time.time_ns(),
                                                 resolution_m=0.02)
                assert not policy.offer_payloads("cam0", boxes, good_sup, time.time_ns()).accepted
                with pytest.raises((InputError, ValueError)):
                    parse_scene(*contract.decode_array(scene))
                continue
            with pytest.raises(InputError):
                contract.decode_array(boxes)
    fams = families(["v0"], ["cam0"])
    assert len(fams) == 11
    # The batch keys: an envelope that is not a batch, or a batch none of whose items decodes as its kind.
    from revisor import batch

    decoders = {"state": messages.State, "nominal": messages.Nominal, "revised": messages.Revised}
    (fleet,) = [f for f in fams if f.name == "fleet batches"]
    for _ in range(500):
        key, payload = fleet.next()
        kind, _group = batch.kind_of(key)
        try:
            items, _bad = batch.split(payload)
        except InputError:
            continue
        for _vid, item in items:
            with pytest.raises(InputError):
                messages.decode(item, decoders[kind])
    assert {"batch_items", "batch_envelope"} <= set(fleet.counts)


def test_an_invented_camera_with_a_nested_header_does_not_stop_the_fusion():
    """Issue 10: two such messages stopped the scene for good (the fleet in fallback until a hub restart)."""
    bus = MemBus()
    svc = FusionService(bus, ["cam0", "cam1"], rate_hz=20.0)  # type: ignore[arg-type]
    deep = _array(b'{"schema":1,"dtype":"<f8","shape":[0],"x":' + b"[" * 30_000 + b"]" * 30_000 + b"}")
    try:
        for cam in ("camX", "cam0"):  # an invented camera, and a real one, both with the nested header
            bus.put(contract.key_boxes(cam), deep)
            bus.put(contract.key_supplementary(cam), deep)
        for seq in (1, 2, 3):
            now = time.time_ns()
            _put_frame(bus, "cam0", seq, now)
            _put_frame(bus, "cam1", seq, now, x=1.01)
            time.sleep(0.06)
        scenes = _scenes(bus, 3)
        assert len(scenes) >= 3
        assert set(scenes[-1][1]["camera_stamps"]) == {"cam0", "cam1"}
        assert "camX" not in svc._raw_boxes  # not even stored
    finally:
        svc.close()


def test_a_lying_frame_widens_the_fusion_margin_for_one_frame_not_for_good():
    policy = FusionPolicy(cameras=["cam0"])
    t = 10**18
    (b, hb), (s, hs) = frame(1, t, res=1e4)
    assert policy.offer("cam0", (b, hb), (s, hs), t).accepted
    assert policy.resolution_m == 1e4
    (b, hb), (s, hs) = frame(2, t + 50_000_000, res=0.02)
    assert policy.offer("cam0", (b, hb), (s, hs), t + 50_000_000).accepted
    assert policy.resolution_m == 0.02


def test_a_made_up_vehicle_far_away_or_reaching_everywhere_does_not_blank_the_cameras():
    """Issue 10: a state with a huge x_m on a made-up id blanked both bridges for 11 s. The real vehicle
    stays in view, the huge one costs nothing, the one whose extras reach over the map is rejected."""
    table = StateTable(timeout_s=1.0)
    now = time.time_ns()
    huge = [[(-1e5, -1e5), (1e5, -1e5), (1e5, 1e5)]] * 64
    table.store(contract.key_state("v0"), contract.encode_json(_state("v0")), now)
    table.store(contract.key_state("fz1"), contract.encode_json(_state("fz1", x_m=1e6, y_m=-1e6)), now)
    table.store(contract.key_state("fz2"), contract.encode_json(_state("fz2", extras=huge)), now)
    table.store(contract.key_state("fz3"), _raw(_state("fz3"), "x_m", "1e308"), now)
    truths = table.truths(now)
    assert sorted(t.label for t in truths) == ["fz1", "v0"]
    assert table.rejected == 2
    assert contract.key_state("fz2") not in table._raw  # a rejected payload is not parsed again
    cams = cameras_for_map(load_map("mcct_sandbox"))
    t0 = time.perf_counter()
    frames = [render_frame(c, truths, noise=DetectorNoise(0, 0, 0)) for c in cams]
    assert time.perf_counter() - t0 < 0.2
    assert "v0" in [lb for f in frames for lb in f.truth_labels]


def test_a_second_publisher_and_an_invented_vehicle_are_reported(caplog):
    table = StateTable(timeout_s=1.0)
    table.known = {"v0"}
    key = contract.key_state("v0")
    for i, seq in enumerate((10, 11, 5, 12, 6)):  # two publishers interleaved: seq goes back
        now = time.time_ns() + i
        table.store(key, contract.encode_json(_state("v0", seq=seq)), now)
        table.truths(now)
    table.store(contract.key_state("fz9"), contract.encode_json(_state("fz9")), time.time_ns())
    with caplog.at_level(logging.WARNING):
        table.truths(time.time_ns())
    assert table.reports["seq_back"] == 2
    assert table.reports["unknown_vehicle"] == 1
    assert "second publisher" in caplog.text or table.rejects.total >= 2


def test_the_rejection_log_logs_each_cause_once_and_stays_bounded():
    lines: list[str] = []

    class Sink(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            lines.append(record.getMessage())

    logger = logging.getLogger("test.rejects")
    logger.addHandler(sink := Sink())
    logger.propagate = False
    clock = [0.0]
    rl = RejectLog(logger, burst=5, lines_per_s=0.5, summary_s=10.0, max_causes=50, clock=lambda: clock[0])
    try:
        for i in range(10_000):
            clock[0] = i * 0.001  # 10 s of a flood at 1000/s
            rl.reject(f"state of fz{i % 3000:x}", f"payload of {i} bytes > 1048576")
            rl.reject("revised", "nested too deeply")
    finally:
        logger.removeHandler(sink)
    assert rl.total == 20_000
    assert len(lines) <= 5 + 10 * 0.5 + 2  # the burst, the refill, the summaries
    assert sum("nested too deeply" in line for line in lines) == 1
    assert len(rl.counts()) <= 50
    assert cause_of("payload of 1048577 bytes for 'fz1'") == cause_of("payload of 9 bytes for 'v2'")


def test_the_worker_forgets_vehicles_it_has_not_heard_of_for_a_while():
    cycle = WorkerCycle(None, warn=lambda m: None)
    for i in range(100):
        cycle.set_state(f"fz{i}", None, rx_ns=i, error="bad")
    assert len(cycle.vehicle_ids()) == 100
    cycle.step(40_000_000_000)
    assert cycle.vehicle_ids() == []
    np.testing.assert_equal(cycle.stats["rejected"], 100)


class _Liveliness:
    """What a worker uses of ``session.liveliness()`` (tokens, a subscriber), doing nothing."""

    class _Entity:
        def undeclare(self) -> None:
            pass

    def declare_subscriber(self, *args, **kwargs):
        return self._Entity()

    def declare_token(self, *args, **kwargs):
        return self._Entity()


def test_the_worker_process_forgets_invented_vehicle_ids_and_keeps_at_most_max_slots():
    """The worker's own record of the vehicles heard of (``_known``, which the pool hashes every cycle) and
    the raw messages it parks for other workers' vehicles are bounded like the core's slots: silent for
    ``FORGET_NS``, or the least recently heard beyond ``MAX_SLOTS``, an id is forgotten."""
    from revision_worker import process
    from revision_worker.cycle import FORGET_NS, MAX_SLOTS
    from tests.membus import Sample

    bus = MemBus()
    bus.liveliness = _Liveliness
    worker = process.Worker(bus, load_map("long_loop"), warmup_s=0.0)
    try:
        for i in range(MAX_SLOTS + 300):  # a fuzzer's invented ids, then one real vehicle, heard last
            worker._on_state(Sample(contract.key_state(f"fz{i}"), b"{}"))
        worker._on_nominal(Sample(contract.key_nominal("v0"), contract.encode_json({"accel_mps2": 0.0})))
        worker._intake()  # (not serving yet: all parked)
        assert len(worker._known) == MAX_SLOTS + 301 and len(worker._parked_states) == MAX_SLOTS + 300
        worker._update_serving(time.monotonic())
        assert len(worker._known) == MAX_SLOTS and "v0" in worker._known
        assert "fz0" not in worker._known and f"fz{MAX_SLOTS + 299}" in worker._known  # the oldest went
        assert set(worker._parked_states) <= set(worker._known)
        gone = worker._forget_silent(time.time_ns() + FORGET_NS + 1)  # then all fall silent
        assert len(gone) == MAX_SLOTS and not worker._known
        assert not worker._parked_states and not worker._parked_nominals
        worker._on_state(Sample(contract.key_state("v0"), b"{}"))  # heard again: known again
        assert list(worker._known) == ["v0"]
    finally:
        worker.close()
