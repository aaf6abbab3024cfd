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
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from revision_worker.barrier import BarrierState, ObstacleTerms, barrier_state, constraint_rows
from revision_worker.core import (
    _NO_GATE,
    _SMALL_ROWS,
    GATEKEEPER,
    Assembled,
    _Gate,
    _satisfied,
    build_qp,
    class_k_gains,
    decide,
    risky_obstacles,
    road_terms_of,
)
from revision_worker.gatekeeper import oncoming_mask
from revision_worker.request import RevisionInput, RevisionParams, parse_request
from revisor.geometry import TRACKED_OBSTACLE_COLUMNS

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

        ego_rows = np.repeat(np.stack([inputs[i].ego for i in owners]), rep, axis=0)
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
    out = []
    for i, inp in enumerate(inputs):
        lo, hi = offsets[i], offsets[i + 1]
        road = road_terms_of(inp)
        if inp.mode != "off" and rows_ok[i]:
            resp = _passthrough(inp, road, h_list[lo:hi], prepared[i])
            if resp is not None:
                out.append(resp)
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
    moving = speed > 1e-3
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
    steps = []
    for i, inp in enumerate(inputs):
        lo, hi = offsets[i], offsets[i + 1]
        accel_min = inp.limits.accel_min_mps2
        stop_s = prm.hold_s + 2.0 * prm.lag_s + max(float(inp.ego[3]), 0.0) / max(-accel_min, 1e-3)
        stand_s = prm.standing_s
        if hi > lo and onc[lo:hi].any():
            stand_s = max(stand_s, float(np.max(arrive[lo:hi])) - stop_s)
        steps.append(max(1, math.ceil(min(stop_s + stand_s, prm.max_horizon_s) / prm.dt_s)))
    horizon = (np.array(steps, dtype=np.float64) * prm.dt_s)[owner]
    speed_o = np.hypot(obs[:, 5], obs[:, 6]) + prm.sigma_k * obs[:, 9]
    half_diag = np.array([0.5 * math.hypot(float(inp.ego[4]), float(inp.ego[5])) for inp in inputs])[owner]
    speed_e = np.array([max(float(inp.ego[3]), 0.0) + max(inp.limits.accel_max_mps2, 0.0) * prm.hold_s
                        for inp in inputs])[owner]
    reach = (half_diag + 0.5 * np.hypot(obs[:, 2], obs[:, 3]) * (1.0 + prm.lateral_ratio)
             + (speed_e + speed_o) * horizon + 0.5 * np.maximum(np.hypot(obs[:, 7], obs[:, 8]), 0.0)
             * horizon * horizon)
    near = dist <= reach
    out: list[tuple[int, np.ndarray] | None] = []
    for i in range(n):
        lo, hi = offsets[i], offsets[i + 1]
        out.append((steps[i], obs[lo:hi][near[lo:hi]]) if hi > lo else None)
    return out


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


def _passthrough(inp: RevisionInput, road, h: list[float],
                 prepared: tuple[int, np.ndarray] | None) -> dict[str, Any] | None:
    """The first branch of ``core.decide`` for a vehicle whose obstacle rows the nominal already satisfies
    (:func:`_risky_rows_hold`): the nominal unchanged if it is within the bounds, satisfies the road rows
    and the gatekeeper verifies it; ``None`` otherwise (the caller takes the full path)."""
    lim = inp.limits
    a0, t0 = inp.nominal.tolist()
    t_max = math.tan(lim.steer_max_rad)
    if not (lim.accel_min_mps2 <= a0 <= lim.accel_max_mps2 and -t_max <= t0 <= t_max):
        return None
    if road is not None and inp.mode == "full" and not _satisfied(road.G, road.b, inp.nominal,
                                                                   inp.params.tolerance):
        return None
    gate = _Gate(inp, road, prepared) if inp.params.gatekeeper else _NO_GATE
    if not gate.ok(a0, t0):
        return None
    return {"barriers": h, "road_barriers": list(road.h) if road is not None else [],
            "min_h": min(h) if h else None, "accel_mps2": a0, "steer_rad": inp.nominal_steer_rad,
            "status": "passthrough", "active": []}
