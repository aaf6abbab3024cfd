"""Planning backbones: what produces the *nominal* command that Revisor then revises.

Deliberately ordinary planners, as the paper's experiments use: an IDM-like speed controller that only
reacts to a leader already inside its own lane (so it is blind to cut-ins until they are in front of it)
and a pure-pursuit tracker that follows a lane's centerline. Pure functions on plain data: the fleet's
vehicle agents, the in-process scenarios and the SUMO experiment all call these same functions.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from revisor.reference_path import ReferencePath, wrap_angle
from vehicle_agents.dynamics import VehicleParams, VehicleState


@dataclass(frozen=True)
class IdmParams:
    """Intelligent Driver Model parameters (Treiber et al.)."""

    desired_speed_mps: float = 15.0
    time_headway_s: float = 1.2
    min_gap_m: float = 2.0
    accel_mps2: float = 1.5  # a: maximum acceleration of the model
    comfort_decel_mps2: float = 2.0  # b: the model's comfortable deceleration
    exponent: float = 4.0
    # The planner's own braking authority, like an ACC that never brakes harder than this: the naive
    # backbone of the paper's experiments, which trusts the safety layer for emergencies.
    max_decel_mps2: float = 9.0


def idm_accel(speed_mps: float, gap_m: float | None, leader_speed_mps: float, p: IdmParams) -> float:
    """IDM acceleration; ``gap_m`` is bumper-to-bumper, ``None`` means a free road."""
    free = 1.0 - (max(speed_mps, 0.0) / max(p.desired_speed_mps, 1e-3)) ** p.exponent
    if gap_m is None:
        return p.accel_mps2 * free
    dv = speed_mps - leader_speed_mps
    s_star = p.min_gap_m + max(0.0, speed_mps * p.time_headway_s
                               + speed_mps * dv / (2.0 * math.sqrt(p.accel_mps2 * p.comfort_decel_mps2)))
    return p.accel_mps2 * (free - (s_star / max(gap_m, 0.05)) ** 2)


def pure_pursuit_steer(state: VehicleState, path: ReferencePath, wheelbase_m: float, lookahead_m: float,
                       lateral_offset_m: float = 0.0) -> float:
    """Front-wheel angle that steers toward the point ``lookahead_m`` ahead on the path (offset by
    ``lateral_offset_m``, left positive, to follow a parallel line such as another lane)."""
    here = path.project(state.x_m, state.y_m)
    tx, ty, _ = path.pose_at(here.s_m + lookahead_m, lateral_offset_m)
    return steer_toward(state.x_m, state.y_m, state.yaw_rad, tx, ty, wheelbase_m)


def steer_toward(x_m: float, y_m: float, yaw_rad: float, target_x_m: float, target_y_m: float,
                 wheelbase_m: float) -> float:
    """Pure pursuit's front-wheel angle from the pose ``(x, y, yaw)`` toward the target point."""
    alpha = wrap_angle(math.atan2(target_y_m - y_m, target_x_m - x_m) - yaw_rad)
    dist = max(math.hypot(target_x_m - x_m, target_y_m - y_m), 1e-3)
    return math.atan2(2.0 * wheelbase_m * math.sin(alpha), dist)


@dataclass(frozen=True)
class Neighbour:
    """What a planner knows of another vehicle (from perception or the fleet's states)."""

    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    length_m: float
    width_m: float


@dataclass(frozen=True)
class LaneFollower:
    """Lane following: pure pursuit on the lane, IDM on the leader in the lane.

    The leader is the nearest vehicle ahead whose centre lies within ``leader_window_m`` of the lane's
    centre line: with the default (less than a lane half-width) a vehicle cutting in is ignored until it is
    mostly in the lane, which is what makes this planner need a safety layer.
    """

    lane: ReferencePath
    idm: IdmParams
    lookahead_time_s: float = 1.0
    min_lookahead_m: float = 2.0
    leader_window_m: float = 0.8
    horizon_m: float = 100.0

    def leader(self, ego: VehicleState, params: VehicleParams,
               others: Iterable[Neighbour]) -> tuple[float | None, float]:
        """(bumper-to-bumper gap, leader speed along the lane) of the leader, or (None, 0)."""
        me = self.lane.project(ego.x_m, ego.y_m)
        best_gap, best_speed = None, 0.0
        for o in others:
            pr = self.lane.project(o.x_m, o.y_m)
            ds = pr.s_m - me.s_m
            if self.lane.closed:
                ds = (ds + 0.5 * self.lane.length_m) % self.lane.length_m - 0.5 * self.lane.length_m
            if ds <= 0.0 or ds > self.horizon_m or abs(pr.d_m) > self.leader_window_m:
                continue
            gap = ds - 0.5 * (params.length_m + o.length_m)
            if best_gap is None or gap < best_gap:
                best_gap = gap
                best_speed = o.speed_mps * math.cos(wrap_angle(o.yaw_rad - pr.heading_rad))
        return best_gap, best_speed

    def command(self, ego: VehicleState, params: VehicleParams,
                others: Iterable[Neighbour]) -> tuple[float, float]:
        """Nominal ``(accel_mps2, steer_rad)``."""
        gap, leader_speed = self.leader(ego, params, others)
        steer = pure_pursuit_steer(ego, self.lane, params.wheelbase_m, self.lookahead_m(ego.speed_mps))
        return self.finish(ego.speed_mps, params, gap, leader_speed, steer)

    def lookahead_m(self, speed_mps: float) -> float:
        return max(self.min_lookahead_m, self.lookahead_time_s * speed_mps)

    def finish(self, speed_mps: float, params: VehicleParams, gap_m: float | None, leader_speed_mps: float,
               steer_rad: float) -> tuple[float, float]:
        """The command from the leader's gap and speed and the pure-pursuit angle (within the limits)."""
        accel = max(idm_accel(speed_mps, gap_m, leader_speed_mps, self.idm), -self.idm.max_decel_mps2)
        return (min(max(accel, params.accel_min_mps2), params.accel_max_mps2),
                min(max(steer_rad, -params.steer_max_rad), params.steer_max_rad))


def leaders_many(lane: ReferencePath, ego_s_m: np.ndarray, ego_length_m: np.ndarray, horizon_m: np.ndarray,
                 window_m: np.ndarray, pair_ego: np.ndarray, pair_cand: np.ndarray, cand_s_m: np.ndarray,
                 cand_d_m: np.ndarray, cand_length_m: np.ndarray, n_cand: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`LaneFollower.leader`'s search for E egos on one lane at once. Ego ``e`` is at arc length
    ``ego_s_m[e]`` on ``lane``; the (ego, candidate) pairs (``pair_ego``, ``pair_cand`` < ``n_cand``: the
    candidates each ego's planner is given) come with the candidate's projection on the lane and length.
    Returns each ego's leader's candidate index (-1: none) and bumper-to-bumper gap (NaN: none): of the
    smallest gaps the one of the lowest candidate index, as the loop's strict ``<`` over them in order."""
    ds = cand_s_m - ego_s_m[pair_ego]
    if lane.closed:
        ds = (ds + 0.5 * lane.length_m) % lane.length_m - 0.5 * lane.length_m
    skip = (ds <= 0.0) | (ds > horizon_m[pair_ego]) | (np.abs(cand_d_m) > window_m[pair_ego])
    gap = ds - 0.5 * (ego_length_m[pair_ego] + cand_length_m)
    n_ego = len(ego_s_m)
    dense = np.full((n_ego, n_cand), np.inf)
    ok = ~skip
    dense[pair_ego[ok], pair_cand[ok]] = gap[ok]
    if not n_cand:
        return np.full(n_ego, -1, dtype=np.int64), np.full(n_ego, np.nan)
    k = np.argmin(dense, axis=1)
    best = dense[np.arange(n_ego), k]
    has = best < np.inf
    return np.where(has, k, -1), np.where(has, best, np.nan)
