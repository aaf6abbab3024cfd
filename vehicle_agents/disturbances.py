"""Scripted disturbances: the one library of what a disturbing vehicle does (brake, cut_in, swerve,
stop_and_go).

Pure: frozen dataclasses and functions on plain numbers, no middleware and no clock of its own. A
disturbance is a kind, a start time and its parameters; :func:`effect` says what it wants at time
``now_s`` (the clock ``start_s`` is on: the fleet's monotonic time, or the scenario time of the in-process
loop), as an :class:`Effect`:

* ``offset_m``: the lateral target offset (left positive) the vehicle's pure pursuit should aim at,
  relative to the reference the caller steers along (a fleet agent: its lane; the in-process scenarios:
  the road's centerline), or ``None`` for "no lateral wish" (follow the reference as usual);
* ``accel_mps2``: a forced longitudinal acceleration replacing the planner's, or ``None``;
* ``lookahead_scale``: factor on the pure-pursuit look-ahead (< 1: a more aggressive manoeuvre);
* ``over``: the disturbance has finished; from then on its effect is its steady state (a cut-in stays at
  its target offset, a swerve is back at its base offset, a brake forces nothing).

Before ``start_s`` a disturbance changes nothing (:data:`NO_EFFECT`). A disturbance is active on the closed
interval ``[start_s, end_s]`` and over after ``end_s``.

Kinds and their maths (the fleet's vehicle agents and the paper scenarios of :mod:`hub.closed_loop` both
use them):

* :class:`Brake`: ``accel_mps2`` (within the vehicle's limits, see :func:`brake`) from ``start_s`` for
  ``duration_s`` (default: for ever). With ``until_speed_mps > 0`` it brakes only while faster than that
  and then holds the speed (forced ``0.0``); with ``until_speed_mps == 0`` it keeps braking (a stopped car
  stays stopped).
* :class:`CutIn`: the offset moves from ``from_offset_m`` to ``to_offset_m`` along a smoothstep ramp of
  ``ramp_s`` (``ramp_s == 0``: an abrupt step, the fleet's cut-in into the neighbouring lane) and stays
  there; during ``duration_s`` (>= ``ramp_s``) the look-ahead is scaled and ``accel_mps2`` (if any) forced.
* :class:`Swerve`: an excursion of ``offset_m`` from ``base_offset_m`` and back: out over ``ramp_s``, held
  for ``hold_s``, back over ``ramp_s`` (``end_s = start_s + 2 ramp_s + hold_s``). ``shape="smoothstep"``
  ramps with smoothsteps (the scenarios); ``shape="half_sine"`` follows one half sine wave (the fleet:
  ``offset_m sin(pi t / (2 ramp_s))`` without a hold).
* :class:`StopAndGo`: a leader that clears the way: ``-decel_mps2`` from ``start_s`` until the vehicle
  stands still, stands ``hold_s``, then ``+accel_mps2`` for ``resume_speed_mps / accel_mps2`` (back to its
  desired speed) and is over. The one thing a pure function cannot know is *when* the vehicle came to a
  standstill: the caller keeps it (:func:`note_stop`, the first ``now_s >= start_s`` at which the speed is
  at most :data:`STOPPED_MPS`) and passes it as ``stopped_s``; until then the brake phase lasts.

:func:`from_fleet_spec` turns a fleet scenario's :class:`revisor.fleet_scenarios.DisturbanceSpec` into one
of these (what ``vehicle_agents.agent`` runs); the in-process scenarios build theirs from
``hub.scenario.Behaviour`` the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Literal

from revisor.errors import finite_number
from revisor.fleet_scenarios import DEFAULT_DURATION_S, DisturbanceSpec
from revisor.vehicle import VehicleParams

__all__ = ["FLEET_CUT_IN_LOOKAHEAD_SCALE", "FLEET_DEFAULT_DURATION_S", "KINDS", "NO_EFFECT", "STOPPED_MPS",
           "Brake", "CutIn", "Disturbance", "Effect", "StopAndGo", "Swerve", "brake", "effect",
           "from_fleet_spec", "note_stop", "smoothstep", "stop_and_go"]

KINDS = ("brake", "cut_in", "swerve")  # the fleet's (from_fleet_spec); StopAndGo: the in-process scenarios
#: A vehicle at most this fast stands still (the vehicle model stops at exactly 0; slack for others).
STOPPED_MPS = 1e-3
#: A fleet agent's cut-in steers with half its usual look-ahead: abrupt, blind to the vehicles there.
FLEET_CUT_IN_LOOKAHEAD_SCALE = 0.5
#: Durations of the fleet's disturbances when the scenario file (or an on-demand request) gives none.
FLEET_DEFAULT_DURATION_S = DEFAULT_DURATION_S  # defined once, with the fleet scenario schema
#: Holding the speed of a ``until_speed_mps`` brake starts this close above that speed.
UNTIL_SPEED_TOLERANCE_MPS = 1e-3


def smoothstep(x: float) -> float:
    """``3x^2 - 2x^3`` on ``x`` clamped to [0, 1]: 0 -> 1 with zero slope at both ends."""
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


@dataclass(frozen=True)
class Effect:
    """What a disturbance wants now (``None``: nothing, the planner's own value stands)."""

    offset_m: float | None = None
    accel_mps2: float | None = None
    lookahead_scale: float = 1.0
    over: bool = False


NO_EFFECT = Effect()


def _finite(name: str, value: float) -> None:
    finite_number(value, name)  # the one number check (InputError, a ValueError, naming the field)


@dataclass(frozen=True)
class Brake:
    """Forced ``accel_mps2`` (<= 0) from ``start_s`` for ``duration_s``; see the module docstring."""

    kind: ClassVar[Literal["brake"]] = "brake"
    start_s: float
    accel_mps2: float
    duration_s: float = math.inf
    until_speed_mps: float = 0.0

    def __post_init__(self) -> None:
        _finite("start_s", self.start_s)
        _finite("accel_mps2", self.accel_mps2)
        if self.accel_mps2 > 0.0:
            raise ValueError(f"a brake's accel_mps2 must be <= 0, got {self.accel_mps2}")
        if not self.duration_s >= 0.0:
            raise ValueError(f"duration_s must be >= 0, got {self.duration_s}")
        if not (math.isfinite(self.until_speed_mps) and self.until_speed_mps >= 0.0):
            raise ValueError(f"until_speed_mps must be finite and >= 0, got {self.until_speed_mps}")

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s


@dataclass(frozen=True)
class CutIn:
    """Lateral move ``from_offset_m`` -> ``to_offset_m`` (smoothstep over ``ramp_s``, 0 = a step)."""

    kind: ClassVar[Literal["cut_in"]] = "cut_in"
    start_s: float
    from_offset_m: float
    to_offset_m: float
    ramp_s: float
    duration_s: float  # look-ahead scale and accel_mps2 apply this long (>= ramp_s)
    accel_mps2: float | None = None
    lookahead_scale: float = 1.0

    def __post_init__(self) -> None:
        for name in ("start_s", "from_offset_m", "to_offset_m", "ramp_s", "duration_s", "lookahead_scale"):
            _finite(name, getattr(self, name))
        if self.ramp_s < 0.0:
            raise ValueError(f"ramp_s must be >= 0, got {self.ramp_s}")
        if self.duration_s < self.ramp_s:
            raise ValueError(f"duration_s ({self.duration_s}) must be >= ramp_s ({self.ramp_s})")
        if self.accel_mps2 is not None:
            _finite("accel_mps2", self.accel_mps2)
        if self.lookahead_scale <= 0.0:
            raise ValueError(f"lookahead_scale must be > 0, got {self.lookahead_scale}")

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def offset_at(self, now_s: float) -> float:
        """The ramp (also before the start: ``from_offset_m``)."""
        if self.ramp_s > 0.0:
            frac = smoothstep((now_s - self.start_s) / self.ramp_s)
        else:
            frac = 1.0 if now_s >= self.start_s else 0.0
        return self.from_offset_m + (self.to_offset_m - self.from_offset_m) * frac


@dataclass(frozen=True)
class Swerve:
    """Excursion of ``offset_m`` from ``base_offset_m`` and back; see the module docstring."""

    kind: ClassVar[Literal["swerve"]] = "swerve"
    start_s: float
    offset_m: float
    ramp_s: float
    hold_s: float = 0.0
    base_offset_m: float = 0.0
    shape: Literal["smoothstep", "half_sine"] = "smoothstep"

    def __post_init__(self) -> None:
        for name in ("start_s", "offset_m", "ramp_s", "hold_s", "base_offset_m"):
            _finite(name, getattr(self, name))
        if self.ramp_s <= 0.0:
            raise ValueError(f"ramp_s must be > 0, got {self.ramp_s}")
        if self.hold_s < 0.0:
            raise ValueError(f"hold_s must be >= 0, got {self.hold_s}")
        if self.shape not in ("smoothstep", "half_sine"):
            raise ValueError(f"shape must be smoothstep or half_sine, got {self.shape!r}")

    @property
    def end_s(self) -> float:
        return self.start_s + 2.0 * self.ramp_s + self.hold_s

    def offset_at(self, now_s: float) -> float:
        """The excursion profile (``base_offset_m`` before the start and after the end)."""
        if self.shape == "smoothstep":
            out = smoothstep((now_s - self.start_s) / self.ramp_s)
            back = smoothstep((now_s - self.start_s - self.ramp_s - self.hold_s) / self.ramp_s)
            return self.base_offset_m + self.offset_m * (out - back)
        if now_s <= self.start_s or now_s >= self.end_s:
            return self.base_offset_m
        t = now_s - self.start_s  # time along the wave: it stands still during the hold
        if t > self.ramp_s:
            t = max(self.ramp_s, t - self.hold_s)
        return self.base_offset_m + self.offset_m * math.sin(math.pi * min(max(t / (2.0 * self.ramp_s), 0.0),
                                                                           1.0))


@dataclass(frozen=True)
class StopAndGo:
    """Brake to a standstill, stand ``hold_s``, drive off to ``resume_speed_mps`` (module docstring)."""

    kind: ClassVar[Literal["stop_and_go"]] = "stop_and_go"
    start_s: float
    decel_mps2: float  # > 0: the braking
    hold_s: float
    accel_mps2: float  # > 0: the drive-off
    resume_speed_mps: float  # the drive-off lasts resume_speed_mps / accel_mps2

    def __post_init__(self) -> None:
        for name in ("start_s", "decel_mps2", "hold_s", "accel_mps2", "resume_speed_mps"):
            _finite(name, getattr(self, name))
        if self.decel_mps2 <= 0.0 or self.accel_mps2 <= 0.0:
            raise ValueError(f"decel_mps2 and accel_mps2 must be > 0, got {self.decel_mps2}, "
                             f"{self.accel_mps2}")
        if self.hold_s < 0.0 or self.resume_speed_mps < 0.0:
            raise ValueError(f"hold_s and resume_speed_mps must be >= 0, got {self.hold_s}, "
                             f"{self.resume_speed_mps}")

    @property
    def end_s(self) -> float:
        """Unknown before the standstill (:meth:`end_s_after`): for ever, as far as the start tells."""
        return math.inf

    def go_s(self, stopped_s: float) -> float:
        """When the drive-off starts, for a standstill reached at ``stopped_s``."""
        return stopped_s + self.hold_s

    def end_s_after(self, stopped_s: float) -> float:
        """When the drive-off is over (back at the resume speed, lag aside)."""
        return self.go_s(stopped_s) + self.resume_speed_mps / self.accel_mps2


Disturbance = Brake | CutIn | Swerve | StopAndGo


def note_stop(d: Disturbance, stopped_s: float | None, now_s: float, speed_mps: float) -> float | None:
    """The standstill time a :class:`StopAndGo` needs (``None`` while it has not stood still since its
    start); the caller keeps the returned value and passes it back every step. Other kinds: ``None``."""
    if not isinstance(d, StopAndGo) or stopped_s is not None:
        return stopped_s
    return now_s if now_s >= d.start_s and speed_mps <= STOPPED_MPS else None


def effect(d: Disturbance, now_s: float, speed_mps: float = 0.0, stopped_s: float | None = None) -> Effect:
    """What ``d`` wants at ``now_s`` from a vehicle driving at ``speed_mps`` (only a brake looks at it);
    ``stopped_s``: a :class:`StopAndGo`'s standstill time (:func:`note_stop`), ignored by the others."""
    if now_s < d.start_s:
        return NO_EFFECT
    if isinstance(d, StopAndGo):
        if stopped_s is None or now_s < d.go_s(stopped_s):
            return Effect(accel_mps2=-d.decel_mps2)  # braking, or standing (the model does not reverse)
        if now_s <= d.end_s_after(stopped_s):
            return Effect(accel_mps2=d.accel_mps2)
        return Effect(over=True)
    active = now_s <= d.end_s
    if isinstance(d, Brake):
        if not active:
            return Effect(over=True)
        # Above until_speed_mps (or with none): brake; then hold the speed (forced 0.0).
        holding = d.until_speed_mps != 0.0 and not speed_mps > d.until_speed_mps + UNTIL_SPEED_TOLERANCE_MPS
        return Effect(accel_mps2=0.0 if holding else d.accel_mps2)
    if isinstance(d, CutIn):
        if not active:
            return Effect(offset_m=d.offset_at(now_s), over=True)
        return Effect(offset_m=d.offset_at(now_s), accel_mps2=d.accel_mps2, lookahead_scale=d.lookahead_scale)
    return Effect(offset_m=d.offset_at(now_s), over=not active)


def brake(start_s: float, params: VehicleParams, *, accel_mps2: float | None = None,
          duration_s: float = math.inf, until_speed_mps: float = 0.0) -> Brake:
    """A brake within ``params``' limits: ``accel_mps2`` (default: full braking, ``accel_min_mps2``)
    clamped to ``[accel_min_mps2, min(0, accel_max_mps2)]``."""
    a = params.accel_min_mps2 if accel_mps2 is None else accel_mps2
    a = min(max(a, params.accel_min_mps2), min(0.0, params.accel_max_mps2))
    return Brake(start_s=start_s, accel_mps2=a, duration_s=duration_s, until_speed_mps=until_speed_mps)


def stop_and_go(start_s: float, params: VehicleParams, *, decel_mps2: float, hold_s: float,
                accel_mps2: float, resume_speed_mps: float) -> StopAndGo:
    """A stop-and-go within ``params``' limits: the braking at most ``-accel_min_mps2``, the drive-off at
    most ``accel_max_mps2``."""
    return StopAndGo(start_s=start_s, decel_mps2=min(decel_mps2, -params.accel_min_mps2), hold_s=hold_s,
                     accel_mps2=min(accel_mps2, params.accel_max_mps2), resume_speed_mps=resume_speed_mps)


def from_fleet_spec(spec: DisturbanceSpec, start_s: float, params: VehicleParams, *,
                    from_offset_m: float = 0.0) -> Disturbance:
    """A fleet scenario's disturbance, started at ``start_s``, as a fleet agent runs it (offsets relative to
    the lane it steers along).

    ``brake``: ``spec.accel_mps2`` (default full braking) for ``duration_s``. ``cut_in``: the agent has
    switched to the target lane at the start; the offset steps at once to that lane (``from_offset_m``: the
    vehicle's offset from it at the start) and the look-ahead is halved for ``duration_s``. ``swerve``: a
    half sine of ``amplitude_m`` over ``duration_s``.
    """
    if spec.kind == "brake":
        return brake(start_s, params, accel_mps2=spec.accel_mps2, duration_s=spec.duration_s)
    if spec.kind == "cut_in":
        return CutIn(start_s=start_s, from_offset_m=from_offset_m, to_offset_m=0.0, ramp_s=0.0,
                     duration_s=spec.duration_s, lookahead_scale=FLEET_CUT_IN_LOOKAHEAD_SCALE)
    if spec.kind == "swerve":
        return Swerve(start_s=start_s, offset_m=spec.amplitude_m, ramp_s=0.5 * spec.duration_s,
                      base_offset_m=from_offset_m, shape="half_sine")
    raise ValueError(f"unknown disturbance kind {spec.kind!r} ({', '.join(KINDS)})")
