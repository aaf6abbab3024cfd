"""Regenerate the road-map data files of this folder: ``python revisor/maps/generate.py``.

The maps are data (``*.json``, validated by :mod:`revisor.maps`); this script is only how their polylines were
drawn, kept so the geometry can be changed and redrawn instead of edited point by point. One layout at two
scales, which is the point: the same code serves the 1:10 sandbox and full-size roads.

Layout (counter-clockwise "stadium" loop, two lanes, travel direction = increasing s)::

            top straight (travel -x)   [virtual boundary on the right = outer side, +y]
         .-----------------------------.
        (                               )   semicircles of road-centerline radius R
         '-----------------------------'
            bottom straight (travel +x)
      ramp ______/  on-ramp from below-left joins the outer (right) lane through an acceleration lane
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _stadium(straight_m: float, radius_m: float, step_m: float, d_m: float) -> list[list[float]]:
    """Closed polyline at lateral offset ``d_m`` (left positive) from the stadium's centerline."""
    r = radius_m - d_m  # left = towards the loop's centre for counter-clockwise travel
    half = 0.5 * straight_m
    pts: list[tuple[float, float]] = []
    n_straight = max(2, math.ceil(straight_m / step_m))
    n_arc = max(8, math.ceil(math.pi * radius_m / step_m))
    for i in range(n_straight):  # bottom, +x
        pts.append((-half + straight_m * i / n_straight, -r))
    for i in range(n_arc):  # right semicircle, centre (half, 0)
        a = -math.pi / 2 + math.pi * i / n_arc
        pts.append((half + r * math.cos(a), r * math.sin(a)))
    for i in range(n_straight):  # top, -x
        pts.append((half - straight_m * i / n_straight, r))
    for i in range(n_arc):  # left semicircle, centre (-half, 0)
        a = math.pi / 2 + math.pi * i / n_arc
        pts.append((-half + r * math.cos(a), r * math.sin(a)))
    pts.append(pts[0])
    return [[round(x, 4), round(y, 4)] for x, y in pts]


def _ramp(straight_m: float, radius_m: float, lane_m: float, s: float, step_m: float) -> dict:
    """The on-ramp lane (world polyline) and the x-ranges of its parts along the bottom straight.

    All x positions are fractions ``s`` of the full-size geometry so both scales keep the same shape:
    feeder at d = -3.5 lanes, S-curve up to an acceleration lane at d = -1.5 lanes, taper into the outer
    lane (d = -0.5 lanes), end of the ramp lane at the end of the straight (then it continues as "outer").
    """
    half = 0.5 * straight_m
    y0 = -radius_m  # the bottom straight's road centerline
    x_start, x_s, x_acc, x_taper, x_end = (-half - 5.0 * s, -half + 15.0 * s, -half + 45.0 * s,
                                           -half + 60.0 * s, -half + 75.0 * s)
    x_final = half
    d_feed, d_acc, d_lane = -3.5 * lane_m, -1.5 * lane_m, -0.5 * lane_m

    def lateral(x: float) -> float:
        def blend(a: float, b: float, x0: float, x1: float) -> float:
            t = min(max((x - x0) / (x1 - x0), 0.0), 1.0)
            return a + (b - a) * 0.5 * (1.0 - math.cos(math.pi * t))
        if x < x_s:
            return d_feed
        if x < x_acc:
            return blend(d_feed, d_acc, x_s, x_acc)
        if x < x_taper:
            return d_acc
        if x < x_end:
            return blend(d_acc, d_lane, x_taper, x_end)
        return d_lane

    n = max(4, math.ceil((x_final - x_start) / step_m))
    xs = np.linspace(x_start, x_final, n + 1)
    lane = [[round(float(x), 4), round(y0 + lateral(float(x)), 4)] for x in xs]
    road = [p for p in lane if p[0] <= x_acc + 5.0 * s]
    # s along the loop's centerline starts at (-half, y0), so s = x + half on the bottom straight.
    return {"lane": lane, "road": road, "merge_s": (x_acc + half, x_end + half)}


def build(name: str, scale: float, description: str, speed_limit_mps: float, vehicle: dict,
          step_m: float, straight_full_m: float = 80.0, radius_full_m: float = 25.0) -> dict:
    s = scale  # the geometry below is written in full-size metres times the scale
    straight_m, radius_m, lane_m = straight_full_m * s, radius_full_m * s, 4.0 * s
    road_w = 2.0 * lane_m
    loop = _stadium(straight_m, radius_m, step_m, 0.0)
    inner = _stadium(straight_m, radius_m, step_m, 0.5 * lane_m)
    outer = _stadium(straight_m, radius_m, step_m, -0.5 * lane_m)
    ramp = _ramp(straight_m, radius_m, lane_m, s, step_m)
    loop_len = 2.0 * straight_m + 2.0 * math.pi * radius_m
    vb_from = straight_m + math.pi * radius_m + 0.25 * straight_m
    vb_to = straight_m + math.pi * radius_m + 0.75 * straight_m
    half = 0.5 * straight_m
    x_min, x_max = -half - radius_m - lane_m - 5.0 * s, half + radius_m + lane_m + 5.0 * s
    y_min, y_max = -radius_m - 4.0 * lane_m - 5.0 * s, radius_m + lane_m + 5.0 * s
    overlap = 10.0 * s
    x_mid, y_mid = 0.0, 0.5 * (y_min + y_max)
    cams = []
    for j, (y0, y1) in enumerate(((y_min, y_mid + overlap), (y_mid - overlap, y_max))):
        for i, (x0, x1) in enumerate(((x_min, x_mid + overlap), (x_mid - overlap, x_max))):
            cams.append({"id": f"cam{2 * j + i}", "x_min_m": round(x0, 3), "y_min_m": round(y0, 3),
                         "x_max_m": round(x1, 3), "y_max_m": round(y1, 3)})
    return {
        "schema": 1,
        "name": name,
        "description": description,
        "scale": scale,
        "lane_width_m": lane_m,
        "speed_limit_mps": speed_limit_mps,
        "bounds_m": [round(x_min, 3), round(y_min, 3), round(x_max, 3), round(y_max, 3)],
        "dimensions": {
            "straight_length_m": straight_m, "curve_radius_m": radius_m,
            "loop_length_m": round(loop_len, 3), "road_width_m": road_w,
        },
        "vehicle": vehicle,
        "roads": [
            {"id": "loop", "closed": True, "centerline": loop, "left_m": lane_m, "right_m": -lane_m,
             "lane_lines_m": [0.0], "zones": [
                 {"id": "merge", "kind": "merge", "s_from_m": round(ramp["merge_s"][0], 3),
                  "s_to_m": round(ramp["merge_s"][1], 3), "right_m": -2.0 * lane_m,
                  "note": "acceleration lane of the on-ramp widens the drivable area on the right"},
                 {"id": "virtual_boundary", "kind": "virtual_boundary", "s_from_m": round(vb_from, 3),
                  "s_to_m": round(vb_to, 3), "right_m": round(-0.75 * lane_m, 4),
                  "note": "a virtual boundary (e.g. a work zone) narrows the right side of the outer lane"},
             ]},
            {"id": "ramp", "closed": False, "centerline": ramp["road"], "left_m": 0.5 * lane_m,
             "right_m": -0.5 * lane_m, "zones": []},
        ],
        "lanes": [
            {"id": "inner", "road": "loop", "closed": True, "polyline": inner, "next": None},
            {"id": "outer", "road": "loop", "closed": True, "polyline": outer, "next": None},
            {"id": "ramp", "road": "ramp", "closed": False, "polyline": ramp["lane"], "next": "outer"},
        ],
        "cameras": cams,
        # Debris just beyond the virtual boundary (inside the physical road, outside the drivable area):
        # the detector does not report it, only the occupancy grid shows it (paper III-A).
        "static_objects": [
            {"id": "debris0", "kind": "debris", "polygon": [
                [round(x, 4), round(y, 4)] for x, y in (
                    (0.05 * straight_m, radius_m + 0.9 * lane_m),
                    (-0.05 * straight_m, radius_m + 0.92 * lane_m),
                    (-0.04 * straight_m, radius_m + 0.98 * lane_m),
                    (0.04 * straight_m, radius_m + 0.99 * lane_m))]},
        ],
    }


def main() -> int:
    mini = {"length_m": 0.45, "width_m": 0.18, "wheelbase_m": 0.27, "accel_min_mps2": -3.0,
            "accel_max_mps2": 1.5, "steer_max_rad": 0.5, "steer_rate_max_radps": 2.5, "speed_max_mps": 2.0,
            "actuator_tau_s": 0.08}
    full = {"length_m": 4.5, "width_m": 1.8, "wheelbase_m": 2.7, "accel_min_mps2": -6.0,
            "accel_max_mps2": 3.0, "steer_max_rad": 0.5, "steer_rate_max_radps": 1.0, "speed_max_mps": 40.0,
            "actuator_tau_s": 0.1}
    maps = {
        "mcct_sandbox": build(
            "mcct_sandbox", 0.1,
            "MCCT-like 1:10 sandbox for mini-vehicles (0.45 x 0.18 m): two-lane stadium loop (8 m straights, "
            "2.5 m curve radius, 0.4 m lanes), an on-ramp merging into the outer lane through an "
            "acceleration lane on the bottom straight, and a virtual boundary narrowing the right side of "
            "the outer lane on the middle half of the top straight. Area (bounds) 14.8 x 8.0 m.",
            1.5, mini, 0.2),
        "full_size_loop": build(
            "full_size_loop", 1.0,
            "The sandbox layout at full size for passenger cars (4.5 x 1.8 m): 80 m straights, 25 m "
            "curve radius, 4 m lanes, same ramp and virtual boundary.",
            15.0, full, 2.0),
        "long_loop": build(
            "long_loop", 1.0,
            "Full-size long loop for fleet benchmarks (200 cars fit at ~18 m spacing): 600 m straights, "
            "100 m curve radius, 4 m lanes, same ramp and virtual boundary.",
            15.0, full, 4.0, straight_full_m=600.0, radius_full_m=100.0),
    }
    for name, data in maps.items():
        (HERE / f"{name}.json").write_text(json.dumps(data, indent=1) + "\n")
        print(f"wrote {HERE / (name + '.json')}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
