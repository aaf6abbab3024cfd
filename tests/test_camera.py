"""Laws of the simulated BEV camera (pure, no network)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from perception_bridge import supplement
from perception_bridge.camera import (
    CameraSpec,
    DetectorNoise,
    ObjectTruth,
    default_cameras,
    polygon_cells,
    rectangle_cells,
    render_frame,
    vehicle_truth_from_state,
)
from revisor.errors import InputError
from revisor.geometry import BOX_COLUMNS, KIND_DETECTED, box_corners
from revisor.messages import State, decode

NO_NOISE = DetectorNoise(0.0, 0.0, 0.0)
CAM = CameraSpec("cam0", 0.0, 0.0, 2.0, 1.5, 0.02)


def _cells_by_shapely(poly: np.ndarray, cam: CameraSpec) -> set[tuple[int, int]]:
    shape = shapely.Polygon(poly)
    rows, cols = cam.shape
    res = cam.resolution_m
    out = set()
    for r in range(rows):
        for c in range(cols):
            cell = shapely.box(cam.x_min_m + c * res, cam.y_min_m + r * res,
                               cam.x_min_m + (c + 1) * res, cam.y_min_m + (r + 1) * res)
            if shape.intersection(cell).area > 1e-9 * res * res:
                out.add((r, c))
    return out


coord = st.floats(0.1, 1.9)
small = st.floats(0.01, 0.4)
angle = st.floats(-math.pi, math.pi)


@settings(max_examples=40, deadline=None)
@given(x=coord, y=st.floats(0.1, 1.4), yaw=angle, length=small, width=small)
def test_rasterisation_is_exact_any_overlap_marks_the_cell(x, y, yaw, length, width):
    poly = box_corners(x, y, length, width, yaw)
    rr, cc = polygon_cells(poly, CAM.shape, CAM.resolution_m, CAM.origin_xy_m)
    got = set(zip(rr.tolist(), cc.tolist(), strict=True))
    want = _cells_by_shapely(poly, CAM)
    # Cells whose overlap is within rounding of zero may go either way; nothing else may differ.
    diff = got ^ want
    for r, c in diff:
        cell = shapely.box(c * 0.02, r * 0.02, (c + 1) * 0.02, (r + 1) * 0.02)
        assert shapely.Polygon(poly).intersection(cell).area < 1e-6 * 0.02**2


@settings(max_examples=30, deadline=None)
@given(boxes=st.lists(st.tuples(st.floats(-0.3, 2.3), st.floats(-0.3, 1.8), st.floats(0.0, 0.5),
                                st.floats(0.0, 0.3), angle), min_size=1, max_size=8))
def test_the_vectorised_rectangle_rasteriser_equals_the_polygon_one(boxes):
    arr = np.array(boxes)
    owner, rr, cc = rectangle_cells(arr, CAM.shape, CAM.resolution_m, CAM.origin_xy_m)
    for k, (x, y, length, width, yaw) in enumerate(boxes):
        r1, c1 = polygon_cells(box_corners(x, y, length, width, yaw), CAM.shape, CAM.resolution_m,
                               CAM.origin_xy_m, convex=True)
        mine = owner == k
        assert set(zip(rr[mine].tolist(), cc[mine].tolist(), strict=True)) == set(
            zip(r1.tolist(), c1.tolist(), strict=True))


def test_axis_aligned_rectangle_on_cell_lines_occupies_exactly_its_cells():
    poly = box_corners(0.5, 0.5, 0.2, 0.1, 0.0)  # x in [0.4, 0.6], y in [0.45, 0.55]
    rr, cc = polygon_cells(poly, CAM.shape, 0.02, (0.0, 0.0))
    assert set(cc.tolist()) == set(range(20, 30))
    assert set(rr.tolist()) == set(range(22, 28))  # 0.45 and 0.55 fall inside cells 22 and 27
    assert len(rr) == 10 * 6


@settings(max_examples=30, deadline=None)
@given(x=st.floats(0.4, 1.6), y=st.floats(0.3, 1.2), yaw=angle)
def test_noise_free_detection_leaves_nothing_to_supplement(x, y, yaw):
    car = ObjectTruth("v1", x, y, yaw, 0.45, 0.18)
    frame = render_frame(CAM, [car], noise=NO_NOISE, rng=np.random.default_rng(0))
    assert frame.labels == [""] and frame.truth_labels == ("v1",)
    assert frame.grid.sum() > 0
    assert supplement(frame.boxes[:, :5], frame.grid, frame.resolution_m, frame.origin_xy_m).shape == (0, 5)


@settings(max_examples=30, deadline=None)
@given(x=st.floats(0.5, 1.5), y=st.floats(0.4, 1.1), yaw=angle, door=st.floats(0.06, 0.15))
def test_an_open_door_is_in_the_grid_not_in_the_box_and_supplement_finds_it(x, y, yaw, door):
    # Door hinged at the front-left corner, opened 90 degrees: sticks out to the left by `door` metres.
    door_poly = np.array([[0.12, 0.09], [0.13, 0.09], [0.13, 0.09 + door], [0.12, 0.09 + door]])
    car = ObjectTruth("v1", x, y, yaw, 0.45, 0.18, extras=(door_poly,))
    frame = render_frame(CAM, [car], noise=NO_NOISE)
    assert frame.boxes.shape == (1, len(BOX_COLUMNS))
    np.testing.assert_allclose(frame.boxes[0, :4], [x, y, 0.45, 0.18], atol=1e-12)
    assert abs(math.remainder(frame.boxes[0, 4] - yaw, math.tau)) < 1e-12
    sup = supplement(frame.boxes[:, :5], frame.grid, frame.resolution_m, frame.origin_xy_m)
    assert len(sup) == 1
    # The supplementary box contains the door's outer end.
    tip = np.array([0.125, 0.09 + door - 0.005]) @ np.array(
        [[math.cos(yaw), math.sin(yaw)], [-math.sin(yaw), math.cos(yaw)]]) + (x, y)
    box = shapely.Polygon(box_corners(*sup[0]))
    assert box.buffer(1e-9).contains(shapely.Point(tip))


def test_debris_is_in_the_grid_only():
    rock = np.array([[1.0, 1.0], [1.06, 1.0], [1.08, 1.05], [1.02, 1.08]])
    frame = render_frame(CAM, [], [rock], noise=NO_NOISE)
    assert frame.boxes.shape == (0, 8) and frame.labels == []
    assert frame.grid.sum() == len(_cells_by_shapely(rock, CAM))


def test_detector_noise_and_misses_follow_the_seed_and_the_probabilities():
    cars = [ObjectTruth(f"v{i}", 0.3 + 0.15 * (i % 10), 0.3 + 0.3 * (i // 10), 0.0, 0.1, 0.05)
            for i in range(40)]
    noise = DetectorNoise(pos_sigma_m=0.01, yaw_sigma_rad=0.02, miss_prob=0.25)
    a = render_frame(CAM, cars, noise=noise, rng=np.random.default_rng(7))
    b = render_frame(CAM, cars, noise=noise, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(a.boxes, b.boxes)
    assert a.truth_labels == b.truth_labels
    n_seen = []
    errors = []
    rng = np.random.default_rng(1)
    for _ in range(50):
        f = render_frame(CAM, cars, noise=noise, rng=rng)
        n_seen.append(len(f.labels))
        truth = {c.label: c for c in cars}
        errors += [row[0] - truth[lab].x_m for row, lab in zip(f.boxes, f.truth_labels, strict=True)]
        assert np.all(f.boxes[:, 7] == KIND_DETECTED)
    assert 0.70 < np.mean(n_seen) / 40 < 0.80
    assert 0.008 < np.std(errors) < 0.012
    # The grid is the truth: noise and misses never change it.
    assert np.array_equal(a.grid, render_frame(CAM, cars, noise=NO_NOISE).grid)


def test_a_camera_measures_pose_and_size_but_no_velocity_and_no_id():
    msg = {"x_m": 1.0, "y_m": 0.7, "yaw_rad": math.pi / 2, "speed_mps": 0.8,
           "length_m": 0.45, "width_m": 0.18, "wheelbase_m": 0.27}
    car = vehicle_truth_from_state(decode(json.dumps(msg).encode(), State), "v7")
    assert (car.vx_mps, car.vy_mps) == pytest.approx((0.0, 0.8))  # the truth knows it ...
    frame = render_frame(CAM, [car], noise=NO_NOISE)
    assert frame.labels == [""] and frame.truth_labels == ("v7",)  # ... the camera does not
    np.testing.assert_allclose(frame.boxes[0, :5], [1.0, 0.7, 0.45, 0.18, math.pi / 2], atol=1e-12)
    np.testing.assert_array_equal(frame.boxes[0, 5:7], [0.0, 0.0])


def test_partially_visible_vehicle_is_detected_whole_and_clipped_in_the_grid():
    car = ObjectTruth("v1", 1.98, 0.5, 0.0, 0.45, 0.18)  # mostly right of the field of view
    frame = render_frame(CAM, [car], noise=NO_NOISE)
    assert frame.truth_labels == ("v1",)
    assert frame.boxes[0, 2] == 0.45
    assert frame.grid[:, -1].sum() > 0 and frame.grid.shape == CAM.shape
    out = ObjectTruth("v2", 5.0, 0.5, 0.0, 0.45, 0.18)
    assert render_frame(CAM, [out], noise=NO_NOISE).labels == []


_OK = {"x_m": 0, "y_m": 0, "yaw_rad": 0, "speed_mps": 0, "length_m": 1, "width_m": 1, "wheelbase_m": 0.6}


@pytest.mark.parametrize(("bad", "field"), [
    ({**_OK, "x_m": 1e308}, "x_m"),
    ({**_OK, "length_m": -1}, "length_m"),
    ({k: v for k, v in _OK.items() if k != "speed_mps"}, "speed_mps"),
    ({**_OK, "extras": [[[0, 0]]]}, "extras"),
    ({**_OK, "speed_mps": "1"}, "speed_mps"),
])
def test_malformed_states_are_rejected_naming_the_field(bad, field):
    """The cameras read states with the one typed decoder: no default size, no guessed field."""
    with pytest.raises(InputError, match=field):
        decode(json.dumps(bad).encode(), State)


def test_default_cameras_cover_the_extent_with_overlap():
    extent = (-1.0, -2.0, 9.0, 4.0)
    cams = default_cameras(extent)
    assert [c.name for c in cams] == ["cam0", "cam1", "cam2", "cam3"]
    union = shapely.union_all([shapely.box(c.x_min_m, c.y_min_m, c.x_max_m, c.y_max_m) for c in cams])
    assert union.equals(shapely.box(*extent))
    # Neighbours overlap by a strip at least a 1:10 car long.
    a, b = cams[0], cams[1]
    assert a.x_max_m - b.x_min_m >= 0.45 - 1e-9
    for c in cams:
        rows, cols = c.shape
        assert cols * c.resolution_m >= c.x_max_m - c.x_min_m - 1e-9
        assert rows * c.resolution_m >= c.y_max_m - c.y_min_m - 1e-9
