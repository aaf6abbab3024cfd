"""A scene that dropped cameras: the vehicles that need a dropped camera's field, and no live camera covers,
get the stale-perception fallback; the others are revised as usual. Pure: no network, no clock."""

from __future__ import annotations

import numpy as np

from revision_worker.coverage import CameraFields
from revision_worker.cycle import WorkerCycle
from revision_worker.requests import parse_scene
from revisor.maps import load_map
from tests.test_worker_cycle import NOW, ROADS, _nominal, _state

SANDBOX = load_map("mcct_sandbox")
FIELDS = CameraFields(SANDBOX.cameras)  # cam0 bottom-left, cam1 bottom-right, cam2 top-left, cam3 top-right
ALL = ("cam0", "cam1", "cam2", "cam3")


def _scene(cameras: tuple[str, ...], dropped: tuple[str, ...] = ()):
    return parse_scene(np.zeros((0, 8)), {"labels": [], "stamp_ns": NOW, "seq": 1,
                                          "camera_stamps": {c: NOW for c in cameras},
                                          "dropped": {c: NOW - 10**9 for c in dropped}})


def test_a_vehicle_in_a_dropped_field_is_blind_unless_another_camera_covers_it() -> None:
    live = ("cam1", "cam3")
    assert FIELDS.blind(-4.0, -2.7, 0.25, 0.0, ["cam0", "cam2"], live) == ["cam0"]
    assert FIELDS.blind(-4.0, -2.7, 0.25, 1.0, ["cam0", "cam2"], live) == ["cam0", "cam2"]  # reaches cam2
    assert FIELDS.blind(5.0, -2.7, 0.25, 1.0, ["cam0", "cam2"], live) == []  # far in cam1's field
    # in the 2 m overlap, standing: cam1 covers it; fast, its next second reaches into cam0's field only
    assert FIELDS.blind(0.0, -2.7, 0.25, 0.0, ["cam0"], live) == []
    assert FIELDS.blind(0.0, -2.7, 0.25, 1.5, ["cam0"], live) == ["cam0"]
    assert FIELDS.blind(-4.0, -2.7, 0.25, 1.0, [], ALL) == []
    assert FIELDS.blind(-4.0, -2.7, 0.25, 1.0, ["nocam"], live) == []  # not a camera of this map


def test_the_cycle_falls_back_for_the_blind_vehicles_only() -> None:
    cyc = WorkerCycle(ROADS, cameras=FIELDS, warn=lambda _: None)
    for vid, s_m in (("left", 0.0), ("right", 7.0)):  # (-4, -2.7) in cam0 only; (3, -2.7) in cam1 only
        cyc.set_state(vid, _state(vid, s_m), NOW)
        cyc.set_nominal(vid, _nominal(vid), NOW)
    cyc.set_scene(_scene(ALL), NOW)
    assert {v: b["status"] for v, b in cyc.step(NOW)} == {"left": "passthrough", "right": "passthrough"}
    cyc.set_scene(_scene(("cam1", "cam3"), ("cam0", "cam2")), NOW)
    out = dict(cyc.step(NOW))
    assert out["left"]["status"] == "fallback" and "camera cam0" in out["left"]["reason"]
    assert out["right"]["status"] != "fallback"


def test_a_camera_missing_from_the_scene_counts_as_dropped_even_if_the_header_forgot_it() -> None:
    cyc = WorkerCycle(ROADS, cameras=FIELDS, warn=lambda _: None)
    cyc.set_state("left", _state("left", 0.0), NOW)
    cyc.set_nominal("left", _nominal("left"), NOW)
    cyc.set_scene(_scene(ALL), NOW)
    cyc.set_scene(_scene(("cam1", "cam3")), NOW)  # a restarted hub has never heard of cam0 and cam2
    (_, body), = cyc.step(NOW)
    assert body["status"] == "fallback" and "cam0" in body["reason"]
    cyc.set_scene(_scene(ALL), NOW)  # the bridge is back
    (_, body), = cyc.step(NOW)
    assert body["status"] == "passthrough"
