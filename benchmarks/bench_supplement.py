"""Benchmark of ``perception_bridge.supplement`` on the working-size scene (not a test).

Scene: 500 x 500 grid of 0.1 m cells (50 m x 50 m), 20 rotated vehicles rasterised as every cell
they touch, plus irregular extras the boxes miss (an open door, a roof load overhanging the rear,
debris, a cone cluster). Boxes are given for the vehicles only, so the supplementary boxes must
cover the extras.

Compared in the same run against a direct baseline: the same cell deletion, then scipy
``linkage(method="single")`` + ``fcluster(criterion="distance")`` on the remaining cell centres, then
the same hull / rectangle step per cluster.

Run: ``.venv/bin/python benchmarks/bench_supplement.py [--repeats N]``
"""

from __future__ import annotations

import argparse
import math
import time

import cv2
import numpy as np
from scipy.cluster.hierarchy import fcluster, linkage

from perception_bridge import supplement
from perception_bridge.conversion import (
    DEFAULT_LINK_FACTOR,
    _boxes_of_hulls,
    _cell_hull,
    _clear_covered,
    covered_mask,
)
from revisor.geometry import box_corners

RES_M = 0.1
SHAPE = (500, 500)
ORIGIN_XY_M = (-25.0, -25.0)


def _fill_world_polygon(grid: np.ndarray, poly_xy_m: np.ndarray) -> None:
    """Mark the cells whose centres fall inside a world polygon (irregular extras)."""
    px = (poly_xy_m - np.asarray(ORIGIN_XY_M)) / RES_M - 0.5  # pixel-centre coordinates
    cv2.fillPoly(grid, [np.round(px * 16).astype(np.int32)], 1, shift=4)


def build_scene(seed: int = 7) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    boxes: list[list[float]] = []
    while len(boxes) < 20:
        x, y = rng.uniform(-22.0, 22.0, size=2)
        if all(math.hypot(x - b[0], y - b[1]) > 6.0 for b in boxes):
            boxes.append([x, y, rng.uniform(4.0, 5.0), rng.uniform(1.7, 2.0), rng.uniform(-math.pi, math.pi)])
    car_boxes = np.array(boxes)
    grid = covered_mask(SHAPE, RES_M, ORIGIN_XY_M, car_boxes).astype(np.uint8)

    # Open driver door of car 0: 1.1 m x 0.12 m, hinged at the front-left corner, opened 60 deg.
    x, y, length, width, yaw = car_boxes[0]
    hinge = np.array([x, y]) + 0.3 * length * np.array([math.cos(yaw), math.sin(yaw)])
    hinge += width / 2 * np.array([-math.sin(yaw), math.cos(yaw)])
    door_yaw = yaw + math.pi - math.radians(60.0)
    d = np.array([math.cos(door_yaw), math.sin(door_yaw)])
    n = np.array([-d[1], d[0]])
    _fill_world_polygon(
        grid, np.array([hinge, hinge + 1.1 * d, hinge + 1.1 * d + 0.12 * n, hinge + 0.12 * n])
    )
    # Ladder on the roof of car 1 overhanging its rear by 1.5 m.
    x, y, length, width, yaw = car_boxes[1]
    back = np.array([x, y]) - (length / 2 - 0.5) * np.array([math.cos(yaw), math.sin(yaw)])
    _fill_world_polygon(
        grid, box_corners(*(back - 0.5 * np.array([math.cos(yaw), math.sin(yaw)])), 2.0, 0.5, yaw)
    )
    # Debris: a random star-shaped polygon away from cars.
    ang = np.sort(rng.uniform(0.0, 2 * math.pi, size=11))
    rad = rng.uniform(0.4, 1.3, size=11)
    free = np.array([0.0, 0.0])
    for _ in range(1000):
        free = rng.uniform(-20.0, 20.0, size=2)
        if all(math.hypot(*(free - b[:2])) > 5.0 for b in car_boxes):
            break
    _fill_world_polygon(grid, free + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1))
    # Cones: four small discs in a row (separate clusters at the default link distance).
    for i in range(4):
        c = free + np.array([2.5 + 1.0 * i, 2.0])
        cv2.circle(grid, tuple(np.round((c - np.asarray(ORIGIN_XY_M)) / RES_M - 0.5).astype(int)), 2, 1, -1)
    return car_boxes, grid


def baseline(boxes: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Same deletion and rectangle step; clustering by scipy single linkage on cell centres."""
    occ = grid != 0
    _clear_covered(occ, boxes, RES_M, *ORIGIN_XY_M)
    rr, cc = np.nonzero(occ)
    if rr.size == 0:
        return np.empty((0, 5))
    if rr.size == 1:
        lab = np.ones(1, dtype=int)
    else:
        centres = np.stack([cc + 0.5, rr + 0.5], axis=1) * RES_M
        lab = fcluster(linkage(centres, method="single"), DEFAULT_LINK_FACTOR * RES_M, criterion="distance")
    # The same (batched) hull and rectangle step as supplement, so the ratio measures clustering.
    hulls = [_cell_hull(rr[lab == j], cc[lab == j]) for j in np.unique(lab)]
    return _boxes_of_hulls(hulls, 0, 0, RES_M, *ORIGIN_XY_M)


def _time_us(fn, repeats: int) -> tuple[float, float]:
    fn()  # warm up
    t = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter_ns()
        fn()
        t[i] = time.perf_counter_ns() - t0
    return float(np.median(t) / 1e3), float(np.percentile(t, 99) / 1e3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=1000, help="timed calls of supplement")
    ap.add_argument("--baseline-repeats", type=int, default=50, help="timed calls of the scipy baseline")
    args = ap.parse_args()

    boxes, grid = build_scene()
    out = supplement(boxes, grid, RES_M, ORIGIN_XY_M)
    ref = baseline(boxes, grid)
    occ = grid != 0
    _clear_covered(occ, boxes, RES_M, *ORIGIN_XY_M)
    same = out.shape == ref.shape and np.allclose(
        np.sort(out[:, 2] * out[:, 3]), np.sort(ref[:, 2] * ref[:, 3]), rtol=1e-9
    )
    print(
        f"scene: grid {SHAPE[0]}x{SHAPE[1]} @ {RES_M} m, {len(boxes)} vehicle boxes, "
        f"{int(occ.sum())} uncovered occupied cells of {int((grid != 0).sum())}, "
        f"{len(out)} supplementary boxes (baseline agrees: {same})"
    )
    med, p99 = _time_us(lambda: supplement(boxes, grid, RES_M, ORIGIN_XY_M), args.repeats)
    bmed, bp99 = _time_us(lambda: baseline(boxes, grid), args.baseline_repeats)
    print(f"supplement      median {med:9.1f} us   p99 {p99:9.1f} us   ({args.repeats} calls)")
    print(f"scipy baseline  median {bmed:9.1f} us   p99 {bp99:9.1f} us   ({args.baseline_repeats} calls)")
    print(f"ratio baseline/supplement (median): {bmed / med:.1f}x")
    print()
    print("| scene | supplement median (µs) | supplement p99 (µs) | scipy baseline median (µs) | ratio |")
    print("|---|---|---|---|---|")
    print(
        f"| {SHAPE[0]}x{SHAPE[1]} @ {RES_M} m, {len(boxes)} vehicles, {len(out)} extra clusters "
        f"| {med:.0f} | {p99:.0f} | {bmed:.0f} | {bmed / med:.1f}x |"
    )


if __name__ == "__main__":
    main()
