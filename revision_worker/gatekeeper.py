"""Gatekeeper: certify a command by a braking backup over a short horizon, before it goes out.

A CBF-QP is myopic: it keeps every barrier ``h >= 0`` *now* and picks the cheapest input, which at speed is
often a sideways move into space that is free now but not in two seconds (an oncoming car in the escape
lane), and its constant-velocity obstacle model cannot see a leader braking harder than it brakes now.
The backup-based safety filters (gatekeeper, model predictive shielding; Agrawal & Panagou 2025, Kim et
al. 2026, see ``../shared/notes/safety-filters.md``) certify a command instead by what follows it: a
candidate command ``u`` is **verified** if the ego, holding ``u`` for ``hold_s`` (a lost cycle and the
vehicles' watchdog) and then braking at its limit with the wheel following the road (the *backup*, the
command the fallback sends), comes to a standstill, and stands there for ``standing_s``, without
overlapping the predicted motion *set* of any obstacle it would be responsible for hitting. Checked again
every cycle from the new state, this keeps a verified backup at hand at all times (the gatekeeper's
recursion): a sideways move is allowed only while braking where it has led would still be safe.

**Ego rollout** (pure kinematics, eq. (veh system)): the candidate's ``a`` for ``hold_s`` on one exact
circular arc, with the wheel turning from its actual angle (the request's ``ego.steer_rad``, if given)
toward the candidate's at ``steer_rate_radps`` (:func:`hold_wheel`); then the backup, whose deceleration
builds up with the actuator lag ``lag_s`` (``a(t) = a_min + (a_hold - a_min) exp(-t / lag_s)``) and, on a
road, runs in the Frenet frame (eq. (frenet system)) with the fallback's lane-keeping steer (feed-forward
of the curvature over the next car length, :func:`lookahead_curvature`, minus the heading error, at the
offset it has, or for an ego straddling a lane line toward the centre of the lane that holds its centre:
``return_d_m``, ``core.backup_return_d_m``, the fallback's braking back into its lane), reached from the
wheel's angle at the end of the hold at ``steer_rate_radps``: the heading
keeps turning while the wheel comes round, which at low speed is most of the story. Without a road the
wheel returns to straight at the same rate.

**Obstacle motion sets** (RSS-style bounds, Shalev-Shwartz et al. 2017), per obstacle and time step, one
oriented rectangle that contains every position the obstacle can be in:

* along its direction of travel (its velocity; the box's heading if it stands still), between the *slow*
  bound -- braking at ``brake_ratio`` x the ego's own braking limit (or harder if it is already braking
  harder), from its speed minus ``sigma_k`` velocity sigmas, until it stands -- and the *fast* bound --
  its speed plus ``sigma_k`` sigmas with its estimated acceleration if positive -- except that a vehicle
  behind the ego heading its way responds properly (RSS): after ``response_s`` it brakes at
  ``response_brake_ratio`` x the ego's limit (so a lane change needs RSS's safe gap to the follower in the
  target lane, not an infinite one); a follower the ego is moving over toward (cutting in front of) responds
  only after ``cut_in_response_s``, the fault rule's cut-in window (``revisor.fault.CUT_IN_WINDOW_S``):
  for that long a rear-end is the ego's fault, so the gap must hold without the follower's help;
* sideways by up to ``lateral_ratio`` x its width each way, reached smoothly over ``lateral_time_s``
  (a car alongside drifting toward the ego), plus the velocity uncertainty over the same time;
* an obstacle on the road heading along it or against it (within ``aligned_rad``) moves along the road
  (Frenet ``s``), keeping its sideways speed relative to the road for up to ``lane_change_ratio`` x its
  width (a cut-in in progress completes): oncoming traffic on a curve stays in its lane; anything else
  moves in a straight line along its velocity.

**Responsibility.** A vehicle wholly behind the ego (its front behind the ego's rear), right behind it
(its centre within ``follower_offset_ratio`` x the ego's width of the ego's line) and heading the same
way, is left out unless the ego moves sideways toward it (``toward_ratio``): the
ego braking in its lane is never at fault for a follower (the fault rule, ``revisor.fault``), and counting
it would freeze a stopped ego for good when a car creeps up behind. One the ego is moving over toward is
kept, so a lane change in front of a fast follower is not verified. Where the road gives its lane
lines, "in the ego's lane" is read from them (:func:`same_lane_mask`: both centres in one lane, across the
road): a car following in the lane that holds the ego's centre is a follower however far it is off the
ego's line, and a move toward it within that lane no cut-in.
**Side followers**: a vehicle wholly behind the ego, heading its way, off the ego's line (its centre more
than ``follower_offset_ratio`` x the ego's width to a side: in another lane, or in the lane a straddling
ego has half entered), the ego not moving over toward it now, is left out *for a candidate whose rollout
does not move over toward it*: by the time
of the overlap, the ego's body reaches toward its side no more than ``drive_off_lateral_ratio`` x the
ego's width farther than now (:func:`body_reach_m`: the centre's sideways move on the road plus the swing
of the corners as the heading turns), and the candidate's wheel is not turned toward it by more than
``drive_off_steer_rad``. Whatever such a car then does to reach the ego (a lane change into the space
beside or behind a braking ego) is its own move: the fault rule blames the one moving sideways, or the
follower in a rear-end. Counting it made full braking in lane unverifiable in dense traffic: its
predicted cut-in (``lane_change_ratio``) swept over the braking ego, and in the SUMO experiment such cars
were 60 % of the steps where nothing verified and the ego braked at its limit. A candidate that steers
toward it, or a rollout that drifts over, still counts it, so a lane change in front of it is not
verified.
Once the rollout stands, an overlap counts only if standing still *where the ego is now* would not
overlap the same set at the same time: a standing ego is responsible only for the conflicts its own motion
created (it stopped in the oncoming lane, or in front of a follower in a lane it moved into), never for
traffic that would run into it where it already is (a car changing lanes into a waiting ego, a truck
passing it closely). Without this a waiting ego could never verify driving off again. But the stop must
be no deeper in that set than the ego is now (``standing_no_deeper``, :func:`separation_m`): a rollout
that creeps on toward a set it nearly touches before it stands has moved into the conflict itself, and
absolving it let a crawl go on one small verified step at a time (into a truck passing alongside, into
the next lane in front of a fast car).
**Driving off**: an ego that stands now (it could stop within one step, so standing where it is *is* one
of its options) is absolved in the same way while its rollout drives away from an obstacle now behind its
centre (forward of where it stands, not displaced sideways toward it, its wheel not turned toward it):
pulling away from a car waiting close behind-beside it is no worse than staying, and without this such a
car froze the stopped ego for good (SUMO seed 22: 19 s held with the way ahead clear). Oncoming traffic
is never absolved, and the horizon runs until it could have arrived (:func:`horizon_steps`): an ego that
has crept into the oncoming lane and stands there is the one outside its lanes (the fault rule's head-on
case), wherever it stopped and however far off the oncoming car still is.
(``cut_in_counts_standing`` makes a vehicle behind in the lane the ego is moving over into count even
then; with it, 11 of 20 SUMO runs reached the goal against 20 of 20 without, at no fewer at-fault
runs: it is off.)
Where an obstacle is already inside the clearance at ``t = 0`` (a car stopped close beside), only contact
counts for it: the clearance is kept where it exists, and a move away is not refused for want of it.
Obstacles the ego already overlaps at ``t = 0``
are left out too: no command can undo a contact, and they must not block every other check.

Pure numpy, vectorised over candidates x obstacles x time steps (a cheap bounding-circle pass first, the
separating-axis test only where circles meet).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from revisor.fault import CUT_IN_WINDOW_S
from revisor.reference_path import ReferencePath

_STANDING_MPS = 1e-6  # the rollout has stopped

__all__ = ["Backup", "GatekeeperParams", "ObstacleSets", "Verdict", "ego_rollout", "hold_wheel",
           "moving_mask", "obstacle_sets", "oncoming_mask", "verify"]


@dataclass(frozen=True)
class GatekeeperParams:
    """Tuning of the check. Ratios are scale-free (the 1:10 sandbox and full-size cars alike)."""

    hold_s: float = 0.2  # the command is held this long before the backup (the vehicles' watchdog time)
    lag_s: float = 0.1  # actuator lag of the backup's braking (``revisor.vehicle.VehicleParams``)
    dt_s: float = 0.1  # time step of the check
    # A standing ego is not safe by standing: it must not stand where traffic will run into it (in the
    # oncoming lane, across a crossing). The check goes on this long after the backup has stopped.
    standing_s: float = 2.0
    max_horizon_s: float = 10.0  # the rollout stops here even if the ego is still moving
    steer_rate_radps: float = 1.0  # the backup's wheel turns at most this fast (a full-size car's)
    brake_ratio: float = 1.0  # others may brake up to this x the ego's own braking limit
    lateral_ratio: float = 0.1  # others may drift sideways up to this x their width, each way ...
    lateral_time_s: float = 1.0  # ... reached (smoothly) after this long
    sigma_k: float = 2.0  # velocity uncertainty counted in sigmas
    sigma_cap_ratio: float = 0.5  # ... but a sideways spread of at most this x the obstacle's width
    clearance_ratio: float = 0.1  # rectangles must stay this x the ego length apart (model mismatch)
    aligned_rad: float = math.radians(30.0)  # moving along (or against) the road within this: follows it
    lane_change_ratio: float = 2.0  # ... keeping its sideways speed for up to this x its width
    follower_angle_rad: float = math.radians(40.0)  # same direction for the follower rule
    # The ego moving sideways toward a follower faster than this x its width per second is cutting in
    # front of it: the follower counts (the fault rule's 0.3 m/s for a car).
    toward_ratio: float = 0.15
    toward_heading_rad: float = math.radians(8.0)  # ... or heading toward it by more than this
    # ... and its centre more than this x the ego's width off to that side (one right behind is left
    # behind by any sideways move). 0.1 was tried (the ego half into a follower's lane, SUMO seeds 1, 6,
    # 83): it counted a tailgater 0.2-0.5 m off the ego's line as cut in front of whenever the ego drifted
    # a little, so nothing verified and the ego braked in front of it (encounters, tailgaters: 58 -> 88
    # collisions of 286); ``follower_offset_ratio`` closes that hole per candidate instead.
    toward_offset_ratio: float = 0.5
    # A follower in the ego's lane is left out outright only while its centre is within this x the ego's
    # width of the ego's line (right behind); one further off to a side is a side follower, judged per
    # candidate (module docstring). inf: every follower overlapping the ego sideways is left out outright,
    # and a straddling ego steering on into the lane of the follower it half-overlaps was verified.
    follower_offset_ratio: float = 0.25
    # A follower in the lane the ego moves over into counts even once the rollout stands (False: the
    # standing rule absolves the ego of it like of anyone else).
    cut_in_counts_standing: bool = False
    # A vehicle behind the ego heading its way responds properly (RSS): it may keep its speed for this long
    # and then brakes at least at this x the ego's own braking limit (RSS's reaction time and b_min).
    response_s: float = 0.5
    response_brake_ratio: float = 0.5
    # ... except one the ego is cutting in front of (moving over toward it): the fault rule holds the ego
    # responsible for a follower's rear-end for ``revisor.fault.CUT_IN_WINDOW_S`` after a cut-in, so such a
    # follower is given that long before it is expected to respond (it keeps its speed and acceleration).
    cut_in_response_s: float = CUT_IN_WINDOW_S
    # Driving off (module docstring): an ego that stands now may drive away from what would reach it where
    # it stands (False: only a standing rollout is absolved, and a car waiting close behind-beside freezes
    # a stopped ego for good).
    drive_off: bool = True
    # ... "away": its rollout not displaced sideways toward the obstacle by more than this x its width, ...
    drive_off_lateral_ratio: float = 0.05
    # ... and its wheel not turned toward the obstacle's side by more than this: at a crawl a lane change
    # barely moves the ego sideways within the conflict's time, but it is still a cut-in in front of the
    # car behind in that lane (SUMO seeds 37, 76: absolved, then rear-ended at fault). Lane keeping on a
    # road's curve needs ~L/R (0.02 rad for a car on R = 150 m), well inside it.
    drive_off_steer_rad: float = math.radians(3.0)
    # Side followers (module docstring): a vehicle wholly behind the ego in another lane, heading its way,
    # is absolved for a candidate whose rollout has not moved over toward it (by more than
    # ``drive_off_lateral_ratio`` x the ego's width, its wheel not turned toward it by more than
    # ``drive_off_steer_rad``). False: such a vehicle always counts, and in dense traffic its cut-in
    # spread made even full braking in lane unverifiable (SUMO: 60 % of the "no command verified" steps).
    side_followers_absolved: bool = True
    # True: standing (and driving off) absolves nothing off to a side (centre beyond
    # ``toward_offset_ratio`` x the ego's width) that the rollout moved over toward or turned its wheel
    # toward (the side-follower test), against the crawl into the next lane one small verified step at a
    # time, each ending where "standing here would be hit too" (SUMO seeds 45, 91: at fault at a crawl
    # within 2 s of the lane change). Measured over the 100 SUMO seeds it traded those two at-fault runs
    # for two others (42, 83) and cost liveness: accident runs 29 -> 32, at the goal 97 -> 92 (of 98
    # compared), mean standstill 0.33 -> 1.46 s. Off.
    standing_toward_counts: bool = False
    # Standing absolves an overlap only where the standing ego is no deeper in the obstacle's set than it
    # is now (:func:`separation_m`, the rectangles' signed separation, worse by at most
    # ``standing_deeper_ratio`` x the ego's width): a rollout that creeps on within the step toward a set
    # it already nearly touches (inside the clearance) before it stands has moved *into* the conflict,
    # and "standing where it is now would overlap too" must not absolve that. Without it an ego at a
    # crawl turned its wheel into a truck passing alongside one verified step at a time (SUMO seed 91:
    # each rollout stood within 0.2 m of where it started, each overlap absolved, the ego hit the truck's
    # side). False: any standing overlap that staying would share is absolved, however much deeper.
    standing_no_deeper: bool = True
    standing_deeper_ratio: float = 0.005
    # The hold starts from the ego's actual acceleration (the request's ``ego.accel_mps2``, if given) and
    # reaches the candidate's through the actuator lag ``lag_s``, as the wheel turns from its actual angle
    # (:func:`hold_accel`). False (or not reported): the candidate's acceleration from the first instant,
    # which for a cruising ego told to brake is ``speed x lag`` of stopping distance it does not have
    # (encounters crossing #32: 17.9 m/s, braking "verified" with a 0.45 m margin one step after the
    # decision, then a contact at 1.8 m/s).
    accel_from_actual: bool = True

class Backup(NamedTuple):
    """The ego's rollouts of C candidates over K + 1 time steps (arrays (C, K + 1))."""

    t_s: np.ndarray  # (K + 1,)
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    speed_mps: np.ndarray
    # sideways displacement from the start: of the Frenet offset on a road, else in the ego's start frame
    lateral_m: np.ndarray | None = None
    # heading relative to the road (Frenet mu) on a road, else relative to the start heading
    heading_rel_rad: np.ndarray | None = None


class ObstacleSets(NamedTuple):
    """Each obstacle's motion set as one rectangle per time step (arrays (N, K + 1))."""

    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    half_length_m: np.ndarray
    half_width_m: np.ndarray
    considered: np.ndarray  # (N,) bool: not a follower in the ego's lane, not overlapping at t = 0
    cut_in: np.ndarray  # (N,) bool: behind, in the lane the ego moves over into (counted even standing)
    oncoming: np.ndarray  # (N,) bool: oncoming traffic (:func:`oncoming_mask`; never absolved while standing)
    side_follower: np.ndarray | None = None  # (N,) bool: wholly behind in another lane, heading its way
    side_sign: np.ndarray | None = None  # (N,) +1 left of the ego, -1 right (responsibility_lateral_m, now)
    off_line: np.ndarray | None = None  # (N,) bool: centre beyond toward_offset_ratio x the ego's width


class Verdict(NamedTuple):
    verified: np.ndarray  # (C,) bool
    first_conflict_s: np.ndarray  # (C,) time of the first overlap (inf if none)
    obstacle: np.ndarray  # (C,) index of the obstacle of the first overlap (-1 if none)


def moving_mask(obs: np.ndarray, prm: GatekeeperParams) -> np.ndarray:
    """Which obstacles move, for the direction of their motion sets, the road they follow and the
    oncoming test: a speed beyond 1e-3 m/s *and* beyond ``sigma_k`` of its velocity sigma (the tracker's
    ``v_sigma_mps``, column 9 of ``obs`` when given), as the acceleration counts only where it stands out
    of its noise. A standing car seen by a noisy camera has a velocity estimate of the noise's size in a
    random direction (~0.3 m/s per axis at 5 cm): read as its direction of travel, that pointed its set
    backwards, toward the ego braking behind it, and sideways into the next lane; and an ego braking in
    lane to stop short of it was not verified (encounters oncoming_escape with a noisy detector: the ego
    escaped sideways off the road instead). Not moving, its set extends along its box's heading from
    where it stands, by its speed plus ``sigma_k`` sigmas (a pull-out forward; a slow reverse within the
    noise is not covered)."""
    speed = np.hypot(obs[:, 5], obs[:, 6])
    v_sig = obs[:, 9] if obs.shape[1] >= 10 else 0.0
    return speed > np.maximum(1e-3, prm.sigma_k * v_sig)


def oncoming_mask(ego_yaw_rad: float, x_m: np.ndarray, y_m: np.ndarray, heading_rad: np.ndarray,
                  moving: np.ndarray, prm: GatekeeperParams, road: ReferencePath | None = None) -> np.ndarray:
    """Which obstacles are oncoming traffic: moving against the ego's heading (beyond
    ``follower_angle_rad`` of head-on) or, on a road, heading more than 90 deg away from the ego and along
    the road against its direction where they are (within ``aligned_rad``). The road's test matters on
    curves: 100 m ahead on a 200 m radius the oncoming lane's traffic heads 150 deg away from the ego, no
    longer "against" it by the first test. (The 90 deg pre-test keeps the projections to the few
    candidates: same-direction traffic never needs one.)"""
    cos_rel = np.cos(heading_rad - ego_yaw_rad)
    onc = moving & (cos_rel <= -math.cos(prm.follower_angle_rad))
    if road is not None:
        for i in np.flatnonzero(moving & ~onc & (cos_rel <= 0.0)).tolist():
            pr = road.project(float(x_m[i]), float(y_m[i]))
            if not road.closed and not 0.0 <= pr.s_m <= road.length_m:
                continue
            onc[i] = abs(math.remainder(float(heading_rad[i]) - pr.heading_rad, math.tau)) >= \
                math.pi - prm.aligned_rad
    return onc


def horizon_steps(speed_mps: float, accel_min_mps2: float, prm: GatekeeperParams,
                  ego: np.ndarray | None = None, obs: np.ndarray | None = None,
                  road: ReferencePath | None = None) -> int:
    """Steps until the backup has certainly stopped, plus ``standing_s``, and, with oncoming traffic
    (``ego``, ``obs`` given; :func:`oncoming_mask`), until ``standing_s`` after the farthest oncoming
    obstacle could have reached the ego (capped at ``max_horizon_s``): a stop in its lane must be seen as
    the conflict it is, however far off the car still is.

    Why ``standing_s`` *after* the arrival: the arrival is a straight line at the obstacle's speed, but
    its motion set keeps widening after its front has passed (the velocity sigma, the sideways drift), so
    a stop half in its lane can first overlap the set a second or two later. A horizon that ended at the
    arrival moved *earlier* in absolute time as the ego slowed (encounters oncoming_escape #77: 6.35 s
    at t = 0.75 s, 6.15 s at 1.15 s) and let through, step by step, a sideways move whose conflict lay
    0.1-2 s beyond it; at 1.2 s the conflict entered the horizon and nothing verified, with the ego
    standing 0.7 m into the oncoming lane. With the margin the horizon's end holds still in absolute
    time while the oncoming car keeps its speed, and the check's verdicts hold from one step to the next
    (the gatekeeper's recursion)."""
    stop_s = prm.hold_s + 2.0 * prm.lag_s + max(speed_mps, 0.0) / max(-accel_min_mps2, 1e-3)
    stand_s = prm.standing_s
    if ego is not None and obs is not None and obs.shape[0]:
        speed = np.hypot(obs[:, 5], obs[:, 6])
        heading = np.arctan2(obs[:, 6], obs[:, 5])
        onc = oncoming_mask(float(ego[2]), obs[:, 0], obs[:, 1], heading, moving_mask(obs, prm), prm, road)
        if onc.any():
            dist = np.hypot(obs[onc, 0] - float(ego[0]), obs[onc, 1] - float(ego[1]))
            v_hi = speed[onc] + (prm.sigma_k * obs[onc, 9] if obs.shape[1] >= 11 else 0.0)
            arrive_s = float(np.max(dist / np.maximum(v_hi, 1e-3)))
            stand_s += max(arrive_s - stop_s, 0.0)
    return max(1, math.ceil(min(stop_s + stand_s, prm.max_horizon_s) / prm.dt_s))


def _arc(x0, y0, yaw0, v0, a, kappa, t):
    """Exact pose after ``t`` on a constant-curvature arc, speed ``max(v0 + a t, 0)`` (broadcasting)."""
    t_move = np.where(a < 0.0, np.minimum(t, v0 / np.maximum(-a, 1e-9)), t)
    sigma = v0 * t_move + 0.5 * a * t_move * t_move  # arc length
    sigma = np.maximum(sigma, 0.0)
    dyaw = kappa * sigma
    small = np.abs(dyaw) < 1e-6
    safe_k = np.where(small, 1.0, kappa)
    sx = np.where(small, sigma * np.cos(yaw0 + 0.5 * dyaw), (np.sin(yaw0 + dyaw) - np.sin(yaw0)) / safe_k)
    sy = np.where(small, sigma * np.sin(yaw0 + 0.5 * dyaw), (np.cos(yaw0) - np.cos(yaw0 + dyaw)) / safe_k)
    return x0 + sx, y0 + sy, yaw0 + dyaw, np.maximum(v0 + a * t, 0.0)


def ego_rollout(ego: np.ndarray, accel_mps2: np.ndarray, tan_steer: np.ndarray, accel_min_mps2: float,
                road: ReferencePath | None, prm: GatekeeperParams, steps: int,
                steer_max_rad: float = 0.5, return_d_m: float = math.nan) -> Backup:
    """Hold each candidate ``(a, tan delta)`` for ``hold_s``, then the backup (module docstring).

    ``ego``: ``EGO_FIELDS`` (x, y, yaw, v, length, width, wheelbase); candidates are arrays (C,);
    ``return_d_m``: the road offset the backup's wheel steers to (``revision_worker.core.backup_return_d_m``:
    the centre of the lane a straddling ego's centre is in), NaN: it keeps the offset it has. This is the
    reference implementation (a loop over time steps); ``gatekeeper_kernel.check`` is the same, compiled.
    """
    x0, y0, yaw0, v0, _, _, wheelbase = (float(v) for v in ego[:7])
    accel_now = float(ego[8]) if len(ego) > 8 and prm.accel_from_actual else math.nan
    a_mean, a_end = hold_accel(accel_now, accel_mps2, prm.lag_s, prm.hold_s)
    a = a_mean[:, None]  # the hold's (mean) acceleration
    steer_now = float(ego[7]) if len(ego) > 7 else math.nan
    tan_hold, delta_end = hold_wheel(steer_now, np.arctan(np.asarray(tan_steer, dtype=np.float64)),
                                     prm.steer_rate_radps, prm.hold_s)
    kappa = tan_hold[:, None] / wheelbase
    t = np.arange(steps + 1) * prm.dt_s
    hold = prm.hold_s
    th = np.minimum(t, hold)[None, :]
    x, y, yaw, _ = _arc(x0, y0, yaw0, v0, a, kappa, th)
    x1, y1, yaw1, v1 = _arc(x0, y0, yaw0, v0, a, kappa, np.array([[hold]]))
    # Backup after the hold: speed from the lagged deceleration.
    tb = np.maximum(t - hold, 0.0)[None, :]
    lag = max(prm.lag_s, 1e-6)
    integral_a = accel_min_mps2 * tb + (a_end[:, None] - accel_min_mps2) * lag * (1.0 - np.exp(-tb / lag))
    v = np.maximum(v1 + integral_a, 0.0)
    # Once stopped it stays stopped (the lagged acceleration may be positive at first).
    stopped = np.maximum.accumulate(v <= 0.0, axis=1)
    v = np.where(stopped, 0.0, v)
    after = (t > hold)[None, :]
    # The wheel turns from the candidate's angle toward the backup's at the steering rate: the heading
    # keeps turning meanwhile (at low speed a heading error takes long to remove).
    delta = delta_end
    rate = prm.steer_rate_radps * prm.dt_s
    xb, yb, yawb = np.array(x), np.array(y), np.array(yaw)
    lat = np.zeros(xb.shape)
    rel = yawb - yaw0
    if road is not None:
        s_f, d_f, mu = _frenet_many(road, x1[:, 0], y1[:, 0], yaw1[:, 0])
        ell = float(ego[4])
        d_start = road.project(x0, y0).d_m
        for k in np.flatnonzero(t <= hold).tolist():
            _, lat[:, k], rel[:, k] = _frenet_many(road, xb[:, k], yb[:, k], yawb[:, k])
            lat[:, k] -= d_start
    else:
        px, py, pyaw = x1[:, 0].copy(), y1[:, 0].copy(), yaw1[:, 0].copy()
    for k in range(steps + 1):
        if t[k] <= hold:
            continue
        vm = 0.5 * (v[:, k] + v[:, k - 1])
        if road is not None:
            kap = lookahead_curvature(road, s_f, ell)
            metric = np.maximum(1.0 - d_f * kap, 0.1)
            target = np.arctan(wheelbase * kap / metric) - mu
            if not math.isnan(return_d_m):  # the Stanley term of road.lane_keeping_steer_rad
                target = target - np.arctan2(d_f - return_d_m, vm + 0.5)
            target = np.clip(target, -steer_max_rad, steer_max_rad)
            delta = delta + np.clip(target - delta, -rate, rate)
            mu = mu + (vm * np.tan(delta) / wheelbase - kap * vm * np.cos(mu) / metric) * prm.dt_s
            s_f = s_f + vm * np.cos(mu) / metric * prm.dt_s
            d_f = d_f + vm * np.sin(mu) * prm.dt_s
            xk, yk, thk = road.poses_at(s_f, d_f)
            xb[:, k], yb[:, k], yawb[:, k] = xk, yk, thk + mu
            lat[:, k] = d_f - d_start
            rel[:, k] = mu
        else:
            delta = delta + np.clip(0.0 - delta, -rate, rate)
            pyaw = pyaw + vm * np.tan(delta) / wheelbase * prm.dt_s
            px = px + vm * np.cos(pyaw) * prm.dt_s
            py = py + vm * np.sin(pyaw) * prm.dt_s
            xb[:, k], yb[:, k], yawb[:, k] = px, py, pyaw
    speed = np.where(after, v, np.maximum(v0 + a * th, 0.0))
    if road is None:
        lat = -(xb - x0) * math.sin(yaw0) + (yb - y0) * math.cos(yaw0)
    return Backup(t, xb, yb, yawb, speed, lat, rel)


def hold_accel(accel_now_mps2: float, accel_cand_mps2: np.ndarray, lag_s: float, hold_s: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """The acceleration during the hold: from the actual ``accel_now_mps2`` toward each candidate's through
    the first-order actuator lag ``lag_s`` (``revisor.vehicle.VehicleParams.actuator_tau_s``). Returns
    ``(its mean over the hold, its value at the end)``; the hold is then driven at that mean (the same
    speed at its end as the lagged profile), and the backup's braking builds up from the end value.
    ``accel_now_mps2`` NaN (not in the request): the candidate's acceleration from the first instant."""
    cand = np.asarray(accel_cand_mps2, dtype=np.float64)
    if math.isnan(accel_now_mps2):
        return cand, cand
    lag = max(lag_s, 1e-6)
    decay = math.exp(-hold_s / lag)
    gap = accel_now_mps2 - cand
    return cand + gap * lag * (1.0 - decay) / max(hold_s, 1e-9), cand + gap * decay


def hold_wheel(steer_now_rad: float, steer_cand_rad: np.ndarray, rate_radps: float, hold_s: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """The wheel during the hold: from the actual angle ``steer_now_rad`` toward each candidate's at the
    steering rate (the vehicle's actuator cannot jump). Returns ``(tan of the mean angle over the hold,
    the angle at its end)``; the hold is then driven as one arc of that mean curvature. ``steer_now_rad``
    NaN (not in the request): the wheel is taken to be at the candidate's angle already.

    Why: a candidate's 0.4 rad at 22 m/s taken as reached at once is a 3 rad/s yaw rate and a 10 m
    sideways dodge within a second, which the gatekeeper then "verified" against a crossing cyclist; the
    real wheel had turned 0.2 rad by the end of the hold and the next cycle braked straight again.
    """
    cand = np.asarray(steer_cand_rad, dtype=np.float64)
    if math.isnan(steer_now_rad):
        return np.tan(cand), cand
    gap = cand - steer_now_rad
    t_r = np.minimum(np.abs(gap) / max(rate_radps, 1e-9), hold_s)
    end = steer_now_rad + np.copysign(rate_radps * t_r, gap)
    mean = (0.5 * (steer_now_rad + end) * t_r + end * (hold_s - t_r)) / max(hold_s, 1e-9)
    return np.tan(mean), end


def lookahead_curvature(road: ReferencePath, s: np.ndarray | float, ell_m: float) -> np.ndarray:
    """The curvature a car must steer to follow the path over its next ``ell_m`` (its own length): the
    heading change from ``s`` to ``s + ell_m`` over ``ell_m``. A polyline's vertex curvature is turn over
    segment length, which a kink between two short segments (a lane's first metre at a merge) makes
    huge; over a car length it is what the car meets. Beyond the path's ends the heading is held."""
    s = np.asarray(s, dtype=np.float64)
    d = road.poses_at(s + ell_m)[2] - road.poses_at(s)[2]
    return (d - 2.0 * math.pi * np.floor(d / (2.0 * math.pi) + 0.5)) / ell_m


def _frenet_many(road: ReferencePath, x: np.ndarray, y: np.ndarray, yaw: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    out = [road.project(float(xi), float(yi)) for xi, yi in zip(x.tolist(), y.tolist(), strict=True)]
    s = np.array([p.s_m for p in out])
    d = np.array([p.d_m for p in out])
    mu = np.array([math.remainder(float(yw) - p.heading_rad, math.tau) for yw, p in zip(yaw.tolist(), out,
                                                                                          strict=True)])
    return s, d, mu


def moving_toward(d_lat: np.ndarray, ego_width_m: float, ego_lateral_mps: float, ego_heading_error_rad: float,
                  prm: GatekeeperParams) -> np.ndarray:
    """The ego is moving over toward an obstacle off to its side: sideways faster than ``toward_ratio`` x
    its width per second, or heading toward it by more than ``toward_heading_rad`` relative to the road (a
    lane change in progress, also while it stands)."""
    side = np.sign(d_lat)
    # Only a vehicle off to one side (centre beyond ``toward_offset_ratio`` x the ego's width) can be moved
    # toward: from one right behind, any sideways move leaves its path.
    return (((ego_lateral_mps * side > prm.toward_ratio * ego_width_m)
             | (math.sin(ego_heading_error_rad) * side > math.sin(prm.toward_heading_rad)))
            & (np.abs(d_lat) > prm.toward_offset_ratio * ego_width_m))


def followers_behind(d_lon: np.ndarray, d_lat: np.ndarray, same_dir: np.ndarray, ego_length_m: float,
                     ego_width_m: float, width_m: np.ndarray, ego_lateral_mps: float,
                     prm: GatekeeperParams, ego_heading_error_rad: float = 0.0,
                     length_m: np.ndarray | None = None) -> np.ndarray:
    """The obstacles the ego is not responsible for (the responsibility rule of the module docstring):
    heading its way, wholly behind it (its front behind the ego's rear: a long truck whose centre is behind
    but whose front is alongside is passing the ego, not following it), overlapping it sideways, and the
    ego not moving over toward them (:func:`moving_toward`: a cut-in in progress makes them count).
    ``length_m``: the obstacles' lengths (``None``: judged by their centres)."""
    toward = moving_toward(d_lat, ego_width_m, ego_lateral_mps, ego_heading_error_rad, prm)
    front = d_lon if length_m is None else d_lon + 0.5 * length_m
    return (same_dir & (front < -0.5 * ego_length_m) & (np.abs(d_lat) < 0.5 * (ego_width_m + width_m))
            & ~toward)


class RoadRows(NamedTuple):
    """The moving obstacles that move along the road (or against it) within ``aligned_rad``, inside the
    road window: their rows and Frenet coordinates (:func:`along_road`)."""
    rows: list[int]
    s_m: np.ndarray
    d_m: np.ndarray
    dpsi: np.ndarray  # their heading relative to the road's there
    heading_rad: np.ndarray  # the road's heading there


def along_road(obs: np.ndarray, heading: np.ndarray, moving: np.ndarray, road: ReferencePath,
                prm: GatekeeperParams) -> RoadRows:
    """The obstacles of ``obs`` (moving ones only, ``heading`` their direction of travel) that follow
    ``road``: the sets along the road and the responsibility rule's offsets across it."""
    rows, s0, d0, dpsi_, road_h = [], [], [], [], []
    for i in np.flatnonzero(moving).tolist():
        pr = road.project(float(obs[i, 0]), float(obs[i, 1]))
        dpsi = math.remainder(float(heading[i]) - pr.heading_rad, math.tau)
        if prm.aligned_rad < abs(dpsi) < math.pi - prm.aligned_rad:
            continue  # crossing the road: a straight line
        if not road.closed and not 0.0 <= pr.s_m <= road.length_m:
            continue  # beyond the window's ends its Frenet frame is extrapolated, not the road
        rows.append(i)
        s0.append(pr.s_m)
        d0.append(pr.d_m)
        dpsi_.append(dpsi)
        road_h.append(pr.heading_rad)
    return RoadRows(rows, np.array(s0), np.array(d0), np.array(dpsi_), np.array(road_h))


def same_lane_mask(ego: np.ndarray, road: ReferencePath | None, road_rows: RoadRows | None,
                   lane_lines_m: tuple[float, ...], n: int, prm: GatekeeperParams,
                   ego_heading_error_rad: float) -> np.ndarray:
    """(N,) the obstacle moves along the road in the lane that holds the ego's centre, by the road's lane
    lines (both read across the road, as :func:`responsibility_lateral_m`; all False without lane lines).

    Why: the responsibility rule took "in the ego's lane" for "within ``follower_offset_ratio`` x its
    width of the ego's line", so a car following in the ego's own lane while the ego stood 1.1 m off the
    lane's centre (a lane change stopped half done) was a *side* follower, and the way back to the lane's
    centre a move toward it, as if cutting in front of it: not verified (SUMO seed 99). The fault rule
    sees no lane change there; neither does the gatekeeper now."""
    out = np.zeros(n, dtype=bool)
    if not lane_lines_m or road is None or road_rows is None or not road_rows.rows \
            or abs(ego_heading_error_rad) > prm.aligned_rad:
        return out
    pe = road.project(float(ego[0]), float(ego[1]))
    if not road.closed and not 0.0 <= pe.s_m <= road.length_m:
        return out
    lines = np.asarray(lane_lines_m, dtype=np.float64)
    lane_ego = int(np.count_nonzero(lines < pe.d_m))
    lane_obs = (lines[None, :] < road_rows.d_m[:, None]).sum(axis=1)
    out[np.array(road_rows.rows)] = lane_obs == lane_ego
    return out


def responsibility_lateral_m(ego: np.ndarray, obs: np.ndarray, road: ReferencePath | None,
                             road_rows: RoadRows | None, prm: GatekeeperParams,
                             ego_heading_error_rad: float) -> np.ndarray:
    """(N,) each obstacle's sideways offset from the ego (+ left) as the responsibility rule reads it (right
    behind, off to a side, which side): across the road (the Frenet ``d`` of the obstacle minus the ego's)
    for an obstacle moving along the road while the ego follows it too (within ``aligned_rad``), else across
    the ego's own heading. The ego's body frame misreads a follower in the same lane once the ego is turned:
    0.05 rad of yaw puts a car 20 m behind 1 m to the side, and on a curve the bend does the same, while
    the rollouts' sideways moves are measured across the road (encounters crossing #1253: braking in lane
    refused for the follower right behind, read as off to the side the rollout moved toward)."""
    ex, ey, eyaw = float(ego[0]), float(ego[1]), float(ego[2])
    c, s = math.cos(eyaw), math.sin(eyaw)
    d_lat = c * (obs[:, 1] - ey) - s * (obs[:, 0] - ex)
    if road is None or road_rows is None or not road_rows.rows \
            or abs(ego_heading_error_rad) > prm.aligned_rad:
        return d_lat
    pe = road.project(ex, ey)
    if not road.closed and not 0.0 <= pe.s_m <= road.length_m:
        return d_lat
    d_lat = d_lat.copy()
    d_lat[np.array(road_rows.rows)] = road_rows.d_m - pe.d_m
    return d_lat


def obstacle_sets(ego: np.ndarray, obs: np.ndarray, accel_min_mps2: float, road: ReferencePath | None,
                  prm: GatekeeperParams, steps: int, ego_lateral_mps: float = 0.0,
                  ego_heading_error_rad: float = 0.0, lane_lines_m: tuple[float, ...] = ()) -> ObstacleSets:
    """Each obstacle's motion set over the horizon (module docstring). ``obs``: (N, 7) or (N, 11)
    (``revisor.geometry.TRACKED_OBSTACLE_COLUMNS``: with acceleration and sigmas); ``lane_lines_m``: the
    road's lane lines (increasing; empty: unknown), for the responsibility rule's same lane."""
    n = obs.shape[0]
    t = np.arange(steps + 1) * prm.dt_s
    x, y, length, width, yaw, vx, vy = (obs[:, k] for k in range(7))
    if obs.shape[1] >= 11:
        ax, ay, v_sig = obs[:, 7], obs[:, 8], obs[:, 9]
        # The tracker's acceleration counts only where it stands out of its noise (sigma_k sigmas).
        sig = np.hypot(ax, ay) > prm.sigma_k * obs[:, 10]
        ax, ay = np.where(sig, ax, 0.0), np.where(sig, ay, 0.0)
    else:
        ax = ay = v_sig = np.zeros(n)
    speed = np.hypot(vx, vy)
    moving = moving_mask(obs, prm)
    heading = np.where(moving, np.arctan2(vy, vx), yaw)
    ch, sh = np.cos(heading), np.sin(heading)
    a_along = ax * ch + ay * sh
    brake = np.maximum(prm.brake_ratio * -accel_min_mps2, -a_along)  # [m/s^2] > 0
    # Slow bound: from speed - k sigma, braking until it stands.
    v_lo = np.maximum(speed - prm.sigma_k * v_sig, 0.0)[:, None]
    tt = t[None, :]
    t_stop = v_lo / np.maximum(brake[:, None], 1e-6)
    tm = np.minimum(tt, t_stop)
    s_lo = v_lo * tm - 0.5 * brake[:, None] * tm * tm
    # Fast bound: speed + k sigma with its acceleration if positive; a vehicle behind the ego heading its
    # way responds properly (RSS): after ``response_s`` it brakes at ``response_brake_ratio`` x the ego's
    # limit, until it stands.
    ex, ey, eyaw, _, elen, ewid = (float(v) for v in ego[:6])
    c, s = math.cos(eyaw), math.sin(eyaw)
    d_lon = c * (x - ex) + s * (y - ey)
    road_rows = along_road(obs, heading, moving, road, prm) if road is not None and n else None
    d_lat = responsibility_lateral_m(ego, obs, road, road_rows, prm, ego_heading_error_rad)
    same_dir = np.cos(heading - eyaw) >= math.cos(prm.follower_angle_rad)
    behind = same_dir & (d_lon < 0.0)
    same_lane = same_lane_mask(ego, road, road_rows, lane_lines_m, n, prm, ego_heading_error_rad)
    toward = moving_toward(d_lat, ewid, ego_lateral_mps, ego_heading_error_rad, prm) & ~same_lane
    resp_s = np.where(behind & toward, prm.cut_in_response_s, prm.response_s)[:, None]
    v_hi = (speed + prm.sigma_k * v_sig)[:, None]
    a_hi = np.maximum(a_along, 0.0)[:, None]
    t_r = np.minimum(tt, resp_s)
    s_hi = v_hi * t_r + 0.5 * a_hi * t_r * t_r
    v_r = v_hi + a_hi * resp_s
    b_r = prm.response_brake_ratio * -accel_min_mps2
    tb = np.minimum(np.maximum(tt - resp_s, 0.0), v_r / max(b_r, 1e-6))
    s_resp = s_hi + v_r * tb - 0.5 * b_r * tb * tb
    s_free = v_hi * tt + 0.5 * a_hi * tt * tt
    s_hi = np.where(behind[:, None], np.maximum(s_resp, s_lo), s_free)
    s_mid = 0.5 * (s_lo + s_hi)
    ramp = np.minimum(tt / max(prm.lateral_time_s, 1e-6), 1.0)
    ramp = ramp * ramp * (3.0 - 2.0 * ramp)  # smoothstep: no lateral jump at t = 0
    lat = (prm.lateral_ratio * width[:, None]
           + np.minimum(prm.sigma_k * v_sig[:, None] * prm.lateral_time_s,
                        prm.sigma_cap_ratio * width[:, None])) * ramp
    # Rectangle axes: the box's own heading, flipped to the direction of travel where it moves.
    rel = np.abs(np.remainder(yaw - heading + math.pi, math.tau) - math.pi)
    box_yaw = np.where(rel > 0.5 * math.pi, yaw + math.pi, yaw)
    # Longitudinal spread is along the direction of travel; for a box moving sideways (rel ~ 90 deg)
    # the rectangle is turned to that direction with its extents swapped.
    sideways = (rel > 0.25 * math.pi) & (rel < 0.75 * math.pi) & moving
    l_along = np.where(sideways, width, length)
    w_across = np.where(sideways, length, width)
    half_l = 0.5 * l_along[:, None] + 0.5 * (s_hi - s_lo)
    half_w = 0.5 * w_across[:, None] + lat
    px = x[:, None] + s_mid * ch[:, None]
    py = y[:, None] + s_mid * sh[:, None]
    pyaw = np.broadcast_to(np.where(sideways, heading, box_yaw)[:, None], px.shape).copy()
    rows: list[int] = []
    if road is not None and road_rows is not None and road_rows.rows:  # (road_rows implies a road)
        # Along the road (module docstring), all such obstacles in one vectorised pass.
        rows = road_rows.rows
        r = np.array(rows)
        cos_psi = np.cos(road_rows.dpsi)  # < 0: oncoming
        v_d = speed[r] * np.sin(road_rows.dpsi)
        # Its sideways speed relative to the road persists (a cut-in in progress), up to a lane change
        # of ``lane_change_ratio`` x its width.
        cap = (prm.lane_change_ratio * width[r])[:, None]
        d_t = road_rows.d_m[:, None] + np.minimum(np.maximum(v_d[:, None] * tt, -cap), cap)
        rx, ry, th = road.poses_at(road_rows.s_m[:, None] + cos_psi[:, None] * s_mid[r], d_t)
        px[r], py[r] = rx, ry
        # the box keeps its yaw relative to the road
        pyaw[r] = th + (box_yaw[r] - road_rows.heading_rad)[:, None]
    # Responsibility: followers in the ego's lane (module docstring).
    follower = followers_behind(d_lon, d_lat, same_dir, elen, ewid, width, ego_lateral_mps, prm,
                                ego_heading_error_rad, length) & ~same_lane
    follower &= np.abs(d_lat) <= prm.follower_offset_ratio * ewid
    # One following in the ego's own lane (by the lane lines) is a follower however far off the ego's line,
    # and a move toward it within the lane no cut-in (same_lane_mask).
    follower |= same_dir & (d_lon + 0.5 * length < -0.5 * elen) & same_lane
    considered = ~follower
    # Vehicles behind in the lane the ego is moving over into: standing does not absolve it of them.
    cut_in = behind & toward
    oncoming = moving & (np.cos(heading - eyaw) <= -math.cos(prm.follower_angle_rad))
    if rows:  # along the road against its direction (oncoming_mask)
        oncoming[np.array(rows)] |= cos_psi < 0.0
    # Side followers: wholly behind, heading the ego's way, in another lane, the ego not moving over toward
    # them now; absolved per candidate in :func:`verify`.
    side = same_dir & (d_lon + 0.5 * length < -0.5 * elen) & ~follower & ~toward
    return ObstacleSets(px, py, pyaw, half_l, half_w, considered, cut_in, oncoming, side,
                        np.where(d_lat >= 0.0, 1.0, -1.0), np.abs(d_lat) > prm.toward_offset_ratio * ewid)


def _driving_away(ego: np.ndarray, rollout: Backup, tan_steer: np.ndarray, ox0: np.ndarray, oy0: np.ndarray,
                  prm: GatekeeperParams) -> np.ndarray:
    """(C, N', K + 1): the rollout drives away from obstacles now behind the ego's centre (forward of where
    it stands, neither displaced sideways nor its wheel turned toward them): the drive-off rule of the
    module docstring. ``tan_steer``: (C,) the candidates' wheels."""
    x0, y0, yaw0 = float(ego[0]), float(ego[1]), float(ego[2])
    ce, se = math.cos(yaw0), math.sin(yaw0)
    lon_o = (ox0 - x0) * ce + (oy0 - y0) * se  # (N',)
    lat_o = -(ox0 - x0) * se + (oy0 - y0) * ce
    lon_e = (rollout.x_m - x0) * ce + (rollout.y_m - y0) * se  # (C, K + 1)
    lat_e = -(rollout.x_m - x0) * se + (rollout.y_m - y0) * ce
    tol = prm.drive_off_lateral_ratio * float(ego[5])
    side = np.sign(lat_o)[None, :, None]
    wheel = np.arctan(np.asarray(tan_steer, dtype=np.float64))[:, None, None]
    away = ((lon_e >= 0.0)[:, None, :] & (lat_e[:, None, :] * side <= tol)
            & (wheel * side <= prm.drive_off_steer_rad))
    return away & (lon_o < 0.0)[None, :, None]


def body_reach_m(lateral_m: np.ndarray | float, heading_rel_rad: np.ndarray | float, side: np.ndarray | float,
                 heading_rel0_rad: np.ndarray | float, length_m: float, width_m: float) -> np.ndarray | float:
    """How much farther toward ``side`` (+1 left) the ego's body reaches than at the start: its centre's
    sideways displacement ``lateral_m`` plus the change of its outermost corner's reach as its heading
    relative to the road goes from ``heading_rel0_rad`` to ``heading_rel_rad`` (turning away swings the
    rear toward that side)."""
    def corner(mu):
        return 0.5 * length_m * np.abs(np.sin(mu)) + 0.5 * width_m * np.cos(mu)
    return lateral_m * side + corner(heading_rel_rad) - corner(heading_rel0_rad)


def _toward_side(ego: np.ndarray, rollout: Backup, tan_steer: np.ndarray, side: np.ndarray,
                 prm: GatekeeperParams) -> np.ndarray:
    """(C, N', K + 1): by step k the rollout's body reaches toward the side ``side`` (N',) (+1 left) more
    than ``drive_off_lateral_ratio`` x its width farther than at the start (:func:`body_reach_m`), or the
    candidate's wheel is turned toward it by more than ``drive_off_steer_rad``, both as it is and beyond
    the wheel that straightens the ego along the road (minus its heading error there): the side-follower
    rule of the module docstring. Straightening is no move toward that side: an ego turned 0.23 rad to the
    right of its lane, braking with the wheel 0.23 rad to the left to follow the road again, had its
    follower behind-left counted as cut in front of, so braking in lane was refused and the ego went on
    into a pedestrian's path (encounters crossing #1253)."""
    tol = prm.drive_off_lateral_ratio * float(ego[5])
    mu0 = rollout.heading_rel_rad[:, :1][:, None, :]
    moved = body_reach_m(rollout.lateral_m[:, None, :], rollout.heading_rel_rad[:, None, :],
                         side[None, :, None], mu0, float(ego[4]), float(ego[5])) > tol
    wheel = np.arctan(np.asarray(tan_steer, dtype=np.float64))[:, None, None] * side[None, :, None]
    return moved | (np.minimum(wheel, wheel + mu0 * side[None, :, None]) > prm.drive_off_steer_rad)


def separation_m(ax_, ay_, ayaw, ahl, ahw, bx, by, byaw, bhl, bhw) -> np.ndarray:
    """Signed separation of oriented rectangles (broadcasting): the largest gap along the four
    separating axes, > 0 apart, <= 0 overlapping (then minus the least penetration depth along them)."""
    tx, ty = bx - ax_, by - ay_
    ca, sa, cb, sb = np.cos(ayaw), np.sin(ayaw), np.cos(byaw), np.sin(byaw)
    best = None
    for ux, uy in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        dist = np.abs(tx * ux + ty * uy)
        ra = ahl * np.abs(ca * ux + sa * uy) + ahw * np.abs(-sa * ux + ca * uy)
        rb = bhl * np.abs(cb * ux + sb * uy) + bhw * np.abs(-sb * ux + cb * uy)
        gap = dist - ra - rb
        best = gap if best is None else np.maximum(best, gap)
    return best


def _overlap(ax_, ay_, ayaw, ahl, ahw, bx, by, byaw, bhl, bhw) -> np.ndarray:
    """Separating-axis test of oriented rectangles (broadcasting); True where they overlap."""
    tx, ty = bx - ax_, by - ay_
    ca, sa, cb, sb = np.cos(ayaw), np.sin(ayaw), np.cos(byaw), np.sin(byaw)
    sep = np.zeros(np.broadcast(tx, ca, cb).shape, dtype=bool)
    for ux, uy in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        dist = np.abs(tx * ux + ty * uy)
        ra = ahl * np.abs(ca * ux + sa * uy) + ahw * np.abs(-sa * ux + ca * uy)
        rb = bhl * np.abs(cb * ux + sb * uy) + bhw * np.abs(-sb * ux + cb * uy)
        sep |= dist > ra + rb
    return ~sep


def verify(ego: np.ndarray, rollout: Backup, sets: ObstacleSets, prm: GatekeeperParams,
           accel_min_mps2: float | None = None, tan_steer: np.ndarray | None = None) -> Verdict:
    """Which candidates' rollouts stay clear of every considered obstacle's motion set.
    For the drive-off rule: ``accel_min_mps2``, the ego's braking limit (does it stand now, can it stop
    within one step?), and ``tan_steer``, the candidates' wheels; either ``None``: that rule is off. The
    side-follower rule needs ``tan_steer`` (``None``: off)."""
    c = rollout.x_m.shape[0]
    if sets.x_m.shape[0] == 0:
        return Verdict(np.ones(c, dtype=bool), np.full(c, np.inf), np.full(c, -1))
    elen, ewid = float(ego[4]), float(ego[5])
    clear = prm.clearance_ratio * elen
    ehl, ehw = 0.5 * elen + clear, 0.5 * ewid + clear
    # Already overlapping at t = 0: nothing to certify against (module docstring).
    now = _overlap(float(ego[0]), float(ego[1]), float(ego[2]), 0.5 * elen, 0.5 * ewid, sets.x_m[:, 0],
                   sets.y_m[:, 0],
                   sets.yaw_rad[:, 0], sets.half_length_m[:, 0], sets.half_width_m[:, 0])
    keep = sets.considered & ~now
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return Verdict(np.ones(c, dtype=bool), np.full(c, np.inf), np.full(c, -1))
    # Where the clearance is already eaten at t = 0 (a car stopped close beside), only contact counts:
    # else no move at all, even away from it, could be verified.
    eaten = _overlap(float(ego[0]), float(ego[1]), float(ego[2]), ehl, ehw, sets.x_m[idx, 0],
                     sets.y_m[idx, 0], sets.yaw_rad[idx, 0], sets.half_length_m[idx, 0],
                     sets.half_width_m[idx, 0])
    clear_n = np.where(eaten, 0.0, clear)[None, :, None]  # (1, N', 1)
    ox, oy = sets.x_m[idx][None], sets.y_m[idx][None]
    ohl, ohw = sets.half_length_m[idx][None], sets.half_width_m[idx][None]
    ex, ey = rollout.x_m[:, None, :], rollout.y_m[:, None, :]
    r_e = math.hypot(ehl, ehw)
    near = np.hypot(ox - ex, oy - ey) <= r_e + np.hypot(ohl, ohw)  # (C, N', K + 1)
    hit = np.zeros(near.shape, dtype=bool)
    ci, ni, ki = np.nonzero(near)
    if ci.size:
        oyaw = sets.yaw_rad[idx]
        cl = clear_n[0, ni, 0]
        hit[ci, ni, ki] = _overlap(rollout.x_m[ci, ki], rollout.y_m[ci, ki], rollout.yaw_rad[ci, ki],
                                   0.5 * elen + cl, 0.5 * ewid + cl, ox[0, ni, ki], oy[0, ni, ki],
                                   oyaw[ni, ki], ohl[0, ni, ki], ohw[0, ni, ki])
    # Standing, the ego is responsible only for conflicts its motion created: a standing rollout counts
    # an overlap only where the ego standing still where it is now would not overlap (module docstring).
    standing = rollout.speed_mps <= _STANDING_MPS  # (C, K + 1)
    drive_off = accel_min_mps2 is not None and tan_steer is not None and prm.drive_off and \
        float(ego[3]) <= -accel_min_mps2 * prm.dt_s
    # Which candidates move toward which side obstacles (the side-follower and standing rules' test), once.
    toward = None
    if (prm.side_followers_absolved or prm.standing_toward_counts) and tan_steer is not None \
            and rollout.lateral_m is not None and sets.side_sign is not None:
        toward = _toward_side(ego, rollout, tan_steer, sets.side_sign[idx], prm)
    if standing.any() or drive_off:
        stay = _overlap(float(ego[0]), float(ego[1]), float(ego[2]), ehl, ehw, ox[0], oy[0],
                        sets.yaw_rad[idx], ohl[0], ohw[0])  # (N', K + 1)
        absolved = stay[None, :, :] & ~sets.oncoming[idx][None, :, None]
        if prm.cut_in_counts_standing:
            absolved = absolved & ~sets.cut_in[idx][None, :, None]
        if prm.standing_toward_counts and toward is not None:
            absolved = absolved & ~(sets.off_line[idx][None, :, None] & toward)
        moving_away = standing[:, None, :]
        if prm.standing_no_deeper:
            # Standing no deeper in the set than now (``standing_no_deeper``): only where it matters.
            cand = hit & moving_away & absolved
            cj, nj, kj = np.nonzero(cand)
            if cj.size:
                oyaw_ = sets.yaw_rad[idx]
                sep_k = separation_m(rollout.x_m[cj, kj], rollout.y_m[cj, kj], rollout.yaw_rad[cj, kj],
                                     0.5 * elen, 0.5 * ewid, ox[0, nj, kj], oy[0, nj, kj], oyaw_[nj, kj],
                                     ohl[0, nj, kj], ohw[0, nj, kj])
                sep_0 = separation_m(float(ego[0]), float(ego[1]), float(ego[2]), 0.5 * elen, 0.5 * ewid,
                                     ox[0, nj, kj], oy[0, nj, kj], oyaw_[nj, kj], ohl[0, nj, kj],
                                     ohw[0, nj, kj])
                deeper = np.zeros(hit.shape, dtype=bool)
                deeper[cj, nj, kj] = sep_k < sep_0 - prm.standing_deeper_ratio * ewid
                moving_away = moving_away & ~deeper
        if drive_off:
            moving_away = moving_away | _driving_away(ego, rollout, tan_steer, sets.x_m[idx, 0],
                                                      sets.y_m[idx, 0], prm)
        hit &= ~(moving_away & absolved)
    if prm.side_followers_absolved and toward is not None:
        hit &= ~(sets.side_follower[idx][None, :, None] & ~toward)
    any_k = hit.any(axis=1)  # (C, K + 1)
    verified = ~any_k.any(axis=1)
    first_k = np.where(verified, -1, np.argmax(any_k, axis=1))
    first_s = np.where(verified, np.inf, rollout.t_s[np.maximum(first_k, 0)])
    obstacle = np.full(c, -1)
    for j in np.flatnonzero(~verified).tolist():
        obstacle[j] = int(idx[np.argmax(hit[j, :, first_k[j]])])
    return Verdict(verified, first_s, obstacle)
