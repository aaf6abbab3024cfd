"""The fleet's fast paths give exactly what the one-vehicle paths give (pure, no network).

* ``revise_many`` (vectorised rows, gains and gatekeeper set-up, the passthrough short-cut) against
  ``revise`` one vehicle at a time, on a few hundred random vehicles with tracked obstacles on straight and
  curved roads, in every mode and with the parameter switches: same status, reason, active rows and
  barrier values bit for bit; the same command bit for bit when it passes through, within 1e-9 otherwise
  (a PIQP solver set up for one problem and updated for another may differ from a fresh one by an ulp).
* ``obstacles_for_all`` (the own-body test for all ego/row pairs in one pass) against the one-ego-at-a-time
  loop it replaced (kept here as the oracle).

If a change to the gatekeeper's set-up (``core._Gate``, ``gatekeeper.horizon_steps``) makes the first test
fail, the batch's twin of it (``batch._gate_prepared``) needs the same change.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from revision_worker import revise_many
from revision_worker.core import revise_parsed
from revision_worker.request import parse_request
from revision_worker.requests import EgoState, SceneArrays, _footprint, obstacles_for_all
from revisor.geometry import box_polygons, boxes_corners
from revisor.reference_path import ReferencePath


def _road(kind: str) -> ReferencePath | None:
    if kind == "none":
        return None
    s = np.linspace(-60.0, 160.0, 90)
    if kind == "straight":
        return ReferencePath(np.c_[s, np.zeros_like(s)])
    th = s / 80.0
    return ReferencePath(np.c_[80.0 * np.sin(th), 80.0 - 80.0 * np.cos(th)])


def _request(rng: np.random.Generator, road: ReferencePath | None) -> dict:
    speed = float(rng.uniform(0.0, 25.0))
    n = int(rng.integers(0, 9))
    obs = np.zeros((n, 11))
    for i in range(n):
        lon = rng.uniform(-40.0, 80.0) if rng.random() < 0.7 else rng.uniform(5.0, 30.0)
        lat = rng.choice([-3.5, 0.0, 0.0, 3.5]) + rng.normal(0.0, 0.4)
        heading = 0.0 if rng.random() < 0.8 else math.pi  # some oncoming
        v = rng.uniform(0.0, 25.0) * (rng.random() > 0.2)
        obs[i, :7] = [lon, lat, rng.uniform(3.5, 5.0), rng.uniform(1.6, 2.0), heading + rng.normal(0, 0.05),
                      v * math.cos(heading), v * math.sin(heading)]
        obs[i, 7:9] = rng.normal(0.0, 2.0, 2) * (rng.random() < 0.5)
        obs[i, 9:11] = np.abs(rng.normal(0.0, [0.3, 0.8]))
    if road is not None:  # on the road: obstacle (lon, lat) as Frenet coordinates
        for i in range(n):
            x, y, h = road.pose_at(float(obs[i, 0]), float(obs[i, 1]))
            c, s = math.cos(h), math.sin(h)
            vx, vy = obs[i, 5], obs[i, 6]
            obs[i, 0], obs[i, 1], obs[i, 4] = x, y, obs[i, 4] + h
            obs[i, 5], obs[i, 6] = c * vx - s * vy, s * vx + c * vy
        ex, ey, eyaw = road.pose_at(0.0, float(rng.normal(0.0, 0.5)))
    else:
        ex, ey, eyaw = 0.0, float(rng.normal(0.0, 0.5)), 0.0
    req = {"ego": {"x_m": ex, "y_m": ey, "yaw_rad": eyaw + float(rng.normal(0.0, 0.05)), "speed_mps": speed,
                   "length_m": 4.5, "width_m": 1.8, "wheelbase_m": 2.7},
           "nominal": {"accel_mps2": float(rng.choice([rng.uniform(-6.0, 3.0), 0.0, 0.3])),
                       "steer_rad": float(rng.choice([rng.uniform(-0.4, 0.4), 0.0, 0.01]))},
           "obstacles": obs, "mode": str(rng.choice(["full", "full", "full", "obstacles", "off"])),
           "limits": {"accel_min_mps2": -6.0, "accel_max_mps2": 3.0, "steer_max_rad": 0.5}}
    if road is not None:
        req["road"] = {"centerline": road, "left_m": 5.25, "right_m": -1.75}
    r = rng.random()
    if r < 0.08:
        req["params"] = {"feasibility": False}
    elif r < 0.14:
        req["params"] = {"gatekeeper": False}
    elif r < 0.2:
        req["params"] = {"alpha1": 1.5, "alpha2": 1.5}
    return req


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if k in ("accel_mps2", "steer_rad") and a["status"] != "passthrough":
            assert a[k] == pytest.approx(b[k], abs=1e-9), k
        else:
            assert a[k] == b[k], (k, a[k], b[k])


@pytest.mark.parametrize("road_kind", ["none", "straight", "curved"])
def test_revise_many_gives_what_revise_gives_one_by_one(road_kind):
    rng = np.random.default_rng({"none": 11, "straight": 12, "curved": 13}[road_kind])
    road = _road(road_kind)
    statuses: set[str] = set()
    for _ in range(5):  # 5 frames of 40 vehicles: 200 vehicles per road kind
        inputs = [parse_request(_request(rng, road)) for _ in range(40)]
        many = revise_many(inputs)
        for a, inp in zip(many, inputs, strict=True):
            _same(a, revise_parsed(inp))
            statuses.add(a["status"])
    assert statuses >= {"passthrough", "fallback"}  # both the short-cut and the full path ran


def test_the_gatekeeper_set_up_for_the_batch_is_the_gates_own():
    """``batch._gate_prepared`` (all vehicles at once) gives each vehicle the horizon and near obstacles
    ``core._Gate`` computes for it alone, bit for bit (a longer horizon rarely changes a verdict, so the
    responses alone would not show a drift)."""
    from revision_worker import batch
    from revision_worker.core import _Gate, road_terms_of
    rng = np.random.default_rng(21)
    for kind in ("none", "straight", "curved"):
        road = _road(kind)
        inputs = [parse_request(_request(rng, road)) for _ in range(60)]
        counts = [x.obstacles.shape[0] for x in inputs]
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(int).tolist()
        obs = np.concatenate([x.obstacles for x in inputs])
        ego_rows = np.repeat(np.stack([x.ego for x in inputs]), counts, axis=0)
        prepared = batch._gate_prepared(inputs, obs, ego_rows, offsets, counts)
        for inp, prep in zip(inputs, prepared, strict=True):
            gate = _Gate(inp, road_terms_of(inp))
            if prep is None:
                assert inp.obstacles.shape[0] == 0
                continue
            assert prep[0] == gate.steps
            assert np.array_equal(prep[1], gate.obs)


def test_the_batch_road_rows_and_gate_verdicts_are_the_one_vehicle_ones():
    """``batch.road_terms_many`` (one compiled pass) is ``core.road_terms_of`` bit for bit, and
    ``batch._gate_passes`` (the kernel over all candidates in one call) gives each candidate the verdict of
    ``core._Gate(...).ok`` on its nominal; both verdicts occur."""
    from revision_worker import batch
    from revision_worker.core import _Gate, road_terms_of
    rng = np.random.default_rng(22)
    verdicts: set[bool] = set()
    for kind in ("none", "straight", "curved"):
        road = _road(kind)
        inputs = [parse_request(_request(rng, road)) for _ in range(80)]
        roads = batch.road_terms_many(inputs)
        for inp, r in zip(inputs, roads, strict=True):
            one = road_terms_of(inp)
            assert (r is None) == (one is None)
            if r is not None:
                assert r[:6] == one[:6] and np.array_equal(r.G, one.G) and np.array_equal(r.b, one.b)
        counts = [x.obstacles.shape[0] for x in inputs]
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(int).tolist()
        obs = np.concatenate([x.obstacles for x in inputs])
        ego_rows = np.repeat(np.stack([x.ego for x in inputs]), counts, axis=0)
        prepared = batch._gate_prepared(inputs, obs, ego_rows, offsets, counts)
        passes = batch._gate_passes(inputs, roads, prepared, [True] * len(inputs))
        for inp, r, prep, ok in zip(inputs, roads, prepared, passes, strict=True):
            a0, t0 = inp.nominal.tolist()
            assert ok == (not inp.params.gatekeeper or _Gate(inp, r, prep).ok(a0, t0))
            verdicts.add(ok)
    assert verdicts == {True, False}


def _obstacles_for_all_reference(egos, scene, now_ns):
    """The one-ego-at-a-time own-body loop of ``obstacles_for_all`` before it was vectorised (oracle):
    the keep mask after the distance and label rules, then per ego the rectangle tests and polygons."""
    obs = scene.obstacles
    keep, near, margin = _masks(egos, scene, now_ns)
    for i in np.flatnonzero(near.any(axis=1)).tolist():
        idx = np.flatnonzero(near[i])
        e = egos[i]
        if not e.extras:
            c, s = math.cos(e.yaw_rad), math.sin(e.yaw_rad)
            hl, hw = 0.5 * e.length_m + margin[i], 0.5 * e.width_m + margin[i]
            rel = boxes_corners(obs[idx]) - (e.x_m, e.y_m)
            u, v = rel @ (c, s), rel @ (-s, c)
            inside_all = ((np.abs(u) <= hl) & (np.abs(v) <= hw)).all(axis=1)
            du, dv = obs[idx, 0] - e.x_m, obs[idx, 1] - e.y_m
            centre_in = (np.abs(du * c + dv * s) <= hl) & (np.abs(dv * c - du * s) <= hw)
            keep[i, idx[inside_all]] = False
            idx = idx[centre_in & ~inside_all]
            if len(idx) == 0:
                continue
        foot = _footprint(e, float(margin[i]))
        polys = box_polygons(obs[idx])
        areas = np.maximum(shapely.area(polys), 1e-12)
        inside = shapely.area(shapely.intersection(polys, foot)) / areas
        keep[i, idx[inside >= 0.5]] = False
    return [obs[k] for k in keep]


def _masks(egos, scene, now_ns):
    """The keep mask before the own-body test, recovered from the function itself: with every row moved
    far from every ego's footprint nothing is "near", so only the distance and label rules apply."""
    import revision_worker.requests as rq
    obs = scene.obstacles
    ex = np.array([e.x_m for e in egos])
    ey = np.array([e.y_m for e in egos])
    speed = np.abs(np.array([e.speed_mps for e in egos]))
    reach_e = np.array([max(0.5 * math.hypot(e.length_m, e.width_m),
                            max((float(np.hypot(p[:, 0], p[:, 1]).max()) for p in e.extras), default=0.0))
                        for e in egos])
    lag_s = max(0.0, (now_ns - scene.stamp_ns) * 1e-9)
    cell = np.full(len(egos), scene.resolution_m)
    margin = np.minimum(2.0 * cell + speed * lag_s, 0.25 * np.array([e.length_m for e in egos]))
    dist = np.hypot(obs[None, :, 0] - ex[:, None], obs[None, :, 1] - ey[:, None])
    touch = reach_e[:, None] + scene.reach_m[None, :] + margin[:, None]
    g = rq.GATEKEEPER
    brake = np.array([abs((e.limits or {}).get("accel_min_mps2", -6.0)) for e in egos])
    look = np.maximum(2.0, g.hold_s + 2.0 * g.lag_s + speed / np.maximum(brake, 1e-3) + g.standing_s)
    keep = dist <= touch + (speed[:, None] + scene.speed_mps[None, :]) * look[:, None]
    for i, e in enumerate(egos):  # traffic coming at the ego: kept for the gatekeeper's whole horizon
        for j in range(obs.shape[0]):
            v = obs[j, 5:7]
            to_ego = np.array([e.x_m - obs[j, 0], e.y_m - obs[j, 1]])
            within = float(v @ to_ego) >= math.cos(rq.APPROACH_ANGLE_RAD) * float(np.hypot(*v)) * dist[i, j]
            if within and float(v @ to_ego) > 0.0 and \
                    dist[i, j] <= touch[i, j] + (speed[i] + scene.speed_mps[j]) * g.max_horizon_s:
                keep[i, j] = True
    ids = {e.vehicle_id: i for i, e in enumerate(egos)}
    vehicle_row = np.array([lab in ids for lab in scene.labels.tolist()], dtype=bool)
    for j in np.flatnonzero(vehicle_row).tolist():
        keep[ids[scene.labels[j]], j] = False
    near = keep & ~vehicle_row[None, :] & (dist <= touch)
    return keep, near, margin


def test_obstacles_for_all_matches_the_one_ego_loop():
    rng = np.random.default_rng(5)
    for _ in range(20):
        n_e = int(rng.integers(1, 25))
        egos = []
        rows = []
        labels = []
        for k in range(n_e):
            x, y, yaw = rng.uniform(0, 200), rng.uniform(-10, 10), rng.uniform(-math.pi, math.pi)
            extras = ()
            if rng.random() < 0.2:  # an opened door on the left
                extras = (np.array([[0.5, 0.9], [-0.5, 0.9], [-0.5, 1.6], [0.5, 1.6]]),)
            egos.append(EgoState(f"v{k}", x, y, yaw, rng.uniform(0, 20), 4.5, 1.8, 2.7, 0, None, extras))
            # its own body as the tracker sees it (noised), sometimes a grid sliver of it, and neighbours
            body = [x + rng.normal(0, 0.2), y + rng.normal(0, 0.2), 4.5 + rng.normal(0, 0.2), 1.8, yaw]
            rows.append(body)
            labels.append(f"t{k}" if rng.random() < 0.8 else "")
            if rng.random() < 0.5:
                c, s = math.cos(yaw), math.sin(yaw)
                off = rng.uniform(-2.5, 2.5)
                rows.append([x + off * c, y + off * s, rng.uniform(0.5, 3.0), rng.uniform(0.3, 2.5), yaw])
                labels.append("")
        for _ in range(int(rng.integers(0, 30))):
            rows.append([rng.uniform(0, 200), rng.uniform(-10, 10), 4.5, 1.8, rng.uniform(-3, 3)])
            labels.append(f"t{len(labels)}")
        arr = np.zeros((len(rows), 11))
        arr[:, :5] = rows
        arr[:, 5] = rng.uniform(-5, 20, len(rows))
        lab = np.asarray(labels, dtype=object)
        scene = SceneArrays(arr, lab, lab == "", 0.5 * np.hypot(arr[:, 2], arr[:, 3]),
                            np.hypot(arr[:, 5], arr[:, 6]), 0, 1, 1.0)
        now = int(rng.integers(0, 80_000_000))
        got = obstacles_for_all(egos, scene, now_ns=now)
        want = _obstacles_for_all_reference(egos, scene, now)
        for g, w in zip(got, want, strict=True):
            assert np.array_equal(g, w)
