"""``revise(request) -> response``: the control revision of eq. (whole cbf), request to response.

1. Validate the request (``ValueError`` naming the field).
2. Barrier values ``h`` (eq. (bf)) of every obstacle, for telemetry and the risk rule.
3. Only *risky* obstacles enter the QP: ``h <= risk_h_max`` (within a few ellipses of the ego), or closing
   in so fast that ``h`` would reach 0 within ``risk_time_s`` at the current ``h_dot``. Far, receding
   obstacles add rows that are slack anyway and only cost solve time.
4. Rows: eq. (d cbf) and eq. (ob fs cons) per risky obstacle (modes "obstacles" and "full"), with the
   obstacle's estimated acceleration (the hub's tracker) and class-K gains scheduled per obstacle on its
   closing speed and the ego's authority toward it (:func:`class_k_gains`); eq. (road cons) for both road
   edges (mode "full" with a road).
5. If the nominal command already satisfies every row and the actuator bounds it is returned unchanged
   (``passthrough``, no solve). Otherwise PIQP solves the QP (``revised``). **Brake before steering**
   (``params.brake_before_steer``): if the QP's answer steers away from the nominal but braking alone
   with the nominal's wheel satisfies every row (:func:`braking_only`, exact, one variable), that is the
   revision. The QP's cheapest change is often a sideways one, and the ego-frame ellipse turns an
   obstacle ahead *on a curve* (off to the inside) into a push toward the outside: into the oncoming lane
   or in front of a follower in the next lane, a lane change the nominal never asked for and the fault
   rule blames on the ego. Steering is kept for what braking cannot do (a car alongside swerving in).
6. Fail safe, never silent. If the QP is infeasible or the solver fails, the rows are relaxed in order of
   what they protect, each stage a new solve, and the answer comes back as ``fallback`` with a ``reason``
   (the raw nominal never does). Every stage's command is first made *no more aggressive* than the
   nominal or full braking along the road (:func:`_no_more_aggressive`: no more throttle than the
   nominal, no more steering toward a risky obstacle ahead than the nominal or the braking steer), and
   must pass step 7, else the next stage runs:

   a. drop the feasibility rows (eq. (ob fs cons) only helps keep the QP feasible; with linear class-K
      gains it can itself become infeasible at speed) -- keep collision and road rows;
   b. also drop the collision rows of followers the ego is not responsible for (behind it, heading its
      way, and the ego not moving over toward them): liveness, a car creeping up behind a stopped ego
      must not freeze it for good once the way ahead is clear;
   c. in lane: the wheel following the road at the current offset, the largest of a few accelerations
      from the nominal's down to full braking that step 7 verifies; an ego straddling a lane line (the
      road's ``lane_lines_m``) first tries the wheel back to the centre of the lane that holds its centre
      (:func:`lane_return_steer_rad`);
   d. collision rows hard, road rows *soft* (one slack, a linear exact penalty): a sideways escape off
      the road, taken only if step 7 verifies it;
   e. the backup: maximum braking with the wheel following the road at the current offset (straight
      without a road) -- unless no braking verifies and either some obstacle near is a track whose
      velocity is not measured yet and the nominal verifies with it standing where seen (its first frame:
      :func:`_unmeasured_standing`, one frame of the nominal instead of full braking on the tracker's
      prior), or the nominal's acceleration along the road, held through the whole horizon, passes
      (:func:`_drive_through`: passing before a crossing pedestrian arrives, where braking would arrive
      just in time to meet them).

7. **The gatekeeper** (:mod:`revision_worker.gatekeeper`, compiled in
   :mod:`revision_worker.gatekeeper_kernel`): in modes "obstacles" and "full" every command that goes
   out -- the passthrough nominal, the QP's answer, each fallback stage -- is certified by a braking
   backup over a short horizon against the predicted motion sets of every nearby obstacle (oncoming and
   rear traffic included, RSS-style bounds). A passthrough or revised command that fails goes to braking
   in lane as in (c); a sideways escape is sent only when verified. ``params.gatekeeper = false`` gives
   the paper's plain CBF-QP (for comparison).

Mode "off" returns the nominal command untouched (status ``passthrough``) with the barriers still reported.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import numpy as np

from revision_worker.barrier import (
    BarrierState,
    ObstacleTerms,
    barrier_state,
    constraint_rows,
    situation_gains,
)
from revision_worker.gatekeeper import (
    GatekeeperParams,
    ObstacleSets,
    Verdict,
    along_road,
    ego_rollout,
    followers_behind,
    horizon_steps,
    lookahead_curvature,
    moving_mask,
    obstacle_sets,
    responsibility_lateral_m,
    verify,
)
from revision_worker.qp import QpSolver
from revision_worker.request import RevisionInput, RevisionParams, parse_request
from revision_worker.road import (
    RoadTerms,
    lane_keeping_steer_rad,
    lateral_extent_m,
    road_terms,
    straddled_lane_centre_m,
)
from revisor.fault import LATERAL_SPEED_MPS
from revisor.geometry import TRACKED_OBSTACLE_COLUMNS, UNKNOWN_SPEED_SIGMA_MPS

_SOLVER = QpSolver()
_EMPTY_G = np.zeros((0, 2))
_EMPTY_B = np.zeros(0)


_SLACK_MAX = 1e6  # an upper bound PIQP can live with (inf bounds make it warn)
_SLACK_Q = 1e-3  # tiny quadratic weight that turns the slack's penalty into a (nearly) linear one
_SMALL_ROWS = 16  # below this, plain Python beats numpy's per-call overhead
GATEKEEPER = GatekeeperParams()
try:  # the compiled check (same verdicts as the numpy reference in revision_worker.gatekeeper)
    from revision_worker import gatekeeper_kernel as _kernel
    _KERNEL_PARAMS = _kernel.params_vector(GATEKEEPER)
except ImportError:  # pragma: no cover - numba missing: the numpy reference, slower
    _kernel = None
USE_KERNEL = True  # False: the numpy reference (the kernel's equivalence tests switch it)
_NO_ROAD = (np.zeros((1, 2)), np.ones((1, 2)), np.ones(1), np.zeros(2), np.zeros(2), False, 1.0)
_NO_LANES = np.zeros(0)  # the kernel's lane lines when the road has none
# _Gate._ok_with's parameter variants (contact only, the estimated motion alone) and their kernel vectors,
# keyed by the gate's parameters and the changes: a handful, built once.
_VARIANTS: dict[tuple, tuple[GatekeeperParams, GatekeeperParams, np.ndarray | None]] = {}
_BRAKE_LEVELS = 6  # braking in lane: levels from the nominal's acceleration down to full braking
_LATER_S = 0.3  # an unverified command beats full braking only if it keeps clear this much longer
#: A body reaching across a lane line by more than this x its width straddles the line
#: (:func:`lane_return_steer_rad`).
_STRADDLE_RATIO = 0.1


def _satisfied(G: np.ndarray, b: np.ndarray, u: np.ndarray, tol: float) -> bool:
    """Every row ``G u <= b`` holds to ``tol`` (relative to ``max(1, |b|)``)."""
    rows = G.shape[0]
    if rows == 0:
        return True
    if rows <= _SMALL_ROWS and u.shape[0] == 2:
        u0, u1 = u.tolist()
        return all(g0 * u0 + g1 * u1 <= bb + tol * max(1.0, abs(bb))
                   for (g0, g1), bb in zip(G.tolist(), b.tolist(), strict=True))
    return bool(np.all(G @ u <= b + tol * np.maximum(1.0, np.abs(b))))


def _active(G: np.ndarray, b: np.ndarray, u: np.ndarray, names: list[str]) -> list[str]:
    """Names of the rows that bind at ``u`` (slack within 1e-6 relative)."""
    if G.shape[0] == 0:
        return []
    slack = (b - G @ u).tolist()
    return [n for n, s, bb in zip(names, slack, b.tolist(), strict=True) if s <= 1e-6 * max(1.0, abs(bb))]


def class_k_gains(prm: RevisionParams, accel_min_mps2: float | np.ndarray, speed_mps: float | np.ndarray,
                  barrier: BarrierState | None = None, wheelbase_m: float | np.ndarray = 1.0,
                  tan_steer_max: float | np.ndarray = 1.0) -> tuple[Any, Any]:
    """``(alpha1, alpha2)`` of eq. (d cbf): fixed when both are set, else adaptive (scalars, or one per
    obstacle row).

    Straight approach to a stopped obstacle at closing speed ``v`` with ``x = d_lon - l_lon``, braking
    authority ``A = |accel_min|`` and ``alpha1 = alpha2 = alpha``: ``h_F * l_lon = A - 2 alpha v + alpha^2 x``
    and, under full braking, ``d(h_F)/dt * l_lon = 2 alpha A - alpha^2 v``. On the boundary ``h_F = 0`` this
    is non-negative iff ``v <= 2 A / alpha``: the feasibility row of eq. (ob fs cons) can be met there only
    while ``alpha <= 2 A / v``. With ``prm.situation_gains`` (the default) ``v`` and ``A`` are each
    obstacle's own closing speed and the ego's authority toward it (:func:`barrier.situation_gains`);
    otherwise ``v`` is the ego's speed for every obstacle. Evaluated once per call and held constant in the
    derivatives, like the frozen ego frame.
    """
    if prm.alpha1 > 0.0 and prm.alpha2 > 0.0:
        return prm.alpha1, prm.alpha2
    if prm.situation_gains and barrier is not None:
        alpha = situation_gains(barrier, speed_mps, wheelbase_m, accel_min_mps2, tan_steer_max,
                                prm.alpha_gain, prm.alpha_max)
        return alpha, alpha
    alpha = np.minimum(prm.alpha_max, prm.alpha_gain * np.abs(accel_min_mps2) / np.maximum(speed_mps, 1e-3))
    return (float(alpha), float(alpha)) if np.ndim(alpha) == 0 else (alpha, alpha)


def revise(request: dict[str, Any]) -> dict[str, Any]:
    """Revise one vehicle's nominal command; see the module docstring and the README's contract."""
    inp = parse_request(request)
    return revise_parsed(inp)


class RevisionQp(NamedTuple):
    """The QP of eq. (whole cbf) in named pieces: ``min (u-u0)' Q (u-u0)  s.t.  G u <= b, lo <= u <= hi``.

    Rows are ordered: ``n_cbf`` collision rows (eq. (d cbf)), then the feasibility rows (eq. (ob fs cons))
    up to ``n_obstacle``, then the road rows (eq. (road cons)).
    """

    u0: np.ndarray
    q_diag: tuple[float, float]
    G: np.ndarray
    b: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    names: list[str]
    n_cbf: int
    n_obstacle: int


def risky_obstacles(h: np.ndarray, h_dot: np.ndarray, risk_h_max: float | np.ndarray,
                    risk_time_s: float | np.ndarray) -> np.ndarray:
    """The rule of step 3: near (``h <= risk_h_max``) or closing in to ``h = 0`` within ``risk_time_s``.

    The thresholds are scalars, or per obstacle row when several vehicles are revised at once.
    """
    return (h <= risk_h_max) | ((h_dot < 0.0) & (h <= -h_dot * risk_time_s))


def road_terms_of(inp: RevisionInput) -> RoadTerms | None:
    """Eq. (road cons) terms of a request's ego on its road (None without a road)."""
    if inp.road is None:
        return None
    x_m, y_m, yaw_rad, speed_mps, length_m, width_m, wheelbase_m = inp.ego[:7].tolist()
    return road_terms(inp.road.path, inp.road.left_m, inp.road.right_m, x_m, y_m, yaw_rad, speed_mps,
                      length_m, width_m, wheelbase_m, inp.params.gamma)


_LAST_BRAKING_STEER: tuple[Any, Any, float] = (None, None, 0.0)  # (inp, road, steer) of the last call


def braking_steer_rad(inp: RevisionInput, road: RoadTerms | None) -> float:
    """The wheel while braking hard: along the road at the current offset, straight without a road, and the
    nominal's where the road is not the lane the ego follows: its heading more than the gatekeeper's
    ``aligned_rad`` (30 deg) off the road's. At an intersection the road lookup (by position) can hand the
    ego a connector it is not taking: recorded Peachtree traffic, a right-turn connector 31-44 deg off an
    ego whose planner went straight and then left, and following it meant full lock to the right for
    0.7 s and 1.4 m off the drivable area. The planner knows where the ego is going; braking along its
    wheel keeps that.

    The last answer is kept (for these very ``inp`` and ``road`` objects): a fallback asks for it once per
    stage and clamp (:func:`_no_more_aggressive`), ~20 us of path lookups each time."""
    global _LAST_BRAKING_STEER
    if road is None or inp.road is None:
        return 0.0
    last = _LAST_BRAKING_STEER
    if last[0] is inp and last[1] is road:
        return last[2]
    lim = inp.limits.steer_max_rad
    if abs(road.mu_rad) > GATEKEEPER.aligned_rad:
        steer = min(max(inp.nominal_steer_rad, -lim), lim)
    else:
        steer = _road_wheel_rad(inp, road)
    _LAST_BRAKING_STEER = (inp, road, steer)
    return steer


def _road_wheel_rad(inp: RevisionInput, road: RoadTerms, d_target_m: float | None = None) -> float:
    """:func:`revision_worker.road.lane_keeping_steer_rad` for the ego of ``inp`` on its road (``inp.road``
    not ``None``): the curvature fed forward over the next car length, at the current offset or toward
    ``d_target_m``."""
    assert inp.road is not None
    ego = inp.ego
    kappa = float(lookahead_curvature(inp.road.path, road.s_m, float(ego[4])))
    return lane_keeping_steer_rad(road, inp.road.left_m, inp.road.right_m, float(ego[5]), float(ego[3]),
                                  float(ego[6]), inp.limits.steer_max_rad, curvature_1pm=kappa,
                                  d_target_m=d_target_m)


def lane_return_steer_rad(inp: RevisionInput, road: RoadTerms | None) -> float | None:
    """The braking wheel that takes an ego straddling a lane line back to the centre of the lane that
    holds its centre (:func:`revision_worker.road.straddled_lane_centre_m`, the road's ``lane_lines_m``),
    else ``None`` (no lane lines, not straddling, off the road's frame as in :func:`braking_steer_rad`).

    Why: braking at the current offset (:func:`braking_steer_rad`) keeps a lane change the gatekeeper
    stopped half done. In the SUMO experiment (seed 99, the core before) the ego stood 0.45 m into the
    target lane for 10 s, 0.25 m beside a truck passing in it: every step in which its wheel had turned
    toward the truck counted the truck against the braking backup, so full braking alternated with the
    planner's next try, and the run missed its goal. In its lane the truck is no conflict, and the planner
    can try again when the gap is there. The way back moves toward the car following in that lane; the
    gatekeeper reads it as the follower in the ego's own lane by the same lane lines
    (``gatekeeper.same_lane_mask``), not as a car the ego cuts in front of. (Where the planner itself keeps
    the ego across the line and the gatekeeper verifies it, the nominal goes out: seed 99 still straddles
    13.4-21 s, mostly on passthrough steps.)"""
    centre = backup_return_d_m(inp, road)
    return None if math.isnan(centre) else _road_wheel_rad(inp, road, centre)


def backup_return_d_m(inp: RevisionInput, road: RoadTerms | None) -> float:
    """The road offset the gatekeeper's backup steers to while it brakes: the centre of the lane that holds
    a straddling ego's centre (as :func:`lane_return_steer_rad`), else NaN (it brakes at the offset it has).

    Why: the backup is what the fallback does when nothing better verifies, and for a straddling ego that
    is braking *back into its lane* (:func:`_in_lane_wheels`; only when that verifies: with nothing
    verified the ego brakes at its offset, :func:`_brake_in_lane`). A backup
    kept at the offset had the ego stand across the line, in the next lane's traffic: a lane change the
    planner began and the gatekeeper stopped half done could verify no braking at all against the car
    coming up in the target lane, and the ego braked at its limit across the line (SUMO, seed 59: about a
    third of its "no command verified" steps, the ego 0.6-0.9 m into the target lane)."""
    if road is None or inp.road is None or not inp.road.lane_lines_m \
            or abs(road.mu_rad) > GATEKEEPER.aligned_rad:
        return math.nan
    width = float(inp.ego[5])
    centre = straddled_lane_centre_m(road.d_m, width, inp.road.right_m, inp.road.left_m,
                                     inp.road.lane_lines_m, _STRADDLE_RATIO * width)
    return math.nan if centre is None else centre


def _in_lane_wheels(inp: RevisionInput, road: RoadTerms | None) -> list[tuple[float, str]]:
    """The wheels braking in lane tries, in order, with how the reason names them: back into the lane
    for a straddling ego (:func:`lane_return_steer_rad`), then along the road at the current offset."""
    back = lane_return_steer_rad(inp, road)
    at_offset = (braking_steer_rad(inp, road), "")
    return [(back, ", back into its lane"), at_offset] if back is not None else [at_offset]


def _telemetry(barrier: BarrierState | None, road: RoadTerms | None) -> dict[str, Any]:
    """The barrier values every response carries, whatever its status."""
    return {
        "barriers": barrier.h.tolist() if barrier is not None else [],
        "road_barriers": list(road.h) if road is not None else [],
        "min_h": float(barrier.h.min()) if barrier is not None else None,
    }


def build_qp(inp: RevisionInput, terms: ObstacleTerms | None, risky: np.ndarray | None,
             road: RoadTerms | None) -> RevisionQp:
    """Assemble eq. (whole cbf) from the obstacle rows (risky obstacles only) and the road rows."""
    lim, prm = inp.limits, inp.params
    blocks_G, blocks_b, names = [], [], []
    n_cbf = 0
    if terms is not None and risky is not None and inp.mode != "off":
        idx = np.flatnonzero(risky)
        if idx.size:
            n_cbf = int(idx.size)
            blocks_G.append(terms.cbf_G[idx])
            blocks_b.append(terms.cbf_b[idx])
            names += [f"obstacle:{i}" for i in idx.tolist()]
            if prm.feasibility:
                blocks_G.append(terms.fs_G[idx])
                blocks_b.append(terms.fs_b[idx])
                names += [f"feasibility:{i}" for i in idx.tolist()]
    n_obstacle = len(names)
    if road is not None and inp.mode == "full":
        blocks_G.append(road.G)
        blocks_b.append(road.b)
        names += ["road:right", "road:left"]
    t_max = math.tan(lim.steer_max_rad)
    return RevisionQp(
        u0=inp.nominal, q_diag=(prm.q_accel, prm.q_steer),
        G=np.concatenate(blocks_G) if len(blocks_G) > 1 else blocks_G[0] if blocks_G else _EMPTY_G,
        b=np.concatenate(blocks_b) if len(blocks_b) > 1 else blocks_b[0] if blocks_b else _EMPTY_B,
        u_min=np.array([lim.accel_min_mps2, -t_max]), u_max=np.array([lim.accel_max_mps2, t_max]),
        names=names, n_cbf=n_cbf, n_obstacle=n_obstacle)


class Assembled(NamedTuple):
    """Everything one revision computes before deciding: barrier values, road terms and the QP."""

    barrier: BarrierState | None
    road: RoadTerms | None
    qp: RevisionQp | None  # None in mode "off"


def assemble(inp: RevisionInput) -> Assembled:
    """Steps 2-4 of the module docstring."""
    ego, lim, prm = inp.ego, inp.limits, inp.params
    length_m, speed_mps, wheelbase_m = float(ego[4]), float(ego[3]), float(ego[6])
    obs = inp.obstacles

    terms: ObstacleTerms | None = None
    barrier: BarrierState | None = None
    risky = None
    if obs.shape[0]:
        barrier = barrier_state(ego, obs, prm.margin_ratio * length_m)
        risky = risky_obstacles(barrier.h, barrier.h_dot, prm.risk_h_max, prm.risk_time_s)
        # Rows are computed (for all obstacles at once: numpy's cost is flat in N here) only when some
        # obstacle is risky; far, receding traffic costs just the barrier values.
        if inp.mode != "off" and risky.any():
            alpha1, alpha2 = class_k_gains(prm, lim.accel_min_mps2, speed_mps, barrier, wheelbase_m,
                                           math.tan(lim.steer_max_rad))
            terms = constraint_rows(barrier, speed_mps, wheelbase_m, accel_min_mps2=lim.accel_min_mps2,
                                    accel_max_mps2=lim.accel_max_mps2, alpha1=alpha1, alpha2=alpha2,
                                    beta=prm.beta)
    road = road_terms_of(inp)
    qp = build_qp(inp, terms, risky, road) if inp.mode != "off" else None
    return Assembled(barrier=barrier, road=road, qp=qp)


def revise_parsed(inp: RevisionInput) -> dict[str, Any]:
    """Steps 2-6 for a validated request."""
    return decide(inp, assemble(inp))


def decide(inp: RevisionInput, parts: Assembled) -> dict[str, Any]:
    """Steps 5-7: passthrough, solve, or fall back, from the assembled pieces; every command that goes out
    in modes "obstacles"/"full" is verified by the gatekeeper (step 7) or is the backup itself."""
    road, qp = parts.road, parts.qp
    response = _telemetry(parts.barrier, road)
    u0 = inp.nominal
    if qp is None:  # mode "off"
        response.update(accel_mps2=float(u0[0]), steer_rad=inp.nominal_steer_rad, status="passthrough",
                        active=[])
        return response

    gate = _Gate(inp, road) if inp.params.gatekeeper else _NO_GATE
    a0, t0 = u0.tolist()
    in_bounds = qp.u_min[0] <= a0 <= qp.u_max[0] and qp.u_min[1] <= t0 <= qp.u_max[1]
    if in_bounds and _satisfied(qp.G, qp.b, u0, inp.params.tolerance):
        if gate.ok(a0, t0):
            response.update(accel_mps2=a0, steer_rad=inp.nominal_steer_rad, status="passthrough", active=[])
            return response
        return _brake_in_lane(inp, parts, gate, response, a0, "nominal not verified by the backup check "
                              f"({gate.why()})", (a0, t0))

    u, status = _SOLVER.solve(u0, qp.q_diag, qp.G, qp.b, qp.u_min, qp.u_max)
    if u is not None and _satisfied(qp.G, qp.b, u, 1e-5):
        a_u, t_u = float(u[0]), float(u[1])
        if _swerves_around_threat_ahead(inp, parts, qp, u):
            # With the nominal's wheel: a revision that steers less than the QP's, never more than the
            # nominal. (The wheel following the road was tried for a nominal steering out of its lane; on
            # recorded Peachtree traffic the road frame at an intersection put that wheel at full lock and
            # swung the ego 4-5 m off the road: 2 departures of 273 egos, against 0.)
            a_b = braking_only(qp, a0, t0)
            if a_b is not None and gate.ok(a_b, t0):
                response.update(accel_mps2=a_b, steer_rad=inp.nominal_steer_rad, status="revised",
                                active=_active(qp.G, qp.b, np.array([a_b, t0]), qp.names),
                                reason="braking alone with the nominal's steering satisfies every row (the "
                                       f"QP's answer steered {math.atan(t_u) - inp.nominal_steer_rad:+.3f}"
                                       " rad)")
                return response
            a_v = _verified_braking(inp, qp, gate, u)
            if a_v is not None:
                response.update(accel_mps2=a_v, steer_rad=inp.nominal_steer_rad, status="revised", active=[],
                                reason="braking with the nominal's steering verified by the backup check "
                                       "(the QP's answer steered "
                                       f"{math.atan(t_u) - inp.nominal_steer_rad:+.3f} rad around a threat "
                                       "ahead)")
                return response
        if gate.ok(a_u, t_u):
            response.update(accel_mps2=a_u, steer_rad=math.atan(t_u), status="revised",
                            active=_active(qp.G, qp.b, u, qp.names))
            return response
        why = gate.why()
        return _brake_in_lane(inp, parts, gate, response, min(a_u, a0),
                              f"revised command not verified by the backup check ({why})", (a_u, t_u))
    return _fallback(inp, qp, parts, gate, response, f"QP infeasible or unsolved (PIQP status {status})")


def _swerves_around_threat_ahead(inp: RevisionInput, parts: Assembled, qp: RevisionQp, u: np.ndarray
                                 ) -> bool:
    """``u`` swerves away from the nominal's wheel (beyond the fault rule's lateral scale within a second)
    around threats ahead (:func:`_threats_ahead`), with brake-before-steering and the gatekeeper on and
    the nominal inside the actuator bounds: the case in which braking with the nominal's wheel is tried
    first (:func:`braking_only` on the rows, then :func:`_verified_braking` by the gatekeeper)."""
    prm = inp.params
    a0, t0 = inp.nominal.tolist()
    return bool(prm.brake_before_steer and prm.gatekeeper
                and _sideways_mps(inp, float(u[1]) - t0) > LATERAL_SPEED_MPS
                and qp.u_min[0] <= a0 <= qp.u_max[0] and qp.u_min[1] <= t0 <= qp.u_max[1]
                and _threats_ahead(inp, parts, qp, u))


def _verified_braking(inp: RevisionInput, qp: RevisionQp, gate: _Gate, u: np.ndarray) -> float | None:
    """For a swerve ``u`` (:func:`_swerves_around_threat_ahead`): the acceleration to send with the
    nominal's wheel instead -- the largest of :func:`_brake_levels` (from the lower of ``u``'s and the
    nominal's acceleration) that the gatekeeper verifies and that keeps the QP's road rows -- or ``None``.

    The rows may want more than braking can give (the ellipse is conservative at speed) while the
    gatekeeper -- the check that certifies what goes out -- still verifies braking. A swerve around a
    threat ahead that braking survives is a lane change the nominal never asked for, verified only to
    the knife edge of the predicted sets: in encounters oncoming_escape #77 the QP's swerve toward the only
    escape lane was verified step by step until the stop it led to lay 0.7 m into the oncoming car's lane,
    where nothing verified any more; braking from the start stopped short of the stopped car. The wheel is
    the nominal's, as in brake-before-steering: the replacement changes the acceleration only. (The wheel
    following the road was tried first: mid-curve, with a heading error, it steered more than the QP's
    answer did, and in the SUMO experiment it held an ego out of the lane change its route needed until
    that lane ended: seeds 23, 41, 55, 59 drove 15-22 s off the road.) Used for the QP's answer and for
    fallback stages (a) and (b)."""
    a0, t0 = inp.nominal.tolist()
    levels = _brake_levels(inp, min(float(u[0]), a0))
    G_r, b_r = qp.G[qp.n_obstacle:], qp.b[qp.n_obstacle:]
    verdict = gate.check(levels, np.full(levels.shape, t0))
    for a, ok in zip(levels.tolist(), verdict.verified.tolist(), strict=True):
        if ok and _satisfied(G_r, b_r, np.array([a, t0]), 1e-5):
            return a
    return None


def _threats_ahead(inp: RevisionInput, parts: Assembled, qp: RevisionQp, u: np.ndarray) -> bool:
    """Every obstacle whose rows bind at the QP's answer ``u`` is wholly ahead of the ego (its rear ahead
    of the ego's front), and there is one: the swerve is around something braking can fall back from. A
    car alongside swerving in is met by stepping away, not by braking: braking barely moves the ego along
    it within the seconds the car takes to arrive (SUMO: forced cut-ins and side-swipes from abreast, met
    by brake-before-steering, became side contacts)."""
    b = parts.barrier
    if b is None:
        return False
    binding = {int(n.split(":")[1]) for n in _active(qp.G[:qp.n_obstacle], qp.b[:qp.n_obstacle], u,
                                                      qp.names[:qp.n_obstacle])}
    if not binding:
        return False
    idx = np.array(sorted(binding))
    rear = b.d1[idx] - 0.5 * inp.obstacles[idx, 2]
    return bool((rear > 0.5 * float(inp.ego[4])).all())


def _sideways_mps(inp: RevisionInput, d_tan: float) -> float:
    """The sideways speed [m/s] a wheel difference ``d_tan`` (in tan) builds up within a second at the
    ego's speed (``v^2 |d_tan| / L``): what brake-before-steering calls a swerve, on the fault rule's
    scale (``LATERAL_SPEED_MPS``); a QP answer that steers less than that is a nudge, not a swerve."""
    speed = max(float(inp.ego[3]), 0.0)
    return speed * speed * abs(d_tan) / float(inp.ego[6])


def braking_only(qp: RevisionQp, a0: float, t0: float, tol: float = 1e-7) -> float | None:
    """The acceleration closest to ``a0`` that satisfies every row of ``qp`` with ``tan delta = t0`` held
    (the nominal's wheel) and the acceleration bounds, or ``None`` if there is none. Exact: each row
    ``G[i,0] a + G[i,1] t0 <= b[i]`` bounds ``a`` from one side, so the set is an interval."""
    g_a, rhs = qp.G[:, 0], qp.b - qp.G[:, 1] * t0
    lo, hi = float(qp.u_min[0]), float(qp.u_max[0])
    up, down, flat = g_a > 1e-12, g_a < -1e-12, np.abs(g_a) <= 1e-12
    if bool((rhs[flat] < -tol).any()):
        return None
    if up.any():
        hi = min(hi, float(np.min(rhs[up] / g_a[up])))
    if down.any():
        lo = max(lo, float(np.max(rhs[down] / g_a[down])))
    if lo > hi + 1e-12:
        return None
    return min(max(a0, lo), hi)


class _Gate:
    """Step 7: the gatekeeper (:mod:`revision_worker.gatekeeper`) for one request, obstacle sets built once.

    Only obstacles that can come near the ego before it could have stopped are checked (a distance bound
    on both motions); with none left every candidate is verified at the cost of that bound.
    """

    def __init__(self, inp: RevisionInput, road: RoadTerms | None,
                 prepared: tuple[int, np.ndarray] | None = None) -> None:
        """``prepared``: ``(steps, near obstacles)`` computed for many vehicles at once by
        :mod:`revision_worker.batch` (the same arithmetic as below, row by row)."""
        self.inp = inp
        self.prm = GATEKEEPER
        ego = inp.ego
        self.accel_min = inp.limits.accel_min_mps2
        self.road = inp.road.path if inp.road is not None else None
        self.lateral_mps = _lateral_speed_mps(inp, road)
        self.heading_error_rad = road.mu_rad if road is not None else 0.0
        self.lanes = inp.road.lane_lines_m if inp.road is not None else ()
        self._lanes_arr = np.array(self.lanes, dtype=np.float64) if self.lanes else _NO_LANES
        self.return_d = backup_return_d_m(inp, road)
        self._sets: ObstacleSets | None = None
        # The kernel's obstacle sets (gatekeeper_kernel.obstacle_sets), built on the first check and kept for
        # the gate's later ones (the fallback stages check several times, the drive-through with a longer
        # hold, contact only): they depend on neither the hold nor the clearance (:meth:`_ok_with`).
        self._kernel_sets: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.last: Verdict | None = None
        if prepared is not None:
            self.steps, self.obs = prepared
            return
        self.steps = horizon_steps(float(ego[3]), self.accel_min, self.prm, ego, inp.obstacles, self.road)
        obs = inp.obstacles
        if obs.shape[1] < len(TRACKED_OBSTACLE_COLUMNS):  # motion unknown: zero acceleration and sigma
            pad = np.zeros((obs.shape[0], len(TRACKED_OBSTACLE_COLUMNS) - obs.shape[1]))
            obs = np.concatenate([obs, pad], axis=1)
        self.obs = obs
        if obs.shape[0]:
            horizon = self.steps * self.prm.dt_s
            speed_o = np.hypot(obs[:, 5], obs[:, 6]) + self.prm.sigma_k * obs[:, 9]
            speed_e = max(float(ego[3]), 0.0) + max(inp.limits.accel_max_mps2, 0.0) * self.prm.hold_s
            reach = (0.5 * math.hypot(float(ego[4]), float(ego[5])) + 0.5 * np.hypot(obs[:, 2], obs[:, 3])
                     * (1.0 + self.prm.lateral_ratio) + (speed_e + speed_o) * horizon
                     + 0.5 * np.maximum(np.hypot(obs[:, 7], obs[:, 8]), 0.0) * horizon * horizon)
            near = np.hypot(obs[:, 0] - float(ego[0]), obs[:, 1] - float(ego[1])) <= reach
            self.obs = obs[near]

    def check(self, accel_mps2: np.ndarray, tan_steer: np.ndarray) -> Verdict:
        self.last = self._verdict(accel_mps2, tan_steer, self.prm)
        return self.last

    def _verdict(self, accel_mps2: np.ndarray, tan_steer: np.ndarray, prm: GatekeeperParams,
                 params: np.ndarray | None = None, backup_mps2: float | None = None) -> Verdict:
        """The candidates' verdict with ``prm`` (the gate's own, or a variant's clearance; the obstacle
        sets do not depend on the hold or the clearance, so they are built once for all); ``params``:
        ``prm`` as the kernel's vector, if known; ``backup_mps2``: the backup's acceleration after the
        hold (default the ego's braking limit; :meth:`ok_through` passes the candidate's own)."""
        backup = self.accel_min if backup_mps2 is None else backup_mps2
        if self.obs.shape[0] == 0:
            c = len(accel_mps2)
            return Verdict(np.ones(c, dtype=bool), np.full(c, np.inf), np.full(c, -1))
        if _kernel is not None and USE_KERNEL:
            road = self.road.arrays() if self.road is not None else _NO_ROAD
            has_road = self.road is not None
            cand_a = np.asarray(accel_mps2, dtype=np.float64)
            cand_t = np.asarray(tan_steer, dtype=np.float64)
            if params is None:
                params = _KERNEL_PARAMS if prm is self.prm else _kernel.params_vector(prm)
            if self._kernel_sets is None:  # the first check builds the sets, with the gate's own parameters
                # (else: no candidates now, the check on them below)
                own = params is _KERNEL_PARAMS and backup_mps2 is None
                first_a, first_t = (cand_a, cand_t) if own else (cand_a[:0], cand_t[:0])
                v, first, which, self._kernel_sets = _kernel.check_keeping_sets(
                    self.inp.ego, self.accel_min, first_a, first_t, self.obs, has_road, *road, _KERNEL_PARAMS,
                    self.lateral_mps, self.inp.limits.steer_max_rad, self.heading_error_rad, self.steps,
                    self._lanes_arr, self.return_d)
                if own:
                    return Verdict(v, first, which)
            v, first, which = _kernel.check_sets(self.inp.ego, backup, cand_a, cand_t,
                                                 *self._kernel_sets, has_road, *road, params,
                                                 self.inp.limits.steer_max_rad, self.steps, self.return_d)
            return Verdict(v, first, which)
        if self._sets is None:
            self._sets = obstacle_sets(self.inp.ego, self.obs, self.accel_min, self.road, self.prm,
                                       self.steps, self.lateral_mps, self.heading_error_rad, self.lanes)
        roll = ego_rollout(self.inp.ego, accel_mps2, tan_steer, backup, self.road, prm,
                           self.steps, self.inp.limits.steer_max_rad, self.return_d)
        return verify(self.inp.ego, roll, self._sets, prm, backup, tan_steer)

    def ok(self, accel_mps2: float, tan_steer: float, contact_only: bool = False, mean_only: bool = False
           ) -> bool:
        """Verified? ``contact_only``: judged without the clearance; ``mean_only``: touching nobody's
        estimated motion (:data:`_MEAN_MOTION`, without the clearance); either leaves :attr:`last` as it
        was."""
        if mean_only:
            return self._ok_with(accel_mps2, tan_steer, **_MEAN_MOTION)
        if contact_only:
            return self._ok_with(accel_mps2, tan_steer, clearance_ratio=0.0)
        return bool(self.check(np.array([accel_mps2]), np.array([tan_steer])).verified[0])

    def ok_through(self, accel_mps2: float, tan_steer: float, contact_only: bool = False,
                   mean_only: bool = False) -> bool:
        """The candidate's acceleration kept through the whole horizon, no braking backup after it: the
        candidate for the hold, then its acceleration with the backup's wheel following the road. Clear
        of every motion set? (:func:`_drive_through`; ``contact_only``: without the clearance;
        ``mean_only``: against the estimated motion alone, without the clearance; leaves :attr:`last` as
        it was.) The wheel follows the road after the hold as the backup's does: the candidate's wheel
        held for the whole horizon was one arc, which on a curve left the road within a few seconds and
        "passed" a stopped car by driving round it on the inside (encounters oncoming_escape #1202, a
        10 s horizon: the nominal's -3.5 m/s^2 sent instead of braking, into the stopped car)."""
        changes = dict(_MEAN_MOTION) if mean_only else \
            {"clearance_ratio": 0.0 if contact_only else self.prm.clearance_ratio}
        return self._ok_with(accel_mps2, tan_steer, backup_mps2=accel_mps2, **changes)

    def _ok_with(self, accel_mps2: float, tan_steer: float, backup_mps2: float | None = None,
                 **changes: float) -> bool:
        """One candidate's verdict with the gate's parameters changed by ``changes`` (and the backup's
        acceleration ``backup_mps2``, see :meth:`_verdict`). The hold and the clearance leave the obstacle
        sets (built once, with the gate's own parameters) as they are; a change of anything else
        (:data:`_MEAN_MOTION`) builds its own."""
        key = (id(self.prm), *sorted(changes.items()))
        variant = _VARIANTS.get(key)
        if variant is None or variant[0] is not self.prm:  # a handful in all; replace() is ~10 us
            prm = dataclasses.replace(self.prm, **changes)
            variant = _VARIANTS[key] = (self.prm, prm, _kernel.params_vector(prm) if _kernel is not None
                                        else None)
        a, t = np.array([accel_mps2]), np.array([tan_steer])
        if changes.keys() <= _KEEPS_SETS or self.obs.shape[0] == 0:
            return bool(self._verdict(a, t, variant[1], variant[2], backup_mps2).verified[0])
        prm = variant[1]
        backup = self.accel_min if backup_mps2 is None else backup_mps2
        if _kernel is not None and USE_KERNEL:
            road = self.road.arrays() if self.road is not None else _NO_ROAD
            has_road = self.road is not None
            sets = _kernel.obstacle_sets(self.inp.ego, self.accel_min, self.obs, has_road, *road, variant[2],
                                         self.lateral_mps, self.heading_error_rad, self.steps,
                                         self._lanes_arr)
            return bool(_kernel.check_sets(self.inp.ego, backup, a, t, *sets, has_road, *road, variant[2],
                                           self.inp.limits.steer_max_rad, self.steps, self.return_d)[0][0])
        sets = obstacle_sets(self.inp.ego, self.obs, self.accel_min, self.road, prm, self.steps,
                             self.lateral_mps, self.heading_error_rad, self.lanes)
        roll = ego_rollout(self.inp.ego, a, t, backup, self.road, prm, self.steps,
                           self.inp.limits.steer_max_rad, self.return_d)
        return bool(verify(self.inp.ego, roll, sets, prm, backup, t).verified[0])

    def first_conflict_s(self) -> float:
        """Of the last single-candidate check."""
        return float(self.last.first_conflict_s[0]) if self.last is not None else math.inf

    def why(self) -> str:
        v = self.last
        if v is None or bool(v.verified.all()):
            return "verified"
        j = int(np.argmin(v.first_conflict_s))
        return f"conflict at {float(v.first_conflict_s[j]):.1f} s with obstacle {int(v.obstacle[j])}"


#: The obstacles' *estimated* motion, without the sets' spread (no braking or sideways bound, no velocity
#: sigmas) and without the clearance: :func:`_drive_through`'s last tie-break between passing and full
#: braking, both judged alike.
_MEAN_MOTION = {"sigma_k": 0.0, "lateral_ratio": 0.0, "brake_ratio": 0.0, "clearance_ratio": 0.0}
#: The GatekeeperParams fields a gate's kept obstacle sets do not depend on
#: (``gatekeeper_kernel.obstacle_sets``): a variant changing only these reuses them, any other builds its own.
_KEEPS_SETS = frozenset({"hold_s", "clearance_ratio"})


class _NoGate:
    """``params.gatekeeper = False``: every candidate counts as verified (the paper's plain CBF-QP)."""

    last = None

    def check(self, accel_mps2: np.ndarray, tan_steer: np.ndarray) -> Verdict:
        c = len(accel_mps2)
        return Verdict(np.ones(c, dtype=bool), np.full(c, np.inf), np.full(c, -1))

    def ok(self, accel_mps2: float, tan_steer: float, contact_only: bool = False, mean_only: bool = False
           ) -> bool:
        return True

    def ok_through(self, accel_mps2: float, tan_steer: float, contact_only: bool = False,
                   mean_only: bool = False) -> bool:
        return True

    def first_conflict_s(self) -> float:
        return math.inf

    def why(self) -> str:
        return "not checked"


_NO_GATE = _NoGate()


def _brake_levels(inp: RevisionInput, accel_cap_mps2: float) -> np.ndarray:
    """A few accelerations from ``accel_cap_mps2`` (clamped into the limits) down to full braking."""
    lim = inp.limits
    top = min(max(accel_cap_mps2, lim.accel_min_mps2), lim.accel_max_mps2)
    return np.linspace(top, lim.accel_min_mps2, _BRAKE_LEVELS) if top > lim.accel_min_mps2 \
        else np.array([lim.accel_min_mps2])


def _least_braking(inp: RevisionInput, road: RoadTerms | None, gate: _Gate, accel_cap_mps2: float
                   ) -> tuple[float | None, float, str]:
    """Braking in lane, as little as verifies: ``(accel, steer, how)`` with the first wheel of
    :func:`_in_lane_wheels` for which some of :func:`_brake_levels` verifies, at the largest such level
    (accel ``None`` if none does; the steer and how are then those at the current offset: with nothing
    verified, no sideways move, see :func:`_brake_in_lane`)."""
    levels = _brake_levels(inp, accel_cap_mps2)
    wheels = _in_lane_wheels(inp, road)
    for steer, how in wheels:
        ok = np.flatnonzero(gate.check(levels, np.full(levels.shape, math.tan(steer))).verified)
        if ok.size:
            return float(levels[ok[0]]), steer, how
    return None, *wheels[-1]  # at the current offset: nothing sideways that is not verified


def _brake_in_lane(inp: RevisionInput, parts: Assembled, gate: _Gate, response: dict[str, Any],
                   accel_cap_mps2: float, reason: str, rejected: tuple[float, float]) -> dict[str, Any]:
    """For a rejected passthrough or QP answer ``rejected = (accel, tan_steer)``, in this order, all
    checked in one gatekeeper pass:

    1. its acceleration with the wheel following the road instead (the revision's answer without its
       sideways move: e.g. speeding up away from a tailgater is kept, the swerve is not) -- ``revised``;
    2. braking in lane as little as verifies (the levels of :func:`_least_braking` from ``accel_cap_mps2``);
    3. if nothing verifies: the rejected command made no more aggressive than the nominal
       (:func:`_no_more_aggressive`) if it keeps clear clearly longer than any braking does (a threat from
       the side or behind that braking cannot escape), else the backup (full braking along the road). A
       fallback never has more throttle than the nominal: only a verified revision (1) may speed up.
    """
    road = parts.road
    levels = _brake_levels(inp, accel_cap_mps2)
    a_q = min(max(rejected[0], inp.limits.accel_min_mps2), inp.limits.accel_max_mps2)
    a_r, t_r = _no_more_aggressive(inp, parts, road, *rejected)
    where = " along the road" if road is not None else ""
    # Each wheel of _in_lane_wheels in turn (back into the lane first, for a straddling ego).
    wheels = _in_lane_wheels(inp, road)
    for steer, how in wheels:
        t_lane = math.tan(steer)
        # (np.concatenate, not np.r_: the same arrays for a fraction of np.r_'s ~5 us of index parsing)
        verdict = gate.check(np.concatenate(([a_q], levels, [a_r])),
                             np.concatenate(([t_lane], np.full(levels.shape, t_lane), [t_r])))
        if verdict.verified[0] and a_q > float(levels[0]):
            response.update(accel_mps2=a_q, steer_rad=steer, status="revised", active=[],
                            reason=f"{reason}; its acceleration {a_q:+.2f} m/s^2 kept in lane{where}{how} "
                                   "(verified)")
            return response
        ok = np.flatnonzero(verdict.verified[1:-1])
        if ok.size:
            a = float(levels[ok[0]])
            response.update(accel_mps2=a, steer_rad=steer, status="fallback", active=[],
                            reason=f"{reason}; in lane{where}{how} at {a:+.2f} m/s^2 (verified)")
            return response
    # Nothing verified: the rest goes on from the last verdict, with the wheel at the current offset. Not
    # the backup's way back into the lane: when no braking on it verifies, what it was certified under
    # (the obstacles' motion bounds) no longer holds, and a sideways move nobody verified is one the fault
    # rule can blame on the ego. Braking back into the lane unverified, the ego moved over at 1.7-1.9 m/s
    # into a tailgater passing it (encounters tailgater #852, #979, #2126 at fault on 174d20b).
    steer = wheels[-1][0]
    if _unmeasured_standing(inp, parts, gate, response, reason):
        return response
    latest = float(verdict.first_conflict_s[1:-1].max())
    conflict_r = float(verdict.first_conflict_s[-1])
    if conflict_r > latest + _LATER_S:
        what = "verified" if verdict.verified[-1] else f"keeps clear longest: {conflict_r:.1f} s"
        response.update(accel_mps2=a_r, steer_rad=math.atan(t_r), status="fallback", active=[],
                        reason=f"{reason}; no braking verified (first conflict {latest:.1f} s), the command "
                               f"made no more aggressive than the nominal ({what})")
        return response
    if _drive_through(inp, gate, steer, response, reason):
        return response
    response.update(accel_mps2=inp.limits.accel_min_mps2, steer_rad=steer, status="fallback", active=[],
                    reason=f"{reason}; maximum braking{where} (no command verified)")
    return response


def _unmeasured_standing(inp: RevisionInput, parts: Assembled, gate: _Gate, response: dict[str, Any],
                         reason: str) -> bool:
    """Nothing verified, and some obstacle near has no velocity measured yet (a track's first frame:
    ``v_sigma_mps >= UNKNOWN_SPEED_SIGMA_MPS``), so its motion sets cover every way it could go at up to
    ~40 m/s. Full braking on that guess is no safe default: through the actuator lag one frame of it already
    cost the pass in front of a crossing cyclist that the nominal cleared (encounters crossing #32, #130: the
    ego braked from t = 0 and stopped in the cyclist's path, at fault; the velocity arrived one frame later).
    For this frame the nominal, made no more aggressive (:func:`_no_more_aggressive`), is sent if it
    verifies with those obstacles standing where they are seen (their velocity, acceleration and velocity
    sigma 0; every other obstacle as it is): one frame of the nominal costs what one more frame of
    perception latency would.
    Sent or not, :attr:`_Gate.last` of ``gate`` is left as it was."""
    obs = inp.obstacles
    if not inp.params.gatekeeper or obs.shape[1] < len(TRACKED_OBSTACLE_COLUMNS) or gate.obs.shape[0] == 0:
        return False
    unknown = obs[:, 9] >= UNKNOWN_SPEED_SIGMA_MPS
    if not bool(unknown.any()):
        return False
    standing = obs.copy()
    standing[unknown, 5:10] = 0.0  # vx, vy, ax, ay, v_sigma (TRACKED_OBSTACLE_COLUMNS)
    a, t = _no_more_aggressive(inp, parts, parts.road, *inp.nominal.tolist())
    if not _Gate(inp._replace(obstacles=standing), parts.road).ok(a, t):
        return False
    which = ", ".join(str(int(i)) for i in np.flatnonzero(unknown))
    response.update(accel_mps2=a, steer_rad=math.atan(t), status="fallback", active=[],
                    reason=f"{reason}; obstacle {which} has no velocity measured yet (a new track): "
                           f"the nominal {a:+.2f} m/s^2, verified with it standing where seen, this frame")
    return True


def _drive_through(inp: RevisionInput, gate: _Gate, steer_rad: float, response: dict[str, Any],
                   reason: str) -> bool:
    """The last resort before unverified full braking: the nominal's acceleration (never more), with the
    wheel following the road, held for the whole horizon with no braking after it. Sent only if that
    stays clear of every motion set while no braking does: a pedestrian stepping out too close to stop
    for, whom the ego passes before they reach its lane (braking would arrive just in time to meet them).
    The open-loop oracle of the encounter testbed keeps such encounters for the same reason.

    Judged with the clearance first; if it only fails for want of the clearance (the margin for model
    mismatch), it is still sent when full braking cannot even avoid *contact* with the predicted sets: of
    two options without the margin, the one predicted to touch nobody beats the one predicted to touch
    (encounters: a cyclist 0.6 m short of the passing ego's flank, braking stopped in its path). If it
    touches even the sets without the clearance, the same tie-break is made on the obstacles' *estimated*
    motion alone (:data:`_MEAN_MOTION`: no braking, sideways or sigma spread, no clearance): sent if
    passing touches nobody's while full braking does (encounters crossing #249: a cyclist whose sets'
    spread was wider than the passing margin, so nothing verified, and full braking arrived at the crossing
    point with them, at fault; holding the speed passed in front of them). The clearance is left out here
    for both: in crossing #32 and #130 the nominal passed a cyclist by 3-4 cm and nothing with more margin
    existed short of more throttle than the nominal (which no fallback may send); with the clearance kept
    for passing the ego braked into them, at fault, where without revision it had not touched them. (That
    variant once made #32 worse, passing one step and braking the next; that was with the first frame's
    full braking on an unmeasured velocity, which :func:`_unmeasured_standing` no longer sends.)"""
    if not inp.params.gatekeeper:
        return False
    a_min = inp.limits.accel_min_mps2
    a = max(min(float(inp.nominal[0]), inp.limits.accel_max_mps2), a_min)
    if a <= a_min:
        return False
    t_s = math.tan(steer_rad)
    how = "stays clear"
    if not gate.ok_through(a, t_s):
        if gate.ok_through(a, t_s, contact_only=True):
            if gate.ok(a_min, t_s, contact_only=True):
                return False
            how = "touches no predicted motion (without the clearance), full braking does"
        elif gate.ok_through(a, t_s, mean_only=True) and not gate.ok(a_min, t_s, mean_only=True):
            how = "touches nobody's estimated motion, full braking does"
        else:
            return False
    response.update(accel_mps2=a, steer_rad=steer_rad, status="fallback", active=[],
                    reason=f"{reason}; no braking verified: the nominal's {a:+.2f} m/s^2 along the road held "
                           f"through the horizon {how} (verified)")
    return True


def _no_more_aggressive(inp: RevisionInput, parts: Assembled, road: RoadTerms | None, a: float, t: float
                        ) -> tuple[float, float]:
    """A fallback stage's command clamped so that it never has more throttle than the nominal (or full
    braking, if the nominal brakes harder) and never more steering toward a risky obstacle ahead than the
    nominal or the braking steer along the road."""
    lim = inp.limits
    a0, t0 = inp.nominal.tolist()
    a = min(a, max(a0, lim.accel_min_mps2))
    t_b = math.tan(braking_steer_rad(inp, road))
    b = parts.barrier
    if b is not None and b.h.size:
        risky = risky_obstacles(b.h, b.h_dot, inp.params.risk_h_max, inp.params.risk_time_s)
        ahead = risky & (b.d1 > 0.0)
        if bool((ahead & (b.d2 > 0.0)).any()):  # something on the left: no more left than allowed
            t = min(t, max(t0, t_b))
        if bool((ahead & (b.d2 < 0.0)).any()):
            t = max(t, min(t0, t_b))
    return a, t


def _lateral_speed_mps(inp: RevisionInput, road: RoadTerms | None) -> float:
    """The ego's sideways speed relative to its road (left positive; 0 without a road)."""
    return float(inp.ego[3]) * math.sin(road.mu_rad) if road is not None else 0.0


def _rear_followers(inp: RevisionInput, parts: Assembled, idx: np.ndarray) -> np.ndarray:
    """Which of the obstacles ``idx`` the ego is not responsible for: followers behind it
    (:func:`revision_worker.gatekeeper.followers_behind`, the gatekeeper's rule)."""
    b = parts.barrier
    obs = inp.obstacles[idx]
    ego = inp.ego
    moving = moving_mask(obs, GATEKEEPER)
    heading = np.where(moving, np.arctan2(obs[:, 6], obs[:, 5]), obs[:, 4])
    same = np.cos(heading - float(ego[2])) >= math.cos(GATEKEEPER.follower_angle_rad)
    road = parts.road
    mu = road.mu_rad if road is not None else 0.0
    # sideways offsets as the gatekeeper's rule reads them: across the road where both follow it
    path = inp.road.path if inp.road is not None else None
    rows = along_road(obs, heading, moving, path, GATEKEEPER) if path is not None and len(idx) else None
    d_lat = responsibility_lateral_m(ego, obs, path, rows, GATEKEEPER, mu)
    return followers_behind(b.d1[idx], d_lat, same, float(ego[4]), float(ego[5]), obs[:, 3],
                            _lateral_speed_mps(inp, road), GATEKEEPER, mu, obs[:, 2])


def _fallback(inp: RevisionInput, qp: RevisionQp, parts: Assembled, gate: _Gate, response: dict[str, Any],
              reason: str) -> dict[str, Any]:
    """Stages (a)-(d) of the module docstring; each stage's answer is clamped (:func:`_no_more_aggressive`)
    and must pass the gatekeeper, else the next stage runs."""
    road = parts.road
    G, b, names = qp.G, qp.b, qp.names

    def accept(u: np.ndarray, why: str, active: list[str], on_road: bool = False) -> dict[str, Any] | None:
        """``u`` (or braking with the nominal's wheel in place of its swerve) if it verifies; ``on_road``:
        and only if it keeps the body on the road (:func:`_stays_on_road`; stage (d))."""
        a_v = _verified_braking(inp, qp, gate, u) if _swerves_around_threat_ahead(inp, parts, qp, u) else None
        if a_v is not None:
            response.update(accel_mps2=a_v, steer_rad=inp.nominal_steer_rad, status="fallback", active=[],
                            reason=f"{reason}; {why}: its answer steered "
                                   f"{math.atan(float(u[1])) - inp.nominal_steer_rad:+.3f} rad around a "
                                   f"threat ahead, braking at {a_v:+.2f} m/s^2 (verified)")
            return response
        a, t = _no_more_aggressive(inp, parts, road, float(u[0]), float(u[1]))
        if not gate.ok(a, t) or (on_road and not _stays_on_road(inp, road, gate, a, t)):
            return None
        response.update(accel_mps2=a, steer_rad=math.atan(t), status="fallback", reason=f"{reason}; {why}",
                        active=active)
        return response

    road_rows = np.arange(qp.n_obstacle, G.shape[0])
    # (a) without the feasibility rows: collision rows and road rows stay.
    if qp.n_obstacle > qp.n_cbf:
        keep = np.concatenate((np.arange(qp.n_cbf), road_rows))
        G_a, b_a = G[keep], b[keep]
        u, _ = _SOLVER.solve(qp.u0, qp.q_diag, G_a, b_a, qp.u_min, qp.u_max)
        if u is not None and _satisfied(G_a, b_a, u, 1e-5):
            out = accept(u, "feasibility constraints relaxed", _active(G_a, b_a, u, [names[i] for i in keep]))
            if out is not None:
                return out
    # (b) without the collision rows of followers behind in the ego's lane (liveness: a car creeping up
    # behind a stopped ego must not freeze it for good once the way ahead is clear).
    if qp.n_cbf and parts.barrier is not None:
        obs_idx = np.array([int(n.split(":")[1]) for n in names[:qp.n_cbf]])
        rear = _rear_followers(inp, parts, obs_idx)
        if rear.any():
            keep = np.concatenate((np.flatnonzero(~rear), road_rows))
            G_b, b_b = G[keep], b[keep]
            u, _ = _SOLVER.solve(qp.u0, qp.q_diag, G_b, b_b, qp.u_min, qp.u_max)
            if u is not None and _satisfied(G_b, b_b, u, 1e-5):
                out = accept(u, "feasibility constraints and rear followers relaxed",
                             _active(G_b, b_b, u, [names[i] for i in keep]))
                if out is not None:
                    return out
    # (c) braking in lane, as little as verifies.
    lim = inp.limits
    a_c, steer_brake, how = _least_braking(inp, road, gate, float(qp.u0[0]))
    where = " along the road" if road is not None else ""
    if a_c is not None:
        response.update(accel_mps2=a_c, steer_rad=steer_brake, status="fallback", active=[],
                        reason=f"{reason}; in lane{where}{how} at {a_c:+.2f} m/s^2 (verified)")
        return response
    t_b = math.tan(steer_brake)
    # (d) collision rows hard, road rows softened by one slack s >= 0:  G_road u - s <= b_road: a sideways
    # escape, taken only if the gatekeeper verifies it.
    G_c, b_c = G[:qp.n_cbf], b[:qp.n_cbf]
    G_r, b_r = G[qp.n_obstacle:], b[qp.n_obstacle:]
    brake_target = (lim.accel_min_mps2, t_b)
    prm = inp.params
    if G_r.shape[0]:
        road_alone, _ = _SOLVER.solve(qp.u0, qp.q_diag, G_r, b_r, qp.u_min, qp.u_max)
        recovering = road_alone is None or not _satisfied(G_r, b_r, road_alone, 1e-5)
        target = (float(qp.u0[0]), float(qp.u0[1])) if recovering else brake_target
        u, slack = _soft_solve(qp, target, [(G_c, b_c, None), (G_r, b_r, prm.road_slack_weight)])
        if u is not None:
            out = accept(u, "feasibility constraints relaxed, road constraints softened "
                            f"(slack {slack[0]:.3g})", _active(G_c, b_c, u, names[:qp.n_cbf]), on_road=True)
            if out is not None:
                return out
    # (e) the backup: maximum braking with the wheel following the road (straight without a road). A "least
    # violation" stage here (collision rows softened too) was tried and measured: it pulled a stopped ego
    # away from a car creeping up behind, but it raised the SUMO experiment's at-fault runs from 3 to 6-8
    # of 50 (it drove into leaders), so braking it is.
    if _unmeasured_standing(inp, parts, gate, response, reason) \
            or _drive_through(inp, gate, steer_brake, response, reason):
        return response
    response.update(accel_mps2=lim.accel_min_mps2, steer_rad=steer_brake, status="fallback",
                    reason=f"{reason}; maximum braking{where} (no command verified)", active=[])
    return response


#: How much farther beyond the road's edge than now a sideways escape (stage (d)) may take the body (m).
_ROAD_EXCESS_TOL_M = 0.05


def _stays_on_road(inp: RevisionInput, road: RoadTerms | None, gate: _Gate, accel_mps2: float,
                   tan_steer: float) -> bool:
    """Whether the gatekeeper's rollout of ``(accel_mps2, tan_steer)`` (held, then braking along the road
    at the offset reached) keeps the ego's body inside the road's edges, or, for an ego already beyond
    one, takes it no farther beyond (by more than :data:`_ROAD_EXCESS_TOL_M`). The body's reach sideways
    is ``revision_worker.road.lateral_extent_m`` at each step (its heading error from the road; the
    curvature's sagitta left out).

    Why: stage (d) softens the road rows to find a sideways escape and the gatekeeper checks obstacles
    only, so an escape *off the road* went out whenever braking in lane was not verified for one step.
    With a noisy detector the verdicts flicker at their margin, and in the encounters' oncoming_escape the
    ego took one such step every few, each 0.15-0.2 m toward the edge, the in-lane steps in between
    holding the offset reached: 1.3 m off its lane's centre, its body over the edge (10 of the 12 road
    departures in the first 2 000 with 5 cm of noise), where braking in lane avoided every contact. A
    sideways escape may use the road's whole width, not leave it; off the road is not a safe place the
    revision may choose for the planner."""
    if inp.road is None or road is None:
        return True
    ego = inp.ego
    roll = ego_rollout(ego, np.array([accel_mps2]), np.array([tan_steer]), gate.accel_min, gate.road,
                       gate.prm, gate.steps, inp.limits.steer_max_rad, gate.return_d)
    d = road.d_m + roll.lateral_m[0]  # the rollout's offsets are from the ego's on this very path
    extent = lateral_extent_m(float(ego[5]), float(ego[4]), roll.heading_rel_rad[0])
    excess = np.maximum(np.maximum(inp.road.right_m + extent - d, d - (inp.road.left_m - extent)), 0.0)
    return float(excess.max()) <= float(excess[0]) + _ROAD_EXCESS_TOL_M


def _soft_solve(qp: RevisionQp, target: tuple[float, float],
                blocks: list[tuple[np.ndarray, np.ndarray, float | None]]
                ) -> tuple[np.ndarray | None, list[float]]:
    """``min (u - target)' Q (u - target) + sum_k w_k s_k`` s.t. ``G_k u - s_k <= b_k``, ``s_k >= 0``.

    A block with weight ``None`` is hard (no slack). Linear penalties are exact: the pull of a softened
    block does not grow with its violation. Written as ``q_s (s - s0)^2`` with a tiny ``q_s`` and
    ``s0 = -w / (2 q_s)`` (gradient ``w`` at ``s = 0``), so the QP stays a plain diagonal QP for PIQP.
    Returns ``(u, slacks)`` or ``(None, [])``.
    """
    blocks = [(G_k, b_k, w) for G_k, b_k, w in blocks if G_k.shape[0]]
    soft = [w for _, _, w in blocks if w is not None]
    n = 2 + len(soft)
    rows = sum(G_k.shape[0] for G_k, _, _ in blocks)
    G_s = np.zeros((rows, n))
    b_s = np.empty(rows)
    r, k = 0, 2
    for G_k, b_k, w in blocks:
        m = G_k.shape[0]
        G_s[r:r + m, :2] = G_k
        b_s[r:r + m] = b_k
        if w is not None:
            G_s[r:r + m, k] = -1.0
            k += 1
        r += m
    u0 = np.array([target[0], target[1], *(-w / (2.0 * _SLACK_Q) for w in soft)])
    q = (qp.q_diag[0], qp.q_diag[1], *([_SLACK_Q] * len(soft)))
    lo = np.array([qp.u_min[0], qp.u_min[1], *([0.0] * len(soft))])
    hi = np.array([qp.u_max[0], qp.u_max[1], *([_SLACK_MAX] * len(soft))])
    sol, _ = _SOLVER.solve(u0, q, G_s, b_s, lo, hi)
    if sol is None or not _satisfied(G_s, b_s, sol, 1e-5):
        return None, []
    return sol[:2], sol[2:].tolist()


def fallback_command(request: dict[str, Any], reason: str) -> dict[str, Any]:
    """The defined safe command for a request that cannot be revised normally (e.g. stale inputs):
    maximum braking, steering along the road when there is one. Never raises on a well-formed request."""
    inp = parse_request(request)
    road = road_terms_of(inp)
    barrier = barrier_state(inp.ego, inp.obstacles, inp.params.margin_ratio * float(inp.ego[4])) \
        if inp.obstacles.shape[0] else None
    return {"accel_mps2": inp.limits.accel_min_mps2, "steer_rad": braking_steer_rad(inp, road),
            "status": "fallback", "reason": reason, **_telemetry(barrier, road), "active": []}
