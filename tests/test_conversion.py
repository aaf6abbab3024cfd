"""Laws of the perception conversion (paper section "Perception Data Conversion").

Oracles are independent of the implementation: shapely polygons for box/cell overlap, scipy's
single-linkage ``fcluster(criterion="distance")`` for the clusters, a brute-force angle sweep for the
minimum-area rectangle.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.spatial import ConvexHull

from perception_bridge import supplement
from perception_bridge.conversion import (
    DEFAULT_LINK_FACTOR,
    box_of_cells,
    covered_mask,
    label_clusters,
    min_area_rectangle,
)

# REVISOR_CONVERSION_EXAMPLES=5000 for a soak run; the default keeps the file at a few seconds.
SETTINGS = settings(
    max_examples=int(os.environ.get("REVISOR_CONVERSION_EXAMPLES", "200")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
TOL_M = 1e-9


# ------------------------------------------------------------------------------------------------
# Oracles and helpers
# ------------------------------------------------------------------------------------------------


def box_polygon(box) -> shapely.Geometry:
    """The box as a shapely geometry (a segment or point when a side is zero)."""
    x, y, length, width, yaw = box
    c, s = math.cos(yaw), math.sin(yaw)
    pts = [
        (x + c * u * length / 2 - s * v * width / 2, y + s * u * length / 2 + c * v * width / 2)
        for u, v in ((1, 1), (-1, 1), (-1, -1), (1, -1))
    ]
    return shapely.MultiPoint(pts).convex_hull


def cell_polygons(shape, res, origin) -> np.ndarray:
    rows, cols = np.indices(shape)
    x0 = origin[0] + cols.ravel() * res
    y0 = origin[1] + rows.ravel() * res
    return shapely.box(x0, y0, x0 + res, y0 + res).reshape(shape)


def overlap_area_and_distance(shape, res, origin, box) -> tuple[np.ndarray, np.ndarray]:
    cells = cell_polygons(shape, res, origin)
    poly = box_polygon(box)
    with np.errstate(all="ignore"):  # GEOS warns on degenerate (zero-size) boxes; results are fine
        return shapely.area(shapely.intersection(cells, poly)), shapely.distance(cells, poly)


def cell_corners(rows, cols, res, origin) -> np.ndarray:
    """(4n, 2) world corners of cells."""
    base = np.stack([origin[0] + cols * res, origin[1] + rows * res], axis=1)
    return np.concatenate([base + np.array(d) * res for d in ((0, 0), (1, 0), (0, 1), (1, 1))])


def inside_box(points: np.ndarray, box, tol: float = TOL_M) -> np.ndarray:
    x, y, length, width, yaw = box
    d = points - np.array([x, y])
    u = d @ np.array([math.cos(yaw), math.sin(yaw)])
    v = d @ np.array([-math.sin(yaw), math.cos(yaw)])
    return (np.abs(u) <= length / 2 + tol) & (np.abs(v) <= width / 2 + tol)


def brute_min_area(points: np.ndarray) -> float:
    hull = points[ConvexHull(points).vertices]
    e = np.roll(hull, -1, axis=0) - hull
    angles = np.concatenate(
        [np.linspace(0.0, math.pi / 2, 3600, endpoint=False), np.arctan2(e[:, 1], e[:, 0])]
    )
    c, s = np.cos(angles), np.sin(angles)
    u = hull @ np.stack([c, s])
    v = hull @ np.stack([-s, c])
    return float(np.min((u.max(0) - u.min(0)) * (v.max(0) - v.min(0))))


def scipy_clusters(rows, cols, res, t) -> list[np.ndarray]:
    """Index arrays of the single-linkage clusters, ordered by first cell (inputs row-major)."""
    if rows.size == 0:
        return []
    if rows.size == 1:
        return [np.array([0])]
    centres = np.stack([(cols + 0.5) * res, (rows + 0.5) * res], axis=1)
    lab = fcluster(linkage(centres, method="single"), t, criterion="distance")
    _, first = np.unique(lab, return_index=True)
    return [np.flatnonzero(lab == lab[i]) for i in np.sort(first)]


def partition(labels_per_cell: np.ndarray) -> set[frozenset[int]]:
    return {frozenset(np.flatnonzero(labels_per_cell == v).tolist()) for v in np.unique(labels_per_cell)}


def away_from_lattice_distances(t_cells: float) -> bool:
    """True if t is not within 1e-6 of any sqrt(integer): ties are not what these laws are about."""
    k = round(t_cells * t_cells)
    return abs(math.sqrt(k) - t_cells) > 1e-6 if k > 0 else True


# ------------------------------------------------------------------------------------------------
# Strategies
# ------------------------------------------------------------------------------------------------

resolutions = st.sampled_from([0.05, 0.1, 0.2, 0.37, 1.0])
origins = st.tuples(st.floats(-1000, 1000), st.floats(-1000, 1000))


@st.composite
def scenes(draw, max_side: int = 14, max_boxes: int = 3):
    res = draw(resolutions)
    origin = draw(origins)
    shape = (draw(st.integers(1, max_side)), draw(st.integers(1, max_side)))
    p = draw(st.sampled_from([0.05, 0.2, 0.5, 0.9]))
    seed = draw(st.integers(0, 2**32 - 1))
    grid = (np.random.default_rng(seed).random(shape) < p).astype(np.uint8)
    n_boxes = draw(st.integers(0, max_boxes))
    boxes = []
    for _ in range(n_boxes):
        boxes.append(
            [
                origin[0] + draw(st.floats(-0.2, 1.2)) * shape[1] * res,
                origin[1] + draw(st.floats(-0.2, 1.2)) * shape[0] * res,
                draw(st.floats(0.0, 6.0)) * res,
                draw(st.floats(0.0, 4.0)) * res,
                draw(st.floats(-2 * math.pi, 2 * math.pi)),
            ]
        )
    return grid, np.array(boxes).reshape(-1, 5), res, origin


# ------------------------------------------------------------------------------------------------
# Step 1: deletion of covered cells
# ------------------------------------------------------------------------------------------------


@SETTINGS
@given(
    res=resolutions,
    origin=origins,
    rel=st.tuples(st.floats(-0.3, 1.3), st.floats(-0.3, 1.3)),
    size=st.tuples(st.floats(0.0, 8.0), st.floats(0.0, 5.0)),
    yaw=st.floats(-4.0, 4.0) | st.sampled_from([0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4]),
)
def test_covered_iff_positive_area_overlap(res, origin, rel, size, yaw):
    shape = (12, 15)
    box = [
        origin[0] + rel[0] * shape[1] * res,
        origin[1] + rel[1] * shape[0] * res,
        size[0] * res,
        size[1] * res,
        yaw,
    ]
    covered = covered_mask(shape, res, origin, [box])
    area, dist = overlap_area_and_distance(shape, res, origin, box)
    # Partial overlap counts: any cell sharing positive area with the box is covered ...
    assert covered[area > 1e-9 * res * res].all()
    # ... and a cell clearly apart from the box is not (exact edge contact may go either way).
    assert not covered[dist > 1e-9 * max(res, abs(origin[0]), abs(origin[1]))].any()


@SETTINGS
@given(
    res=st.sampled_from([0.1, 0.2, 0.25]),
    xy=st.tuples(st.floats(-30.0, 30.0), st.floats(-30.0, 30.0)),
    size=st.tuples(st.floats(3.5, 5.2), st.floats(1.5, 2.1)),
    yaw=st.floats(-math.pi, math.pi),
)
def test_no_phantom_ring_around_a_detected_car(res, xy, size, yaw):
    """A car rasterised as every cell it touches, fully covered by its box, leaves nothing."""
    # A window around the car keeps the shapely oracle cheap; the origin is off the cell lattice.
    origin = (xy[0] - 3.0 - 0.013, xy[1] - 3.0 + 0.007)
    shape = (round(6.0 / res), round(6.0 / res))
    box = [xy[0], xy[1], size[0], size[1], yaw]
    area, _ = overlap_area_and_distance(shape, res, origin, box)
    grid = (area > 1e-9 * res * res).astype(np.uint8)
    assert grid.sum() > 0
    out = supplement([box], grid, res, origin)
    assert out.shape == (0, 5)


def test_cell_touching_box_edge_exactly_is_kept():
    """Axis-aligned box whose edges lie on cell boundaries: neighbours sharing only an edge survive."""
    grid = np.ones((6, 6), dtype=np.uint8)
    box = [3.0, 3.0, 2.0, 2.0, 0.0]  # covers x, y in [2, 4]: cells 2..3 exactly
    covered = covered_mask(grid.shape, 1.0, (0.0, 0.0), [box])
    expected = np.zeros((6, 6), dtype=bool)
    expected[2:4, 2:4] = True
    np.testing.assert_array_equal(covered, expected)


def test_cell_partly_under_box_is_removed():
    grid = np.zeros((5, 5), dtype=np.uint8)
    grid[2, 3] = 1  # cell x in [3, 4]
    box = [2.0, 2.5, 2.02, 0.5, 0.0]  # reaches x = 3.01: 1 % of the cell
    assert supplement([box], grid, 1.0, (0.0, 0.0)).shape == (0, 5)
    box_short = [2.0, 2.5, 1.98, 0.5, 0.0]  # stops at x = 2.99: the cell is not under it
    assert supplement([box_short], grid, 1.0, (0.0, 0.0)).shape == (1, 5)


# ------------------------------------------------------------------------------------------------
# Step 2: clustering is single linkage
# ------------------------------------------------------------------------------------------------


@SETTINGS
@given(
    shape=st.tuples(st.integers(1, 11), st.integers(1, 11)),
    p=st.sampled_from([0.03, 0.1, 0.3, 0.6]),
    seed=st.integers(0, 2**32 - 1),
    t_cells=st.floats(0.0, 4.5),
    pad=st.sampled_from([0, 20]),
    res=resolutions,
)
def test_clusters_equal_scipy_single_linkage(shape, p, seed, t_cells, pad, res):
    assume(away_from_lattice_distances(t_cells))
    grid = np.random.default_rng(seed).random(shape) < p
    # Padding with empty cells makes the occupancy sparse: exercises the cell-list path as well
    # as the image (OpenCV connected components) path.
    grid = np.pad(grid, ((0, pad), (pad, 0)))
    labels, k = label_clusters(grid, res, t_cells * res)
    rows, cols = np.nonzero(grid)
    ref = scipy_clusters(rows, cols, res, t_cells * res)
    assert k == len(ref)
    assert partition(labels[rows, cols]) == {frozenset(c.tolist()) for c in ref}
    assert (labels[~grid] == 0).all()


def test_default_threshold_is_the_8_neighbourhood():
    grid = np.zeros((8, 8), dtype=np.uint8)
    grid[1, 1] = grid[2, 2] = 1  # diagonal neighbours: one cluster
    grid[2, 4] = 1  # two cells right of (2, 2): distance 2 cells, a separate cluster
    out = supplement([], grid, 0.1, (0.0, 0.0))
    assert out.shape == (2, 5)
    assert pytest.approx(1.01 * math.sqrt(2)) == DEFAULT_LINK_FACTOR


@pytest.mark.parametrize("offset", [(0, 3), (3, 4), (2, 2), (1, 5)])
@pytest.mark.parametrize("res", [0.1, 0.25])
def test_clusters_split_exactly_when_gap_exceeds_threshold(offset, res):
    """Two blobs whose nearest cell centres are d apart: one cluster iff d <= link distance."""
    di, dj = offset
    grid = np.zeros((20, 20), dtype=np.uint8)
    grid[3:6, 2:5] = 1  # blob A; its nearest cell to B is (5, 4)
    grid[5 + di : 9 + di, 4 + dj : 7 + dj] = 1  # blob B starts at (5 + di, 4 + dj)
    d = res * math.hypot(di, dj)
    assert supplement([], grid, res, (1.0, 2.0), link_distance_m=d * (1 + 1e-6)).shape == (1, 5)
    assert supplement([], grid, res, (1.0, 2.0), link_distance_m=d * (1 - 1e-6)).shape == (2, 5)


# ------------------------------------------------------------------------------------------------
# Steps 3-4 and the whole conversion
# ------------------------------------------------------------------------------------------------


@SETTINGS
@given(scene=scenes(), t_factor=st.none() | st.floats(0.0, 3.5))
def test_every_uncovered_cell_lies_in_its_clusters_box_of_minimum_area(scene, t_factor):
    grid, boxes, res, origin = scene
    t = None if t_factor is None else t_factor * res
    assume(t_factor is None or away_from_lattice_distances(t_factor))
    out = supplement(boxes, grid, res, origin, link_distance_m=t)
    assert out.dtype == np.float64 and out.ndim == 2 and out.shape[1] == 5

    remaining = (grid != 0) & ~covered_mask(grid.shape, res, origin, boxes)
    rows, cols = np.nonzero(remaining)
    clusters = scipy_clusters(rows, cols, res, DEFAULT_LINK_FACTOR * res if t is None else t)
    assert out.shape[0] == len(clusters)
    scale = max(1.0, abs(origin[0]), abs(origin[1]))
    for box, idx in zip(out, clusters, strict=True):
        corners = cell_corners(rows[idx], cols[idx], res, origin)
        # Every corner of every cell of the cluster is in (or on) the cluster's box.
        assert inside_box(corners, box, tol=1e-9 * scale).all()
        # The box is the minimum-area rectangle of the cluster's hull: never larger than the
        # brute-force sweep (which includes the hull-edge angles) and no smaller than it.
        area, best = box[2] * box[3], brute_min_area(corners - corners.mean(axis=0))
        assert area <= best * (1 + 1e-9)
        assert area >= best * (1 - 1e-6)
        # Output convention.
        assert box[2] >= box[3] > 0
        assert -math.pi / 2 <= box[4] < math.pi / 2


@SETTINGS
@given(
    points=st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=3, max_size=40),
    offset=st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)),
)
def test_min_area_rectangle_matches_brute_force(points, offset):
    pts = np.array(points) + np.array(offset)
    centred = pts - pts.mean(axis=0)
    try:
        hull = ConvexHull(centred)
    except Exception:  # degenerate (collinear) input: not a polygon
        assume(False)
    assume(hull.volume > 1e-3)
    cx, cy, length, width, yaw = min_area_rectangle(pts[hull.vertices])
    assert length * width <= brute_min_area(centred) * (1 + 1e-9)
    assert length * width >= brute_min_area(centred) * (1 - 1e-6)
    assert inside_box(pts, (cx, cy, length, width, yaw), tol=1e-9 * 1e4).all()
    assert length >= width and -math.pi / 2 <= yaw < math.pi / 2


def test_empty_grid_gives_no_boxes():
    for grid in (np.zeros((50, 40)), np.zeros((0, 0)), np.zeros((0, 7), dtype=bool)):
        out = supplement(np.empty((0, 5)), grid, 0.1, (0.0, 0.0))
        assert out.shape == (0, 5) and out.dtype == np.float64


def test_ogm_only_input_boxes_every_blob():
    grid = np.zeros((40, 60), dtype=np.uint8)
    grid[5:10, 5:25] = 1  # 2.0 m x 0.5 m along x
    grid[30:38, 50:52] = 1  # 0.2 m x 0.8 m along y
    for boxes in ([], np.empty((0, 5)), ()):
        out = supplement(boxes, grid, 0.1, (10.0, -5.0))
        assert out.shape == (2, 5)
        np.testing.assert_allclose(out[0], [10.0 + 1.5, -5.0 + 0.75, 2.0, 0.5, 0.0], atol=1e-12)
        np.testing.assert_allclose(out[1][:4], [10.0 + 5.1, -5.0 + 3.4, 0.8, 0.2], atol=1e-12)
        assert abs(out[1][4]) == pytest.approx(math.pi / 2)


def test_input_grid_is_not_modified_and_grid_dtypes_agree():
    rng = np.random.default_rng(3)
    grid = (rng.random((30, 30)) < 0.2).astype(np.uint8)
    before = grid.copy()
    boxes = [[1.5, 1.5, 1.0, 0.6, 0.4]]
    ref = supplement(boxes, grid, 0.1, (0.0, 0.0))
    np.testing.assert_array_equal(grid, before)
    for g in (grid.astype(bool), grid.astype(np.float32) * 0.7, grid.T.copy().T, np.asfortranarray(grid)):
        np.testing.assert_array_equal(supplement(boxes, g, 0.1, (0.0, 0.0)), ref)


def test_fully_covered_grid_gives_no_boxes():
    grid = np.ones((10, 10), dtype=np.uint8)
    assert supplement([[0.5, 0.5, 2.0, 2.0, 0.3]], grid, 0.1, (0.0, 0.0)).shape == (0, 5)


GOOD = {
    "boxes": [[0.0, 0.0, 1.0, 1.0, 0.0]],
    "grid": np.zeros((4, 4)),
    "resolution_m": 0.1,
    "origin_xy_m": (0, 0),
}


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"boxes": [[0.0, 0.0, 1.0, 1.0]]}, "boxes"),
        ({"boxes": np.zeros((2, 5, 1))}, "boxes"),
        ({"boxes": [0.0, 0.0, 1.0, 1.0, 0.0]}, "boxes"),
        ({"boxes": [[0.0, 0.0, 1.0], [1.0, 2.0]]}, "boxes"),
        ({"boxes": [["a", 0, 1, 1, 0]]}, "boxes"),
        ({"boxes": [[math.nan, 0.0, 1.0, 1.0, 0.0]]}, "boxes"),
        ({"boxes": [[0.0, 0.0, 1.0, 1.0, math.inf]]}, "boxes"),
        ({"boxes": [[0.0, 0.0, -1.0, 1.0, 0.0]]}, "negative"),
        ({"boxes": [[0.0, 0.0, 1.0, -0.1, 0.0]]}, "negative"),
        ({"grid": np.zeros(4)}, "grid"),
        ({"grid": np.zeros((2, 2, 2))}, "grid"),
        ({"grid": np.array([["a", "b"]])}, "grid"),
        ({"resolution_m": 0.0}, "resolution_m"),
        ({"resolution_m": -0.1}, "resolution_m"),
        ({"resolution_m": math.nan}, "resolution_m"),
        ({"resolution_m": math.inf}, "resolution_m"),
        ({"resolution_m": "fine"}, "resolution_m"),
        ({"origin_xy_m": (0.0, math.nan)}, "origin_xy_m"),
        ({"origin_xy_m": (math.inf, 0.0)}, "origin_xy_m"),
        ({"origin_xy_m": (0.0, 0.0, 0.0)}, "origin_xy_m"),
        ({"link_distance_m": -1.0}, "link_distance_m"),
        ({"link_distance_m": math.nan}, "link_distance_m"),
        ({"link_distance_m": math.inf}, "link_distance_m"),
    ],
)
def test_bad_input_raises_value_error_naming_the_argument(change, needle):
    kwargs = {**GOOD, **change}
    link = kwargs.pop("link_distance_m", None)
    with pytest.raises(ValueError, match=needle):
        supplement(**kwargs, link_distance_m=link)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 40))
def test_box_of_cells_does_not_depend_on_cell_order(seed, n):
    rng = np.random.default_rng(seed)
    rows, cols = rng.integers(-5, 9, n), rng.integers(3, 20, n)
    perm = rng.permutation(n)
    a = box_of_cells(rows, cols, 0.1, (2.0, -1.0))
    b = box_of_cells(rows[perm], cols[perm], 0.1, (2.0, -1.0))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    corners = cell_corners(rows, cols, 0.1, (2.0, -1.0))
    assert inside_box(corners, a).all()
