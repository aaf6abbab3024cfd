"""Laws of the disturbance library (vehicle_agents.disturbances) and the fleet agent running it."""

from __future__ import annotations

import itertools
import math
import time

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from revisor.fleet_scenarios import DisturbanceSpec, load_scenario
from revisor.vehicle import VehicleParams
from vehicle_agents.agent import VehicleAgent
from vehicle_agents.disturbances import (
    FLEET_CUT_IN_LOOKAHEAD_SCALE,
    NO_EFFECT,
    STOPPED_MPS,
    Brake,
    CutIn,
    StopAndGo,
    Swerve,
    brake,
    effect,
    from_fleet_spec,
    note_stop,
    smoothstep,
    stop_and_go,
)

# Pure arithmetic: no deadline (a loaded shared machine would make the 200 ms default flaky).
laws = settings(deadline=None)

times = st.floats(-50.0, 150.0, allow_nan=False)
starts = st.floats(0.0, 100.0, allow_nan=False)
offsets = st.floats(-10.0, 10.0, allow_nan=False)
ramps = st.floats(0.01, 20.0, allow_nan=False)
speeds = st.floats(0.0, 60.0, allow_nan=False)


@st.composite
def cut_ins(draw: st.DrawFn) -> CutIn:
    ramp = draw(st.one_of(st.just(0.0), ramps))
    return CutIn(start_s=draw(starts), from_offset_m=draw(offsets), to_offset_m=draw(offsets), ramp_s=ramp,
                 duration_s=ramp + draw(st.floats(0.0, 10.0)),
                 accel_mps2=draw(st.one_of(st.none(), st.floats(-10.0, 5.0))),
                 lookahead_scale=draw(st.floats(0.1, 1.0)))


@st.composite
def swerves(draw: st.DrawFn) -> Swerve:
    return Swerve(start_s=draw(starts), offset_m=draw(offsets), ramp_s=draw(ramps),
                  hold_s=draw(st.floats(0.0, 10.0)), base_offset_m=draw(offsets),
                  shape=draw(st.sampled_from(("smoothstep", "half_sine"))))


@st.composite
def vehicle_params(draw: st.DrawFn) -> VehicleParams:
    return VehicleParams(accel_min_mps2=draw(st.floats(-15.0, -0.1)), accel_max_mps2=draw(st.floats(0.1,
                                                                                                    5.0)))


@st.composite
def brakes(draw: st.DrawFn) -> tuple[Brake, VehicleParams]:
    p = draw(vehicle_params())
    b = brake(draw(starts), p, accel_mps2=draw(st.one_of(st.none(), st.floats(-50.0, 50.0))),
              duration_s=draw(st.one_of(st.just(math.inf), st.floats(0.0, 20.0))),
              until_speed_mps=draw(st.one_of(st.just(0.0), st.floats(0.0, 30.0))))
    return b, p


disturbances = st.one_of(cut_ins(), swerves(), brakes().map(lambda bp: bp[0]))


# ------------------------------------------------------------------ laws
@laws
@given(disturbances, st.floats(1e-9, 100.0), speeds)
def test_before_its_start_a_disturbance_changes_nothing(d, before_s: float, speed: float) -> None:
    assert effect(d, d.start_s - before_s, speed) == NO_EFFECT


@laws
@given(cut_ins(), st.lists(times, min_size=2, max_size=40))
def test_cut_in_moves_monotonically_from_start_to_target_and_stays_there(d: CutIn, ts: list[float]) -> None:
    ts = sorted(ts)
    path = [effect(d, t).offset_m for t in ts]
    path = [d.from_offset_m if o is None else o for o in path]  # before the start: still at the start
    sign = math.copysign(1.0, d.to_offset_m - d.from_offset_m)
    tol = 1e-12 * (1.0 + abs(d.from_offset_m) + abs(d.to_offset_m))
    for a, b in itertools.pairwise(path):
        assert sign * (b - a) >= -tol
    lo, hi = sorted((d.from_offset_m, d.to_offset_m))
    assert all(lo - tol <= o <= hi + tol for o in path)
    arrived = d.offset_at(d.start_s + d.ramp_s)
    assert arrived == pytest.approx(d.to_offset_m, abs=1e-9)
    for t in ts:
        if t >= d.start_s + d.ramp_s:
            assert effect(d, t).offset_m == arrived  # stays there, also once over


@laws
@given(swerves(), st.floats(1e-6, 100.0), st.floats(0.0, 1.0))
def test_swerve_returns_to_its_base_offset(d: Swerve, after_s: float, frac: float) -> None:
    e = effect(d, d.end_s + after_s)
    assert e.over and e.accel_mps2 is None
    assert e.offset_m == pytest.approx(d.base_offset_m, abs=1e-9)
    # On the way it never goes beyond the excursion, nor to the other side of the base.
    during = effect(d, d.start_s + frac * (d.end_s - d.start_s))
    assert not during.over
    excursion = during.offset_m - d.base_offset_m
    assert -1e-9 <= math.copysign(1.0, d.offset_m) * excursion <= abs(d.offset_m) + 1e-9


@laws
@given(swerves())
def test_swerve_reaches_its_excursion_and_holds_it(d: Swerve) -> None:
    for t in (d.start_s + d.ramp_s, d.start_s + d.ramp_s + 0.5 * d.hold_s, d.start_s + d.ramp_s + d.hold_s):
        assert effect(d, t).offset_m == pytest.approx(d.base_offset_m + d.offset_m, abs=1e-6)


@laws
@given(brakes(), times, speeds)
def test_brake_acceleration_is_within_the_vehicle_limits(bp: tuple[Brake, VehicleParams], t: float,
                                                         speed: float) -> None:
    d, p = bp
    e = effect(d, t, speed)
    assert e.offset_m is None and e.lookahead_scale == 1.0
    if e.accel_mps2 is not None:
        assert p.accel_min_mps2 <= e.accel_mps2 <= min(0.0, p.accel_max_mps2)
    assert (e.accel_mps2 is not None) == (d.start_s <= t <= d.end_s)
    assert e.over == (t > d.end_s)


@laws
@given(brakes(), speeds)
def test_brake_holds_the_speed_once_down_to_until_speed(bp: tuple[Brake, VehicleParams],
                                                        speed: float) -> None:
    d, _ = bp
    a = effect(d, d.start_s, speed).accel_mps2
    if d.until_speed_mps == 0.0 or speed > d.until_speed_mps + 1e-3:
        assert a == d.accel_mps2
    else:
        assert a == 0.0


@laws
@given(disturbances, st.floats(0.0, 1.0))
def test_active_on_its_interval_over_after_it(d, frac: float) -> None:
    end = d.end_s if math.isfinite(d.end_s) else d.start_s + 1e6
    assert not effect(d, d.start_s + frac * (end - d.start_s), 5.0).over
    if math.isfinite(d.end_s):
        assert effect(d, d.end_s + 1e-3, 5.0).over


# ------------------------------------------------------------------ the maths both users had
def test_cut_in_ramp_is_a_smoothstep_and_a_zero_ramp_is_a_step() -> None:
    d = CutIn(start_s=2.0, from_offset_m=-1.75, to_offset_m=1.75, ramp_s=4.0, duration_s=4.0, accel_mps2=-1.0)
    assert effect(d, 3.0).offset_m == pytest.approx(-1.75 + 3.5 * smoothstep(0.25))
    assert effect(d, 4.0).offset_m == pytest.approx(0.0) and effect(d, 4.0).accel_mps2 == -1.0
    assert effect(d, 6.0).accel_mps2 == -1.0  # the window is closed at its end
    assert effect(d, 6.001).accel_mps2 is None and effect(d, 6.001).over
    step = CutIn(start_s=1.0, from_offset_m=0.4, to_offset_m=0.0, ramp_s=0.0, duration_s=3.0,
                 lookahead_scale=0.5)
    e = effect(step, 1.0)
    assert e.offset_m == 0.0 and e.lookahead_scale == 0.5 and e.accel_mps2 is None


def test_swerve_shapes() -> None:
    smooth = Swerve(start_s=1.0, offset_m=2.0, ramp_s=1.0, hold_s=0.5, base_offset_m=-1.75)
    assert smooth.end_s == 3.5
    assert effect(smooth, 1.5).offset_m == pytest.approx(-1.75 + 2.0 * smoothstep(0.5))
    assert effect(smooth, 3.0).offset_m == pytest.approx(-1.75 + 2.0 * (1.0 - smoothstep(0.5)))
    sine = Swerve(start_s=0.0, offset_m=0.2, ramp_s=1.0, shape="half_sine")  # the fleet: 2 s in all
    for t in (0.3, 1.0, 1.7):
        assert effect(sine, t).offset_m == pytest.approx(0.2 * math.sin(math.pi * t / 2.0))


@pytest.mark.parametrize("bad", [
    lambda: Brake(start_s=0.0, accel_mps2=1.0),
    lambda: CutIn(start_s=0.0, from_offset_m=0.0, to_offset_m=1.0, ramp_s=2.0, duration_s=1.0),
    lambda: Swerve(start_s=0.0, offset_m=1.0, ramp_s=0.0),
    lambda: Swerve(start_s=0.0, offset_m=1.0, ramp_s=1.0, shape="zigzag"),  # type: ignore[arg-type]
    lambda: CutIn(start_s=math.nan, from_offset_m=0.0, to_offset_m=1.0, ramp_s=1.0, duration_s=1.0),
])
def test_invalid_disturbances_are_rejected(bad) -> None:
    with pytest.raises(ValueError):
        bad()


def test_from_fleet_spec() -> None:
    p = VehicleParams(accel_min_mps2=-3.0, accel_max_mps2=1.5)

    def spec(kind: str, **kw) -> DisturbanceSpec:
        base = {"kind": kind, "at_s": 8.0, "duration_s": 2.0, "every_s": None, "accel_mps2": None,
                "to_lane": None, "amplitude_m": 0.2}
        return DisturbanceSpec(**{**base, **kw})

    b = from_fleet_spec(spec("brake"), 10.0, p)
    assert isinstance(b, Brake) and b.accel_mps2 == -3.0 and b.end_s == 12.0
    assert from_fleet_spec(spec("brake", accel_mps2=-9.0), 10.0, p).accel_mps2 == -3.0  # within limits
    c = from_fleet_spec(spec("cut_in"), 10.0, p, from_offset_m=0.4)
    assert isinstance(c, CutIn) and effect(c, 10.0).offset_m == 0.0
    assert effect(c, 11.0).lookahead_scale == FLEET_CUT_IN_LOOKAHEAD_SCALE
    s = from_fleet_spec(spec("swerve"), 10.0, p)
    assert isinstance(s, Swerve) and s.end_s == 12.0 and effect(s, 11.0).offset_m == pytest.approx(0.2)


# ------------------------------------------------------------------ the fleet agent runs the library
def test_agent_swerve_goes_out_and_comes_back_to_its_lane() -> None:
    sc = load_scenario("sandbox_fleet")
    a = VehicleAgent(sc.vehicle("v0"), sc.road_map, 0.0)
    a.state = type(a.state)(a.state.x_m, a.state.y_m, a.state.yaw_rad, 0.8)
    t, peak = 0.0, 0.0
    assert a.disturb("swerve", 0.0) is None and isinstance(a.disturbance, Swerve)
    while t < 6.0:
        t += 0.02
        _, steer = a.nominal(t, [])
        a.on_revised({"accel_mps2": 0.0, "steer_rad": steer, "status": "passthrough",  # pass through
                      "stamp_ns": time.time_ns()}, t)
        a.step(t, 0.02)
        d = a.lane.project(a.state.x_m, a.state.y_m).d_m
        peak = max(peak, abs(d))
        if t > 2.0:
            assert a.disturbance is None
    assert peak > 0.05 and abs(a.lane.project(a.state.x_m, a.state.y_m).d_m) < 0.05


# ------------------------------------------------------------------------------------------ stop_and_go
@st.composite
def stop_and_gos(draw: st.DrawFn) -> StopAndGo:
    return StopAndGo(start_s=draw(starts), decel_mps2=draw(st.floats(0.1, 10.0)), hold_s=draw(st.floats(0.0,
                                                                                                          20.0)),
                     accel_mps2=draw(st.floats(0.1, 5.0)), resume_speed_mps=draw(speeds))


@laws
@given(stop_and_gos(), times, speeds)
def test_stop_and_go_brakes_until_it_has_stood_still(d, t, v):
    """Before its standstill is known (stopped_s None) it brakes from start_s, whatever the speed."""
    e = effect(d, t, v, None)
    assert e == NO_EFFECT if t < d.start_s else e.accel_mps2 == -d.decel_mps2 and not e.over


@laws
@given(stop_and_gos(), st.floats(0.0, 30.0), st.floats(0.0, 60.0))
def test_stop_and_go_stands_hold_s_then_drives_off_for_resume_over_accel_then_is_over(d, after_start, dt):
    stopped = d.start_s + after_start
    drive_s = d.resume_speed_mps / d.accel_mps2
    assume(min(abs(dt - d.hold_s), abs(dt - d.hold_s - drive_s)) > 1e-6)  # not on a boundary's rounding
    e = effect(d, stopped + dt, 0.0, stopped)
    if dt < d.hold_s:
        assert e.accel_mps2 == -d.decel_mps2  # standing (the vehicle model does not reverse)
    elif dt <= d.hold_s + drive_s:
        assert e.accel_mps2 == d.accel_mps2 and not e.over
    else:
        assert e.over and e.accel_mps2 is None


@laws
@given(stop_and_gos(), times, speeds)
def test_note_stop_records_the_first_standstill_after_the_start_and_keeps_it(d, t, v):
    got = note_stop(d, None, t, v)
    assert got == (t if t >= d.start_s and v <= STOPPED_MPS else None)
    assert note_stop(d, 3.0, t, v) == 3.0, "once known it never moves"
    assert note_stop(brake(0.0, VehicleParams()), None, t, 0.0) is None, "other kinds keep nothing"


@laws
@given(vehicle_params(), st.floats(0.1, 20.0), st.floats(0.1, 10.0))
def test_stop_and_go_stays_within_the_vehicle_s_limits(p, decel, accel):
    d = stop_and_go(0.0, p, decel_mps2=decel, hold_s=1.0, accel_mps2=accel, resume_speed_mps=10.0)
    assert d.decel_mps2 == min(decel, -p.accel_min_mps2) and d.accel_mps2 == min(accel, p.accel_max_mps2)


def test_stop_and_go_rejects_non_positive_rates():
    for bad in ({"decel_mps2": 0.0}, {"accel_mps2": -1.0}, {"hold_s": -1.0}):
        kw = {"start_s": 0.0, "decel_mps2": 3.0, "hold_s": 1.0, "accel_mps2": 1.0, "resume_speed_mps": 5.0,
              **bad}
        with pytest.raises(ValueError):
            StopAndGo(**kw)
