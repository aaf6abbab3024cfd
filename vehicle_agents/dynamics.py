"""The vehicle model every simulated vehicle moves by: the paper's kinematic bicycle, eq. (veh system).

``x_dot = v cos(phi)``, ``y_dot = v sin(phi)``, ``v_dot = a``, ``phi_dot = v tan(delta) / L``, with the
position at the centre of the vehicle's rectangle (the paper's mass centre). On top of the paper's model a
simulated vehicle has what real actuators have: a first-order lag from command to actual acceleration and
steer angle, saturation of both, a steering-rate limit and no reversing (a braking car stops, it does not
drive backwards). One implementation serves the fleet, the in-process scenarios and the SUMO experiment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from revisor.vehicle import VehicleParams


@dataclass(frozen=True)
class VehicleState:
    """Pose, speed and the *actual* actuator outputs (after lag and saturation)."""

    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    accel_mps2: float = 0.0
    steer_rad: float = 0.0


def _clip(value: float, lo: float, hi: float) -> float:
    return lo if value < lo else hi if value > hi else value


def step(state: VehicleState, params: VehicleParams, accel_cmd_mps2: float, steer_cmd_rad: float,
         dt_s: float) -> VehicleState:
    """Advance one step of ``dt_s`` under the commanded acceleration and front-wheel angle.

    Actuators first (lag toward the saturated command, exact for a first-order system over the step),
    then the bicycle integrated with the midpoint rule, which is accurate enough at 50 Hz and keeps the
    model free of any solver state.
    """
    if not (math.isfinite(accel_cmd_mps2) and math.isfinite(steer_cmd_rad)):
        # A non-finite command never reaches the wheels: brake, hold the wheel.
        accel_cmd_mps2, steer_cmd_rad = params.accel_min_mps2, state.steer_rad
    a_cmd = _clip(accel_cmd_mps2, params.accel_min_mps2, params.accel_max_mps2)
    d_cmd = _clip(steer_cmd_rad, -params.steer_max_rad, params.steer_max_rad)
    blend = 1.0 - math.exp(-dt_s / params.actuator_tau_s) if params.actuator_tau_s > 0 else 1.0
    accel = state.accel_mps2 + blend * (a_cmd - state.accel_mps2)
    steer_target = state.steer_rad + blend * (d_cmd - state.steer_rad)
    max_dsteer = params.steer_rate_max_radps * dt_s
    steer = state.steer_rad + _clip(steer_target - state.steer_rad, -max_dsteer, max_dsteer)

    speed = state.speed_mps + accel * dt_s
    if speed <= 0.0:
        # Stop within the step rather than reverse; the time actually spent moving is v0 / |a|.
        moving_dt = state.speed_mps / -accel if accel < 0 else 0.0
        speed = 0.0
        accel = min(accel, 0.0) if state.speed_mps > 0 else 0.0
    else:
        moving_dt = dt_s
        speed = min(speed, params.speed_max_mps)
    v_mid = 0.5 * (state.speed_mps + speed)
    yaw_rate = v_mid * math.tan(steer) / params.wheelbase_m
    yaw_mid = state.yaw_rad + 0.5 * yaw_rate * moving_dt
    x = state.x_m + v_mid * math.cos(yaw_mid) * moving_dt
    y = state.y_m + v_mid * math.sin(yaw_mid) * moving_dt
    yaw = math.remainder(state.yaw_rad + yaw_rate * moving_dt, math.tau)
    return VehicleState(x_m=x, y_m=y, yaw_rad=yaw, speed_mps=speed, accel_mps2=accel, steer_rad=steer)

