"""The fallback respects the vehicle's own limits: a state without limits brakes at the fleet's vehicle
limits (the map's: -3 m/s^2 for the sandbox's mini-vehicles), never at the core's full-size -6; limits in a
state are bounded. Pure: no network."""

from __future__ import annotations

import pytest

from revision_worker.cycle import WorkerCycle
from revision_worker.requests import parse_state
from revisor.errors import InputError
from revisor.maps import load_map
from tests.test_worker_cycle import NOW, ROADS, _nominal, _pose_state_msg

SANDBOX = load_map("mcct_sandbox")
V = SANDBOX.vehicle
MAP_LIMITS = {"accel_min_mps2": V.accel_min_mps2, "accel_max_mps2": V.accel_max_mps2,
              "steer_max_rad": V.steer_max_rad}


def test_a_stale_vehicle_without_limits_brakes_at_the_maps_limit_not_the_full_size_default() -> None:
    assert MAP_LIMITS["accel_min_mps2"] == -3.0
    msg = _pose_state_msg(23.0)
    msg.pop("limits")
    for default, expected in ((MAP_LIMITS, -3.0), (None, -6.0)):  # with / without the map's limits
        cyc = WorkerCycle(ROADS, warn=lambda _: None, default_limits=default)
        cyc.set_state("v2", parse_state(msg, "v2"), NOW)
        cyc.set_nominal("v2", _nominal("v2"), NOW)
        (_, body), = cyc.step(NOW)  # no scene: the stale-perception fallback
        assert body["status"] == "fallback" and body["accel_mps2"] == expected


@pytest.mark.parametrize("limits", [
    {"accel_min_mps2": -100.0, "accel_max_mps2": 1.5, "steer_max_rad": 0.5},
    {"accel_min_mps2": -3.0, "accel_max_mps2": 1e6, "steer_max_rad": 0.5},
    {"accel_min_mps2": -3.0, "accel_max_mps2": 1.5, "steer_max_rad": 2.0},
    {"accel_min_mps2": 1.0, "accel_max_mps2": 1.5, "steer_max_rad": 0.5},
])
def test_implausible_limits_in_a_state_are_refused(limits: dict) -> None:
    msg = _pose_state_msg(23.0)
    msg["limits"] = limits
    with pytest.raises(InputError):
        parse_state(msg, "v2")
