"""The QP of eq. (whole cbf) and its PIQP solve.

``min (u - u0)^T Q (u - u0)  s.t.  G u <= b,  u_min <= u <= u_max`` with ``u = [a, tan(delta)]``.
As PIQP's dense form: ``P = 2Q``, ``c = -2 Q u0``, ``G u <= h_u`` one-sided (``h_l`` left out: with
``h_l = -1e9`` PIQP 0.7 was seen to stop at its iteration limit on a trivially feasible 2-row problem).

PIQP 0.7 facts that shape this module (``../shared/notes/piqp.md``): always pass keywords to ``setup``
(the positional order builds a different problem); ``update`` reuses memory only when the dimensions stay
the same, so one solver is kept per row count (and Q) and only updated after its first setup. Rows are
*not* padded to a fixed count: padding rows with ``G = 0, h_u = 1e9`` made PIQP 0.7 stop at its iteration
limit on feasible problems (seen in ``tests/test_revise.py``'s oracle test), and a row count is at most
``2 * risky obstacles + 2``, so a solver per count is cheap. A ``solve()`` after a ``setup()`` that raised
can crash the process, so shapes are checked before and a solver whose setup failed is thrown away.
"""

from __future__ import annotations

import threading

import numpy as np
import piqp

SOLVE_COUNT = [0]  # PIQP solves so far in this process (benchmarks compare a revision with its solves)


class QpSolver:
    """PIQP dense solvers, one per (row count, Q) and per thread, set up once and then only updated."""

    def __init__(self) -> None:
        self._local = threading.local()

    def _solver(self, rows: int, q_diag: tuple[float, ...], G: np.ndarray, h_u: np.ndarray,
                c: np.ndarray, x_l: np.ndarray, x_u: np.ndarray) -> tuple[piqp.DenseSolver, bool]:
        cache = getattr(self._local, "solvers", None)
        if cache is None:
            cache = self._local.solvers = {}
        key = (rows, q_diag)
        solver = cache.get(key)
        if solver is not None:
            return solver, False
        solver = piqp.DenseSolver()
        solver.settings.verbose = False
        solver.settings.compute_timings = False
        P = np.asfortranarray(np.diag([2.0 * q for q in q_diag]))
        solver.setup(P=P, c=c, G=G, h_u=h_u, x_l=x_l, x_u=x_u)
        cache[key] = solver
        return solver, True

    def solve(self, u0: np.ndarray, q_diag: tuple[float, ...], G: np.ndarray, b: np.ndarray,
              u_min: np.ndarray, u_max: np.ndarray) -> tuple[np.ndarray | None, int]:
        """Solve ``min (u-u0)' diag(q) (u-u0)  s.t.  G u <= b, u_min <= u <= u_max``.

        Returns ``(u, status)`` with ``u = None`` unless PIQP reports solved.
        """
        rows, n = G.shape[0], len(q_diag)
        if G.shape != (rows, n) or b.shape != (rows,) or u0.shape != (n,) or u_min.shape != (n,) \
                or u_max.shape != (n,):
            raise ValueError(f"QP shapes do not match: G {G.shape}, b {b.shape}, u0 {u0.shape}, n {n}")
        if rows == 0:  # Q is diagonal, so the box-constrained minimiser is the clipped nominal
            return np.clip(u0, u_min, u_max), int(piqp.PIQP_SOLVED)
        G_f = np.asfortranarray(G)  # float64 already (built by numpy from floats); PIQP wants F order
        c = -2.0 * np.asarray(q_diag) * u0
        try:
            solver, fresh = self._solver(rows, q_diag, G_f, b, c, u_min, u_max)
        except Exception:  # a failed setup must never be solved (segfault): drop it
            return None, piqp.PIQP_INVALID_SETTINGS
        if not fresh:
            solver.update(c=c, G=G_f, h_u=b, x_l=u_min, x_u=u_max)
        SOLVE_COUNT[0] += 1
        status = solver.solve()
        if status != piqp.PIQP_SOLVED and not fresh:
            # An updated solver carries state from its earlier problems: on a borderline problem it was
            # seen to stop at its iteration limit (-1) where a fresh one reports it infeasible (-2), so the
            # answer depended on what the process had solved before (revise vs revise_many, a replay vs
            # the live run). An unsolved problem is re-solved by a fresh solver: history-free, and only
            # on the fallback path, which costs several solves anyway.
            self._local.solvers.pop((rows, q_diag), None)
            try:
                solver, _ = self._solver(rows, q_diag, G_f, b, c, u_min, u_max)
            except Exception:
                return None, piqp.PIQP_INVALID_SETTINGS
            SOLVE_COUNT[0] += 1
            status = solver.solve()
        if status != piqp.PIQP_SOLVED:
            return None, int(status)
        return np.array(solver.result.x, dtype=np.float64), int(status)
