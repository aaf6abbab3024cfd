"""Laws of ``revision_worker.revise``: passthrough, bounds, QP optimality, fail-safe, validation."""

from __future__ import annotations

import copy
import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from revision_worker import revise
from revision_worker.qp import QpSolver
from revision_worker.request import parse_request
from revisor.geometry import box_corners

STRAIGHT = [[-200.0, 0.0], [400.0, 0.0]]


def request(**over):
    req = {
        "ego": {"x_m": 0.0, "y_m": 0.0, "yaw_rad": 0.0, "speed_mps": 12.0, "length_m": 4.5, "width_m": 1.8,
                "wheelbase_m": 2.7},
        "nominal": {"accel_mps2": 0.5, "steer_rad": 0.0},
        "obstacles": [],
        "road": {"centerline": STRAIGHT, "left_m": 5.25, "right_m": -1.75},
    }
    req.update(over)
    return req


def car(x, y, vx=0.0, vy=0.0, yaw=0.0):
    return {"x_m": x, "y_m": y, "yaw_rad": yaw, "length_m": 4.5, "width_m": 1.8, "vx_mps": vx, "vy_mps": vy}


# ------------------------------------------------------------------ passthrough and revision
def test_safe_nominal_passes_through_unchanged():
    req = request(obstacles=[car(80.0, 3.5, vx=12.0)], nominal={"accel_mps2": 0.3, "steer_rad": 0.01})
    out = revise(req)
    assert out["status"] == "passthrough"
    assert out["accel_mps2"] == 0.3 and out["steer_rad"] == 0.01  # bit-identical, not re-derived


def test_unsafe_nominal_is_revised_within_bounds_and_rows():
    req = request(obstacles=[car(35.0, 0.0)], nominal={"accel_mps2": 2.0, "steer_rad": 0.0}, mode="obstacles")
    out = revise(req)
    assert out["status"] == "revised"
    assert -6.0 <= out["accel_mps2"] <= 3.0 and abs(out["steer_rad"]) <= 0.5 + 1e-12
    assert out["accel_mps2"] < 2.0  # it brakes (or at least stops accelerating)
    assert out["active"], "a revised command must name the constraint that bound it"


def test_mode_off_returns_nominal_even_when_unsafe():
    req = request(obstacles=[car(10.0, 0.0)], nominal={"accel_mps2": 3.0, "steer_rad": 0.1}, mode="off")
    out = revise(req)
    assert (out["status"], out["accel_mps2"], out["steer_rad"]) == ("passthrough", 3.0, 0.1)
    assert len(out["barriers"]) == 1


def test_out_of_bounds_nominal_is_clipped_not_passed():
    out = revise(request(nominal={"accel_mps2": 9.0, "steer_rad": 0.0}, limits={"accel_min_mps2": -5.0,
                         "accel_max_mps2": 2.0, "steer_max_rad": 0.4}))
    assert out["status"] == "revised" and out["accel_mps2"] == pytest.approx(2.0, abs=1e-6)


def test_barriers_reported_in_request_order():
    obs = [car(50.0, 0.0), car(8.0, 3.5), car(200.0, 0.0)]
    out = revise(request(obstacles=obs, mode="off"))
    h = out["barriers"]
    assert len(h) == 3 and h[1] < h[0] < h[2]
    assert out["min_h"] == min(h)
    assert len(out["road_barriers"]) == 2


# ------------------------------------------------------------------ fail-safe
def test_infeasible_gives_fallback_braking_never_the_nominal():
    # 15 m/s, a stopped car 8 m ahead, the road leaves no room to swerve: nothing satisfies the rows.
    req = request(ego={**request()["ego"], "speed_mps": 15.0}, obstacles=[car(8.0, 0.0)],
                  road={"centerline": STRAIGHT, "left_m": 1.75, "right_m": -1.75},
                  nominal={"accel_mps2": 2.0, "steer_rad": 0.0})
    out = revise(req)
    assert out["status"] == "fallback" and out["reason"]
    assert out["accel_mps2"] == pytest.approx(-6.0, abs=1e-6)


def test_road_rows_relaxed_before_giving_up():
    # A car cuts in beside us: braking alone cannot avoid it, staying between the road edges neither.
    req = request(obstacles=[car(2.0, 2.4, vx=12.0, vy=-3.0)], nominal={"accel_mps2": 0.0, "steer_rad": 0.0},
                  road={"centerline": STRAIGHT, "left_m": 1.75, "right_m": -1.75})
    out = revise(req)
    assert out["status"] == "fallback"
    assert "relaxed" in out["reason"] or "maximum braking" in out["reason"]


def test_fallback_on_a_curve_brakes_along_the_road_and_stays_on_it():
    """The defined safe command on a curve: full braking with the wheel following the road. The closed
    loop is the one world loop (:func:`hub.world.run_world`): the cameras die after the first frame, so
    200 ms later the fleet's worker answers with its stale-perception fallback. Braking from 15 m/s on a
    40 m radius with the wheel straight leaves a 3.5 m road; the fallback keeps the ego on it."""
    from hub.world import Body, Perception, run_world, single_road_map
    from revision_worker.requests import RoadWindows
    from revisor.reference_path import ReferencePath
    from vehicle_agents.dynamics import VehicleParams, VehicleState, step

    radius = 40.0
    th = np.linspace(-0.2, 2.5, 400)
    curve = np.c_[radius * np.sin(th), radius - radius * np.cos(th)]  # left turn through the origin
    path = ReferencePath(curve)
    params = VehicleParams()

    class Curve:  # a hub.world.World: the ego alone on the curve, its planner holding the wheel straight
        dt_s = 0.05
        roads = RoadWindows(single_road_map("curve", path, 1.75, -1.75, params))
        ego = VehicleState(0.0, 0.0, 0.0, 15.0)

        def egos(self):
            return {"ego": params}

        def ego_state(self, vid):
            return self.ego

        def ego_extras(self, vid):
            return ()

        def bodies(self, t):
            e = self.ego
            return [Body("ego", e.x_m, e.y_m, e.yaw_rad, e.speed_mps, params.length_m, params.width_m)]

        def on_contacts(self, contacts, t):
            return bool(contacts)

        def finished(self, t):
            return False

        def nominal(self, vid, t, bodies):
            return 0.0, 0.0

        def advance(self, ego_states, t):
            self.ego = ego_states["ego"]

        def departure_m(self, vid):
            return 0.0

    def worst_offset(state):
        corners = box_corners(state.x_m, state.y_m, params.length_m, params.width_m, state.yaw_rad)
        return max(abs(path.project(x, y).d_m) for x, y in corners)

    world, worst, bodies = Curve(), [0.0], []

    def observe(rec):
        worst[0] = max(worst[0], worst_offset(rec.state))
        if rec.body is not None and rec.t_s > 0.2 + 1e-9:
            bodies.append(rec.body)

    cameras_die = Perception(period_s=1e3)  # one frame at t = 0, the next in 1000 s
    res = run_world(world, mode="full", perception=cameras_die, duration_s=10.0, observer=observe)
    assert res.failures == []
    assert bodies and all(b["status"] == "fallback" and b["accel_mps2"] == -6.0
                          and b["reason"].startswith("stale perception") for b in bodies)
    assert world.ego.speed_mps == 0.0
    assert worst[0] < 1.75

    # The naive "full brake, zero steer" drives off the road.
    state, naive = VehicleState(0.0, 0.0, 0.0, 15.0), 0.0
    for _ in range(200):
        state = step(state, params, -6.0, 0.0, 0.05)
        naive = max(naive, worst_offset(state))
    assert naive > 1.75


# ------------------------------------------------------------------ validation
@pytest.mark.parametrize(("path", "value", "needle"), [
    (("ego", "speed_mps"), float("nan"), "ego.speed_mps"),
    (("ego", "x_m"), "1.0", "ego.x_m"),
    (("nominal", "accel_mps2"), float("inf"), "nominal.accel_mps2"),
    (("nominal", "steer_rad"), None, "nominal.steer_rad"),
    (("ego", "width_m"), -1.0, "ego.width_m"),
])
def test_bad_fields_raise_value_error_naming_the_field(path, value, needle):
    req = copy.deepcopy(request())
    req[path[0]][path[1]] = value
    with pytest.raises(ValueError, match=needle.replace(".", r"\.")):
        revise(req)


def test_missing_and_malformed_sections():
    req = request()
    del req["ego"]["wheelbase_m"]
    with pytest.raises(ValueError, match=r"ego\.wheelbase_m"):
        revise(req)
    with pytest.raises(ValueError, match=r"obstacles\[1\]\.vx_mps"):
        revise(request(obstacles=[car(1.0, 1.0), {**car(2.0, 2.0), "vx_mps": float("nan")}]))
    with pytest.raises(ValueError, match=r"obstacles\[0\]\.yaw_rad"):
        bad = car(1.0, 1.0)
        del bad["yaw_rad"]
        revise(request(obstacles=[bad]))
    with pytest.raises(ValueError, match="mode"):
        revise(request(mode="fast"))
    with pytest.raises(ValueError, match=r"road\.centerline"):
        revise(request(road={"centerline": [[0.0, 0.0]], "left_m": 1.0, "right_m": -1.0}))
    with pytest.raises(ValueError, match="right_m"):
        revise(request(road={"centerline": STRAIGHT, "left_m": -1.0, "right_m": 1.0}))
    with pytest.raises(ValueError, match=r"params\.alpha9"):
        revise(request(params={"alpha9": 1.0}))
    with pytest.raises(ValueError, match="request"):
        revise([1, 2])  # type: ignore[arg-type]


def test_obstacles_may_be_an_array():
    nominal = {"accel_mps2": 2.0, "steer_rad": 0.0}
    as_dicts = revise(request(obstacles=[car(30.0, 0.5, vx=3.0)], nominal=nominal))
    arr = np.array([[30.0, 0.5, 4.5, 1.8, 0.0, 3.0, 0.0]])  # OBSTACLE_COLUMNS order
    as_array = revise(request(obstacles=arr, nominal={"accel_mps2": 2.0, "steer_rad": 0.0}))
    # Same problem, same answer (to solver precision: PIQP's setup and update paths round differently).
    assert as_dicts["status"] == as_array["status"] and as_dicts["barriers"] == as_array["barriers"]
    assert as_dicts["accel_mps2"] == pytest.approx(as_array["accel_mps2"], abs=1e-7)
    assert as_dicts["steer_rad"] == pytest.approx(as_array["steer_rad"], abs=1e-7)


# ------------------------------------------------------------------ the QP against an exact oracle
def exact_qp(u0, q, G, b, lo, hi):
    """Enumerate active sets of a 2-variable QP (bounds as rows): exact to rounding."""
    A = np.vstack([G, np.eye(2), -np.eye(2)])
    c = np.concatenate([b, hi, -lo])
    Qm = np.diag(q)
    best, best_cost = None, math.inf
    feasible = lambda u: np.all(A @ u <= c + 1e-9)  # noqa: E731
    candidates = [u0]
    for i in range(len(A)):  # one active row: minimise on the line A_i u = c_i
        a = A[i]
        lam = (a @ u0 - c[i]) / (a @ np.linalg.solve(Qm, a))
        candidates.append(u0 - lam * np.linalg.solve(Qm, a))
    for i, j in itertools.combinations(range(len(A)), 2):  # two active rows: a vertex
        M = A[[i, j]]
        if abs(np.linalg.det(M)) > 1e-12:
            candidates.append(np.linalg.solve(M, c[[i, j]]))
    for u in candidates:
        if feasible(u):
            cost = (u - u0) @ Qm @ (u - u0)
            if cost < best_cost:
                best, best_cost = u, cost
    return best, best_cost


@settings(max_examples=400, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), rows=st.integers(1, 12))
def test_piqp_solution_matches_active_set_enumeration(seed, rows):
    rng = np.random.default_rng(seed)
    u0 = rng.uniform([-6, -0.5], [3, 0.5])
    q = (1.0, float(rng.uniform(1, 100)))
    G = rng.normal(size=(rows, 2))
    feasible_point = rng.uniform([-5, -0.4], [2, 0.4])
    b = G @ feasible_point + rng.uniform(0, 2, rows)  # feasible by construction
    lo, hi = np.array([-6.0, -0.55]), np.array([3.0, 0.55])
    u, status = QpSolver().solve(u0, q, G, b, lo, hi)
    _, ref_cost = exact_qp(u0, q, G, b, lo, hi)
    assert u is not None, f"PIQP status {status} on a feasible QP"
    cost = (u - u0) @ np.diag(q) @ (u - u0)
    assert cost <= ref_cost + 1e-6 * max(1.0, ref_cost)
    assert np.all(G @ u <= b + 1e-6) and np.all(u >= lo - 1e-7) and np.all(u <= hi + 1e-7)


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 10))
def test_revised_command_respects_bounds_and_is_never_raw_unsafe_nominal(seed, n):
    rng = np.random.default_rng(seed)
    obs = [car(float(rng.uniform(-30, 60)), float(rng.uniform(-6, 6)), float(rng.uniform(-5, 15)),
               float(rng.uniform(-2, 2)), float(rng.uniform(-0.5, 0.5))) for _ in range(n)]
    nominal = {"accel_mps2": float(rng.uniform(-6, 3)), "steer_rad": float(rng.uniform(-0.5, 0.5))}
    req = request(obstacles=obs, nominal=nominal, mode=str(rng.choice(["obstacles", "full"])))
    out = revise(req)
    assert -6.0 - 1e-9 <= out["accel_mps2"] <= 3.0 + 1e-9
    assert abs(out["steer_rad"]) <= 0.5 + 1e-9
    if out["status"] == "passthrough":
        assert (out["accel_mps2"], out["steer_rad"]) == (nominal["accel_mps2"], nominal["steer_rad"])
    parse_request(req)  # the request itself stays valid (revise does not mutate it)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), vehicles=st.integers(1, 8))
def test_revise_many_equals_revise_one_by_one(seed, vehicles):
    from revision_worker import revise_many
    rng = np.random.default_rng(seed)
    reqs = []
    for _ in range(vehicles):
        n = int(rng.integers(0, 6))
        obs = [car(float(rng.uniform(-20, 50)), float(rng.uniform(-6, 6)), float(rng.uniform(-5, 15)),
                   float(rng.uniform(-2, 2)), float(rng.uniform(-0.5, 0.5))) for _ in range(n)]
        ego = {**request()["ego"], "x_m": float(rng.uniform(-5, 5)), "speed_mps": float(rng.uniform(0, 20)),
               "yaw_rad": float(rng.uniform(-0.3, 0.3))}
        reqs.append(request(ego=ego, obstacles=obs, mode=str(rng.choice(["off", "obstacles", "full"])),
                            nominal={"accel_mps2": float(rng.uniform(-6, 3)),
                                     "steer_rad": float(rng.uniform(-0.4, 0.4))},
                            params={"alpha1": 1.5, "alpha2": 1.5} if rng.random() < 0.3 else None))
    many = revise_many(reqs)
    one = [revise(r) for r in reqs]
    for a, b in zip(many, one, strict=True):
        assert a["status"] == b["status"] and a.get("reason") == b.get("reason")
        assert a["barriers"] == pytest.approx(b["barriers"], rel=1e-12, abs=1e-12)
        assert a["accel_mps2"] == pytest.approx(b["accel_mps2"], abs=1e-6)
        assert a["steer_rad"] == pytest.approx(b["steer_rad"], abs=1e-6)


def test_revise_many_names_the_bad_request():
    from revision_worker import revise_many
    bad = request()
    bad["ego"]["speed_mps"] = float("nan")
    with pytest.raises(ValueError, match=r"requests\[1\]: ego\.speed_mps"):
        revise_many([request(), bad])


def test_cached_limits_still_reject_a_bool_that_equals_a_cached_number():
    ok = {"accel_min_mps2": -5.0, "accel_max_mps2": 1.0, "steer_max_rad": 0.4}
    revise(request(limits=ok))
    with pytest.raises(ValueError, match=r"limits\.accel_max_mps2"):
        revise(request(limits={**ok, "accel_max_mps2": True}))


# ------------------------------------------------------------------ a lane change stopped half done
def test_a_straddling_ego_brakes_back_into_its_lane_not_at_the_line():
    """The planner steers the ego over the lane line at 1.75 m, in front of a car coming up in the target
    lane. With the lane lines in the request the gatekeeper's backup brakes back toward the centre of the
    lane that holds the ego's centre (0 m): the QP's answer verifies against that backup (a car 14 m back
    at 16 m/s), and where it does not (10 m back at 20 m/s) the fallback steers back into the lane at
    the acceleration it had, verified. Without lane lines the backup brakes at the offset, 0.35 m across
    the line, nothing verifies and the ego brakes at its limit."""
    road = {"centerline": STRAIGHT, "left_m": 5.25, "right_m": -1.75, "lane_lines_m": [1.75]}
    plain_road = {k: v for k, v in road.items() if k != "lane_lines_m"}
    ego = {"x_m": 0.0, "y_m": 1.2, "yaw_rad": 0.03, "speed_mps": 12.0, "length_m": 4.5, "width_m": 1.8,
           "wheelbase_m": 2.7}
    for x_m, vx_mps, verified_as in ((-14.0, 16.0, "revised"), (-10.0, 20.0, "fallback")):
        req = request(ego=ego, nominal={"accel_mps2": 0.0, "steer_rad": 0.06},
                      obstacles=[car(x_m, 3.5, vx=vx_mps)], road=road)
        out = revise(req)
        assert out["status"] == verified_as and "no command verified" not in out.get("reason", ""), out
        assert out["accel_mps2"] > -1.0  # not braking hard
        if verified_as == "fallback":
            assert "back into its lane" in out["reason"] and "(verified)" in out["reason"], out["reason"]
            assert out["steer_rad"] < -0.05  # toward the lane centre
        plain = revise(request(**{**req, "road": plain_road}))
        assert plain["accel_mps2"] < -2.0, plain  # braking hard (at its limit or a softened road)


def test_with_nothing_verified_a_straddling_ego_brakes_at_its_offset_not_sideways():
    """The car coming up in the target lane is 6 m back at 20 m/s: no braking verifies, not even back into
    the lane. Full braking then keeps the wheel at the current offset (here it cancels the heading, -0.03
    rad), not the way back (-0.13 rad): a sideways move nobody verified is one the fault rule can blame on
    the ego (encounters tailgater #979 on 174d20b: braking back into its lane unverified, the ego moved
    over at 1.9 m/s into the tailgater passing it)."""
    road = {"centerline": STRAIGHT, "left_m": 5.25, "right_m": -1.75, "lane_lines_m": [1.75]}
    req = request(ego={"x_m": 0.0, "y_m": 1.2, "yaw_rad": 0.03, "speed_mps": 12.0, "length_m": 4.5,
                       "width_m": 1.8, "wheelbase_m": 2.7},
                  nominal={"accel_mps2": 0.0, "steer_rad": 0.06}, obstacles=[car(-6.0, 3.5, vx=20.0)],
                  road=road)
    out = revise(req)
    assert "no command verified" in out["reason"] and "back into its lane" not in out["reason"], out["reason"]
    assert out["accel_mps2"] == -6.0 and abs(out["steer_rad"] + 0.03) < 0.01, out


@pytest.mark.parametrize("lines", [[2.0, 1.0], [float("nan")], "1.75", [True]])
def test_bad_lane_lines_are_rejected(lines):
    req = request()
    req["road"]["lane_lines_m"] = lines
    with pytest.raises(ValueError, match=r"road\.lane_lines_m"):
        revise(req)
