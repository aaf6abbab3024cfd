"""``revise_many``: the revision of many vehicles at once, identical in result to ``revise`` one by one.

A fleet worker revises every vehicle once per perception frame. Called one at a time, ``revise`` spends
most of its time in numpy's fixed per-call overhead (a few dozen array operations on a handful of
obstacles). Here every (vehicle, obstacle) pair of the frame is one row of the *same* arrays, so eq. (bf)
and the rows of eqs. (d cbf), (ob fs cons) cost one vectorised pass for the whole fleet; then each vehicle
gets its own road rows, passthrough check and, only when needed, its own PIQP solve, through exactly the
code ``revise`` uses (``core.build_qp`` and ``core.decide``).

Two short-cuts keep a healthy fleet cheap, both giving exactly what ``core.decide`` gives:

* the class-K gains (``core.class_k_gains``) run once over all rows of the vehicles that share a
  ``RevisionParams`` (elementwise, so each row gets the value its own vehicle's call would give);
* a vehicle with no risky obstacle (the common case: nothing near) only has its road rows, so its QP is
  not assembled: the nominal's bounds, road rows and gatekeeper are checked directly (the first branch of
  ``core.decide``), and only if one of them fails does the vehicle take the full path (``build_qp`` +
  ``decide``), which checks it all again and revises. ``tests/test_batch_equivalence.py`` compares
  every response with ``revise`` one by one.

The per-vehicle steps of that short-cut run for the whole frame at once, each the same arithmetic as
the one-vehicle code elementwise: the road rows of every vehicle in one compiled pass
(:func:`road_terms_many`), the bounds and road-row tests as arrays (:func:`_passthrough_candidates`), the
gatekeeper's set-up (:func:`_gate_prepared`) and its kernel over all candidates in one call
(:func:`_gate_passes`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from revision_worker import core
from revision_worker.barrier import BarrierState, ObstacleTerms, barrier_state, constraint_rows
from revision_worker.core import (
    _SMALL_ROWS,
    GATEKEEPER,
    Assembled,
    _Gate,
    _lateral_speed_mps,
    build_qp,
    class_k_gains,
    decide,
    risky_obstacles,
    road_terms_of,
)
from revision_worker.gatekeeper import moving_mask, oncoming_mask
from revision_worker.request import RevisionInput, RevisionParams, parse_request
from revision_worker.road import RoadTerms, road_terms_rows
from revisor.geometry import TRACKED_OBSTACLE_COLUMNS

try:  # the gatekeeper's kernel over many vehicles (the same check as core._Gate's)
    from revision_worker import gate_batch_kernel as _gate_kernel
except ImportError:  # pragma: no cover - numba missing: core._Gate one vehicle at a time
    _gate_kernel = None

_SHORT_CUT_MIN = 4  # vehicles in a batch from which the passthrough short-cut pays


def _slice(nt, lo: int, hi: int):
    return type(nt)(*(field[lo:hi] for field in nt))


def revise_many(requests: Sequence[dict[str, Any] | RevisionInput]) -> list[dict[str, Any]]:
    """Revise several vehicles; ``ValueError`` (naming the request index and field) on bad input."""
    inputs: list[RevisionInput] = []
    for i, r in enumerate(requests):
        if isinstance(r, RevisionInput):
            inputs.append(r)
            continue
        try:
            inputs.append(parse_request(r))
        except ValueError as exc:
            raise ValueError(f"requests[{i}]: {exc}") from None
    counts = [inp.obstacles.shape[0] for inp in inputs]
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(int).tolist()
    barrier: BarrierState | None = None
    terms: ObstacleTerms | None = None
    risky = None
    if offsets[-1]:
        owners = [i for i, n in enumerate(counts) if n]
        obs = np.concatenate([inputs[i].obstacles for i in owners])
        rep = np.array([counts[i] for i in owners])

        def per_row(values: list[float]) -> np.ndarray:
            return np.repeat(np.asarray(values, dtype=np.float64), rep)

        ego_rows = np.repeat(np.array([inputs[i].ego for i in owners]), rep, axis=0)
        prm = [inputs[i].params for i in owners]
        lim = [inputs[i].limits for i in owners]
        barrier = barrier_state(ego_rows, obs, per_row([p.margin_ratio * float(inputs[i].ego[4])
                                                        for p, i in zip(prm, owners, strict=True)]))
        risky = risky_obstacles(barrier.h, barrier.h_dot, per_row([p.risk_h_max for p in prm]),
                                per_row([p.risk_time_s for p in prm]))
        if risky.any():
            a_min = per_row([lm.accel_min_mps2 for lm in lim])
            tan_max = np.tan(per_row([lm.steer_max_rad for lm in lim]))
            alpha1 = np.empty(len(obs))
            alpha2 = np.empty(len(obs))
            # Gains through the one rule of ``revise`` (``core.class_k_gains``): elementwise, so one call
            # over the rows of all vehicles sharing a RevisionParams gives each row its own vehicle's value.
            groups: dict[int, tuple[RevisionParams, list[int]]] = {}
            for p, i in zip(prm, owners, strict=True):
                groups.setdefault(id(p), (p, []))[1].append(i)
            for p, members in groups.values():
                rows = _rows_of(offsets, members)
                g1, g2 = class_k_gains(p, a_min[rows], ego_rows[rows, 3], _take(barrier, rows),
                                       ego_rows[rows, 6], tan_max[rows])
                alpha1[rows], alpha2[rows] = g1, g2
            terms = constraint_rows(barrier, ego_rows[:, 3], ego_rows[:, 6], accel_min_mps2=a_min,
                                    accel_max_mps2=per_row([lm.accel_max_mps2 for lm in lim]),
                                    alpha1=alpha1, alpha2=alpha2, beta=per_row([p.beta for p in prm]))
    n = len(inputs)
    any_risky = _any_per_vehicle(risky, offsets, n)
    if n < _SHORT_CUT_MIN:  # a few vehicles: the set-up of the short-cut costs more than it saves
        rows_ok, prepared = [False] * n, [None] * n
    else:
        rows_ok = _risky_rows_hold(inputs, terms, risky, offsets, counts) if terms is not None else [True] * n
        prepared = _gate_prepared(inputs, obs, ego_rows, offsets, counts) if offsets[-1] else [None] * n
    h_list = barrier.h.tolist() if barrier is not None else []
    # A few vehicles (a single-ego harness): one kernel call each, the same arithmetic, no path store.
    roads = road_terms_many(inputs) if n >= _SHORT_CUT_MIN else [road_terms_of(inp) for inp in inputs]
    passes = _gate_passes(inputs, roads, prepared, _passthrough_candidates(inputs, roads, rows_ok))
    out = []
    for i, inp in enumerate(inputs):
        lo, hi = offsets[i], offsets[i + 1]
        road = roads[i]
        if passes[i]:
            h = h_list[lo:hi]
            out.append({"barriers": h, "road_barriers": list(road.h) if road is not None else [],
                        "min_h": min(h) if h else None, "accel_mps2": float(inp.nominal[0]),
                        "steer_rad": inp.nominal_steer_rad, "status": "passthrough", "active": []})
            continue
        b_i = _slice(barrier, lo, hi) if barrier is not None and hi > lo else None
        r_i = risky[lo:hi] if risky is not None and hi > lo else None
        t_i = _slice(terms, lo, hi) if terms is not None and hi > lo and any_risky[i] else None
        qp = build_qp(inp, t_i, r_i, road) if inp.mode != "off" else None
        out.append(decide(inp, Assembled(barrier=b_i, road=road, qp=qp)))
    return out


def _risky_rows_hold(inputs: list[RevisionInput], terms: ObstacleTerms, risky: np.ndarray,
                     offsets: list[int], counts: list[int]) -> list[bool]:
    """Per vehicle: the nominal satisfies every obstacle row its QP would have (eq. (d cbf) and, with
    ``params.feasibility``, eq. (ob fs cons) of each risky obstacle), to the passthrough tolerance.

    ``core._satisfied``'s arithmetic, row by row (``g0 u0 + g1 u1 <= b + tol max(1, |b|)``), which it
    uses up to ``_SMALL_ROWS`` rows; a vehicle with more rows (or rows in another shape) gets ``False``
    and takes the full path, where ``_satisfied`` decides with a matrix product."""
    n = len(inputs)
    owner = np.repeat(np.arange(n), counts)
    u0 = np.array([inp.nominal for inp in inputs])[owner]
    tol = np.array([inp.params.tolerance for inp in inputs])[owner]
    feas = np.array([inp.params.feasibility for inp in inputs])[owner]

    def holds(G: np.ndarray, b: np.ndarray) -> np.ndarray:
        return G[:, 0] * u0[:, 0] + G[:, 1] * u0[:, 1] <= b + tol * np.maximum(1.0, np.abs(b))

    fails = risky & (~holds(terms.cbf_G, terms.cbf_b) | (feas & ~holds(terms.fs_G, terms.fs_b)))
    n_risky = np.bincount(owner[risky], minlength=n)
    n_fail = np.bincount(owner[fails], minlength=n)
    out = []
    for i, inp in enumerate(inputs):
        rows = int(n_risky[i]) * (2 if inp.params.feasibility else 1) + 2
        out.append(bool(n_fail[i] == 0 and rows <= _SMALL_ROWS and inp.nominal.shape == (2,)))
    return out


def _gate_prepared(inputs: list[RevisionInput], obs: np.ndarray, ego_rows: np.ndarray, offsets: list[int],
                   counts: list[int]) -> list[tuple[int, np.ndarray] | None]:
    """``core._Gate``'s set-up for every vehicle in one pass over all obstacle rows: the horizon
    (``gatekeeper.horizon_steps``: the stop, the standing time and the nearest oncoming car's arrival) and
    the obstacles that can come near before then. The same elementwise arithmetic as one vehicle at a
    time; per-vehicle parts (the stop time, the maximum over the oncoming rows) in the same Python.
    ``None`` for a vehicle without obstacles or with rows lacking the tracker's columns (``_Gate`` then
    sets itself up)."""
    prm = GATEKEEPER
    n = len(inputs)
    if obs.shape[1] != len(TRACKED_OBSTACLE_COLUMNS):
        return [None] * n
    owner = np.repeat(np.arange(n), counts)
    speed = np.hypot(obs[:, 5], obs[:, 6])
    heading = np.arctan2(obs[:, 6], obs[:, 5])
    moving = moving_mask(obs, prm)
    cos_rel = np.cos(heading - ego_rows[:, 2])
    onc = moving & (cos_rel <= -math.cos(prm.follower_angle_rad))
    # gatekeeper.oncoming_mask's road test, for the few rows it projects (heading > 90 deg away)
    maybe = moving & ~onc & (cos_rel <= 0.0)
    if maybe.any():
        for i, inp in enumerate(inputs):
            lo, hi = offsets[i], offsets[i + 1]
            if inp.road is not None and hi > lo and maybe[lo:hi].any():
                onc[lo:hi] = oncoming_mask(float(inp.ego[2]), obs[lo:hi, 0], obs[lo:hi, 1], heading[lo:hi],
                                           moving[lo:hi], prm, inp.road.path)
    dist = np.hypot(obs[:, 0] - ego_rows[:, 0], obs[:, 1] - ego_rows[:, 1])
    arrive = np.where(onc, dist / np.maximum(speed + prm.sigma_k * obs[:, 9], 1e-3), -np.inf)
    # gatekeeper.horizon_steps for every vehicle: the same operations elementwise, in the same order
    ego_speed = np.array([float(inp.ego[3]) for inp in inputs])
    brake = np.array([-inp.limits.accel_min_mps2 for inp in inputs])
    stop_s = prm.hold_s + 2.0 * prm.lag_s + np.maximum(ego_speed, 0.0) / np.maximum(brake, 1e-3)
    stand_s = np.full(n, prm.standing_s)
    has = np.flatnonzero(np.diff(offsets) > 0)  # vehicles with obstacle rows: their rows, segment by segment
    if has.size:
        starts = np.asarray(offsets, dtype=np.int64)[has]
        onc_any = np.logical_or.reduceat(onc, starts)
        latest = np.maximum.reduceat(arrive, starts)
        late = has[onc_any]
        stand_s[late] = prm.standing_s + np.maximum(latest[onc_any] - stop_s[late], 0.0)
    steps_v = np.maximum(1, np.ceil(np.minimum(stop_s + stand_s, prm.max_horizon_s) / prm.dt_s))
    steps = steps_v.astype(np.int64).tolist()
    horizon = (steps_v * prm.dt_s)[owner]
    speed_o = np.hypot(obs[:, 5], obs[:, 6]) + prm.sigma_k * obs[:, 9]
    half_diag = np.array([0.5 * math.hypot(float(inp.ego[4]), float(inp.ego[5])) for inp in inputs])[owner]
    speed_e = np.array([max(float(inp.ego[3]), 0.0) + max(inp.limits.accel_max_mps2, 0.0) * prm.hold_s
                        for inp in inputs])[owner]
    reach = (half_diag + 0.5 * np.hypot(obs[:, 2], obs[:, 3]) * (1.0 + prm.lateral_ratio)
             + (speed_e + speed_o) * horizon + 0.5 * np.maximum(np.hypot(obs[:, 7], obs[:, 8]), 0.0)
             * horizon * horizon)
    near = dist <= reach
    # Each vehicle's near rows as a slice of one gathered array (in row order, as obs[lo:hi][near[lo:hi]]).
    near_obs = obs[near]
    cut = np.concatenate([[0], np.cumsum(near)])[offsets].tolist()
    return [(steps[i], near_obs[cut[i]:cut[i + 1]]) if offsets[i + 1] > offsets[i] else None
            for i in range(n)]


def _rows_of(offsets: list[int], members: list[int]) -> np.ndarray:
    """The obstacle rows of these vehicles, in order."""
    if len(members) == len(offsets) - 1 or members == list(range(members[0], members[-1] + 1)):
        return np.arange(offsets[members[0]], offsets[members[-1] + 1])
    return np.concatenate([np.arange(offsets[i], offsets[i + 1]) for i in members])


def _take(nt, rows: np.ndarray):
    return type(nt)(*(field[rows] for field in nt))


def _any_per_vehicle(risky: np.ndarray | None, offsets: list[int], n: int) -> list[bool]:
    """Whether each vehicle has a risky obstacle row."""
    if risky is None or not risky.size:
        return [False] * n
    owner = np.repeat(np.arange(n), np.diff(offsets))
    return (np.bincount(owner[risky], minlength=n) > 0).tolist()


def road_terms_many(inputs: list[RevisionInput]) -> list[RoadTerms | None]:
    """``core.road_terms_of`` of every input, the vehicles with a road in one compiled pass
    (:func:`revision_worker.road.road_terms_rows`: row by row the arithmetic of ``road_terms``)."""
    with_road = [i for i, inp in enumerate(inputs) if inp.road is not None]
    out: list[RoadTerms | None] = [None] * len(inputs)
    if not with_road:
        return out
    sel = [inputs[i] for i in with_road]
    rows = road_terms_rows([inp.road.path for inp in sel], np.array([inp.ego for inp in sel]),
                           [inp.road.left_m for inp in sel], [inp.road.right_m for inp in sel],
                           [inp.params.gamma for inp in sel])
    G = np.empty((len(sel), 2, 2))
    G[:, 0, 0] = -rows[:, 7]
    G[:, 0, 1] = -rows[:, 8]
    G[:, 1, 0] = rows[:, 7]
    G[:, 1, 1] = rows[:, 8]
    b = np.ascontiguousarray(rows[:, 9:11])
    make = RoadTerms._make  # positional: (s_m, d_m, mu_rad, curvature_1pm, heading_rad, h, G, b)
    for k, (i, r) in enumerate(zip(with_road, rows.tolist(), strict=True)):
        out[i] = make((r[0], r[1], r[2], r[3], r[4], (r[5], r[6]), G[k], b[k]))
    return out


def _passthrough_candidates(inputs: list[RevisionInput], roads: list[RoadTerms | None],
                            rows_ok: list[bool]) -> list[bool]:
    """Per vehicle, the first tests of ``core.decide``'s passthrough for the whole frame at once (mode not
    "off",
    obstacle rows hold, the nominal within the bounds and, in mode "full", satisfying the road rows to
    ``core._satisfied``'s tolerance, the same arithmetic elementwise); only these vehicles are offered the
    short-cut, which then asks the gatekeeper."""
    idx = [i for i, inp in enumerate(inputs) if rows_ok[i] and inp.mode != "off"]
    out = [False] * len(inputs)
    if not idx:
        return out
    tan_of: dict[float, float] = {}
    lims = [inputs[i].limits for i in idx]
    t_max = np.array([tan_of.setdefault(lm.steer_max_rad, math.tan(lm.steer_max_rad)) for lm in lims])
    u0 = np.array([inputs[i].nominal for i in idx])
    a0, t0 = u0[:, 0], u0[:, 1]
    ok = ((np.array([lm.accel_min_mps2 for lm in lims]) <= a0) & (a0 <= np.array([lm.accel_max_mps2
                                                                                   for lm in lims]))
          & (-t_max <= t0) & (t0 <= t_max))
    full_road = [k for k, i in enumerate(idx) if roads[i] is not None and inputs[i].mode == "full"]
    if full_road:
        G = np.array([roads[idx[k]].G for k in full_road])
        b = np.array([roads[idx[k]].b for k in full_road])
        tol = np.array([inputs[idx[k]].params.tolerance for k in full_road])[:, None]
        a, t = a0[full_road][:, None], t0[full_road][:, None]
        holds = (G[:, :, 0] * a + G[:, :, 1] * t <= b + tol * np.maximum(1.0, np.abs(b))).all(axis=1)
        ok[full_road] &= holds
    for k in np.flatnonzero(ok).tolist():
        out[idx[k]] = True
    return out


def _gate_passes(inputs: list[RevisionInput], roads: list[RoadTerms | None],
                 prepared: list[tuple[int, np.ndarray] | None], candidate: list[bool]) -> list[bool]:
    """The last test of the first branch of ``core.decide`` for the candidates of
    :func:`_passthrough_candidates`: the gatekeeper verifies the nominal (``_Gate(inp, road).ok(a0, t0)``).
    Per vehicle ``True``: the nominal passes unchanged; ``False``: the full path (which checks it all again).

    A vehicle with nothing near enough to check (no obstacles, or none left by the gate's distance bound)
    passes without a kernel call, as in ``_Gate``; the vehicles on a road are checked in one call of the
    kernel over all of them (:func:`revision_worker.gate_batch_kernel.check_each`: ``check`` itself, with
    the arguments ``_Gate`` gives it); the rest (no road, no kernel) through ``_Gate``."""
    out = list(candidate)
    batch: list[int] = []
    for i, ok in enumerate(candidate):
        inp = inputs[i]
        if not ok or not inp.params.gatekeeper:
            continue
        prep = prepared[i]
        if inp.obstacles.shape[0] == 0 or (prep is not None and prep[1].shape[0] == 0):
            continue  # ``_Gate`` verifies every candidate without a kernel call
        if prep is not None and roads[i] is not None and _gate_kernel is not None and core.USE_KERNEL:
            batch.append(i)
        else:
            a0, t0 = inp.nominal.tolist()
            out[i] = _Gate(inp, roads[i], prep).ok(a0, t0)
    if batch:
        sel = [inputs[i] for i in batch]
        verified = _gate_kernel.check_each(
            np.array([inp.ego for inp in sel]), [inp.limits.accel_min_mps2 for inp in sel],
            [float(inp.nominal[0]) for inp in sel], [float(inp.nominal[1]) for inp in sel],
            [prepared[i][1] for i in batch], [inp.road.path for inp in sel], core._KERNEL_PARAMS,
            [_lateral_speed_mps(inp, roads[i]) for i, inp in zip(batch, sel, strict=True)],
            [inp.limits.steer_max_rad for inp in sel], [roads[i].mu_rad for i in batch],
            [prepared[i][0] for i in batch], [inp.road.lane_lines_m for inp in sel],
            [core.backup_return_d_m(inp, roads[i]) for i, inp in zip(batch, sel, strict=True)])
        for i, ok in zip(batch, verified.tolist(), strict=True):
            out[i] = ok
    return out
