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
    alpha = wrap_angle(math.atan2(ty - state.y_m, tx - state.x_m) - state.yaw_rad)
    dist = max(math.hypot(tx - state.x_m, ty - state.y_m), 1e-3)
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
        accel = max(idm_accel(ego.speed_mps, gap, leader_speed, self.idm), -self.idm.max_decel_mps2)
        lookahead = max(self.min_lookahead_m, self.lookahead_time_s * ego.speed_mps)
        steer = pure_pursuit_steer(ego, self.lane, params.wheelbase_m, lookahead)
        return (min(max(accel, params.accel_min_mps2), params.accel_max_mps2),
                min(max(steer, -params.steer_max_rad), params.steer_max_rad))
