"""The in-process closed loop of one scenario: planner -> revision -> vehicle model, deterministic.

Consumes a :class:`hub.scenario.Scenario`, a revision mode (``off`` | ``obstacles`` | ``full``) and whether
supplementary boxes from the occupancy grid are used; produces a :class:`RunResult` with the metrics of the
run and a per-step trace for plots. Every step (``dt_s``):

1. every background vehicle (BV) acts out its scripted behaviour: pure pursuit on the road with a lateral
   offset that ramps for a cut-in or a swerve, IDM toward its desired speed, or a scripted hard brake.
   BVs ignore the ego on purpose: they are the disturbance;
2. perception, built as the worker builds it: one box per BV (true pose and velocity) and, if the scenario
   has a grid, an occupancy grid around the ego in which every cell that any part of any vehicle touches
   (bodies, the ego's included, and loads sticking out) is occupied (``perception_bridge.camera.rasterise``,
   the fleet's camera rasteriser: positive-area overlap, the convention the conversion deletes by);
   ``perception_bridge.supplement`` turns
   the cells no box covers into supplementary boxes (static: a grid carries no velocity);
3. the ego's planner (``vehicle_agents.planners.LaneFollower``, whose IDM is blind to cut-ins) gives the
   nominal command, which ``revision_worker.revise`` revises in the requested mode;
4. every vehicle moves by ``vehicle_agents.dynamics.step`` (the one vehicle model);
5. checks with shapely: the ego's rectangle against every other rectangle and every load (a collision
   ends the run: what follows a crash says nothing about the revision), and the ego's corners against the
   drivable area in the Frenet frame of the road.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely

from hub.scenario import Behaviour, GridSpec, Scenario, VehicleSpec
from perception_bridge import supplement
from perception_bridge.camera import rasterise
from revision_worker import revise
from revisor.contract import MODES
from revisor.geometry import box_corners
from revisor.reference_path import ReferencePath
from vehicle_agents.dynamics import VehicleState, step
from vehicle_agents.planners import IdmParams, LaneFollower, Neighbour, idm_accel, pure_pursuit_steer


@dataclass
class RunResult:
    scenario: str
    mode: str
    supplementary: bool
    metrics: dict[str, Any]
    trace: dict[str, np.ndarray] = field(repr=False)

    def summary(self) -> dict[str, Any]:
        """JSON-ready: the run's identity and its metrics."""
        return {"scenario": self.scenario, "mode": self.mode, "supplementary": self.supplementary,
                **self.metrics}


# ----------------------------------------------------------------------------------------------------------
# Background vehicles: scripted behaviour on top of the shared planners
# ----------------------------------------------------------------------------------------------------------


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def target_offset_m(spec: VehicleSpec, t_s: float) -> float:
    """The lateral offset from the road centerline that a BV's pure pursuit aims at, at time ``t_s``."""
    b = spec.behaviour
    base = spec.lane_offset_m
    if b.kind == "cut_in":
        return base + (b.to_offset_m - base) * _smoothstep((t_s - b.at_s) / b.duration_s)
    if b.kind == "swerve":
        out = _smoothstep((t_s - b.at_s) / b.duration_s)
        back = _smoothstep((t_s - b.at_s - b.duration_s - b.hold_s) / b.duration_s)
        return base + b.offset_m * (out - back)
    return base


def _idm(spec: VehicleSpec) -> IdmParams:
    p = spec.planner
    extra = {} if p.brake_limit_mps2 is None else {"max_decel_mps2": p.brake_limit_mps2}
    return IdmParams(desired_speed_mps=p.desired_speed_mps, time_headway_s=p.time_headway_s,
                     min_gap_m=p.min_gap_m, accel_mps2=p.accel_mps2, comfort_decel_mps2=p.comfort_decel_mps2,
                     **extra)


def bv_command(spec: VehicleSpec, state: VehicleState, road: ReferencePath, t_s: float) -> tuple[float,
                                                                                                 float]:
    """(accel_mps2, steer_rad) of a background vehicle at ``t_s``."""
    b: Behaviour = spec.behaviour
    lookahead = max(spec.planner.min_lookahead_m, spec.planner.lookahead_time_s * state.speed_mps)
    steer = pure_pursuit_steer(state, road, spec.params.wheelbase_m, lookahead,
                               lateral_offset_m=target_offset_m(spec, t_s))
    accel = idm_accel(state.speed_mps, None, 0.0, _idm(spec))
    if b.kind == "brake" and t_s >= b.at_s:
        # Brake hard down to until_speed, then hold it (a stopped car stays stopped).
        accel = -b.decel_mps2 if state.speed_mps > b.until_speed_mps + 1e-3 else (
            -b.decel_mps2 if b.until_speed_mps == 0.0 else 0.0)
    elif b.kind == "cut_in" and b.accel_mps2 is not None and b.at_s <= t_s <= b.at_s + b.duration_s:
        accel = b.accel_mps2
    return accel, steer


# ----------------------------------------------------------------------------------------------------------
# Perception: boxes, the occupancy grid, supplementary boxes
# ----------------------------------------------------------------------------------------------------------


def body_polygon(state: VehicleState, spec: VehicleSpec) -> shapely.Polygon:
    return shapely.Polygon(box_corners(state.x_m, state.y_m, spec.params.length_m, spec.params.width_m,
                                       state.yaw_rad))


def load_polygons(state: VehicleState, spec: VehicleSpec) -> list[shapely.Polygon]:
    """The vehicle's load parts in the world frame."""
    c, s = math.cos(state.yaw_rad), math.sin(state.yaw_rad)
    out = []
    for part in spec.load:
        x = state.x_m + c * part.x_m - s * part.y_m
        y = state.y_m + s * part.x_m + c * part.y_m
        out.append(shapely.Polygon(box_corners(x, y, part.length_m, part.width_m, state.yaw_rad)))
    return out


def grid_window(ego: VehicleState, spec: GridSpec) -> tuple[tuple[float, float], int]:
    """(origin_xy_m, cells per side) of a world-aligned grid around the ego, the origin snapped to the
    resolution so that cells do not shimmer as the ego moves."""
    res = spec.resolution_m
    n = round(2.0 * spec.half_size_m / res)
    x0 = math.floor((ego.x_m - spec.half_size_m) / res) * res
    y0 = math.floor((ego.y_m - spec.half_size_m) / res) * res
    return (x0, y0), n


def box_row(state: VehicleState, spec: VehicleSpec) -> list[float]:
    """[x_m, y_m, length_m, width_m, yaw_rad, vx_mps, vy_mps] of a detected vehicle."""
    return [state.x_m, state.y_m, spec.params.length_m, spec.params.width_m, state.yaw_rad,
            state.speed_mps * math.cos(state.yaw_rad), state.speed_mps * math.sin(state.yaw_rad)]


def perceive(scenario: Scenario, ego: VehicleState, others: list[VehicleState], *,
             supplementary: bool) -> tuple[list[dict[str, float]], int]:
    """The obstacle list the revision gets, and how many of its entries are supplementary boxes."""
    keys = ("x_m", "y_m", "length_m", "width_m", "yaw_rad", "vx_mps", "vy_mps")
    rows = [box_row(s, v) for s, v in zip(others, scenario.vehicles, strict=True)]
    obstacles = [dict(zip(keys, r, strict=True)) for r in rows]
    if scenario.grid is None or not supplementary:
        return obstacles, 0
    origin, n = grid_window(ego, scenario.grid)
    polys = [body_polygon(ego, scenario.ego)]
    for s, v in zip(others, scenario.vehicles, strict=True):
        polys.append(body_polygon(s, v))
        polys.extend(load_polygons(s, v))
    grid = np.zeros((n, n), dtype=np.uint8)
    rasterise(grid, [np.asarray(poly.exterior.coords)[:-1] for poly in polys], scenario.grid.resolution_m,
              origin)
    # As the worker: the ego is in the grid and in the box list (its own cells are covered), then left out.
    boxes = np.array([box_row(ego, scenario.ego)[:5]] + [r[:5] for r in rows], dtype=np.float64)
    extra = supplement(boxes, grid, scenario.grid.resolution_m, origin)
    for b in extra:
        obstacles.append(dict(zip(keys, [*map(float, b), 0.0, 0.0], strict=True)))
    return obstacles, len(extra)


# ----------------------------------------------------------------------------------------------------------
# The loop
# ----------------------------------------------------------------------------------------------------------


def _initial_state(road: ReferencePath, spec: VehicleSpec) -> VehicleState:
    x, y, yaw = road.pose_at(spec.s_m, spec.lane_offset_m)
    return VehicleState(x_m=x, y_m=y, yaw_rad=yaw, speed_mps=spec.speed_mps)


def ego_lane_path(road: ReferencePath, spec: VehicleSpec) -> ReferencePath:
    """The lane the ego's planner follows: the road at ``lane_offset_m``, or a smooth merge to another
    offset when the scenario gives a ``lane_change``."""
    lc = spec.lane_change
    if lc is None:
        return ReferencePath(road.offset_polyline(spec.lane_offset_m))
    s = np.arange(0.0, road.length_m, 0.5)
    d = spec.lane_offset_m + (lc.to_offset_m - spec.lane_offset_m) * np.array(
        [_smoothstep((si - lc.start_s_m) / lc.length_m) for si in s])
    return ReferencePath([road.pose_at(si, di)[:2] for si, di in zip(s, d, strict=True)])


def run(scenario: Scenario, mode: str, *, supplementary: bool = True) -> RunResult:
    """Run one scenario in one revision mode; deterministic (no randomness, no wall clock in the loop)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    road = ReferencePath(scenario.road.centerline_m)
    ego_spec = scenario.ego
    ego_lane = ego_lane_path(road, ego_spec)
    planner = LaneFollower(lane=ego_lane, idm=_idm(ego_spec),
                           lookahead_time_s=ego_spec.planner.lookahead_time_s,
                           min_lookahead_m=ego_spec.planner.min_lookahead_m,
                           leader_window_m=ego_spec.planner.leader_window_m)
    p = ego_spec.params
    road_msg = {"centerline": road, "left_m": scenario.road.left_m, "right_m": scenario.road.right_m}
    limits = {"accel_min_mps2": p.accel_min_mps2, "accel_max_mps2": p.accel_max_mps2,
              "steer_max_rad": p.steer_max_rad}

    ego = _initial_state(road, ego_spec)
    others = [_initial_state(road, v) for v in scenario.vehicles]
    n_steps = round(scenario.duration_s / scenario.dt_s)
    tr: dict[str, list] = {k: [] for k in ("t_s", "x_m", "y_m", "yaw_rad", "speed_mps", "lateral_offset_m",
                                          "accel0_mps2", "steer0_rad", "accel_mps2", "steer_rad", "min_h",
                                          "departure_m", "n_supplementary")}
    others_xy = [[] for _ in others]
    statuses: dict[str, int] = {}
    min_h = math.inf
    min_dist = math.inf
    collision: tuple[float, str] | None = None
    revise_s: list[float] = []
    wall0 = time.perf_counter()

    for k in range(n_steps + 1):
        t = k * scenario.dt_s
        # ---- checks on the current state (k = 0 included: a scenario must not start in a crash)
        ego_poly = body_polygon(ego, ego_spec)
        hit = None
        for s, v in zip(others, scenario.vehicles, strict=True):
            parts = [(v.id, body_polygon(s, v))] + [
                (f"{v.id}:load[{i}]", lp) for i, lp in enumerate(load_polygons(s, v))]
            for label, poly in parts:
                min_dist = min(min_dist, float(shapely.distance(ego_poly, poly)))
                if hit is None and ego_poly.intersects(poly):
                    hit = label
        corners = box_corners(ego.x_m, ego.y_m, p.length_m, p.width_m, ego.yaw_rad)
        depth = 0.0
        for cx, cy in corners:
            d = road.project(cx, cy).d_m
            depth = max(depth, d - scenario.road.left_m, scenario.road.right_m - d)
        lateral = road.project(ego.x_m, ego.y_m).d_m - ego_spec.lane_offset_m
        for i, s in enumerate(others):
            others_xy[i].append((s.x_m, s.y_m, s.yaw_rad))
        if hit is not None:
            collision = (t, hit)
        if collision is not None or k == n_steps:
            tr["t_s"].append(t)
            for key, val in (("x_m", ego.x_m), ("y_m", ego.y_m), ("yaw_rad", ego.yaw_rad),
                             ("speed_mps", ego.speed_mps), ("lateral_offset_m", lateral),
                             ("departure_m", max(depth, 0.0))):
                tr[key].append(val)
            for key in ("accel0_mps2", "steer0_rad", "accel_mps2", "steer_rad", "min_h", "n_supplementary"):
                tr[key].append(math.nan)
            break

        # ---- the ego: perception -> planner -> revision
        obstacles, n_sup = perceive(scenario, ego, others, supplementary=supplementary)
        neighbours = [Neighbour(s.x_m, s.y_m, s.yaw_rad, s.speed_mps, v.params.length_m, v.params.width_m)
                      for s, v in zip(others, scenario.vehicles, strict=True)]
        a0, d0 = planner.command(ego, p, neighbours)  # the IDM's own braking authority applies
        request = {"ego": {"x_m": ego.x_m, "y_m": ego.y_m, "yaw_rad": ego.yaw_rad, "speed_mps": ego.speed_mps,
                           "length_m": p.length_m, "width_m": p.width_m, "wheelbase_m": p.wheelbase_m},
                   "nominal": {"accel_mps2": a0, "steer_rad": d0}, "obstacles": obstacles, "road": road_msg,
                   "limits": limits, "mode": mode}
        if scenario.revision_params:
            request["params"] = dict(scenario.revision_params)
        t0 = time.perf_counter()
        response = revise(request)
        revise_s.append(time.perf_counter() - t0)
        a, d = float(response["accel_mps2"]), float(response["steer_rad"])
        status = str(response.get("status", "?"))
        statuses[status] = statuses.get(status, 0) + 1
        step_h = response.get("min_h")
        if step_h is None:
            hs = list(response.get("barriers") or [])
            step_h = min(hs) if hs else None
        if step_h is not None and math.isfinite(float(step_h)):
            min_h = min(min_h, float(step_h))

        for key, val in (("t_s", t), ("x_m", ego.x_m), ("y_m", ego.y_m), ("yaw_rad", ego.yaw_rad),
                         ("speed_mps", ego.speed_mps), ("lateral_offset_m", lateral),
                         ("accel0_mps2", a0), ("steer0_rad", d0), ("accel_mps2", a), ("steer_rad", d),
                         ("min_h", math.nan if step_h is None else float(step_h)),
                         ("departure_m", max(depth, 0.0)), ("n_supplementary", n_sup)):
            tr[key].append(val)

        # ---- everyone moves
        new_others = []
        for s, v in zip(others, scenario.vehicles, strict=True):
            acc, st = bv_command(v, s, road, t)
            new_others.append(step(s, v.params, acc, st, scenario.dt_s))
        others = new_others
        ego = step(ego, p, a, d, scenario.dt_s)

    trace = {k: np.asarray(v, dtype=np.float64) for k, v in tr.items()}
    for i, v in enumerate(scenario.vehicles):
        trace[f"pose:{v.id}"] = np.asarray(others_xy[i], dtype=np.float64)  # (steps, [x_m, y_m, yaw_rad])
    acc_delta = np.abs(trace["accel_mps2"] - trace["accel0_mps2"])
    steer_delta = np.abs(trace["steer_rad"] - trace["steer0_rad"])
    max_depth = float(np.max(trace["departure_m"]))
    metrics = {
        "collision": collision is not None,
        "collision_time_s": None if collision is None else round(collision[0], 6),
        "collision_with": None if collision is None else collision[1],
        "min_distance_m": float(min_dist) if math.isfinite(min_dist) else None,
        "min_h": float(min_h) if math.isfinite(min_h) else None,
        "max_lateral_offset_m": float(np.max(np.abs(trace["lateral_offset_m"]))),
        "road_departure": max_depth > 0.0,
        "road_departure_depth_m": max_depth,
        "mean_abs_delta_accel_mps2": float(np.nanmean(acc_delta)) if len(acc_delta) > 1 else 0.0,
        "mean_abs_delta_steer_rad": float(np.nanmean(steer_delta)) if len(steer_delta) > 1 else 0.0,
        "min_speed_mps": float(np.min(trace["speed_mps"])),
        "fallbacks": statuses.get("fallback", 0),
        "revised_steps": statuses.get("revised", 0),
        "steps": len(revise_s),
        "simulated_s": float(trace["t_s"][-1]),
        "runtime_s": time.perf_counter() - wall0,
        "revise_ms_mean": 1e3 * float(np.mean(revise_s)) if revise_s else 0.0,
        "revise_ms_max": 1e3 * float(np.max(revise_s)) if revise_s else 0.0,
    }
    return RunResult(scenario=scenario.name, mode=mode, supplementary=supplementary, metrics=metrics,
                     trace=trace)
