"""The perception bridge and the hub's fusion as real processes on a free loopback port.

The test publishes vehicle states (one with an opened door, one vehicle in the cameras' overlap, and
garbage) and checks what the cameras publish and what the hub fuses.
"""

from __future__ import annotations

import math
import threading
import time
from collections import defaultdict

import pytest
import zenoh

from revisor import contract, geometry
from revisor.maps import load_map
from revisor.transport import client_config
from tests.conftest import wait_until
from tests.test_worker_process import _kill, _start

SANDBOX = load_map("mcct_sandbox")
DOOR = [[0.12, 0.09], [0.13, 0.09], [0.13, 0.21], [0.12, 0.21]]
# (x, y, yaw): v0 in the middle (all four fields of view overlap there), v1 with its door open in one view.
CAMERAS = ("cam0", "cam1", "cam2", "cam3")
VEHICLES = {"v0": (0.0, -0.6, 0.0), "v1": (-5.0, -2.7, 0.0)}


@pytest.fixture(scope="module")
def bridge():
    procs = []
    session = None
    stop = threading.Event()
    got: dict[str, list[tuple[dict, object]]] = defaultdict(list)
    try:
        hub, line = _start(["hub", "--listen", "tcp/127.0.0.1:0"], "hub: listening on")
        procs.append(hub)
        endpoint = line.split("listening on ")[1].split()[0]
        per, _ = _start(["perception", "--connect", endpoint, "--seed", "3", "--miss-prob", "0"],
                        "perception:")
        procs.append(per)
        session = zenoh.open(client_config(endpoint))

        def on_sample(sample: zenoh.Sample) -> None:
            arr, header = contract.decode_array(sample.payload.to_bytes())
            got[str(sample.key_expr)].append((header, arr))

        subs = [session.declare_subscriber("revisor/perception/**", on_sample),
                session.declare_subscriber(contract.key_scene(), on_sample)]

        def publish() -> None:
            seq = 0
            while not stop.is_set():
                seq += 1
                for vid, (x, y, yaw) in VEHICLES.items():
                    msg = {"x_m": x, "y_m": y, "yaw_rad": yaw, "speed_mps": 0.5, "length_m": 0.45,
                           "width_m": 0.18, "wheelbase_m": 0.27}
                    if vid == "v1":
                        msg["extras"] = [DOOR]
                    session.put(contract.key_state(vid), contract.encode_json(contract.stamp(msg, seq, vid)))
                session.put(contract.key_state("bad"), b'{"x_m": NaN, "y_m": 0}')
                session.put(contract.key_state("worse"), b"\xff\xfe not json")
                time.sleep(0.05)

        thread = threading.Thread(target=publish, daemon=True)
        thread.start()
        # The frames the tests count: 25 of every camera key and of the fused scene, within the 2 s it
        # used to sleep (20 Hz minus start-up; the tests' own assertions judge what arrived).
        keys = [k(cam) for cam in CAMERAS for k in (contract.key_boxes, contract.key_supplementary,
                                                    contract.key_grid)] + [contract.key_scene()]
        wait_until(lambda: all(len(got[k]) >= 25 for k in keys), 2.0, fail=False)
        yield got, per
        stop.set()
        thread.join(timeout=2)
        for s in subs:
            s.undeclare()
    finally:
        stop.set()
        if session is not None:
            session.close()
        for p in reversed(procs):
            _kill(p)


def test_every_camera_publishes_boxes_supplementary_and_grid_at_the_rate(bridge):
    got, per = bridge
    assert per.poll() is None, "perception died on the garbage states"
    for cam in CAMERAS:
        for key in (contract.key_boxes(cam), contract.key_supplementary(cam), contract.key_grid(cam)):
            frames = got[key]
            assert len(frames) >= 25, (key, len(frames))  # ~2 s at 20 Hz, minus start-up
            header = frames[-1][0]
            assert header["camera"] == cam and isinstance(header["stamp_ns"], int)
        header, grid = got[contract.key_grid(cam)][-1]
        assert header["resolution_m"] == pytest.approx(0.02) and len(header["origin_xy_m"]) == 2
        assert grid.dtype.name == "uint8" and grid.max() == 1
    # v0 sits where all four views overlap: every camera detects it, as a camera does: pose and size, no
    # id, no velocity (its state says 0.5 m/s); the header gives the detector's noise for the tracker.
    for cam in CAMERAS:
        header, boxes = got[contract.key_boxes(cam)][-1]
        assert boxes.shape[1] == len(geometry.BOX_COLUMNS) and set(header["labels"]) == {""}
        assert header["pos_sigma_m"] == pytest.approx(0.005)
        near = [b for b in boxes if math.hypot(b[0] - 0.0, b[1] + 0.6) < 0.03]
        assert len(near) == 1 and near[0][5] == 0.0 and near[0][6] == 0.0


def test_the_hub_fuses_one_obstacle_per_vehicle_plus_the_door(bridge):
    got, _ = bridge
    scenes = got[contract.key_scene()]
    assert len(scenes) >= 25
    header, obstacles = scenes[-1]
    labels = header["labels"]
    assert obstacles.shape[1] == len(geometry.SCENE_COLUMNS)
    assert len(set(labels)) == len(labels) and all(lab.startswith("t") for lab in labels)
    # Seen by four cameras, v0 is one obstacle; v1 one more; its door (and the map's debris) supplementary.
    for x, y, _yaw in VEHICLES.values():
        near = [o for o in obstacles if math.hypot(o[0] - x, o[1] - y) < 0.03]
        assert len(near) == 1 and near[0][7] == geometry.KIND_DETECTED
    sup = [o for o in obstacles if o[7] == geometry.KIND_SUPPLEMENTARY]
    door = [o for o in sup if math.hypot(o[0] - (-5.0 + 0.125), o[1] - (-2.7 + 0.15)) < 0.05]
    assert len(door) == 1
    debris = SANDBOX.static_objects
    assert len(sup) == 1 + len(debris)
    # Standing still for many frames: the tracks keep their ids and know they stand (the tracker's velocity,
    # not the states' 0.5 m/s the cameras never saw).
    before, _ = scenes[-10]
    assert set(before["labels"]) == set(labels)
    speed = (obstacles[:, 5] ** 2 + obstacles[:, 6] ** 2) ** 0.5
    assert (obstacles[:, 10] < 0.3).all() and (speed <= 3.5 * obstacles[:, 10]).all(), obstacles[:, 5:]
    # The scene's stamp is the oldest camera frame it used.
    assert header["stamp_ns"] == min(header["camera_stamps"].values())
    assert set(header["camera_stamps"]) == {"cam0", "cam1", "cam2", "cam3"}
