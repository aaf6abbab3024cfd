"""Laws of the revision worker's pure cycle (``revision_worker.cycle.WorkerCycle``): no network, no clock.

The same rules the worker process lives by (``tests/test_worker_process.py`` checks them over a real
router): stale inputs give the fallback, a silent planner gets nothing, a rejected nominal gets a fallback
naming why, mode off passes the nominal, the batch falls back to one-by-one, shards split the fleet.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from revision_worker import cycle as cycle_module
from revision_worker.cycle import WorkerCycle
from revision_worker.requests import RoadWindows, parse_nominal, parse_scene, parse_state, shard_of
from revisor import geometry
from revisor.contract import MODES
from revisor.maps import load_map

SANDBOX = load_map("mcct_sandbox")
ROADS = RoadWindows(SANDBOX)
ROAD = SANDBOX.roads["loop"].path
LANE_D_M = -0.2  # the outer lane's centre
ACCEL_MIN = -3.0
STALE_MS = 200.0
NOW = 10**18
MS = 10**6
STALE_NS = int(STALE_MS * MS)
ENVELOPE = ("id", "stamp_ns", "seq", "schema")
TELEMETRY = ("mode", "solve_us", "perception_stamp_ns", "scene_seq", "nominal_seq", "nominal_stamp_ns",
             "nominal", "worker")
SHARD_IDS = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789_-", min_size=1, max_size=12)


def _pose_state_msg(s_m: float, speed: float = 1.0) -> dict:
    x, y, yaw = ROAD.pose_at(s_m, LANE_D_M)
    return {"x_m": x, "y_m": y, "yaw_rad": yaw, "speed_mps": speed, "length_m": 0.45, "width_m": 0.18,
            "wheelbase_m": 0.27, "limits": {"accel_min_mps2": ACCEL_MIN, "accel_max_mps2": 1.5,
                                            "steer_max_rad": 0.5}}


def _state(vid: str, s_m: float, stamp_ns: int | None = NOW, speed: float = 1.0):
    msg = _pose_state_msg(s_m, speed)
    if stamp_ns is not None:
        msg["stamp_ns"] = stamp_ns
    return parse_state(msg, vid)


def _nominal(vid: str, accel: float = 0.5, steer: float = 0.0, stamp_ns: int | None = NOW, seq: int = 7):
    msg = {"accel_mps2": accel, "steer_rad": steer, "seq": seq}
    if stamp_ns is not None:
        msg["stamp_ns"] = stamp_ns
    return parse_nominal(msg, vid)


def _scene(rows=(), labels=(), stamp_ns: int = NOW, seq: int = 3, tracked: bool = False):
    """Boxes (s_m, d_m, vx, vy) on the loop as the fused scene message decodes (``tracked``: with the
    tracker's motion columns, zero acceleration, sigmas 0.05 m/s and 0.5 m/s^2)."""
    boxes = []
    for s_m, d_m, vx, vy in rows:
        x, y, yaw = ROAD.pose_at(s_m, d_m)
        motion = [0.0, 0.0, 0.05, 0.5] if tracked else []
        boxes.append([x, y, 0.45, 0.18, yaw, vx, vy, geometry.KIND_DETECTED, *motion])
    n = len(geometry.SCENE_COLUMNS if tracked else geometry.BOX_COLUMNS)
    arr = np.array(boxes, dtype=float).reshape(-1, n)
    return parse_scene(arr, {"labels": list(labels), "stamp_ns": stamp_ns, "seq": seq, "resolution_m": 0.02})


def _cycle(**kw) -> tuple[WorkerCycle, list[str]]:
    warnings: list[str] = []
    kw.setdefault("stale_ms", STALE_MS)
    return WorkerCycle(ROADS, warn=warnings.append, **kw), warnings


def _ready(vid: str = "v2", s_m: float = 23.0, *, scene=True, **kw) -> tuple[WorkerCycle, list[str]]:
    """A cycle with one vehicle alone on its stretch of road, fresh state, nominal and scene."""
    cyc, warnings = _cycle(**kw)
    cyc.set_state(vid, _state(vid, s_m), NOW)
    cyc.set_nominal(vid, _nominal(vid), NOW)
    if scene:
        cyc.set_scene(_scene(), NOW)
    return cyc, warnings


def _only(out: list[tuple[str, dict]], vid: str) -> dict:
    assert [v for v, _ in out] == [vid], out
    return out[0][1]


# ------------------------------------------------------------------------------------------ pass, telemetry
def test_a_safe_nominal_passes_with_the_telemetry_and_without_an_envelope():
    cyc, warnings = _ready(name="1of3", shard=(shard_of("v2", 3), 3))
    body = _only(cyc.step(NOW + 10 * MS), "v2")
    assert body["status"] == "passthrough" and body["accel_mps2"] == 0.5 and body["steer_rad"] == 0.0
    assert all(k in body for k in TELEMETRY) and not any(k in body for k in ENVELOPE)
    assert body["mode"] == "full" and body["worker"] == "1of3"
    assert body["nominal"] == {"accel_mps2": 0.5, "steer_rad": 0.0}
    assert body["nominal_seq"] == 7 and body["nominal_stamp_ns"] == NOW
    assert body["perception_stamp_ns"] == NOW and body["scene_seq"] == 3
    assert isinstance(body["solve_us"], float) and body["solve_us"] >= 0
    assert len(body["road_barriers"]) == 2 and body.get("reason") is None
    assert cyc.stats["cycles"] == 1 and cyc.stats["commands"] == 1 and cyc.stats["fallback"] == 0
    assert not warnings


def test_the_request_of_the_last_step_is_kept():
    cyc, _ = _ready()
    cyc.step(NOW)
    req = cyc.last_requests()["v2"]
    assert req["mode"] == "full" and req["nominal"] == {"accel_mps2": 0.5, "steer_rad": 0.0}
    assert "road" in req and req["obstacles"].shape == (0, len(geometry.TRACKED_OBSTACLE_COLUMNS))
    cyc.set_nominal("v2", _nominal("v2", stamp_ns=NOW - 10 * STALE_NS), NOW - 10 * STALE_NS)
    cyc.step(NOW)
    assert cyc.last_requests() == {}  # no command, no request


def test_without_roads_the_request_has_no_road():
    cyc = WorkerCycle(None, stale_ms=STALE_MS)
    cyc.set_state("v2", _state("v2", 23.0), NOW)
    cyc.set_nominal("v2", _nominal("v2"), NOW)
    cyc.set_scene(_scene(), NOW)
    body = _only(cyc.step(NOW), "v2")
    assert body["status"] == "passthrough" and "road" not in cyc.last_requests()["v2"]


# ------------------------------------------------------------------------------------------ staleness
@settings(max_examples=25, deadline=None)
@given(age_ms=st.floats(min_value=STALE_MS + 1, max_value=100 * STALE_MS), mode=st.sampled_from(["obstacles",
                                                                                                  "full"]))
def test_a_stale_ego_state_gives_the_fallback(age_ms, mode):
    cyc, _ = _ready(mode=mode)
    now = NOW + int(age_ms * MS)
    cyc.set_nominal("v2", _nominal("v2", stamp_ns=now), now)
    cyc.set_scene(_scene(stamp_ns=now), now)
    body = _only(cyc.step(now), "v2")
    assert body["status"] == "fallback" and body["reason"].startswith("stale ego state")
    assert body["accel_mps2"] == ACCEL_MIN and abs(body["steer_rad"]) < 0.5
    assert cyc.stats["fallback"] == 1


@settings(max_examples=25, deadline=None)
@given(age_ms=st.floats(min_value=0, max_value=STALE_MS - 1))
def test_a_fresh_ego_state_is_not_stale(age_ms):
    cyc, _ = _ready()
    body = _only(cyc.step(NOW + int(age_ms * MS)), "v2")
    assert body["status"] == "passthrough"


def test_a_state_without_stamp_ages_from_its_arrival():
    cyc, _ = _ready()
    cyc.set_state("v2", _state("v2", 23.0, stamp_ns=None), NOW - 2 * STALE_NS)
    assert _only(cyc.step(NOW), "v2")["reason"].startswith("stale ego state")


def test_a_rejected_state_keeps_the_previous_one_which_ages_into_stale():
    cyc, warnings = _ready()
    for _ in range(3):
        cyc.set_state("v2", None, NOW + MS, "state of v2: field 'x_m' is not finite (nan)")
    assert cyc.stats["rejected"] == 3 and len(warnings) == 1 and "rejected state of v2" in warnings[0]
    assert _only(cyc.step(NOW + 10 * MS), "v2")["status"] == "passthrough"
    later = NOW + 2 * STALE_NS
    cyc.set_nominal("v2", _nominal("v2", stamp_ns=later), later)
    cyc.set_scene(_scene(stamp_ns=later), later)
    assert _only(cyc.step(later), "v2")["reason"].startswith("stale ego state")


@pytest.mark.parametrize("mode", ["obstacles", "full"])
def test_no_scene_gives_the_stale_perception_fallback(mode):
    cyc, _ = _ready(scene=False, mode=mode)
    body = _only(cyc.step(NOW), "v2")
    assert body["status"] == "fallback" and body["reason"] == "stale perception (no scene received)"
    assert body["accel_mps2"] == ACCEL_MIN
    assert body["perception_stamp_ns"] is None and body["scene_seq"] is None


@settings(max_examples=25, deadline=None)
@given(age_ms=st.floats(min_value=STALE_MS + 1, max_value=100 * STALE_MS))
def test_a_stale_scene_gives_the_stale_perception_fallback(age_ms):
    cyc, _ = _ready()
    now = NOW + int(age_ms * MS)
    cyc.set_state("v2", _state("v2", 23.0, stamp_ns=now), now)
    cyc.set_nominal("v2", _nominal("v2", stamp_ns=now), now)
    body = _only(cyc.step(now), "v2")
    assert body["status"] == "fallback" and body["reason"].startswith("stale perception (")
    assert f"> {STALE_MS:.0f} ms" in body["reason"] and body["accel_mps2"] == ACCEL_MIN
    assert body["perception_stamp_ns"] == NOW  # the telemetry names the scene it judged


def test_a_rejected_scene_keeps_the_previous_one_and_warns_once():
    cyc, warnings = _ready()
    for _ in range(2):
        cyc.set_scene(None, NOW, "bad magic")
    assert cyc.stats["rejected"] == 2 and warnings == ["rejected scene: bad magic"]
    assert _only(cyc.step(NOW), "v2")["status"] == "passthrough"


@settings(max_examples=25, deadline=None)
@given(age_ms=st.floats(min_value=STALE_MS + 1, max_value=100 * STALE_MS), stamped=st.booleans(),
       mode=st.sampled_from(MODES))
def test_a_stale_nominal_gets_no_command(age_ms, stamped, mode):
    cyc, _ = _ready(mode=mode)
    then = NOW - int(age_ms * MS)
    cyc.set_nominal("v2", _nominal("v2", stamp_ns=then if stamped else None), then)
    assert cyc.step(NOW) == []
    assert cyc.stats["cycles"] == 1 and cyc.stats["commands"] == 0


def test_a_nominal_that_arrived_late_but_fresh_is_answered():
    cyc, _ = _ready()
    # Received long ago but stamped now (a clock detail): only both being old silences the vehicle.
    cyc.set_nominal("v2", _nominal("v2", stamp_ns=NOW), NOW - 10 * STALE_NS)
    assert _only(cyc.step(NOW), "v2")["status"] == "passthrough"


# ------------------------------------------------------------------------------------------ bad input
def test_a_nominal_from_an_unknown_vehicle_gets_no_command_and_one_warning():
    cyc, warnings = _ready()
    cyc.set_nominal("ghost", _nominal("ghost"), NOW)
    for _ in range(3):
        out = cyc.step(NOW)
        assert [v for v, _ in out] == ["v2"]
    assert len(warnings) == 1 and "unknown vehicle ghost" in warnings[0]


@settings(max_examples=15, deadline=None)
@given(mode=st.sampled_from(MODES), why=st.text(min_size=1, max_size=30))
def test_a_rejected_nominal_gets_a_fallback_naming_why_and_others_are_served(mode, why):
    cyc, warnings = _ready(mode=mode)
    cyc.set_state("v3", _state("v3", 12.0), NOW)
    cyc.set_nominal("v3", None, NOW, why)
    cyc.set_nominal("v3", None, NOW, why)
    out = dict(cyc.step(NOW))
    assert set(out) == {"v2", "v3"}
    assert out["v3"]["status"] == "fallback" and out["v3"]["reason"] == f"rejected nominal: {why}"
    assert out["v3"]["accel_mps2"] == ACCEL_MIN and out["v3"]["nominal_seq"] is None
    assert out["v2"]["status"] == "passthrough"
    assert cyc.stats["rejected"] == 2 and len(warnings) == 1
    # A good nominal clears the rejection.
    cyc.set_nominal("v3", _nominal("v3"), NOW)
    assert dict(cyc.step(NOW))["v3"]["status"] != "fallback"


def test_set_mode_refuses_unknown_modes():
    cyc, _ = _cycle()
    with pytest.raises(ValueError):
        cyc.set_mode("sideways")
    with pytest.raises(ValueError):
        WorkerCycle(ROADS, mode="sideways")
    assert cyc.mode == "full"
    for mode in MODES:
        cyc.set_mode(mode)
        assert cyc.mode == mode


# ------------------------------------------------------------------------------------------ modes
@settings(max_examples=40, deadline=None)
@given(accel=st.floats(-20.0, 20.0), steer=st.floats(-1.5, 1.5), scene=st.sampled_from(["fresh", "stale",
                                                                                           "none"]))
def test_mode_off_passes_the_nominal_bit_identical(accel, steer, scene):
    cyc, _ = _cycle(mode="off")
    cyc.set_state("v1", _state("v1", 2.0), NOW)
    cyc.set_nominal("v1", _nominal("v1", accel, steer), NOW)
    if scene != "none":
        stamp = NOW if scene == "fresh" else NOW - 10 * STALE_NS
        cyc.set_scene(_scene([(2.8, LANE_D_M, 0.0, 0.0)], ["car9"], stamp_ns=stamp), NOW)
    body = _only(cyc.step(NOW), "v1")
    assert body["status"] == "passthrough" and body["mode"] == "off"
    assert math.copysign(1, body["accel_mps2"]) == math.copysign(1, accel) and body["accel_mps2"] == accel
    assert body["steer_rad"] == steer and math.copysign(1, body["steer_rad"]) == math.copysign(1, steer)
    if scene == "fresh":  # the unrevised baseline still reports the barrier of the car ahead
        assert body["barriers"] and body["min_h"] < 1.0


def test_full_throttle_toward_a_stopped_car_is_revised():
    cyc, _ = _cycle()
    cyc.set_state("v1", _state("v1", 2.0), NOW)
    cyc.set_nominal("v1", _nominal("v1", 1.5), NOW)
    cyc.set_scene(_scene([(2.0, LANE_D_M, 1.0, 0.0), (2.8, LANE_D_M, 0.0, 0.0)], ["v1", "car9"]), NOW)
    body = _only(cyc.step(NOW), "v1")
    assert body["status"] in ("revised", "fallback") and body["accel_mps2"] < 0.0
    assert body["nominal"] == {"accel_mps2": 1.5, "steer_rad": 0.0}


def test_revision_params_reach_every_revision_and_equal_the_core_with_those_params():
    """The cycle's tuning is the core's: the same request with the same params gives the same command."""
    from revision_worker import revise

    answers = []
    for params in (None, {"alpha1": 0.3, "alpha2": 0.3}):
        cyc = WorkerCycle(ROADS, params=params)
        cyc.set_state("v1", _state("v1", 2.0), NOW)
        cyc.set_nominal("v1", _nominal("v1", 1.5), NOW)
        cyc.set_scene(_scene([(2.0, LANE_D_M, 1.0, 0.0), (2.8, LANE_D_M, 0.0, 0.0)], ["v1", "car9"]), NOW)
        body = _only(cyc.step(NOW), "v1")
        request = cyc.last_requests()["v1"]
        assert ("params" in request) == (params is not None)
        core = revise(request)
        assert (body["status"], body["accel_mps2"]) == pytest.approx((core["status"], core["accel_mps2"]),
                                                                     abs=1e-7)
        answers.append(body["accel_mps2"])
    assert answers[0] != pytest.approx(answers[1], abs=1e-6)  # the gains did change the revision


# ------------------------------------------------------------------------------------------ the ego itself
@settings(max_examples=20, deadline=None)
@given(s_m=st.floats(0.0, ROAD.length_m - 1e-3), label=st.sampled_from(["v2", "", "t3"]))
def test_the_ego_is_not_its_own_obstacle(s_m, label):
    """Labelled with its id, unlabelled, or a track of the hub's tracker (which knows no vehicle ids)."""
    cyc, _ = _cycle()
    cyc.set_state("v2", _state("v2", s_m), NOW)
    cyc.set_nominal("v2", _nominal("v2"), NOW)
    far = (s_m + 0.5 * ROAD.length_m) % ROAD.length_m
    cyc.set_scene(_scene([(s_m, LANE_D_M, 1.0, 0.0), (far, LANE_D_M, 0.0, 0.0)],
                         [label, "car9"]), NOW)
    body = _only(cyc.step(NOW), "v2")
    obstacles = cyc.last_requests()["v2"]["obstacles"]
    assert obstacles.shape[0] == 0  # its own box gone, the far car out of reach
    assert body["barriers"] == [] and body["status"] != "fallback"


@pytest.mark.parametrize("labels", [["v2", "car9"], ["t1", "t2"]])
def test_another_car_next_to_the_ego_stays_an_obstacle(labels):
    cyc, _ = _cycle()
    cyc.set_state("v2", _state("v2", 23.0), NOW)
    cyc.set_nominal("v2", _nominal("v2"), NOW)
    cyc.set_scene(_scene([(23.0, LANE_D_M, 1.0, 0.0), (23.8, LANE_D_M, 0.0, 0.0)], labels, tracked=True), NOW)
    cyc.step(NOW)
    obstacles = cyc.last_requests()["v2"]["obstacles"]
    x, y, _ = ROAD.pose_at(23.8, LANE_D_M)
    assert obstacles.shape[0] == 1 and np.allclose(obstacles[0, :2], [x, y])


# ------------------------------------------------------------------------------------------ batch
def test_a_raising_batch_falls_back_to_one_by_one(monkeypatch, caplog):
    def scene():
        return _scene([(2.0, LANE_D_M, 1.0, 0.0), (3.2, LANE_D_M, 0.0, 0.0), (23.0, LANE_D_M, 1.0, 0.0)],
                      ["v1", "car9", "v2"])

    def run() -> dict[str, dict]:
        cyc, _ = _cycle()
        for vid, s_m, accel in (("v1", 2.0, 1.5), ("v2", 23.0, 0.5)):
            cyc.set_state(vid, _state(vid, s_m), NOW)
            cyc.set_nominal(vid, _nominal(vid, accel), NOW)
        cyc.set_scene(scene(), NOW)
        return dict(cyc.step(NOW))

    batched = run()

    def broken(_inputs):
        raise RuntimeError("batch broke")

    monkeypatch.setattr(cycle_module, "revise_many", broken)
    one_by_one = run()
    assert "revise_many failed" in caplog.text
    assert set(one_by_one) == {"v1", "v2"}
    assert batched["v1"]["status"] == "revised" and batched["v2"]["status"] == "passthrough"
    for vid in ("v1", "v2"):
        for key in ("status", "accel_mps2", "steer_rad", "barriers", "road_barriers", "reason"):
            assert one_by_one[vid].get(key) == pytest.approx(batched[vid].get(key)), (vid, key)


def test_a_vehicle_whose_revision_raises_brakes_and_the_others_are_served(monkeypatch):
    def broken(_inputs):
        raise RuntimeError("batch broke")

    real = cycle_module.revise_parsed

    def picky(inp):
        if float(inp.nominal[0]) == 1.25:
            raise RuntimeError("this one")
        return real(inp)

    monkeypatch.setattr(cycle_module, "revise_many", broken)
    monkeypatch.setattr(cycle_module, "revise_parsed", picky)
    cyc, _ = _ready()
    cyc.set_state("v1", _state("v1", 2.0), NOW)
    cyc.set_nominal("v1", _nominal("v1", 1.25), NOW)
    out = dict(cyc.step(NOW))
    assert out["v2"]["status"] == "passthrough"
    assert out["v1"]["status"] == "fallback" and out["v1"]["accel_mps2"] == ACCEL_MIN
    assert out["v1"]["reason"].startswith("revision failed")


# ------------------------------------------------------------------------------------------ shards
@settings(max_examples=30, deadline=None)
@given(ids=st.lists(SHARD_IDS, min_size=1, max_size=6, unique=True), n=st.integers(1, 4))
def test_shards_split_the_fleet(ids, n):
    served: dict[str, list[int]] = {vid: [] for vid in ids}
    for i in range(n):
        cyc, _ = _cycle(shard=(i, n), name=f"{i}of{n}")
        cyc.set_scene(_scene(), NOW)
        for k, vid in enumerate(ids):
            cyc.set_state(vid, _state(vid, 1.5 * k), NOW)
            cyc.set_nominal(vid, _nominal(vid), NOW)
        for vid, body in cyc.step(NOW):
            served[vid].append(i)
            assert body["worker"] == f"{i}of{n}"
        assert sorted(cyc.vehicle_ids()) == sorted(v for v in ids if cyc.mine(v))
    assert served == {vid: [shard_of(vid, n)] for vid in ids}


def test_a_vehicle_of_another_shard_gets_nothing():
    other = next(v for v in (f"v{k}" for k in range(100)) if shard_of(v, 2) == 1)
    cyc, warnings = _cycle(shard=(0, 2))
    assert not cyc.mine(other)
    cyc.set_state(other, _state(other, 23.0), NOW)
    cyc.set_nominal(other, _nominal(other), NOW)
    cyc.set_nominal(other, None, NOW, "bad")
    cyc.set_scene(_scene(), NOW)
    assert cyc.step(NOW) == [] and cyc.vehicle_ids() == [] and not warnings
    assert cyc.stats["rejected"] == 0
