"""Laws of the dashboard's pure parts: the scene model, its statistics, and the h = 0 barrier outline.

No network, no browser: messages are built with the contract's own codecs, exactly as the fleet sends them.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from dashboard.barrier_outline import barrier_ellipses, polylines_to_segments
from dashboard.model import (
    FALLBACK,
    NO_COMMAND,
    PASSTHROUGH,
    REVISED,
    STATUS_COLORS_RGB,
    WATCHDOG,
    FleetModel,
    RingBuffer,
    predict_endpoints,
)
from revision_worker.barrier import barrier_values
from revision_worker.request import RevisionParams
from revisor.contract import encode_array, encode_json
from revisor.geometry import KIND_SUPPLEMENTARY, box_corners, overlapping_pairs
from revisor.maps import MAPS_DIR

T0 = 1_700_000_000_000_000_000  # a fixed "now" in ns: the model never reads the clock itself
MS = 1_000_000


def state(vid: str, x: float, y: float, yaw: float = 0.0, *, t_ns: int = T0, speed: float = 1.0,
          **extra) -> bytes:
    msg = {"x_m": x, "y_m": y, "yaw_rad": yaw, "speed_mps": speed, "length_m": 0.45, "width_m": 0.18,
           "wheelbase_m": 0.27, "accel_mps2": 0.0, "steer_rad": 0.0, "watchdog": False, "id": vid,
           "stamp_ns": t_ns, "seq": 1, "schema": 1}
    msg.update(extra)
    return encode_json(msg)


def revised(status: str, *, t_ns: int = T0, accel: float = 0.0, steer: float = 0.0, **extra) -> bytes:
    msg = {"accel_mps2": accel, "steer_rad": steer, "status": status, "min_h": 0.8, "barriers": [0.8, 2.0],
           "active": ["obstacle:v1"], "solve_us": 400.0, "stamp_ns": t_ns, "seq": 1, "schema": 1}
    msg.update(extra)
    return encode_json(msg)


def nominal(accel: float, steer: float = 0.0, *, t_ns: int = T0) -> bytes:
    return encode_json({"accel_mps2": accel, "steer_rad": steer, "stamp_ns": t_ns, "seq": 1, "schema": 1})


@pytest.fixture
def model() -> FleetModel:
    return FleetModel(t0_ns=T0 - 10_000 * MS, stale_s=1.0, window_s=5.0)


# ---------------------------------------------------------------- decoding and bad input
def test_state_is_kept_and_shown(model):
    assert model.ingest_state("v0", state("v0", 1.0, 2.0, 0.5))
    frame = model.frame(T0)
    assert frame.ids == ("v0",)
    assert frame.poses[0] == pytest.approx([1.0, 2.0, 0.5])
    assert frame.sizes_m[0] == pytest.approx([0.45, 0.18])


@pytest.mark.parametrize("payload", [
    b"{not json", b"[1, 2]", b'{"x_m": 1.0}',  # malformed, not an object, missing fields
    b'{"x_m": NaN, "y_m": 0, "yaw_rad": 0}',  # NaN (json.loads accepts it: the model must not)
    b'{"x_m": "1", "y_m": 0, "yaw_rad": 0}', b'{"x_m": true, "y_m": 0, "yaw_rad": 0}',
    b'{"x_m": 1, "y_m": 0, "yaw_rad": 0, "length_m": -1}',
])
def test_bad_state_is_rejected_and_the_last_good_one_kept(model, payload):
    model.ingest_state("v0", state("v0", 1.0, 2.0))
    assert not model.ingest_state("v0", payload)
    assert model.rejected == 1 and model.last_rejection.startswith("state v0")
    assert model.frame(T0).poses[0][:2] == pytest.approx([1.0, 2.0])


@pytest.mark.parametrize("payload", [b"", b"RVA1", b"RVA1\x05\x00{bad}", encode_array(np.zeros((3, 2))),
                                     encode_array(np.full((1, 8), np.nan))])
def test_bad_arrays_are_rejected(model, payload):
    assert not model.ingest_boxes("cam0", payload)
    assert not model.ingest_grid("cam0", payload)
    assert model.rejected == 2
    assert model.frame(T0).detected_outlines.shape == (0, 2, 2)


def test_bad_commands_map_and_mode_are_rejected(model):
    model.ingest_state("v0", state("v0", 0.0, 0.0))
    assert not model.ingest_revised("v0", b'{"accel_mps2": 1e999, "steer_rad": 0}', T0)
    assert not model.ingest_revised("v0", encode_json({"accel_mps2": 0, "steer_rad": 0, "status": 3}), T0)
    assert not model.ingest_nominal("v0", b"nope", T0)
    assert not model.ingest_map(b'{"schema": 1}')
    assert not model.ingest_worker_mode(b'{"mode": "sideways"}')
    assert model.rejected == 5
    assert model.worker_mode == "?"


def test_commands_for_unknown_vehicles_change_no_vehicle(model):
    assert not model.ingest_revised("ghost", revised(PASSTHROUGH), T0)
    assert model.frame(T0).ids == ()
    assert model.rejected == 0  # not malformed, only nothing to draw it on


# ---------------------------------------------------------------- statuses
def test_status_colour_follows_revision_and_watchdog(model):
    for vid, y in (("a", 0.0), ("b", 1.0), ("c", 2.0), ("d", 3.0), ("e", 4.0)):
        model.ingest_state(vid, state(vid, 0.0, y, watchdog=vid == "d"))
    model.ingest_revised("a", revised(PASSTHROUGH), T0)
    model.ingest_revised("b", revised(REVISED), T0)
    model.ingest_revised("c", revised(FALLBACK), T0)
    model.ingest_revised("d", revised(PASSTHROUGH), T0)  # the watchdog in the state wins
    frame = model.frame(T0)
    assert frame.statuses == (PASSTHROUGH, REVISED, FALLBACK, WATCHDOG, NO_COMMAND)
    assert [tuple(c) for c in frame.colors] == [STATUS_COLORS_RGB[s] for s in frame.statuses]
    assert len(set(STATUS_COLORS_RGB.values())) == len(STATUS_COLORS_RGB)


def test_stale_command_and_stale_vehicle(model):
    model.ingest_state("v0", state("v0", 0.0, 0.0))
    model.ingest_revised("v0", revised(REVISED, t_ns=T0), T0)
    assert model.frame(T0 + 500 * MS).statuses == (REVISED,)
    # The command is older than stale_s: the vehicle is shown without a current command ...
    model.ingest_state("v0", state("v0", 0.0, 0.0, t_ns=T0 + 1500 * MS))
    assert model.frame(T0 + 1500 * MS).statuses == (NO_COMMAND,)
    # ... and a vehicle whose state is stale is not shown at all.
    assert model.frame(T0 + 3000 * MS).ids == ()


# ---------------------------------------------------------------- fleet statistics
def test_rates_fallbacks_and_latency(model):
    model.ingest_state("v0", state("v0", 0.0, 0.0))
    # 100 commands over the last second, 1 in 4 revised, 1 in 10 fallback, latency 1..100 ms.
    for i in range(100):
        status = FALLBACK if i % 10 == 0 else REVISED if i % 4 == 1 else PASSTHROUGH
        arrival = T0 - (100 - i) * 10 * MS
        msg = revised(status, t_ns=arrival - 1 * MS, perception_stamp_ns=arrival - (i + 1) * MS)
        model.ingest_revised("v0", msg, arrival)
    stats = model.stats(T0)
    assert stats.commands_per_s == pytest.approx(100 / 5.0)
    assert stats.revisions_per_s == pytest.approx(sum(1 for i in range(100) if i % 10 and i % 4 == 1) / 5.0)
    assert stats.fallbacks_total == 10
    assert stats.latency_p99_ms == pytest.approx(np.percentile(np.arange(1, 101), 99))
    # Ten seconds later everything has left the window; the fallback total stays.
    later = model.stats(T0 + 10_000 * MS)
    assert later.commands_per_s == 0 and later.fallbacks_total == 10 and math.isnan(later.latency_p99_ms)


def test_latency_falls_back_to_the_command_stamp(model):
    model.ingest_state("v0", state("v0", 0.0, 0.0))
    model.ingest_revised("v0", revised(PASSTHROUGH, t_ns=T0 - 3 * MS), T0)
    assert model.stats(T0).latency_p99_ms == pytest.approx(3.0)


def test_collisions_are_counted_once_per_contact(model):
    model.ingest_state("a", state("a", 0.0, 0.0, speed=0.0))
    model.ingest_state("b", state("b", 1.0, 0.0, speed=0.0))
    assert model.update_collisions(T0) == 0
    model.ingest_state("b", state("b", 0.3, 0.05, speed=0.0))  # overlaps a
    assert model.update_collisions(T0) == 1
    assert model.update_collisions(T0) == 1  # still in contact: not a new collision
    assert model.stats(T0).collisions_total == 1
    model.ingest_state("b", state("b", 1.0, 0.0, speed=0.0))
    model.update_collisions(T0)
    model.ingest_state("b", state("b", 0.2, 0.0, speed=0.0))
    model.update_collisions(T0)
    stats = model.stats(T0)
    assert (stats.collisions_now, stats.collisions_total) == (1, 2)


def test_collision_check_carries_states_to_a_common_time(model):
    # b's state is 100 ms old and b drives away from a at 2 m/s: at T0 they are 0.2 m further apart.
    model.ingest_state("a", state("a", 0.0, 0.0, speed=0.0))
    model.ingest_state("b", state("b", 0.3, 0.0, speed=2.0, t_ns=T0 - 100 * MS))
    assert model.update_collisions(T0) == 0


def test_worker_modes_per_shard(model):
    model.ingest_worker_mode(encode_json({"mode": "full", "shard": "0"}))
    assert model.worker_mode == "full"
    model.ingest_worker_mode(encode_json({"mode": "off", "shard": "1"}))
    assert model.worker_mode == "mixed: full, off"
    model.ingest_worker_mode(encode_json({"mode": "off", "shard": "0"}))
    assert model.worker_mode == "off"


# ---------------------------------------------------------------- boxes, grids, arrows, history
def test_boxes_supplementary_and_grid(model):
    rows = np.array([[0.0, 0.0, 0.45, 0.18, 0.0, 0, 0, 0.0],
                     [2.0, 0.0, 0.3, 0.3, 0.0, 0, 0, KIND_SUPPLEMENTARY]])
    assert model.ingest_boxes("cam0", encode_array(rows, stamp_ns=T0, labels=["v0", ""]))
    sup = np.array([[5.0, 5.0, 0.2, 0.1, 0.3]])
    assert model.ingest_supplementary("cam1", encode_array(sup, stamp_ns=T0))
    frame = model.frame(T0)
    assert frame.detected_outlines.shape == (4, 2, 2)
    assert frame.supplementary_outlines.shape == (8, 2, 2)
    # outline corners are the rectangle's corners
    assert {tuple(np.round(p, 6)) for p in frame.detected_outlines[:, 0]} == {
        tuple(np.round(c, 6)) for c in box_corners(0.0, 0.0, 0.45, 0.18, 0.0)}
    cells = np.zeros((20, 30), np.uint8)
    cells[5, 7] = 1
    assert model.ingest_grid("cam0", encode_array(cells, stamp_ns=T0, seq=3, resolution_m=0.1,
                                                  origin_xy_m=[-1.0, -2.0]))
    grid = model.grids["cam0"]
    assert grid.size_m == pytest.approx((3.0, 2.0)) and grid.center_m == pytest.approx((0.5, -1.0))
    # stale camera data disappears from the frame
    assert model.frame(T0 + 2000 * MS).detected_outlines.shape == (0, 2, 2)


def test_command_arrows_compare_nominal_and_revised(model):
    model.ingest_state("v0", state("v0", 0.0, 0.0, speed=1.0))
    model.ingest_nominal("v0", nominal(1.0), T0)
    model.ingest_revised("v0", revised(REVISED, accel=-3.0), T0)
    frame = model.frame(T0)
    nominal_len = np.linalg.norm(np.diff(frame.nominal_arrows[0], axis=0))
    revised_len = np.linalg.norm(np.diff(frame.revised_arrows[0], axis=0))
    # 1 s ahead: 1 m/s + 1 m/s^2 -> 1.5 m; braking at 3 m/s^2 stops after 1/6 m.
    assert nominal_len == pytest.approx(1.5, rel=1e-6)
    assert revised_len == pytest.approx(1.0 / 6.0, rel=0.05)


def test_predicted_endpoint_turns_with_steer():
    end = predict_endpoints(np.zeros(2), np.zeros(2), np.zeros(2), np.ones(2), np.full(2, 0.27), np.zeros(2),
                            np.array([0.3, -0.3]), 1.0)
    assert end[0, 1] > 0.1 and end[1, 1] == pytest.approx(-end[0, 1])  # left steer goes left (+y)


def test_history_rows_pair_nominal_with_revised(model):
    model.ingest_state("v0", state("v0", 0.0, 0.0))
    model.ingest_nominal("v0", nominal(1.0, 0.1), T0)
    model.ingest_revised("v0", revised(REVISED, accel=-1.0, steer=0.05, min_h=0.25), T0)
    t, a_nom, a_rev, d_nom, d_rev, min_h = model.history("v0")
    assert (a_nom[-1], a_rev[-1], d_nom[-1], d_rev[-1], min_h[-1]) == (1.0, -1.0, 0.1, 0.05, 0.25)
    assert t[-1] == pytest.approx(10.0)


def test_history_prefers_the_nominal_the_worker_echoes(model):
    model.ingest_state("v0", state("v0", 0.0, 0.0))
    model.ingest_nominal("v0", nominal(1.0, 0.1), T0)  # a newer nominal than the one revised below
    model.ingest_revised("v0", revised(REVISED, accel=-1.0, nominal={"accel_mps2": 0.7, "steer_rad": 0.02},
                                       solve_us=250.0), T0)
    _, a_nom, _, d_nom, _, _ = model.history("v0")
    assert (a_nom[-1], d_nom[-1]) == (0.7, 0.02)
    assert model.vehicles["v0"].revised.solve_time_ms == pytest.approx(0.25)


def test_ring_buffer_keeps_the_newest_in_order():
    ring = RingBuffer(4, 2)
    for i in range(10):
        ring.append((i, -i))
    a, b = ring.arrays()
    assert list(a) == [6, 7, 8, 9] and list(b) == [-6, -7, -8, -9] and len(ring) == 4


@given(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-4, 4)), min_size=2, max_size=12))
@settings(max_examples=60, deadline=None)
def test_overlap_pairs_agree_with_shapely(poses):
    arr = np.array(poses)
    n = len(arr)
    corners = box_corners(arr[:, 0], arr[:, 1], np.full(n, 1.0), np.full(n, 0.4), arr[:, 2])
    polys = [shapely.Polygon(c) for c in corners]
    expected = {(i, j) for i in range(len(polys)) for j in range(i + 1, len(polys))
                if polys[i].intersection(polys[j]).area > 1e-9}
    assert set(overlapping_pairs(corners)) == expected


# ---------------------------------------------------------------- map
def test_default_map_geometry():
    model = FleetModel(t0_ns=T0)
    raw = json.loads((MAPS_DIR / "mcct_sandbox.json").read_text())
    raw.update(stamp_ns=T0, seq=0)  # the hub's envelope on revisor/map
    assert model.ingest_map(encode_json(raw)), model.last_rejection
    g = model.map
    assert len(g.edges) == 2 * len(raw["roads"])  # left and right edge of every road
    assert len(g.lane_lines) == 1  # the two-lane loop has one lane divider, the ramp none
    assert len(g.virtual_boundaries) == 1
    # The virtual boundary lies inside the loop's right edge, at its documented offset.
    loop = model.road_map.roads["loop"]
    zone = next(z for z in loop.zones if z.kind == "virtual_boundary")
    for x, y in g.virtual_boundaries[0]:
        assert loop.path.project(x, y).d_m == pytest.approx(zone.right_m, abs=1e-3)
    x0, y0, x1, y1 = g.bounds_m()
    bx0, by0, bx1, by1 = model.road_map.bounds_m
    assert bx0 <= x0 and by0 <= y0 and x1 <= bx1 and y1 <= by1


# ---------------------------------------------------------------- barrier outline, eq. (bf)
obstacle_st = st.fixed_dictionaries({
    "x_m": st.floats(-3, 3), "y_m": st.floats(-3, 3), "yaw_rad": st.floats(-math.pi, math.pi),
    "length_m": st.floats(0.1, 1.0), "width_m": st.floats(0.1, 0.5)})


@given(ego_yaw=st.floats(-math.pi, math.pi), obstacle=obstacle_st, t=st.floats(0, 2 * math.pi))
@settings(max_examples=80, deadline=None)
def test_outline_is_where_the_worker_barrier_is_zero(ego_yaw, obstacle, t):
    ego = dict(x=0.3, y=-0.2, yaw=ego_yaw, length=0.45, width=0.18)
    outlines, h = barrier_ellipses(ego["x"], ego["y"], ego["yaw"], ego["length"], ego["width"], [obstacle],
                                   points=64)
    margin = RevisionParams().margin_ratio * ego["length"]
    ego_arr = np.array([ego["x"], ego["y"], ego["yaw"], 0.0, ego["length"], ego["width"], 0.27])

    def worker_h(px: float, py: float) -> float:
        obs = np.array([[px, py, obstacle["length_m"], obstacle["width_m"], obstacle["yaw_rad"], 0.0, 0.0]])
        return float(barrier_values(ego_arr, obs, margin)[0][0])

    # every outline vertex, as the obstacle's centre, gives h = 0 in the worker's own barrier
    for px, py in outlines[0][::8]:
        assert worker_h(px, py) == pytest.approx(0.0, abs=1e-9)
    # the h reported for the obstacle is the worker's
    assert h[0] == pytest.approx(worker_h(obstacle["x_m"], obstacle["y_m"]), abs=1e-9)
    # law: an obstacle centred on or outside the outline does not overlap the ego (h >= 0 => no overlap)
    k = int(t / (2 * math.pi) * 64)
    px, py = outlines[0][k]
    ego_poly = shapely.Polygon(box_corners(ego["x"], ego["y"], ego["length"], ego["width"], ego["yaw"]))
    obs_poly = shapely.Polygon(box_corners(px, py, obstacle["length_m"], obstacle["width_m"],
                                           obstacle["yaw_rad"]))
    assert ego_poly.intersection(obs_poly).area < 1e-9


def test_outline_segments_and_empty_input():
    outlines, h = barrier_ellipses(0, 0, 0, 0.45, 0.18, [])
    assert outlines.shape[0] == 0 and h.shape == (0,)
    assert polylines_to_segments(outlines).shape == (0, 2, 2)
    one, _ = barrier_ellipses(0, 0, 0, 0.45, 0.18, [{"x_m": 1, "y_m": 0, "yaw_rad": 0, "length_m": 0.45,
                                                      "width_m": 0.18}], points=10)
    segs = polylines_to_segments(one)
    assert segs.shape == (10, 2, 2)
    assert segs[-1, 1] == pytest.approx(segs[0, 0])  # closed
    # semi-axis along the ego's heading is l_lon > l_lat
    assert one[0][:, 0].max() > one[0][:, 1].max()
    with pytest.raises(ValueError):
        barrier_ellipses(math.nan, 0, 0, 0.45, 0.18, [{"x_m": 1, "y_m": 0, "yaw_rad": 0, "length_m": 1,
                                                       "width_m": 1}])
