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

import numpy as np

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



# ---------------------------------------------------------------------- many vehicles at once
#: Columns of a state array (:func:`step_many`): one row per vehicle, the fields of :class:`VehicleState`.
STATE_COLUMNS = ("x_m", "y_m", "yaw_rad", "speed_mps", "accel_mps2", "steer_rad")


@dataclass(frozen=True)
class ParamsArrays:
    """The :class:`VehicleParams` of a group of vehicles as one array per field (for :func:`step_many`);
    the actuator lags as the distinct values and each vehicle's index into them (the lag's blend is one
    ``math.exp`` per distinct lag and step, not one per vehicle)."""

    accel_min_mps2: np.ndarray
    accel_max_mps2: np.ndarray
    steer_max_rad: np.ndarray
    steer_rate_max_radps: np.ndarray
    speed_max_mps: np.ndarray
    wheelbase_m: np.ndarray
    taus_s: tuple[float, ...]
    tau_index: np.ndarray

    @classmethod
    def of(cls, params: list[VehicleParams]) -> ParamsArrays:
        taus = sorted({p.actuator_tau_s for p in params})
        where = {t: i for i, t in enumerate(taus)}
        col = lambda name: np.array([getattr(p, name) for p in params], dtype=np.float64)  # noqa: E731
        return cls(col("accel_min_mps2"), col("accel_max_mps2"), col("steer_max_rad"),
                   col("steer_rate_max_radps"), col("speed_max_mps"), col("wheelbase_m"), tuple(taus),
                   np.array([where[p.actuator_tau_s] for p in params], dtype=np.int64))


def _map(fn, values: np.ndarray) -> np.ndarray:
    """``fn`` (a ``math`` function) on every element: numpy's SIMD transcendental functions differ from
    ``math``'s in the last bit on some machines, and :func:`step_many` must equal :func:`step` exactly."""
    return np.fromiter(map(fn, values.tolist()), dtype=np.float64, count=len(values))


def _clip_many(value: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.where(value < lo, lo, np.where(value > hi, hi, value))  # exactly _clip, element by element


def step_many(state: np.ndarray, params: ParamsArrays, accel_cmd_mps2: np.ndarray, steer_cmd_rad: np.ndarray,
              dt_s: float) -> np.ndarray:
    """:func:`step` for every vehicle of a group in one vectorised pass: ``state`` is (N, 6) (columns
    :data:`STATE_COLUMNS`), the commands (N,); returns the new (N, 6) state. Each row equals, bit for bit,
    what :func:`step` gives for that vehicle (the same operations in the same order; the transcendental
    functions are ``math``'s, element by element)."""
    x0, y0, yaw0, v0, a0, st0 = (state[:, k] for k in range(6))
    a_cmd = np.asarray(accel_cmd_mps2, dtype=np.float64)
    d_cmd = np.asarray(steer_cmd_rad, dtype=np.float64)
    finite = np.isfinite(a_cmd) & np.isfinite(d_cmd)  # a non-finite command: brake, hold the wheel
    a_cmd = np.where(finite, a_cmd, params.accel_min_mps2)
    d_cmd = np.where(finite, d_cmd, st0)
    a_cmd = _clip_many(a_cmd, params.accel_min_mps2, params.accel_max_mps2)
    d_cmd = _clip_many(d_cmd, -params.steer_max_rad, params.steer_max_rad)
    blends = [1.0 - math.exp(-dt_s / tau) if tau > 0 else 1.0 for tau in params.taus_s]
    blend = np.array(blends, dtype=np.float64)[params.tau_index]
    accel = a0 + blend * (a_cmd - a0)
    steer_target = st0 + blend * (d_cmd - st0)
    max_dsteer = params.steer_rate_max_radps * dt_s
    steer = st0 + _clip_many(steer_target - st0, -max_dsteer, max_dsteer)

    speed = v0 + accel * dt_s
    stopping = speed <= 0.0
    # Stop within the step rather than reverse; the time actually spent moving is v0 / |a|.
    braking = stopping & (accel < 0)
    moving_dt = np.where(stopping, 0.0, dt_s)
    moving_dt[braking] = v0[braking] / -accel[braking]
    accel = np.where(stopping, np.where(v0 > 0, np.where(accel > 0.0, 0.0, accel), 0.0), accel)
    speed = np.where(stopping, 0.0, np.where(params.speed_max_mps < speed, params.speed_max_mps, speed))
    v_mid = 0.5 * (v0 + speed)
    yaw_rate = v_mid * _map(math.tan, steer) / params.wheelbase_m
    yaw_mid = yaw0 + 0.5 * yaw_rate * moving_dt
    x = x0 + v_mid * _map(math.cos, yaw_mid) * moving_dt
    y = y0 + v_mid * _map(math.sin, yaw_mid) * moving_dt
    yaw = _map(lambda a: math.remainder(a, math.tau), yaw0 + yaw_rate * moving_dt)
    return np.column_stack([x, y, yaw, speed, accel, steer])
