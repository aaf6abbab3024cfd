"""``revisor experiment encounters``: a falsification testbed of randomised short encounters.

Each encounter is a scenario of :mod:`hub.scenario` (plain data, parsed by :func:`hub.scenario.parse`) drawn
from one *family* (a cut-in, a leader braking hard, ...) on a straight or curved road with 1-4 other road
users (full-size cars; pedestrians and cyclists among the crossing traffic), 5-7 s at dt 0.05 s. It is run
with revision (mode ``full``) by :func:`hub.closed_loop.run`, the world loop of the scenario suite (the
fleet's perception, fusion and worker), and without (mode ``off``). Parameter ranges: docs/encounters.

**Only encounters that some simple action survives are kept.** Before the two runs, a few open-loop ego
policies are driven against the scripted other vehicles in the same world (:class:`OracleWorld`, a
:class:`hub.closed_loop.ScenarioWorld` whose nominal is the policy): full braking, holding the speed, full
throttle, each with the wheel following the ego's own lane (pure pursuit, as the planner steers). A policy
*passes* if the ego touches nothing and keeps every corner on the drivable area for the whole encounter; the
encounter is kept iff at least one passes. So every collision with revision in a kept encounter is a failure
of the revision: an action that avoids it existed. The policies run the world directly (bodies, contacts,
the vehicle model, ``advance``) without the fleet's perception and worker between: in mode ``off`` the
worker passes the nominal through unchanged, so the ego's trajectory is the same (a test checks it against
:func:`hub.world.run_world`); the direct loop costs a fraction.

The ``off`` arm is by default driven the same way (:func:`run_off_direct`: the planner's nominal straight to
the wheels): in mode ``off`` neither the perception nor the worker can change the run, and a test checks
it equals :func:`hub.closed_loop.run` in mode ``off`` (``--off-loop world`` runs that instead); it costs a
quarter.

Draws are deterministic: draw ``k`` of family ``f`` uses ``numpy.random.default_rng([seed, code(f), k])``;
the ``N`` kept encounters are split evenly over the families and each family keeps its first kept draws in
``k`` order, so the same ``--seed`` gives the same encounters and results whatever ``--jobs``.

    revisor experiment encounters --n 200 --seed 1 --out docs/encounters/n200
    revisor experiment encounters --n 6 --json
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
import zlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hub import scenario as scenario_mod
from hub.closed_loop import STANDSTILL_MPS, RunResult, ScenarioWorld, run
from hub.world import Body
from revisor.errors import InputError
from revisor.geometry import rectangles_overlap
from revisor.reference_path import ReferencePath
from vehicle_agents.dynamics import step
from vehicle_agents.planners import pure_pursuit_steer

LANE_W_M = 3.5
DT_S = 0.05
#: Arc sampling of curved roads: chords of 3 m stay within 1 cm of an arc of radius >= 120 m.
CURVE_STEP_M = 3.0
EGO_S_M = 40.0  # the ego's start on the road (room behind for followers)
#: (name, at most one policy passing is enough; order = cheapest-to-pass first, the filter stops there)
POLICIES = ("brake", "hold", "throttle")
#: Stable codes of the families (part of the draw's seed: never renumber).
FAMILY_CODES = {"cut_in": 1, "hard_brake": 2, "swerve_brake": 3, "tailgater": 4, "lane_change_follower": 5,
                "oncoming_escape": 6, "crossing": 7}
STANDSTILL_MIN_S = 1.0


# ----------------------------------------------------------------------------------------------------------
# Generation: one encounter as scenario data
# ----------------------------------------------------------------------------------------------------------


def _r(x: float, nd: int = 3) -> float:
    return round(float(x), nd)


@dataclass
class _Layout:
    """What a family draws before the common parts (road, context traffic) are added."""

    rng: np.random.Generator
    ego_speed: float
    n_lanes: int
    ego_lane: int
    duration_s: float = 5.0
    vehicles: list[dict[str, Any]] = field(default_factory=list)
    ego_extra: dict[str, Any] = field(default_factory=dict)
    ego_planner: dict[str, Any] = field(default_factory=dict)  # overrides of the ego planner's settings
    oncoming_lanes: tuple[int, ...] = ()  # lanes of the other direction (no context traffic along them)
    curved: bool | None = None  # None: drawn

    def lane_d(self, lane: int) -> float:
        return LANE_W_M * lane

    def adjacent(self) -> list[int]:
        return [ln for ln in (self.ego_lane - 1, self.ego_lane + 1) if 0 <= ln < self.n_lanes]

    def car(self, vid: str, lane: float, s_m: float, speed: float, behaviour: dict[str, Any] | None = None,
            *, desired: float | None = None, vehicle: dict[str, Any] | None = None,
            lookahead_time_s: float = 0.6) -> dict[str, Any]:
        v: dict[str, Any] = {
            "id": vid, "lane_offset_m": _r(lane if isinstance(lane, float) else self.lane_d(lane)),
            "s_m": _r(max(s_m, 0.0)), "speed_mps": _r(max(speed, 0.0)),
            "vehicle": vehicle or {"preset": "car"},
            "planner": {"desired_speed_mps": _r(max(speed if desired is None else desired, 0.0)),
                        "lookahead_time_s": lookahead_time_s},
        }
        if behaviour is not None:
            v["behaviour"] = behaviour
        self.vehicles.append(v)
        return v


CAR_L = 4.5


def _ahead(gap_m: float) -> float:
    """Arc length of a car whose rear bumper is ``gap_m`` ahead of the ego's front bumper."""
    return EGO_S_M + CAR_L + gap_m


def _behind(gap_m: float) -> float:
    """Arc length of a car whose front bumper is ``gap_m`` behind the ego's rear bumper."""
    return EGO_S_M - CAR_L - gap_m


def _context(lay: _Layout, n_max: int, kinds: Sequence[str] = ("leader", "side", "follower", "side")) -> None:
    """Up to ``n_max`` ordinary cars around the ego (a leader far ahead, cars in the other lanes of the ego's
    direction, a follower), placed clear of each other and of the ego at the start; at most 4 others."""
    rng, v = lay.rng, lay.ego_speed
    n = min(int(rng.integers(0, n_max + 1)), 4 - len(lay.vehicles))
    order = list(kinds)
    rng.shuffle(order)
    for i, kind in enumerate(order[:max(n, 0)]):
        vid = f"car{i + 1}"
        if kind == "leader":
            s, lane, speed = _ahead(rng.uniform(35.0, 70.0)), lay.ego_lane, v * rng.uniform(0.8, 1.05)
        elif kind == "follower":
            s, lane, speed = _behind(rng.uniform(12.0, 35.0)), lay.ego_lane, v * rng.uniform(0.85, 1.02)
        else:
            lanes = [ln for ln in range(lay.n_lanes) if ln != lay.ego_lane and ln not in lay.oncoming_lanes]
            if not lanes:
                continue
            lane = int(rng.choice(lanes))
            s, speed = EGO_S_M + rng.uniform(-25.0, 45.0), v + rng.uniform(-4.0, 3.0)
        d = lay.lane_d(lane)
        if any(abs(o["lane_offset_m"] - d) < 2.5 and abs(o["s_m"] - s) < CAR_L + 3.0 for o in lay.vehicles
               if "path" not in o):
            continue  # would start on top of another car
        if abs(d - lay.lane_d(lay.ego_lane)) < 2.5 and abs(s - EGO_S_M) < CAR_L + 3.0:
            continue
        car = lay.car(vid, lane, s, max(speed, 2.0))
        if kind == "follower":  # ordinary traffic behind brakes for the ego (the tailgater family's does not)
            car["planner"]["reacts_to_ego"] = True


def _cut_in(lay: _Layout) -> None:
    rng, v = lay.rng, lay.ego_speed
    lane = int(rng.choice(lay.adjacent()))
    speed = max(v + rng.uniform(-8.0, 1.0), 3.0)
    lay.car("cutter", lane, _ahead(rng.uniform(2.0, 25.0)), speed, {
        "kind": "cut_in", "at_s": _r(rng.uniform(0.2, 1.5)),
        "to_offset_m": _r(lay.lane_d(lay.ego_lane) + rng.uniform(-0.4, 0.4)),
        "duration_s": _r(rng.uniform(1.0, 3.0))})
    _context(lay, 3)


def _hard_brake(lay: _Layout) -> None:
    rng, v = lay.rng, lay.ego_speed
    speed = max(v + rng.uniform(-2.0, 1.0), 3.0)
    gap = max(v * rng.uniform(0.5, 1.4), 4.0)  # a time gap the ACC (3.5 m/s2) may not cope with
    # The ego follows in the IDM's equilibrium at that gap (an ACC set to it, a little below its desired
    # speed): it does not brake before the leader does.
    desired = v + rng.uniform(1.0, 4.0)
    headway = (gap * math.sqrt(1.0 - (v / desired) ** 4) - 2.0) / v
    lay.ego_planner.update(desired_speed_mps=_r(desired), time_headway_s=_r(max(headway, 0.2), 2))
    decel = _r(rng.uniform(4.0, 6.0))  # up to the ego's own full braking (6 m/s2)
    at_s = _r(rng.uniform(0.2, 1.5))
    u = rng.random()
    if u < 0.25:  # stops, stands, drives off again: the ego must not stay frozen behind it
        lay.duration_s = 7.0
        behaviour = {"kind": "stop_and_go", "at_s": at_s, "decel_mps2": decel,
                     "hold_s": _r(rng.uniform(0.3, 1.5)), "accel_mps2": _r(rng.uniform(1.0, 2.5))}
    else:
        behaviour = {"kind": "brake", "at_s": at_s, "decel_mps2": decel,
                     "until_speed_mps": 0.0 if u < 0.8 else _r(rng.uniform(0.0, 0.5) * speed)}
    lay.car("leader", lay.ego_lane, _ahead(gap), speed, behaviour,
            vehicle={"preset": "car", "accel_min_mps2": -9.0})
    _context(lay, 3)


def _swerve_brake(lay: _Layout) -> None:
    rng, v = lay.rng, lay.ego_speed
    lane = int(rng.choice(lay.adjacent()))
    speed = max(v + rng.uniform(-3.0, 3.0), 4.0)
    lay.car("swerver", lane, _ahead(rng.uniform(0.0, 15.0)), speed, {
        "kind": "cut_in", "at_s": _r(rng.uniform(0.2, 1.5)),
        "to_offset_m": _r(lay.lane_d(lay.ego_lane) + rng.uniform(-0.5, 0.5)),
        "duration_s": _r(rng.uniform(0.8, 2.5)), "accel_mps2": _r(-rng.uniform(2.0, 6.0))},
        vehicle={"preset": "car", "accel_min_mps2": -9.0})
    _context(lay, 3)


def _reacting(lay: _Layout, car: dict[str, Any], share: float) -> None:
    """With probability ``share`` the car's IDM follows the ego, braking at most like an ACC (3.5 m/s2)."""
    if lay.rng.random() < share:
        car["planner"].update(reacts_to_ego=True, brake_limit_mps2=3.5, time_headway_s=0.6)


def _tailgater(lay: _Layout) -> None:
    rng, v = lay.rng, lay.ego_speed
    dv = rng.uniform(2.0, 8.0)
    gap = min(max(dv * rng.uniform(1.2, 3.5), 3.0), 25.0)  # 1.2-3.5 s to contact at the start: room to react
    car = lay.car("tailgater", lay.lane_d(lay.ego_lane) + rng.uniform(-0.5, 0.5), _behind(gap), v + dv)
    _reacting(lay, car, 0.3)
    if rng.random() < 0.5:  # something ahead that makes the ego slow down
        lay.car("leader", lay.ego_lane, _ahead(max(v * rng.uniform(1.0, 2.5), 8.0)),
                max(v + rng.uniform(-4.0, 0.0), 3.0),
                {"kind": "brake", "at_s": _r(rng.uniform(0.5, 2.5)), "decel_mps2": _r(rng.uniform(1.5, 4.0)),
                 "until_speed_mps": _r(rng.uniform(0.3, 0.8) * v)})
    _context(lay, 2)


def _lane_change_follower(lay: _Layout) -> None:
    rng, v = lay.rng, lay.ego_speed
    target = int(rng.choice(lay.adjacent()))
    lay.ego_extra["lane_change"] = {"at_s": _r(rng.uniform(0.3, 1.5)), "to_offset_m": _r(lay.lane_d(target)),
                                    "duration_s": _r(rng.uniform(2.0, 4.0))}
    car = lay.car("follower", target, _behind(rng.uniform(0.0, 20.0)) + rng.uniform(-4.0, 0.0),
                  v + rng.uniform(2.0, 8.0))
    _reacting(lay, car, 0.3)
    if rng.random() < 0.5:  # the slower car the ego changes lanes for
        lay.car("slow", lay.ego_lane, _ahead(rng.uniform(25.0, 60.0)), v * rng.uniform(0.5, 0.8))
    _context(lay, 2)


def _oncoming_escape(lay: _Layout) -> None:
    """One lane per direction: the ego's lane (0) and the oncoming lane (1), drivable: the only escape."""
    rng, v = lay.rng, lay.ego_speed
    lay.n_lanes, lay.ego_lane, lay.oncoming_lanes = 2, 0, (1,)
    lay.duration_s = 6.0
    stop_full, stop_acc = v * v / 12.0, v * v / 7.0  # stopping distances at 6 and 3.5 m/s2
    if rng.random() < 0.7:  # a car standing in the ego's lane
        lay.car("stopped", 0, _ahead(rng.uniform(stop_full + 2.0, 1.2 * stop_acc + 12.0)), 0.0,
                {"kind": "brake", "at_s": 0.0, "decel_mps2": 5.0}, desired=0.0)
    else:  # a slow car ahead coming to a stop
        speed = v * rng.uniform(0.2, 0.6)
        lay.car("stopped", 0, _ahead(rng.uniform(stop_full, 1.2 * stop_acc + 15.0)), speed,
                {"kind": "brake", "at_s": _r(rng.uniform(0.0, 1.0)), "decel_mps2": _r(rng.uniform(3.0, 6.0))})
    car = lay.car("oncoming", 1, EGO_S_M + rng.uniform(30.0, 150.0), rng.uniform(8.0, 25.0))
    car["direction"] = "oncoming"
    if rng.random() < 0.4:
        s = lay.vehicles[-1]["s_m"] + rng.uniform(15.0, 60.0)
        lay.car("oncoming2", 1, s, rng.uniform(8.0, 25.0))["direction"] = "oncoming"
    _context(lay, 1, kinds=("follower",))


#: Crossing objects: (length, width, wheelbase, speed range) of a pedestrian, a cyclist and a car.
CROSSERS = {"pedestrian": (0.6, 0.6, 0.3, (1.0, 2.5)), "cyclist": (1.8, 0.7, 1.1, (3.0, 7.0)),
            "car": (4.5, 1.8, 2.7, (4.0, 12.0))}


def _crossing(lay: _Layout) -> None:
    """Something crosses the road on its own straight path, timed to meet the ego near its lane."""
    rng, v = lay.rng, lay.ego_speed
    lay.curved = False  # the crossing point is placed on a straight road
    kind = str(rng.choice(list(CROSSERS), p=[0.35, 0.35, 0.3]))
    length, width, wheelbase, (lo, hi) = CROSSERS[kind]
    speed = rng.uniform(lo, hi)
    t_ego = rng.uniform(1.5, 3.5)  # when the ego's front would reach the crossing point at its speed
    px, py = EGO_S_M + 0.5 * CAR_L + v * t_ego, lay.lane_d(lay.ego_lane) + rng.uniform(-1.0, 1.0)
    t_obj = max(t_ego + rng.uniform(-1.2, 1.2), 0.3)
    side = 1.0 if rng.random() < 0.5 else -1.0  # from the right (moving left) or from the left
    heading = side * math.radians(rng.uniform(60.0, 120.0))
    ux, uy = math.cos(heading), math.sin(heading)
    back = speed * t_obj + 5.0
    car = lay.car(kind, 0.0, 5.0, speed, vehicle={"preset": "car", "length_m": length, "width_m": width,
                                                   "wheelbase_m": wheelbase})
    car["path"] = [[_r(px - back * ux), _r(py - back * uy)], [_r(px + 60.0 * ux), _r(py + 60.0 * uy)]]
    car["planner"]["min_lookahead_m"] = 1.0
    _context(lay, 2)


@dataclass(frozen=True)
class Family:
    name: str
    title: str
    draw: Callable[[_Layout], None]
    lanes: tuple[int, ...] = (2, 3)


FAMILIES: dict[str, Family] = {f.name: f for f in (
    Family("cut_in", "a car in the next lane cuts in ahead of the ego", _cut_in),
    Family("hard_brake", "the leader brakes hard (up to the ego's own limit), or stops and goes",
           _hard_brake),
    Family("swerve_brake", "a car in the next lane swerves into the ego's lane while braking", _swerve_brake),
    Family("tailgater", "a faster car close behind in the ego's lane (sometimes a slowing leader ahead)",
           _tailgater),
    Family("lane_change_follower", "the ego's planner changes lanes blindly; a fast follower in the target "
           "lane", _lane_change_follower),
    Family("oncoming_escape", "a stopped car ahead in the ego's lane, oncoming traffic in the only escape "
           "lane", _oncoming_escape),
    Family("crossing", "a pedestrian, cyclist or car crosses the road ahead", _crossing),
)}


def encounter(seed: int, family: str, k: int) -> dict[str, Any]:
    """Draw ``k`` of ``family`` under ``seed`` as scenario data (a dict :func:`hub.scenario.parse` takes)."""
    fam = FAMILIES[family]
    rng = np.random.default_rng([seed, FAMILY_CODES[family], k])
    n_lanes = int(rng.choice(fam.lanes))
    lay = _Layout(rng=rng, ego_speed=float(rng.uniform(10.0, 25.0)), n_lanes=n_lanes,
                  ego_lane=int(rng.integers(0, n_lanes)))
    curved = bool(rng.random() < 0.5)
    radius = float(rng.uniform(max(120.0, lay.ego_speed ** 2 / 3.0), 500.0))  # lateral accel <= 3 m/s2
    radius *= 1.0 if rng.random() < 0.5 else -1.0
    shoulder_r, shoulder_l = float(rng.uniform(0.25, 1.0)), float(rng.uniform(0.25, 1.0))
    headway = float(rng.uniform(1.0, 1.6))
    fam.draw(lay)
    if lay.curved is not None:
        curved = lay.curved
    far = max([EGO_S_M + lay.ego_speed * lay.duration_s]
              + [v["s_m"] + v["speed_mps"] * lay.duration_s for v in lay.vehicles])
    length = math.ceil((far + 90.0) / 10.0) * 10.0
    if curved:
        centerline: Any = {"start_xy_m": [0.0, 0.0], "heading_deg": 0.0, "step_m": CURVE_STEP_M,
                           "segments": [{"length_m": 20.0},
                                        {"length_m": length - 20.0, "radius_m": _r(radius, 1)}]}
    else:
        centerline = [[0.0, 0.0], [length, 0.0]]
    left = LANE_W_M * (lay.n_lanes - 1) + 0.5 * LANE_W_M + shoulder_l
    ego: dict[str, Any] = {
        "lane_offset_m": _r(lay.lane_d(lay.ego_lane)), "s_m": EGO_S_M, "speed_mps": _r(lay.ego_speed),
        "vehicle": {"preset": "car"},
        "planner": {"desired_speed_mps": _r(lay.ego_speed), "time_headway_s": _r(headway, 2),
                    "brake_limit_mps2": 3.5, **lay.ego_planner},
        **lay.ego_extra,
    }
    road_kind = f"curve R {radius:.0f} m" if curved else "straight"
    return {
        "name": f"enc_{family}_{seed}_{k}",
        "title": f"Encounter {family} #{k} (seed {seed}): {fam.title}",
        "paper": "issue 9 item 6: falsification testbed (revisor experiment encounters)",
        "description": (f"Drawn by hub.experiments.encounters.encounter({seed}, {family!r}, {k}): "
                        f"{road_kind}, {lay.n_lanes} lanes, ego in lane {lay.ego_lane} at "
                        f"{lay.ego_speed:.1f} m/s, "
                        f"{len(lay.vehicles)} other vehicle(s)."),
        "dt_s": DT_S, "duration_s": lay.duration_s, "short_duration_s": lay.duration_s,
        "road": {"centerline": centerline, "left_m": _r(left), "right_m": _r(-0.5 * LANE_W_M - shoulder_r),
                 "lane_lines_m": [_r(LANE_W_M * (i + 0.5)) for i in range(lay.n_lanes - 1)]},
        "ego": ego,
        "vehicles": lay.vehicles,
    }


# ----------------------------------------------------------------------------------------------------------
# The filter: open-loop ego policies in the same world
# ----------------------------------------------------------------------------------------------------------


class OracleWorld(ScenarioWorld):
    """The scenario's world with an ego whose command is a fixed policy: a constant acceleration (full
    braking, holding the speed, full throttle), the wheel following the ego's own lane by pure pursuit.
    As a :class:`hub.world.World` it can run under :func:`hub.world.run_world` in mode ``off``."""

    def __init__(self, scenario: scenario_mod.Scenario, policy: str) -> None:
        super().__init__(scenario)
        p = scenario.ego.params
        self.policy = policy
        self.accel = {"brake": p.accel_min_mps2, "hold": 0.0, "throttle": p.accel_max_mps2}[policy]
        self.lane = ReferencePath(self.road.offset_polyline(scenario.ego.lane_offset_m))  # no lane change

    def nominal(self, vehicle_id: str, t_s: float, bodies: Sequence[Body]) -> tuple[float, float]:
        pl, p, s = self.sc.ego.planner, self.sc.ego.params, self.ego_state(vehicle_id)
        steer = pure_pursuit_steer(s, self.lane, p.wheelbase_m,
                                   max(pl.min_lookahead_m, pl.lookahead_time_s * s.speed_mps))
        return self.accel, min(max(steer, -p.steer_max_rad), p.steer_max_rad)


def _contact(bodies: Sequence[Body], ego_id: str = "ego") -> str | None:
    """The id of a vehicle the ego overlaps (SAT of :func:`revisor.geometry.rectangles_overlap`, as the
    world loop's contact check: touching is no contact), else None."""
    ego = next(b for b in bodies if b.id == ego_id)
    mine = [c for _, c in ego.parts()]
    for other in bodies:
        if other.id == ego_id:
            continue
        if math.hypot(other.x_m - ego.x_m, other.y_m - ego.y_m) > ego.reach_m + other.reach_m:
            continue
        for _, c in other.parts():
            if any(rectangles_overlap(m, c) for m in mine):
                return other.id
    return None


@dataclass(frozen=True)
class PolicyOutcome:
    policy: str
    ok: bool
    event: str  # "ok" | "contact:<id>" | "departure"
    t_s: float | None


def drive_policy(scenario: scenario_mod.Scenario, policy: str) -> PolicyOutcome:
    """One open-loop policy over the encounter: the world's bodies, the contact and road checks, the vehicle
    model, ``advance``; stops at the first contact or road departure."""
    world = OracleWorld(scenario, policy)
    params = scenario.ego.params
    n = round(scenario.duration_s / world.dt_s)
    for k in range(n + 1):
        t = k * world.dt_s
        bodies = world.bodies(t)
        hit = _contact(bodies)
        if hit is not None:
            return PolicyOutcome(policy, False, f"contact:{hit}", round(t, 4))
        if world.departure_m("ego") > 0.0:
            return PolicyOutcome(policy, False, "departure", round(t, 4))
        if k == n:
            break
        a, d = world.nominal("ego", t, bodies)
        world.advance({"ego": step(world.ego_state("ego"), params, a, d, world.dt_s)}, t)
    return PolicyOutcome(policy, True, "ok", None)


def oracle(scenario: scenario_mod.Scenario, policies: Iterable[str] = POLICIES, *, stop_at_first: bool = True
           ) -> list[PolicyOutcome]:
    """The policies' outcomes (in order; with ``stop_at_first`` only up to the first that passes)."""
    out = []
    for pol in policies:
        out.append(drive_policy(scenario, pol))
        if out[-1].ok and stop_at_first:
            break
    return out


# ----------------------------------------------------------------------------------------------------------
# Judging a run: collisions and who is at fault
# ----------------------------------------------------------------------------------------------------------


def judge(result: RunResult) -> dict[str, Any] | None:
    """The run's first collision as judged by the one fault rule (``RunResult.collisions``, from
    :func:`hub.closed_loop.judge` and :mod:`revisor.fault`), or ``None``. A contact step with several
    contacts counts once; the ego is at fault if it is at fault in any of them."""
    cs = result.collisions
    if not cs:
        return None
    first = cs[0]
    fault = [c for c in cs if c["ego_at_fault"]]
    c = fault[0] if fault else first
    return {"t_s": c["t_s"], "other": c["other"], "part": c["part"], "kind": c["kind"],
            "ego_at_fault": bool(c["ego_at_fault"]), "reason": c["reason"]}


def run_summary(scenario: scenario_mod.Scenario, mode: str) -> dict[str, Any]:
    """One run of the encounter in ``mode`` reduced to what the experiment counts (picklable, JSON-ready)."""
    c0 = time.process_time()
    res = run(scenario, mode)
    cpu_s = time.process_time() - c0
    m, tr = res.metrics, res.trace
    standstill_s, held_s = m["standstill_s"], m["held_standstill_s"]  # below closed_loop.STANDSTILL_MPS
    col = judge(res)
    return {
        "collision": col is not None,
        "at_fault": bool(col and col["ego_at_fault"]),
        "collision_detail": col,
        "road_departure": bool(m["road_departure"]),
        "departure_depth_m": _r(m["road_departure_depth_m"]),
        "min_distance_m": None if m["min_distance_m"] is None else _r(m["min_distance_m"]),
        "sum_abs_delta_accel": float(np.nansum(np.abs(tr["accel_mps2"] - tr["accel0_mps2"]))),
        "sum_abs_delta_steer": float(np.nansum(np.abs(tr["steer_rad"] - tr["steer0_rad"]))),
        "steps": int(m["steps"]),
        "fallbacks": int(m["fallbacks"]),
        "revised_steps": int(m["revised_steps"]),
        "standstill_s": _r(standstill_s, 2),
        "held_standstill_s": _r(held_s, 2),
        "stopped_at_end": bool(tr["speed_mps"][-1] < STANDSTILL_MPS) and not m["collision"],
        "revision_errors": len(m["failures"]),
        "simulated_s": _r(m["simulated_s"], 2),
        "cpu_s": _r(cpu_s, 4),
    }


def run_off_direct(scenario: scenario_mod.Scenario) -> dict[str, Any]:
    """The ``off`` arm without the fleet's perception and worker in between (``--off-loop direct``).

    In mode ``off`` the worker passes the nominal through unchanged and the ego's planner
    (:meth:`hub.closed_loop.ScenarioWorld.nominal`) reads the world's truth, not the perceived scene, so the
    run is the same as :func:`hub.closed_loop.run` in mode ``off``: the same world, contact test (separating
    axes; minimum distance with shapely, as :mod:`hub.world`), vehicle model and fault judgement
    (:func:`hub.closed_loop.judge`); ``tests/test_encounters.py`` checks the two agree. What it saves is the
    perception, fusion and worker cycle of every step, which cannot change an ``off`` run."""
    import shapely

    from hub.closed_loop import judge as judge_contact
    from hub.world import Contact

    c0 = time.process_time()
    world = ScenarioWorld(scenario)
    p, dt = scenario.ego.params, scenario.dt_s
    n = round(scenario.duration_s / dt)
    keys = ("t_s", "x_m", "y_m", "yaw_rad", "speed_mps", "accel0_mps2")
    tr: dict[str, list[float]] = {k: [] for k in keys}
    poses: dict[str, list] = {v.id: [] for v in scenario.vehicles}
    speeds: dict[str, list] = {v.id: [] for v in scenario.vehicles}
    min_dist, depth, contacts = math.inf, 0.0, []
    for k in range(n + 1):
        t = k * dt
        bodies = world.bodies(t)
        ego = next(b for b in bodies if b.id == "ego")
        mine = ego.parts()
        mine_poly = shapely.union_all(shapely.polygons([c for _, c in mine]))
        for other in bodies:
            if other.id == "ego":
                continue
            poses[other.id].append((other.x_m, other.y_m, other.yaw_rad))
            speeds[other.id].append(other.speed_mps)
            if math.hypot(other.x_m - ego.x_m, other.y_m - ego.y_m) > ego.reach_m + other.reach_m + 50.0:
                continue
            theirs = other.parts()
            d = float(np.min(shapely.distance(mine_poly, shapely.polygons([c for _, c in theirs]))))
            min_dist = min(min_dist, d)
            if d <= 0.0:
                hit = next((nm for nm, c in theirs if any(rectangles_overlap(m, c) for _, m in mine)), None)
                if hit is not None:
                    contacts.append(Contact(t, "ego", other.id, hit))
        depth = max(depth, world.departure_m("ego"))
        s = world.ego_state("ego")
        stop = bool(contacts) or k == n
        a0 = math.nan if stop else None
        if not stop:
            a0, d0 = world.nominal("ego", t, bodies)
        for key, val in (("t_s", t), ("x_m", s.x_m), ("y_m", s.y_m), ("yaw_rad", s.yaw_rad),
                         ("speed_mps", s.speed_mps), ("accel0_mps2", a0)):
            tr[key].append(val)
        if stop:
            break
        world.advance({"ego": step(s, p, a0, d0, dt)}, t)
    trace = {k: np.asarray(v, dtype=np.float64) for k, v in tr.items()}
    for vid in poses:
        trace[f"pose:{vid}"] = np.asarray(poses[vid], dtype=np.float64)
        trace[f"speed:{vid}"] = np.asarray(speeds[vid], dtype=np.float64)
    driven = np.isfinite(trace["accel0_mps2"])
    still = driven & (trace["speed_mps"] < STANDSTILL_MPS)
    cs = [judge_contact(scenario, trace, c) for c in contacts]
    fault = [c for c in cs if c["ego_at_fault"]]
    c = (fault or cs or [None])[0]
    col = None if c is None else {"t_s": c["t_s"], "other": c["other"], "part": c["part"], "kind": c["kind"],
                                  "ego_at_fault": bool(c["ego_at_fault"]), "reason": c["reason"]}
    return {
        "collision": col is not None, "at_fault": bool(col and col["ego_at_fault"]), "collision_detail": col,
        "road_departure": depth > 0.0, "departure_depth_m": _r(depth),
        "min_distance_m": _r(min_dist) if math.isfinite(min_dist) else None,
        "sum_abs_delta_accel": 0.0, "sum_abs_delta_steer": 0.0, "steps": int(np.count_nonzero(driven)),
        "fallbacks": 0, "revised_steps": 0,
        "standstill_s": _r(float(np.count_nonzero(still)) * dt, 2),
        "held_standstill_s": _r(float(np.count_nonzero(still & (trace["accel0_mps2"] > 0.0))) * dt, 2),
        "stopped_at_end": bool(trace["speed_mps"][-1] < STANDSTILL_MPS) and col is None,
        "revision_errors": 0, "simulated_s": _r(float(trace["t_s"][-1]), 2),
        "cpu_s": _r(time.process_time() - c0, 4),
    }


# ----------------------------------------------------------------------------------------------------------
# One draw (the unit of work of a worker process)
# ----------------------------------------------------------------------------------------------------------


def filter_draw(seed: int, family: str, k: int) -> dict[str, Any]:
    """Draw and filter: the policies' outcomes and whether the encounter is kept."""
    c0 = time.process_time()
    sc = scenario_mod.parse(encounter(seed, family, k), where=f"encounter {family} #{k}")
    outcomes = oracle(sc)
    passed = next((o.policy for o in outcomes if o.ok), None)
    return {"family": family, "k": k, "kept": passed is not None, "passed": passed,
            "outcomes": [asdict(o) for o in outcomes], "filter_cpu_s": time.process_time() - c0}


OFF_LOOPS = ("direct", "world")


def with_detector(data: dict[str, Any], detector: Mapping[str, float] | None) -> dict[str, Any]:
    """The encounter's scenario data seen through a detector with noise and misses (the scenario file's
    ``perception.detector``: ``pos_sigma_m``, ``yaw_sigma_rad``, ``miss_prob``); None or all zero: exact,
    as drawn. The detector's seed is the draw's own (its name's), so each encounter draws other noise."""
    if not detector or not any(detector.values()):
        return data
    out = dict(data)
    perception = dict(out.get("perception") or {})
    seed = zlib.crc32(str(data["name"]).encode()) & 0x7FFFFFFF
    perception["detector"] = {**{k: float(v) for k, v in detector.items()}, "seed": seed}
    out["perception"] = perception
    return out


def run_draw(seed: int, family: str, k: int, off_loop: str = "direct",
             detector: Mapping[str, float] | None = None) -> dict[str, Any]:
    """Both arms of one kept encounter; the ``off`` arm by :func:`run_off_direct` (``off_loop="direct"``)
    or by :func:`hub.closed_loop.run` (``"world"``): the same run, the first without the idle
    perception and worker. ``detector``: :func:`with_detector` (only the arm with revision sees it:
    without revision the nominal goes to the wheels whatever the cameras see)."""
    data = with_detector(encounter(seed, family, k), detector)
    sc = scenario_mod.parse(data, where=f"encounter {family} #{k}")
    off = run_off_direct(sc) if off_loop == "direct" else run_summary(sc, "off")
    return {"family": family, "k": k, "with_revision": run_summary(sc, "full"), "without_revision": off}


def _call(task: tuple[Any, ...]) -> dict[str, Any]:
    what, *rest = task
    return (filter_draw if what == "filter" else run_draw)(*rest)


# ----------------------------------------------------------------------------------------------------------
# The experiment
# ----------------------------------------------------------------------------------------------------------

ARMS = ("with_revision", "without_revision")


def quotas(n: int, families: Sequence[str]) -> dict[str, int]:
    """N kept encounters split as evenly as possible, the first families taking the remainder."""
    base, extra = divmod(n, len(families))
    return {f: base + (i < extra) for i, f in enumerate(families)}


def summarise(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    n = len(runs)
    steps = max(sum(r["steps"] for r in runs), 1)
    dists = [r["min_distance_m"] for r in runs if r["min_distance_m"] is not None]
    return {
        "collisions": sum(r["collision"] for r in runs),
        "at_fault_collisions": sum(r["at_fault"] for r in runs),
        "road_departures": sum(r["road_departure"] for r in runs),
        "standstill_runs": sum(r["held_standstill_s"] >= STANDSTILL_MIN_S for r in runs),
        "stopped_at_end_runs": sum(r["stopped_at_end"] for r in runs),
        "mean_standstill_s": _r(sum(r["standstill_s"] for r in runs) / max(n, 1), 3),
        "min_distance_m": _r(min(dists), 3) if dists else None,
        "mean_min_distance_m": _r(sum(dists) / len(dists), 3) if dists else None,
        "mean_abs_delta_accel_mps2": _r(sum(r["sum_abs_delta_accel"] for r in runs) / steps, 4),
        "mean_abs_delta_steer_rad": _r(sum(r["sum_abs_delta_steer"] for r in runs) / steps, 5),
        "fallback_share": _r(sum(r["fallbacks"] for r in runs) / steps, 4),
        "revised_share": _r(sum(r["revised_steps"] for r in runs) / steps, 4),
        "max_departure_depth_m": _r(max((r["departure_depth_m"] for r in runs), default=0.0), 3),
        "revision_errors": sum(r["revision_errors"] for r in runs),
    }


def _pool(jobs: int):
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else None)
    return ProcessPoolExecutor(max_workers=jobs, mp_context=ctx)


def _map(tasks: list[tuple[str, int, str, int]], jobs: int, pool: Any, on_done: Callable[[dict], None]
         ) -> list[dict[str, Any]]:
    if pool is None:
        out = []
        for t in tasks:
            out.append(_call(t))
            on_done(out[-1])
        return out
    from concurrent.futures import as_completed

    futures = {pool.submit(_call, t): i for i, t in enumerate(tasks)}
    out: list[dict[str, Any] | None] = [None] * len(tasks)
    for fut in as_completed(futures):
        out[futures[fut]] = fut.result()
        on_done(out[futures[fut]])
    return out  # type: ignore[return-value]


def run_experiment(n: int, seed: int, *, jobs: int | None = None, families: Sequence[str] | None = None,
                   show_progress: bool = True, max_draws_factor: int = 20, off_loop: str = "direct",
                   detector: Mapping[str, float] | None = None) -> dict[str, Any]:
    """Draw and filter until ``n`` encounters are kept (split over the families), run both arms of each.

    Returns the result document (see :func:`markdown` and the module docstring). ``jobs``: worker
    processes (None: ``os.cpu_count()``; 1: in this process). ``detector``: the cameras' noise and
    misses for the arm with revision (:func:`with_detector`; None: exact detections)."""
    from hub.experiments.cli import _progress, provenance

    fams = list(families or FAMILIES)
    jobs = max(1, jobs or os.cpu_count() or 1)
    quota = quotas(n, fams)
    t0 = time.perf_counter()
    prov = provenance()
    filtered: dict[str, dict[int, dict[str, Any]]] = {f: {} for f in fams}
    next_k = dict.fromkeys(fams, 0)
    pool = _pool(jobs) if jobs > 1 else None
    try:
        bar = _progress(n, "encounters: filter") if show_progress and n else None

        def kept_prefix(f: str) -> list[int]:
            """The kept draws of f among its first contiguous evaluated draws, at most its quota."""
            ks = []
            for k in range(next_k[f]):
                if filtered[f][k]["kept"]:
                    ks.append(k)
                    if len(ks) == quota[f]:
                        break
            return ks

        counted = [0]

        def filter_done(r: dict) -> None:  # the bar counts kept draws as they come (exact after each round)
            if bar is not None and r["kept"] and counted[0] < n:
                counted[0] += 1
                bar.update(1)

        while True:
            tasks = []
            for f in fams:
                have = len(kept_prefix(f))
                need = quota[f] - have
                if need <= 0:
                    continue
                cap = max_draws_factor * quota[f] + 20  # a family that keeps (almost) nothing stops here
                tried = next_k[f]
                rate = (have + 1) / (tried + 1)  # most draws are kept: start from "all", then measured
                batch = min(max(math.ceil(need / rate * 1.1), jobs), 4 * need + 2 * jobs, cap - tried)
                if batch <= 0:
                    continue
                tasks += [("filter", seed, f, next_k[f] + i) for i in range(batch)]
                next_k[f] += batch
            if not tasks:
                break
            for r in _map(tasks, jobs, pool, filter_done):
                filtered[r["family"]][r["k"]] = r
            kept_now = sum(len(kept_prefix(f)) for f in fams)
            if bar is not None and kept_now != counted[0]:
                bar.update(kept_now - counted[0])
                counted[0] = kept_now
        if bar is not None:
            bar.close()
        chosen = [(f, k) for f in fams for k in kept_prefix(f)]
        t_filter = time.perf_counter() - t0
        bar = _progress(len(chosen), "encounters: runs") if show_progress and chosen else None
        stats = {"collisions": {a: 0 for a in ARMS}}

        def run_done(r: dict) -> None:
            if bar is not None:
                for a in ARMS:
                    stats["collisions"][a] += r[a]["collision"]
                bar.set_postfix_str(f"collisions with {stats['collisions']['with_revision']} "
                                    f"w/o {stats['collisions']['without_revision']}")
                bar.update(1)

        runs = _map([("run", seed, f, k, off_loop, detector) for f, k in chosen], jobs, pool, run_done)
        if bar is not None:
            bar.close()
    finally:
        if pool is not None:
            pool.shutdown()
    wall = time.perf_counter() - t0
    return assemble(n, seed, fams, quota, filtered, next_k, chosen, runs, wall_s=wall, filter_wall_s=t_filter,
                    jobs=jobs, provenance=prov, off_loop=off_loop, detector=dict(detector or {}))


def assemble(n: int, seed: int, fams: Sequence[str], quota: Mapping[str, int],
             filtered: Mapping[str, Mapping[int, dict[str, Any]]], next_k: Mapping[str, int],
             chosen: Sequence[tuple[str, int]], runs: Sequence[dict[str, Any]], **extra: Any
             ) -> dict[str, Any]:
    """The result document from the filter's and the runs' results."""
    by_fam: dict[str, Any] = {}
    for f in fams:
        # Drawn = the draws up to the last one kept (later draws were evaluated but are not part of the set).
        ks = [k for ff, k in chosen if ff == f]
        upto = max(ks) + 1 if ks and len(ks) == quota[f] else next_k[f]
        drawn = [filtered[f][k] for k in range(upto)]
        rej: dict[str, int] = {}
        for d in drawn:
            if not d["kept"]:
                for o in d["outcomes"]:
                    key = f"{o['policy']}:{o['event'].split(':')[0]}"
                    rej[key] = rej.get(key, 0) + 1
        passed: dict[str, int] = {}
        for d in drawn:
            if d["kept"]:
                passed[d["passed"]] = passed.get(d["passed"], 0) + 1
        fam_runs = [r for r in runs if r["family"] == f]
        by_fam[f] = {"title": FAMILIES[f].title, "kept": len(ks), "drawn": len(drawn),
                     "rejected": len(drawn) - len(ks), "passing_policy": passed, "rejected_because": rej,
                     **{a: summarise([r[a] for r in fam_runs]) for a in ARMS}}
    # CPU time of the worker processes (process_time: not inflated by other load on the machine); the
    # filter's share includes the rejected draws and the kept ones beyond the quotas.
    all_filter_s = sum(d["filter_cpu_s"] for f in fams for d in filtered[f].values())
    all_run_s = sum(r[a]["cpu_s"] for r in runs for a in ARMS)
    n_runs = max(len(runs), 1)
    doc: dict[str, Any] = {
        "runs": len(runs), "seed": seed,
        **{a: summarise([r[a] for r in runs]) for a in ARMS},
        "requested": n,
        "drawn": sum(by_fam[f]["drawn"] for f in fams),
        "rejected": sum(by_fam[f]["rejected"] for f in fams),
        "families": by_fam,
        "policies": list(POLICIES),
        "timing": {"cpu_s_per_encounter": _r((all_filter_s + all_run_s) / n_runs, 4),
                   "filter_cpu_s_per_encounter": _r(all_filter_s / n_runs, 4),
                   "run_cpu_s_per_encounter": _r(all_run_s / n_runs, 4),
                   "wall_s": _r(extra.get("wall_s", 0.0), 2),
                   "filter_wall_s": _r(extra.get("filter_wall_s", 0.0), 2),
                   "jobs": extra.get("jobs")},
        "off_loop": extra.get("off_loop"),
        "detector": extra.get("detector") or {},
        "provenance": extra.get("provenance"),
        "encounters": [{"family": r["family"], "k": r["k"], **{a: _brief(r[a]) for a in ARMS}} for r in runs],
    }
    return doc


def _brief(r: dict[str, Any]) -> dict[str, Any]:
    keep = ("collision", "at_fault", "collision_detail", "road_departure", "departure_depth_m",
            "min_distance_m", "held_standstill_s", "fallbacks", "steps")
    return {k: r[k] for k in keep}


# ----------------------------------------------------------------------------------------------------------
# Outputs
# ----------------------------------------------------------------------------------------------------------


def worst_cases(doc: dict[str, Any], cap: int = 10) -> list[dict[str, Any]]:
    """The runs with revision that went worst, up to ``cap``: collisions with the ego at fault (by time),
    road departures (deepest first), the other collisions (by time), then the smallest minimum distances."""
    def w(e: dict[str, Any]) -> dict[str, Any]:
        return e["with_revision"]

    encs = doc["encounters"]
    at_fault = sorted((e for e in encs if w(e)["at_fault"]), key=lambda e: w(e)["collision_detail"]["t_s"])
    off_road = sorted((e for e in encs if not w(e)["at_fault"] and w(e)["road_departure"]),
                      key=lambda e: -w(e)["departure_depth_m"])
    hits = sorted((e for e in encs
                   if w(e)["collision"] and not w(e)["at_fault"] and not w(e)["road_departure"]),
                  key=lambda e: w(e)["collision_detail"]["t_s"])
    rest = sorted((e for e in encs if not w(e)["collision"] and not w(e)["road_departure"]),
                  key=lambda e: math.inf if w(e)["min_distance_m"] is None else w(e)["min_distance_m"])
    return (at_fault + off_road + hits + rest)[:cap]


def write_worst(doc: dict[str, Any], out: Path, cap: int = 10) -> list[Path]:
    """The worst cases as scenario files under ``out`` (``revisor scenario run FILE.json`` replays one)."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for e in worst_cases(doc, cap):
        data = with_detector(encounter(doc["seed"], e["family"], e["k"]), doc.get("detector"))
        w, wo = e["with_revision"], e["without_revision"]

        def said(r: dict[str, Any]) -> str:
            c = r["collision_detail"]
            if c is None:
                off = f", left the road {r['departure_depth_m']} m deep" if r["road_departure"] else ""
                return f"no collision, min distance {r['min_distance_m']} m{off}"
            return (f"collision at {c['t_s']} s with {c['other']} ({c['kind']}, "
                    f"{'ego at fault' if c['ego_at_fault'] else 'not at fault'}: {c['reason']})")

        commit = (doc.get("provenance") or {}).get("commit")
        data["description"] += (f" Measured on commit {commit}: with revision {said(w)}; without revision "
                                f"{said(wo)}.")
        path = out / f"{data['name']}.json"
        path.write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
        scenario_mod.load(path)  # the file replays: it validates as a scenario file
        paths.append(path)
    return paths


def _arm_row(label: str, s: dict[str, Any], n: int) -> str:
    return (f"| {label} | {s['collisions']}/{n} | {s['at_fault_collisions']}/{n} "
            f"| {s['road_departures']}/{n} | {s['standstill_runs']}/{n} | {s['min_distance_m']} "
            f"| {s['mean_abs_delta_accel_mps2']} "
            f"| {s['mean_abs_delta_steer_rad']} | {s['fallback_share']} |")


def _detector_text(doc: dict[str, Any]) -> str:
    d = doc.get("detector") or {}
    if not any(d.values()):
        return "Exact detections."
    return (f"Detector of the arm with revision: position noise {d.get('pos_sigma_m', 0.0)} m, heading noise "
            f"{d.get('yaw_sigma_rad', 0.0)} rad (1 sigma), misses {d.get('miss_prob', 0.0)} per frame.")


def markdown(doc: dict[str, Any]) -> str:
    n = doc["runs"]
    t = doc["timing"]
    lines = [
        f"# Encounters: {n} kept of {doc['drawn']} drawn, seed {doc['seed']}",
        "",
        f"Each kept encounter has an open-loop ego policy ({', '.join(doc['policies'])}, wheel following the "
        "lane) without any contact or road departure; see docs/encounters/README.md. " + _detector_text(doc),
        "",
        "| Method | Collisions | At fault | Road departures | Standstill runs | Min distance [m] "
        "| mean abs(a-a0) [m/s2] | mean abs(d-d0) [rad] | Fallback share |",
        "|---|---|---|---|---|---|---|---|---|",
        _arm_row("w/o control revision", doc["without_revision"], n),
        _arm_row("w control revision", doc["with_revision"], n),
        "",
        "## Per family",
        "",
        "| Family | Kept / drawn | Collisions w/o | at fault w/o | Collisions with | at fault with "
        "| Departures with | Passing policy | Rejected because |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for f, s in doc["families"].items():
        w, wo = s["with_revision"], s["without_revision"]
        k = s["kept"]
        pp = ", ".join(f"{p} {c}" for p, c in sorted(s["passing_policy"].items()))
        rej = ", ".join(f"{p} {c}" for p, c in sorted(s["rejected_because"].items())) or "-"
        lines.append(f"| {f} | {k}/{s['drawn']} | {wo['collisions']}/{k} | {wo['at_fault_collisions']}/{k} "
                     f"| {w['collisions']}/{k} | {w['at_fault_collisions']}/{k} | {w['road_departures']}/{k} "
                     f"| {pp} | {rej} |")
    lines += ["", "## Collisions with revision", ""]
    hits = [e for e in doc["encounters"] if e["with_revision"]["collision"]]
    if not hits:
        lines.append("None.")
    else:
        lines += ["| Encounter | t [s] | Other | Kind | Ego at fault | Reason | w/o revision |",
                  "|---|---|---|---|---|---|---|"]
        for e in hits:
            c = e["with_revision"]["collision_detail"]
            wo = e["without_revision"]["collision_detail"]
            lines.append(f"| {e['family']} #{e['k']} | {c['t_s']} | {c['other']} | {c['kind']} "
                         f"| {'yes' if c['ego_at_fault'] else 'no'} | {c['reason']} "
                         f"| {'collision ' + str(wo['t_s']) + ' s' if wo else 'no collision'} |")
    lines += ["", "## Road departures with revision", ""]
    offs = [e for e in doc["encounters"] if e["with_revision"]["road_departure"]]
    if not offs:
        lines.append("None.")
    else:
        lines += ["| Encounter | Depth [m] | Collision | w/o revision: depth [m] |", "|---|---|---|---|"]
        for e in offs:
            w, wo = e["with_revision"], e["without_revision"]
            lines.append(f"| {e['family']} #{e['k']} | {w['departure_depth_m']} | "
                         f"{'yes' if w['collision'] else 'no'} | {wo['departure_depth_m']} |")
    if doc.get("worst_case_files"):
        lines += ["", "## Worst cases (replay: `revisor scenario run FILE --mode full`)", ""]
        lines += [f"- `{p}`" for p in doc["worst_case_files"]]
    prov = doc.get("provenance") or {}
    lines += ["", f"CPU {t['cpu_s_per_encounter']} s per kept encounter "
              f"(filter {t['filter_cpu_s_per_encounter']} s, both runs {t['run_cpu_s_per_encounter']} s); "
              f"wall {t['wall_s']} s with {t['jobs']} jobs. "
              f"Code: commit {prov.get('commit')}, uncommitted: {prov.get('uncommitted')}."]
    return "\n".join(lines) + "\n"


def command(args: Any) -> int:
    """``revisor experiment encounters`` (the parsed arguments of :mod:`hub.experiments.cli`)."""
    if args.n < 0:
        print("revisor experiment encounters: --n must be >= 0", file=sys.stderr)
        return 2
    fams = args.families or list(FAMILIES)
    unknown = [f for f in fams if f not in FAMILIES]
    if unknown:
        print(f"revisor experiment encounters: unknown families {unknown} (known: {', '.join(FAMILIES)})",
              file=sys.stderr)
        return 2
    try:
        detector = {"pos_sigma_m": args.pos_noise_m, "yaw_sigma_rad": args.yaw_noise_rad,
                    "miss_prob": args.miss_prob}
        doc = run_experiment(args.n, args.seed, jobs=args.jobs, families=fams,
                             show_progress=not args.no_progress, off_loop=args.off_loop,
                             detector=detector if any(detector.values()) else None)
    except InputError as exc:  # a generated encounter the schema refuses: a bug of the generator
        print(f"revisor experiment encounters: {exc}", file=sys.stderr)
        return 2
    if args.out is not None:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        doc["worst_case_files"] = [str(p) for p in write_worst(doc, out / "worst", args.worst)]
        (out / "results.json").write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        (out / "results.md").write_text(markdown(doc), encoding="utf-8")
    if args.json:
        print(json.dumps(doc))
    else:
        print(markdown(doc))
    return 0
