"""The gatekeeper's compiled check (:func:`revision_worker.gatekeeper_kernel.check`, unchanged) for many
vehicles in one call: one candidate each, every vehicle with its own road, obstacles and horizon.

Why: a passthrough vehicle's check is one kernel call, and the call itself (building the ``_Gate``, the
argument arrays, numba's dispatch of 20 arguments) cost as much as the check; ``revise_many`` checks all
of a frame's passthrough candidates through here instead. The verdicts are the kernel's own (the loop
calls ``check`` with each vehicle's arguments exactly as ``core._Gate`` passes them); the batch
equivalence tests compare every response with ``revise`` one by one.

The compiled loop itself (:func:`revision_worker.gatekeeper_kernel.check_each`) lives in the kernel's own
file: numba's cache keys a function's machine code on its own file only, so a loop compiled here with
``cache=True`` kept running the ``check`` of the day it was cached after ``gatekeeper_kernel.py`` changed
(tested: ``tests/test_gatekeeper_kernel.py::test_cached_kernels_call_only_their_own_file``).
"""

from __future__ import annotations

import numpy as np

from revision_worker.gatekeeper import GatekeeperParams
from revision_worker.gatekeeper_kernel import check_each as _check_each
from revision_worker.gatekeeper_kernel import params_vector
from revision_worker.road_kernel import PathSlots
from revisor.reference_path import ReferencePath

__all__ = ["RoadArrays", "check_each", "preload", "warm_up"]


class RoadArrays(PathSlots):
    """Paths' :meth:`ReferencePath.arrays` concatenated (the store of ``road_kernel.PathSlots``)."""

    def _pack(self, path: ReferencePath) -> tuple[tuple, int]:
        parts = path.arrays()
        return parts, parts[2].shape[0]

    def arrays(self) -> tuple:
        """``(starts, dirs, lens, heads, cums, seg_off, vert_off, closed, length)``."""
        return super().arrays()

    def _concat(self, parts: list[tuple]) -> tuple:
        seg_off = np.zeros(len(parts) + 1, dtype=np.int64)
        seg_off[1:] = np.cumsum([a[2].shape[0] for a in parts])
        vert_off = np.zeros(len(parts) + 1, dtype=np.int64)
        vert_off[1:] = np.cumsum([a[3].shape[0] for a in parts])
        return (np.ascontiguousarray(np.concatenate([a[0] for a in parts])),
                np.ascontiguousarray(np.concatenate([a[1] for a in parts])),
                np.concatenate([a[2] for a in parts]), np.concatenate([a[3] for a in parts]),
                np.concatenate([a[4] for a in parts]), seg_off, vert_off,
                np.array([a[5] for a in parts], dtype=np.bool_),
                np.array([a[6] for a in parts], dtype=np.float64))


_ROADS = RoadArrays()


def check_each(ego: np.ndarray, accel_min: np.ndarray, cand_a: np.ndarray, cand_t: np.ndarray,
               obs: list[np.ndarray], paths: list[ReferencePath], params: np.ndarray, lateral: np.ndarray,
               steer_max: np.ndarray, heading_error: np.ndarray, steps: np.ndarray,
               lanes: list[tuple[float, ...]] | None = None, return_d: list[float] | None = None
               ) -> np.ndarray:
    """Per vehicle (rows of ``ego``, one entry each in the other arguments; ``obs`` each vehicle's
    obstacle rows, ``paths`` its road, ``lanes`` its road's lane lines, ``None``: none known;
    ``return_d`` the offset its backup returns to, ``None`` or NaN: none): whether ``check`` verifies its
    one candidate."""
    n = ego.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    if n == 0:
        return out
    n_lanes = np.array([len(x) for x in lanes] if lanes is not None else [0] * n, dtype=np.int64)
    lanes_2d = np.zeros((n, max(int(n_lanes.max()), 1)))
    for v in np.flatnonzero(n_lanes).tolist():
        lanes_2d[v, :n_lanes[v]] = lanes[v]  # type: ignore[index]
    path_of, (starts, dirs, lens, heads, cums, seg_off, vert_off, closed, length) = _ROADS.lookup(paths)
    obs_off = np.zeros(n + 1, dtype=np.int64)
    obs_off[1:] = np.cumsum([o.shape[0] for o in obs])
    _check_each(np.ascontiguousarray(ego, dtype=np.float64), np.asarray(accel_min, dtype=np.float64),
                np.asarray(cand_a, dtype=np.float64), np.asarray(cand_t, dtype=np.float64),
                np.ascontiguousarray(np.concatenate(obs), dtype=np.float64), obs_off, path_of, starts, dirs,
                lens, heads, cums, seg_off, vert_off, closed, length, params,
                np.asarray(lateral, dtype=np.float64), np.asarray(steer_max, dtype=np.float64),
                np.asarray(heading_error, dtype=np.float64), np.asarray(steps, dtype=np.int64), lanes_2d,
                n_lanes, np.full(n, np.nan) if return_d is None else np.asarray(return_d, dtype=np.float64),
                out)
    return out


def preload(paths: list[ReferencePath]) -> None:
    """Add these paths (e.g. every road window of a map, at start-up) to the store that
    :func:`check_each` uses, so that no control cycle rebuilds it."""
    _ROADS.lookup(paths)


def warm_up() -> None:
    """Compile (or load from the cache) now, on a tiny scene, not in the first control cycle."""
    path = ReferencePath([[-10.0, 0.0], [100.0, 0.0]])
    ego = np.array([[0.0, 0.0, 0.0, 10.0, 4.5, 1.8, 2.7, np.nan]])
    obs = np.array([[30.0, 0.0, 4.5, 1.8, 0.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    check_each(ego, np.array([-6.0]), np.array([0.0]), np.array([0.0]), [obs], [path],
               params_vector(GatekeeperParams()), np.array([0.0]), np.array([0.5]), np.array([0.0]),
               np.array([40]), [(1.75,)])


warm_up()
