"""The road projection and the road rows compiled with numba:
:meth:`revisor.reference_path.ReferencePath.project` and :func:`revision_worker.road.road_terms` as plain
loops on the path's packed arrays (:meth:`ReferencePath.packed`).

Why compiled: every vehicle of every cycle is projected on its road twice (the road window of
``RoadWindows.road_for`` and eq. (road cons) on the window), and the pure-Python projection plus the
road rows cost ~14 µs per vehicle, a quarter of a passthrough vehicle's cost. Here a call costs about
numba's dispatch (~1 µs).

Same arithmetic, in the same order, as the Python code: the same grid (the cell's candidate segments in
ascending order, the first nearest one kept), the exhaustive search when the nearest candidate is farther
than a cell, the same interpolation and extrapolation past an open path's ends. ``ReferencePath.project``
stays the reference (``tests/test_road_kernel.py`` compares both on straight, curved and closed paths and
points beyond the ends).

Compiled once per machine (``cache=True``) and loaded at import by :func:`warm_up`, so no control cycle
waits for the compiler. The per-point helpers only read arrays and are compiled without numba's reference
counting (``_nrt=False``: no atomic incref/decref of each array argument per call, see
:mod:`revision_worker.gatekeeper_kernel`).
"""

from __future__ import annotations

import math
import threading
import weakref

import numpy as np
from numba import njit

from revisor.reference_path import GRID_KEY_BASE, GRID_KEY_LIMIT, Projection, ReferencePath

__all__ = ["PathSlots", "PathStore", "preload", "project", "road_terms_many", "road_terms_tuple", "warm_up"]

_MIN_METRIC = 0.1  # revision_worker.road._MIN_METRIC (1 - d kappa kept away from 0)
_TWO_PI = 2.0 * math.pi


@njit(cache=True)
def _wrap(angle):
    """``reference_path.wrap_angle``: Python's float ``%`` (numba keeps its sign rule)."""
    return (angle + math.pi) % _TWO_PI - math.pi


@njit(cache=True, _nrt=False)
def _nearest(x, y, tab, keys, starts, items, cell):
    """Index of the nearest segment: the grid cell's candidates if the best is within a cell, else all."""
    n_keys = keys.shape[0]
    if n_keys:
        fx = np.floor(x / cell)  # a float: a point far out must not overflow the int conversion
        fy = np.floor(y / cell)
        if abs(fx) < GRID_KEY_LIMIT and abs(fy) < GRID_KEY_LIMIT:
            key = np.int64(fx) * GRID_KEY_BASE + np.int64(fy)
            j = np.searchsorted(keys, key)
            if j < n_keys and keys[j] == key:
                best = -1
                best_d2 = np.inf
                for m in range(starts[j], starts[j + 1]):
                    k = items[m]
                    rx = x - tab[k, 0]
                    ry = y - tab[k, 1]
                    ux = tab[k, 2]
                    uy = tab[k, 3]
                    seg_len = tab[k, 4]
                    t = rx * ux + ry * uy
                    t = 0.0 if t < 0.0 else seg_len if t > seg_len else t
                    dx = rx - t * ux
                    dy = ry - t * uy
                    d2 = dx * dx + dy * dy
                    if d2 < best_d2:
                        best = k
                        best_d2 = d2
                if best_d2 <= cell * cell:
                    return best
    # ReferencePath._nearest_segment_exhaustive (np.argmin: the first of equal minima)
    best = 0
    best_d2 = np.inf
    for k in range(tab.shape[0]):
        rx = x - tab[k, 0]
        ry = y - tab[k, 1]
        along = rx * tab[k, 2] + ry * tab[k, 3]
        along = min(max(along, 0.0), tab[k, 4])
        dx = rx - along * tab[k, 2]
        dy = ry - along * tab[k, 3]
        d2 = dx * dx + dy * dy
        if d2 < best_d2 or k == 0:
            best = k
            best_d2 = d2
    return best


@njit(cache=True, _nrt=False)
def _project(x, y, tab, keys, starts, items, cell, closed):
    """``(s, d, heading (wrapped), curvature, segment)``: ``ReferencePath._frenet_on_segment``."""
    i = _nearest(x, y, tab, keys, starts, items, cell)
    sx = tab[i, 0]
    sy = tab[i, 1]
    ux = tab[i, 2]
    uy = tab[i, 3]
    seg_len = tab[i, 4]
    along = (x - sx) * ux + (y - sy) * uy
    along_c = min(max(along, 0.0), seg_len)
    d = -(x - sx) * uy + (y - sy) * ux
    f = along_c / seg_len
    heading = tab[i, 5] + f * (tab[i, 6] - tab[i, 5])
    kappa = tab[i, 7] + f * (tab[i, 8] - tab[i, 7])
    extrapolate = not closed and ((i == 0 and along < 0.0) or (i == tab.shape[0] - 1 and along > seg_len))
    s = tab[i, 9] + (along if extrapolate else along_c)
    return s, d, _wrap(heading), kappa, i


@njit(cache=True, _nrt=False)
def _road_terms(x, y, yaw, speed, length, width, wheelbase, left, right, gamma, tab, keys, starts, items,
                cell, closed):
    """``revision_worker.road.road_terms`` as a flat tuple:
    ``(s, d, mu, kappa, heading, h_r0, h_r1, c_a, c_t, b0, b1)`` with ``G = [[-c_a, -c_t], [c_a, c_t]]``."""
    s, d, heading, kappa, _ = _project(x, y, tab, keys, starts, items, cell, closed)
    mu = _wrap(yaw - heading)
    sin_mu = math.sin(mu)
    cos_mu = math.cos(mu)
    half_l = 0.5 * length
    extent = 0.5 * width * abs(cos_mu) + half_l * abs(sin_mu) + 0.5 * half_l * half_l * abs(kappa)
    h_r0 = d - (right + extent)
    h_r1 = (left - extent) - d
    d_dot = speed * sin_mu
    metric = max(1.0 - d * kappa, _MIN_METRIC)
    drift = -kappa * speed * speed * cos_mu * cos_mu / metric
    c_a = sin_mu
    c_t = speed * speed * cos_mu / wheelbase
    g2 = gamma * gamma
    b0 = drift + 2.0 * gamma * d_dot + g2 * h_r0
    b1 = -drift - 2.0 * gamma * d_dot + g2 * h_r1
    return s, d, mu, kappa, heading, h_r0, h_r1, c_a, c_t, b0, b1


def project(path: ReferencePath, x_m: float, y_m: float) -> Projection:
    """:meth:`ReferencePath.project`, compiled (``ValueError`` for a non-finite point, as there)."""
    x_m, y_m = float(x_m), float(y_m)
    if not (math.isfinite(x_m) and math.isfinite(y_m)):
        raise ValueError(f"cannot project a non-finite point ({x_m}, {y_m})")
    s, d, heading, kappa, seg = _project(x_m, y_m, *path.packed())
    return Projection(s_m=s, d_m=d, heading_rad=heading, curvature_1pm=kappa, segment=seg)


def road_terms_tuple(path: ReferencePath, left_m: float, right_m: float, x_m: float, y_m: float,
                     yaw_rad: float, speed_mps: float, length_m: float, width_m: float, wheelbase_m: float,
                     gamma: float) -> tuple[float, ...]:
    """:func:`_road_terms` for one ego (floats in, the flat tuple out)."""
    return _road_terms(float(x_m), float(y_m), float(yaw_rad), float(speed_mps), float(length_m),
                       float(width_m), float(wheelbase_m), float(left_m), float(right_m), float(gamma),
                       *path.packed())


@njit(cache=True)
def _road_terms_many(slot, ego, left, right, gamma, tabs, seg_off, keys, key_off, starts, start_off, items,
                     item_off, cells, closed, out):
    """:func:`_road_terms` for every row of ``ego`` (x, y, yaw, speed, length, width, wheelbase first) on
    its path ``slot`` of the store's concatenated arrays; row ``v`` of ``out`` is its flat tuple."""
    for v in range(slot.shape[0]):
        p = slot[v]
        r = _road_terms(ego[v, 0], ego[v, 1], ego[v, 2], ego[v, 3], ego[v, 4], ego[v, 5], ego[v, 6], left[v],
                        right[v], gamma[v], tabs[seg_off[p]:seg_off[p + 1]], keys[key_off[p]:key_off[p + 1]],
                        starts[start_off[p]:start_off[p + 1]], items[item_off[p]:item_off[p + 1]], cells[p],
                        closed[p])
        for j in range(11):
            out[v, j] = r[j]


@njit(cache=True, _nrt=False)
def _offsets_src(r, s, closed, length, zone_off, zone_from, zone_to, zone_has_left, zone_has_right):
    """``revisor.maps.Road.offsets_at`` as the sources of (left, right): the index of the zone that set
    each (the last one containing ``s``), -1 for the road's default."""
    if closed:
        s = s % length
    src_l = -1
    src_r = -1
    for z in range(zone_off[r], zone_off[r + 1]):
        if zone_from[z] <= s <= zone_to[z]:
            if zone_has_left[z]:
                src_l = z
            if zone_has_right[z]:
                src_r = z
    return src_l, src_r


@njit(cache=True)
def _road_at_many(xs, ys, road_slot, road_len, road_left, road_right, zone_off, zone_from, zone_to,
                  zone_left, zone_right, zone_has_left, zone_has_right, win_count, back, stride, tabs,
                  seg_off, keys, key_off, starts, start_off, items, item_off, cells, closed, out_road,
                  out_left, out_right, out_win):
    """``revisor.maps.RoadMap.road_at`` + ``RoadWindows.road_for`` for every point: the road (first in
    order whose drivable area contains the point, else the nearest), the sources of its offsets at the
    point's arc length (:func:`_offsets_src`) and the window index."""
    n_roads = road_slot.shape[0]
    for v in range(xs.shape[0]):
        best_r = -1
        best_out = np.inf
        best_s = 0.0
        for r in range(n_roads):
            p = road_slot[r]
            s, d, _, _, _ = _project(xs[v], ys[v], tabs[seg_off[p]:seg_off[p + 1]],
                                     keys[key_off[p]:key_off[p + 1]], starts[start_off[p]:start_off[p + 1]],
                                     items[item_off[p]:item_off[p + 1]], cells[p], closed[p])
            length = road_len[r]
            if not closed[p] and not 0.0 <= s <= length:
                outside = max(-s, s - length)
            else:
                src_l, src_r = _offsets_src(r, s, closed[p], length, zone_off, zone_from, zone_to,
                                            zone_has_left, zone_has_right)
                left = zone_left[src_l] if src_l >= 0 else road_left[r]
                right = zone_right[src_r] if src_r >= 0 else road_right[r]
                outside = max(max(d - left, right - d), 0.0)
                if outside == 0.0:
                    best_r = r
                    best_s = s
                    break
            if best_r < 0 or outside < best_out:
                best_r = r
                best_out = outside
                best_s = s
        r = best_r
        p = road_slot[r]
        src_l, src_r = _offsets_src(r, best_s, closed[p], road_len[r], zone_off, zone_from, zone_to,
                                    zone_has_left, zone_has_right)
        out_road[v] = r
        out_left[v] = src_l
        out_right[v] = src_r
        k = 0
        if win_count[r] > 1:
            s0 = best_s - back
            if closed[p]:
                s0 = s0 % road_len[r]
            f = np.floor(s0 / stride)
            k = win_count[r] - 1 if f >= win_count[r] - 1 else 0 if f <= 0.0 else int(f)
        out_win[v] = k


class PathSlots:
    """Many paths' arrays concatenated, so that one kernel call serves a frame's vehicles, each on its own
    road window; what a path contributes (:meth:`_pack`) and how the parts are joined (:meth:`_concat`) is
    the subclass's.

    A path is added on first use, known by identity (a weak reference: the store keeps its arrays, not the
    path, so a harness building a road per run does not keep every road alive); the concatenation is
    rebuilt only after paths were added (a fleet's road windows are all added at start-up). Past
    ``max_segments`` (a few MB of arrays; a 200-car fleet map has ~11 000) it starts over."""

    def __init__(self, max_segments: int = 50_000) -> None:
        self.max_segments = max_segments
        self.lock = threading.Lock()  # held from slots() to arrays() (:meth:`lookup`): one store for both
        self._clear()

    def _clear(self) -> None:
        self._slot: dict[int, int] = {}  # id(path) -> slot, valid while the slot's weak reference is it
        self._refs: list[weakref.ref] = []
        self._parts: list[tuple] = []
        self._segments = 0
        self._arrays: tuple | None = None

    def _pack(self, path: ReferencePath) -> tuple[tuple, int]:
        """The path's own arrays and its number of segments."""
        raise NotImplementedError

    def _concat(self, parts: list[tuple]) -> tuple:
        """The concatenation of the paths' arrays, in slot order."""
        raise NotImplementedError

    def slots(self, paths: list[ReferencePath]) -> np.ndarray:
        """The store's slot of each path (added if new)."""
        out = np.empty(len(paths), dtype=np.int64)
        for attempt in range(2):  # a second pass (never clearing) only if the store started over
            restarted = False
            for i, path in enumerate(paths):
                k = self._slot.get(id(path))
                if k is None or self._refs[k]() is not path:  # new, or a dead path's id reused
                    parts, n = self._pack(path)
                    if attempt == 0 and self._segments + n > self.max_segments and self._refs:
                        self._clear()
                        restarted = True
                    k = self._slot[id(path)] = len(self._refs)
                    self._refs.append(weakref.ref(path))
                    self._parts.append(parts)
                    self._segments += n
                    self._arrays = None
                out[i] = k
            if not restarted:
                break
        return out

    def arrays(self) -> tuple:
        if self._arrays is None:
            self._arrays = self._concat(self._parts)
        return self._arrays

    def lookup(self, paths: list[ReferencePath]) -> tuple[np.ndarray, tuple]:
        """Each path's slot and the concatenation, under the store's lock (new paths are added first)."""
        with self.lock:
            return self.slots(paths), self.arrays()


class PathStore(PathSlots):
    """The paths' packed arrays (:meth:`ReferencePath.packed`) for the compiled projection and road rows."""

    def _pack(self, path: ReferencePath) -> tuple[tuple, int]:
        parts = path.packed()
        return parts, parts[0].shape[0]

    def arrays(self) -> tuple:
        """The concatenation: ``(tabs, seg_off, keys, key_off, starts, start_off, items, item_off, cells,
        closed)``, each path's own arrays at ``[off[p]:off[p + 1]]``."""
        return super().arrays()

    def _concat(self, parts: list[tuple]) -> tuple:
        packed = parts or [ReferencePath([[0.0, 0.0], [1.0, 0.0]]).packed()]

        def cat(j: int, dtype: type, width: int | None = None) -> tuple[np.ndarray, np.ndarray]:
            parts = [pk[j] for pk in packed]
            off = np.zeros(len(parts) + 1, dtype=np.int64)
            off[1:] = np.cumsum([len(a) for a in parts])
            empty = np.empty((0, width) if width else 0, dtype=dtype)
            return np.concatenate(parts).astype(dtype, copy=False) if parts else empty, off

        tabs, seg_off = cat(0, np.float64, 10)
        keys, key_off = cat(1, np.int64)
        starts, start_off = cat(2, np.int64)
        items, item_off = cat(3, np.int64)
        cells = np.array([pk[4] for pk in packed], dtype=np.float64)
        closed = np.array([pk[5] for pk in packed], dtype=np.bool_)
        return (tabs, seg_off, keys, key_off, starts, start_off, items, item_off, cells, closed)


_STORE = PathStore()


def road_terms_many(paths: list[ReferencePath], ego: np.ndarray, left_m: np.ndarray, right_m: np.ndarray,
                    gamma: np.ndarray) -> np.ndarray:
    """:func:`road_terms_tuple` for many egos at once (rows of ``ego``: x, y, yaw, speed, length, width,
    wheelbase, ...; one path each): an (n, 11) array of the flat tuples, row by row the same values."""
    out = np.empty((len(paths), 11))
    if len(paths):
        slot, arrays = _STORE.lookup(paths)
        _road_terms_many(slot, np.ascontiguousarray(ego, dtype=np.float64), np.asarray(left_m, np.float64),
                         np.asarray(right_m, np.float64), np.asarray(gamma, np.float64), *arrays, out)
    return out


def preload(paths: list[ReferencePath]) -> None:
    """Add these paths (e.g. every road window of a map, at start-up) to the store that
    :func:`road_terms_many` uses, so that no control cycle rebuilds it."""
    _STORE.lookup(paths)


def warm_up() -> None:
    """Compile (or load from the cache) now, on a tiny path, not in the first control cycle."""
    path = ReferencePath([[0.0, 0.0], [10.0, 0.0], [20.0, 1.0]])
    project(path, 5.0, 1.0)
    road_terms_tuple(path, 2.0, -2.0, 5.0, 1.0, 0.0, 5.0, 4.5, 1.8, 2.7, 1.5)
    store = PathStore()
    _road_terms_many(store.slots([path]), np.array([[5.0, 1.0, 0.0, 5.0, 4.5, 1.8, 2.7]]), np.array([2.0]),
                     np.array([-2.0]), np.array([1.5]), *store.arrays(), np.empty((1, 11)))


warm_up()
