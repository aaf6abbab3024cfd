"""Laws of the fusion policy (hub.fusion_policy: pairing, triggering, staleness, the scene header), pure and
on a fake clock; and the thin node around it (hub.fusion_service) wired to an in-memory bus."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from hub.fusion import FusionParams, fuse
from hub.fusion_policy import ACCEPTED, DUPLICATE, REJECTED, WAITING, FusionPolicy
from hub.fusion_service import FusionService
from hub.tracking import TrackerParams
from revisor import contract, geometry
from tests.membus import MemBus, key_matches

MS = 1_000_000
T0 = 10**18  # wall-clock ns
RATE_HZ = 20.0
TIMEOUT_NS = 25 * MS  # half a period at 20 Hz
MAX_AGE_NS = 200 * MS


def frame(seq: int, stamp_ns: int, n_boxes: int = 1, res: float | None = 0.02, x: float = 1.0,
          sup_seq: int | None = None):
    """A camera frame as two decoded messages: ``(boxes, header), (supplementary, header)``."""
    boxes = np.zeros((n_boxes, 8))
    boxes[:, 0] = x + 0.01 * np.arange(n_boxes)
    boxes[:, 1] = 1.0
    boxes[:, 2:4] = (0.4, 0.2)
    labels = ["v1"] + [""] * (n_boxes - 1) if n_boxes else []
    sup = np.array([[x + 3.0, 2.0, 0.1, 0.1, 0.0]])
    hb = {"seq": seq, "stamp_ns": stamp_ns, "labels": labels}
    hs = {"seq": seq if sup_seq is None else sup_seq, "stamp_ns": stamp_ns}
    if res is not None:
        hs["resolution_m"] = res
    return (boxes, hb), (sup, hs)


def offer(policy: FusionPolicy, cam: str, seq: int, stamp_ns: int, now_ns: int, **kw):
    return policy.offer(cam, *frame(seq, stamp_ns, **kw), now_ns)


def fusions_of_rounds(cams, order, rounds, start_ns=T0, step_ns=MS):
    """The decisions ``(trigger, FuseNow)`` per round when, every round, every camera delivers frame
    ``seq = round`` (in ``order``), each offer followed by a poll, then all stored frames are offered again
    (the node re-offers what it holds), and the node wakes at its deadline (``trigger = "timeout"``)."""
    policy = FusionPolicy(rate_hz=RATE_HZ)
    now = start_ns
    per_round = []
    for r in range(1, rounds + 1):
        got = []
        stamp = now  # the round's capture time, the same for all cameras
        for i in order:
            now += step_ns
            assert offer(policy, cams[i], r, stamp, now).status == ACCEPTED
            d = policy.poll(now)
            if d is not None:
                got.append((i, d))
        for i in order:  # the same frames again: duplicates
            assert offer(policy, cams[i], r, stamp, now).status == DUPLICATE
            assert policy.poll(now) is None
        if policy.pending:
            now += policy.wait_ns(now)
            d = policy.poll(now)
            assert d is not None
            got.append(("timeout", d))
        per_round.append(got)
        now += 40 * MS
    return per_round


# ------------------------------------------------------------------------------------------ the stamp
stamps = st.dictionaries(st.sampled_from(["cam0", "cam1", "cam2", "cam3", "cam4"]),
                         st.integers(-400 * MS, 50 * MS), min_size=1)


@settings(max_examples=60, deadline=None)
@given(stamps)
def test_a_scene_is_never_stamped_newer_than_its_oldest_camera_frame(ages):
    policy = FusionPolicy(rate_hz=RATE_HZ)
    now = T0
    for seq, (cam, age) in enumerate(ages.items(), 1):
        offer(policy, cam, seq, now - age, now)
    d = policy.decide(now)
    fresh = {c: now - a for c, a in ages.items() if a <= 200 * MS}
    if not fresh:
        assert d is None  # no fresh camera: no scene at all, not an empty one
        return
    assert d is not None
    h = d.header
    assert h.camera_stamps == fresh
    assert h.stamp_ns == min(fresh.values())
    assert all(h.stamp_ns <= o.stamp_ns for o in d.observations)
    # The same scene as the fusion math gives over all the latest frames (the service's old way).
    old = fuse(list(policy.frames.values()), now, d.params)
    new = fuse(d.observations, d.now_ns, d.params)
    assert (old.stamp_ns, old.camera_stamps, old.dropped) == (h.stamp_ns, h.camera_stamps, h.dropped)
    np.testing.assert_array_equal(old.obstacles, new.obstacles)
    assert old.labels == new.labels


def test_a_stale_camera_is_dropped_and_named_with_its_stamp():
    policy = FusionPolicy(rate_hz=RATE_HZ)
    offer(policy, "cam0", 1, T0 - 10 * MS, T0)
    offer(policy, "cam1", 1, T0 - 201 * MS, T0)  # delivered now, but the frame itself is old
    offer(policy, "cam2", 1, T0 - 200 * MS, T0)  # exactly at the limit: still fresh
    d = policy.decide(T0)
    assert d is not None
    assert d.header.dropped == {"cam1": T0 - 201 * MS}
    assert set(d.header.camera_stamps) == {"cam0", "cam2"}
    assert [o.camera for o in d.observations] == ["cam0", "cam2"]
    assert d.header.stamp_ns == T0 - 200 * MS
    # Later the fresh ones age out too; with none fresh there is no scene.
    later = policy.decide(T0 + 180 * MS)
    assert later.header.camera_stamps == {"cam0": T0 - 10 * MS}
    assert later.header.dropped == {"cam1": T0 - 201 * MS, "cam2": T0 - 200 * MS}
    assert policy.decide(T0 + 300 * MS) is None


# ------------------------------------------------------------------------------------------ triggering
@settings(max_examples=60, deadline=None)
@given(st.integers(1, 5).flatmap(lambda n: st.tuples(st.just(n), st.permutations(range(n)))),
       st.integers(1, 4))
def test_one_seq_from_all_active_cameras_triggers_exactly_one_fusion(n_order, rounds):
    n, order = n_order
    cams = [f"cam{i}" for i in range(n)]
    per_round = fusions_of_rounds(cams, list(order), rounds)
    # Round 1, at start-up: nobody is active yet, so the first frame fuses at once and the others (not
    # waited for, each one the first of its camera) follow at the timeout.
    assert [t for t, _ in per_round[0]] == [order[0]] + (["timeout"] if n > 1 else [])
    # Every later round, all cameras active: exactly one fusion, when the last one delivers, with every
    # camera's frame of that round.
    for r, got in enumerate(per_round[1:], 2):
        assert len(got) == 1, (r, got)
        trigger, d = got[0]
        assert trigger == order[-1]
        assert sorted(d.header.camera_stamps) == sorted(cams)
        assert all(o.stamp_ns == d.header.stamp_ns for o in d.observations)


def test_a_frame_is_complete_only_when_both_halves_carry_its_seq():
    policy = FusionPolicy(rate_hz=RATE_HZ)
    v = offer(policy, "cam0", 2, T0, T0, sup_seq=1)
    assert v.status == WAITING and not v.rejected
    assert policy.pending == frozenset() and policy.poll(T0 + TIMEOUT_NS) is None
    assert offer(policy, "cam0", 2, T0, T0).status == ACCEPTED


def test_a_late_camera_does_not_block_the_others_past_the_timeout():
    policy = FusionPolicy(rate_hz=RATE_HZ)
    for cam in ("cam0", "cam1", "cam2"):
        offer(policy, cam, 1, T0, T0)
    assert policy.poll(T0) is not None  # round 1
    t = T0 + 50 * MS
    offer(policy, "cam0", 2, t, t)
    offer(policy, "cam1", 2, t, t)  # cam2 is late
    assert policy.poll(t) is None
    assert policy.wait_s(t) == pytest.approx(0.025)
    assert policy.poll(t + TIMEOUT_NS - 1) is None
    assert policy.wait_s(t + 10 * MS) == pytest.approx(0.015)
    d = policy.poll(t + TIMEOUT_NS)
    assert d is not None
    # cam2's last frame is still fresh: it is used, and it makes the scene's stamp.
    assert d.header.camera_stamps == {"cam0": t, "cam1": t, "cam2": T0}
    assert d.header.stamp_ns == T0
    assert policy.poll(t + TIMEOUT_NS) is None  # once
    assert policy.wait_s(t + TIMEOUT_NS) == pytest.approx(1 / RATE_HZ)  # idle: a period


def test_a_dead_camera_stops_counting_as_active():
    policy = FusionPolicy(rate_hz=RATE_HZ)
    offer(policy, "cam0", 1, T0, T0)
    offer(policy, "cam1", 1, T0, T0)
    policy.poll(T0)
    t = T0 + 201 * MS  # cam1 has been silent for longer than max_age: no longer waited for
    offer(policy, "cam0", 2, t, t)
    assert policy.active(t) == {"cam0"}
    d = policy.poll(t)
    assert d is not None and d.header.dropped == {"cam1": T0}


def test_a_clock_stepping_back_does_not_hold_the_fusion():
    policy = FusionPolicy(rate_hz=RATE_HZ)
    offer(policy, "cam0", 1, T0, T0)
    offer(policy, "cam1", 1, T0, T0)
    policy.poll(T0)
    offer(policy, "cam0", 2, T0 + 50 * MS, T0 + 50 * MS)
    assert policy.wait_s(T0 + 40 * MS) == 0.0
    assert policy.poll(T0 + 40 * MS) is not None


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["a", "b", "c"]), st.integers(0, 60 * MS)), max_size=40))
@example([("b", 0), ("a", 0), ("a", 20_929_754), ("a", 4_070_245)])  # a deadline 1 ns short in float s
def test_any_arrival_pattern_fuses_once_per_new_frame_round_and_never_waits_past_the_timeout(arrivals):
    """Fake-clock run of the node's loop: a fusion is never due for longer than the timeout, and each
    fusion uses only what was offered (every decision is backed by at least one new frame)."""
    policy = FusionPolicy(rate_hz=RATE_HZ)
    now, seq = T0, {}
    for cam, dt in arrivals:
        deadline = now + policy.wait_ns(now)  # exact: float seconds at 1e18 ns lose the last ns
        if policy.pending and now + dt >= deadline:  # the node wakes at its deadline
            d = policy.poll(deadline)
            assert d is not None, "a pending frame waited past the timeout"
            assert policy.pending == frozenset()
        now += dt
        seq[cam] = seq.get(cam, 0) + 1
        assert offer(policy, cam, seq[cam], now, now).accepted
        before = policy.pending
        d = policy.poll(now)
        if d is not None:
            assert before and cam in before
            assert d.header.stamp_ns <= min(d.header.camera_stamps.values())
            assert policy.poll(now) is None


# ------------------------------------------------------------------------------------------ bad input
json_values = st.sampled_from([None, True, 0, 1, -5, 2**70, 1.5, float("nan"), float("inf"), "", "x",
                                [], ["v1"], [""], [1], {}, {"a": 1}])
headers = st.dictionaries(st.sampled_from(["seq", "stamp_ns", "labels", "resolution_m", "x"]), json_values)
arrays = st.sampled_from([np.zeros((1, 8)), np.zeros((2, 7)), np.zeros(8), np.array(3.0), np.zeros((0, 8)),
                          np.full((1, 8), np.nan), np.zeros((1, 5)), np.zeros((3,)), np.array(["x"]),
                          np.full((1, 8), -1.0), np.zeros((2, 5), dtype=np.int8)])
cam_ids = st.sampled_from(["cam0", "", "a/b", "*", "cam$", 7, None])


@settings(max_examples=150, deadline=None)
@given(cam_ids, arrays, headers | json_values, arrays, headers | json_values)
def test_malformed_input_never_raises_out_of_the_policy(cam, b, hb, s, hs):
    policy = FusionPolicy(rate_hz=RATE_HZ)
    v = policy.offer(cam, (b, hb), (s, hs), T0)
    assert v.status in (ACCEPTED, WAITING, DUPLICATE, REJECTED)
    if v.rejected:
        assert v.reason
        assert policy.frames == {} and policy.pending == frozenset()
    if v.accepted:
        assert policy.decide(T0 + 1) is not None or policy.frames[cam].stamp_ns < T0 - MAX_AGE_NS


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=64) | st.builds(lambda h: contract._HDR.pack(contract._MAGIC, len(h)) + h,
                                          st.binary(max_size=40)))
def test_undecodable_payloads_are_rejected_with_a_reason(raw):
    policy = FusionPolicy(rate_hz=RATE_HZ)
    good = contract.encode_array(np.zeros((0, 5)), seq=1, stamp_ns=T0)
    for v in (policy.offer_payloads("cam0", raw, good, T0), policy.offer_payloads("cam0", good, raw, T0)):
        assert v.rejected and v.reason


@pytest.mark.parametrize(("mutate", "reason"), [
    (lambda hb, hs: hb.update(stamp_ns=1.5e18) or hs, "integers"),
    (lambda hb, hs: hb.update(stamp_ns=True) or hs, "integers"),
    (lambda hb, hs: hb.pop("seq") and hs.pop("seq"), "integers"),
    (lambda hb, hs: hb.update(labels="v1"), "labels"),
    (lambda hb, hs: hb.update(labels=["v1", "v2"]), "labels"),
    (lambda hb, hs: hs.update(resolution_m=float("inf")), "resolution_m"),
    (lambda hb, hs: hb.update(pos_sigma_m=-0.01), "pos_sigma_m"),
    (lambda hb, hs: hb.update(pos_sigma_m="5 mm"), "pos_sigma_m"),
])
def test_malformed_frames_are_rejected_with_their_reason(mutate, reason):
    (b, hb), (s, hs) = frame(1, T0)
    mutate(hb, hs)
    v = FusionPolicy().offer("cam0", (b, hb), (s, hs), T0)
    assert v.rejected and reason in v.reason


def test_the_tracker_takes_the_noisiest_detector_and_the_grid_scale():
    """Tracker tuning from what the cameras say: their ``pos_sigma_m``, the map's scale from their grid
    (0.2 m x scale); full size with the detector's default noise before any camera said anything."""
    policy = FusionPolicy()
    assert policy.tracker_params() == TrackerParams.for_scale(1.0)
    for cam, sigma in (("cam0", 0.004), ("cam1", 0.006)):
        (b, hb), (s, hs) = frame(1, T0)
        hb["pos_sigma_m"] = sigma
        assert policy.offer(cam, (b, hb), (s, hs), T0).accepted
    p = policy.tracker_params()
    want = TrackerParams.for_scale(0.1, pos_sigma_m=0.006, resolution_m=0.02)
    assert p.pos_sigma_m == 0.006 and p.grid_sigma_m == pytest.approx(0.02)
    assert p.speed_sigma0_mps == pytest.approx(want.speed_sigma0_mps)
    assert p.jerk_psd == pytest.approx(want.jerk_psd)


def test_bad_and_unknown_camera_ids_are_rejected():
    anyone = FusionPolicy()
    assert anyone.offer("cam9", *frame(1, T0), T0).accepted  # default: cameras are whoever publishes
    for bad in ("", "a/b", "cam*", None):
        assert anyone.offer(bad, *frame(1, T0), T0).rejected
    fixed = FusionPolicy(cameras=["cam0", "cam1"])
    v = fixed.offer("cam9", *frame(1, T0), T0)
    assert v.rejected and "unknown camera" in v.reason
    assert fixed.offer("cam1", *frame(1, T0), T0).accepted


def test_the_coarsest_grid_widens_the_absorption_margin():
    policy = FusionPolicy(FusionParams(absorb_margin_m=0.04))
    offer(policy, "cam0", 1, T0, T0, res=0.01)
    assert policy.decide(T0).params.absorb_margin_m == 0.04
    assert policy.decide(T0).header.resolution_m == 0.01
    offer(policy, "cam1", 1, T0, T0, res=0.2)
    offer(policy, "cam2", 1, T0, T0, res=0.05)
    d = policy.decide(T0)
    assert d.params.absorb_margin_m == pytest.approx(0.4)
    assert d.header.resolution_m == 0.2
    assert FusionPolicy().offer("c", *frame(1, T0, res=None), T0).accepted
    bare = FusionPolicy()
    bare.offer("c", *frame(1, T0, res=None), T0)
    assert bare.decide(T0).header.resolution_m is None


def test_bad_rates_are_refused():
    for rate in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError):
            FusionPolicy(rate_hz=rate)


def test_the_policy_loads_no_middleware():
    code = "import sys, hub.fusion_policy; sys.exit('zenoh' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


# ------------------------------------------------------------------------------------------ the node
def test_membus_key_expressions():
    assert key_matches("revisor/perception/*/boxes", "revisor/perception/cam0/boxes")
    assert not key_matches("revisor/perception/*/boxes", "revisor/perception/a/b/boxes")
    assert key_matches("revisor/**", "revisor/a/b") and key_matches("revisor/**", "revisor")
    assert not key_matches("revisor/*", "revisor")


def _put_frame(bus: MemBus, cam: str, seq: int, stamp_ns: int, **kw) -> None:
    (b, hb), (s, hs) = frame(seq, stamp_ns, **kw)
    bus.put(contract.key_boxes(cam), contract.encode_array(b, **hb))
    bus.put(contract.key_supplementary(cam), contract.encode_array(s, **hs))


def _scenes(bus: MemBus, n: int, timeout_s: float = 2.0):
    deadline = time.monotonic() + timeout_s
    while len(bus.published(contract.key_scene())) < n and time.monotonic() < deadline:
        time.sleep(0.005)
    return [contract.decode_array(p) for p in bus.published(contract.key_scene())]


def test_the_service_fuses_on_new_frames_only_and_skips_garbage(caplog):
    bus = MemBus()
    svc = FusionService(bus, rate_hz=RATE_HZ)  # type: ignore[arg-type]
    try:
        bus.put(contract.key_boxes("camX"), b"RVA1 garbage")
        empty = contract.encode_array(np.zeros((0, 5)), seq=1, stamp_ns=1)
        bus.put(contract.key_supplementary("camX"), empty)
        now = time.time_ns()
        _put_frame(bus, "cam0", 1, now - 10 * MS)
        _put_frame(bus, "cam1", 1, now - 20 * MS, x=1.01)
        assert len(_scenes(bus, 1)) >= 1
        time.sleep(0.1)
        _put_frame(bus, "cam0", 2, time.time_ns())
        _put_frame(bus, "cam1", 2, time.time_ns())
        time.sleep(0.1)
        scenes = _scenes(bus, 2)
        time.sleep(0.2)  # no new frame: no new scene (event-driven, no timer)
        assert len(_scenes(bus, 0)) == len(scenes) <= 4
        obstacles, h = scenes[-1]
        assert h["camera_stamps"].keys() == {"cam0", "cam1"}  # camX's garbage never made it in
        assert h["stamp_ns"] == min(h["camera_stamps"].values())
        # One vehicle seen by two cameras, one supplementary box: two tracks, the same over the scenes.
        assert h["labels"] == ["t1", "t2"] and all(x["labels"] == h["labels"] for _, x in scenes)
        assert obstacles.shape == (2, len(geometry.SCENE_COLUMNS))
        assert list(obstacles[:, 7]) == [geometry.KIND_DETECTED, geometry.KIND_SUPPLEMENTARY]
        assert [x["seq"] for _, x in scenes] == list(range(1, len(scenes) + 1))
        assert h["resolution_m"] == 0.02 and h["dropped"] == {}
        assert h["fused_ns"] >= h["stamp_ns"]
        assert "rejected frame of camera camX" in caplog.text
    finally:
        svc.close()
    assert svc.fused_count == len(bus.published(contract.key_scene()))
