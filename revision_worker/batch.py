"""``revise_many``: the revision of many vehicles at once, identical in result to ``revise`` one by one.

A fleet worker revises every vehicle once per perception frame. Called one at a time, ``revise`` spends
most of its time in numpy's fixed per-call overhead (a few dozen array operations on a handful of
obstacles). Here every (vehicle, obstacle) pair of the frame is one row of the *same* arrays, so eq. (bf)
and the rows of eqs. (d cbf), (ob fs cons) cost one vectorised pass for the whole fleet; then each vehicle
gets its own road rows, passthrough check and, only when needed, its own PIQP solve, through exactly the
code ``revise`` uses (``core.build_qp`` and ``core.decide``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from revision_worker.barrier import BarrierState, ObstacleTerms, barrier_state, constraint_rows
from revision_worker.core import Assembled, build_qp, class_k_gains, decide, risky_obstacles, road_terms_of
from revision_worker.request import RevisionInput, parse_request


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
            # Gains per vehicle through the one rule of ``revise`` (``core.class_k_gains``), on each
            # vehicle's slice of the rows.
            for p, i in zip(prm, owners, strict=True):
                lo, hi = offsets[i], offsets[i + 1]
                g1, g2 = class_k_gains(p, a_min[lo:hi], ego_rows[lo:hi, 3], _slice(barrier, lo, hi),
                                       ego_rows[lo:hi, 6], tan_max[lo:hi])
                alpha1[lo:hi], alpha2[lo:hi] = g1, g2
            terms = constraint_rows(barrier, ego_rows[:, 3], ego_rows[:, 6], accel_min_mps2=a_min,
                                    accel_max_mps2=per_row([lm.accel_max_mps2 for lm in lim]),
                                    alpha1=alpha1, alpha2=alpha2, beta=per_row([p.beta for p in prm]))
    out = []
    for i, inp in enumerate(inputs):
        lo, hi = offsets[i], offsets[i + 1]
        b_i = _slice(barrier, lo, hi) if barrier is not None and hi > lo else None
        r_i = risky[lo:hi] if risky is not None and hi > lo else None
        t_i = _slice(terms, lo, hi) if terms is not None and hi > lo and r_i is not None and r_i.any() \
            else None
        road = road_terms_of(inp)
        qp = build_qp(inp, t_i, r_i, road) if inp.mode != "off" else None
        out.append(decide(inp, Assembled(barrier=b_i, road=road, qp=qp)))
    return out
