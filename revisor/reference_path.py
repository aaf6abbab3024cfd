"""Reference paths and the Frenet frame of eq. (frenet system).

A road's centerline arrives as a polyline. Eq. (frenet system) needs, at the ego's closest point, the arc
length ``s``, the signed lateral offset ``d`` (left of the direction of travel positive), the reference
heading ``theta`` and the curvature ``kappa``. A polyline's own curvature is zero on every segment with
kinks at the vertices, which would make ``mu_dot`` (and so the road rows) jump; instead the curvature is
estimated at every vertex from its two neighbouring segments (turning angle over the mean segment length,
the discrete curvature of the circle through three points in the limit) and interpolated linearly along
each segment, and the heading is interpolated the same way so that ``mu = phi - theta`` is continuous.

A path whose first and last points coincide is closed (a loop): arc length then wraps.
Everything here is pure numpy; a :class:`ReferencePath` is immutable after construction.

Projection is on the hot path of every revision, so a path keeps a uniform grid of cells of size ``c``
listing every segment that comes within ``c`` of the cell. For a query point, the nearest of its cell's
segments is the nearest of all whenever it lies within ``c``: any closer segment would be within ``c`` of
the point, so within ``c`` of its cell, so listed. Otherwise (a point far from the road) the exact
search over all segments runs. Either way the answer is the global nearest segment.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

_CLOSE_TOL_M = 1e-6
# The grid cell (ix, iy) as one sortable int64 key for compiled code (:meth:`ReferencePath.packed`): cell
# indices stay below GRID_KEY_LIMIT in magnitude, so ix * GRID_KEY_BASE + iy is unique and ordered by
# (ix, iy).
GRID_KEY_LIMIT = 1 << 30
GRID_KEY_BASE = 1 << 32


def wrap_angle(angle_rad: float) -> float:
    """Wrap to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


class Projection(NamedTuple):
    """Frenet coordinates of one point on a :class:`ReferencePath` (eq. (frenet system))."""

    s_m: float  # arc length of the closest point
    d_m: float  # signed lateral offset, left positive
    heading_rad: float  # reference heading theta at s (smoothed)
    curvature_1pm: float  # kappa at s (smoothed), left turn positive
    segment: int  # index of the closest segment


class ReferencePath:
    """A polyline reference path with smoothed heading and curvature."""

    __slots__ = (
        "__weakref__",  # compiled code's stores (revision_worker) know a path without keeping it alive
        "_cell_m",
        "_cells",
        "_grid",
        "_heading_v",
        "_kappa_v",
        "_packed",
        "_scalars",
        "_seg_dir",
        "_seg_len",
        "_seg_start",
        "closed",
        "cum_s_m",
        "length_m",
        "points_m",
    )

    def __init__(self, points_m: np.ndarray | list, *, closed: bool | None = None) -> None:
        pts = np.asarray(points_m, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise ValueError(f"centerline must be a list of [x_m, y_m] pairs, got shape {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("centerline contains NaN or inf")
        # Drop repeated points: zero-length segments have no direction.
        keep = np.ones(len(pts), dtype=bool)
        keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > _CLOSE_TOL_M
        is_loop = len(pts) > 2 and np.linalg.norm(pts[0] - pts[-1]) <= _CLOSE_TOL_M
        pts = pts[keep]
        if is_loop and np.linalg.norm(pts[0] - pts[-1]) > _CLOSE_TOL_M:
            pts = np.vstack([pts, pts[:1]])  # the duplicate end was dropped above: restore closure
        if len(pts) < 2:
            raise ValueError("centerline needs at least two distinct points")
        self.closed = bool(is_loop if closed is None else closed)
        if self.closed and np.linalg.norm(pts[0] - pts[-1]) > _CLOSE_TOL_M:
            pts = np.vstack([pts, pts[:1]])
        self.points_m = pts
        seg = np.diff(pts, axis=0)
        self._seg_len = np.linalg.norm(seg, axis=1)
        self._seg_dir = seg / self._seg_len[:, None]
        self._seg_start = pts[:-1]
        self.cum_s_m = np.concatenate([[0.0], np.cumsum(self._seg_len)])
        self.length_m = float(self.cum_s_m[-1])

        seg_heading = np.unwrap(np.arctan2(self._seg_dir[:, 1], self._seg_dir[:, 0]))
        n_seg = len(seg_heading)
        # Turning angle and curvature at interior vertices; at a loop's seam the first and last
        # segments are neighbours, on an open path the end vertices take their neighbour's value.
        heading_v = np.empty(n_seg + 1)
        kappa_v = np.empty(n_seg + 1)
        if n_seg >= 2:
            turn = np.diff(seg_heading)
            mean_len = 0.5 * (self._seg_len[:-1] + self._seg_len[1:])
            heading_v[1:-1] = seg_heading[:-1] + 0.5 * turn
            kappa_v[1:-1] = turn / mean_len
        if self.closed and n_seg >= 2:
            turn0 = wrap_angle(seg_heading[0] - seg_heading[-1])
            k0 = turn0 / (0.5 * (self._seg_len[0] + self._seg_len[-1]))
            kappa_v[0] = kappa_v[-1] = k0
            heading_v[0] = seg_heading[0] - 0.5 * turn0
            heading_v[-1] = heading_v[0] + (seg_heading[-1] - seg_heading[0]) + turn0
        else:
            heading_v[0] = seg_heading[0]
            heading_v[-1] = seg_heading[-1]
            kappa_v[0] = kappa_v[1] if n_seg >= 2 else 0.0
            kappa_v[-1] = kappa_v[-2] if n_seg >= 2 else 0.0
        self._heading_v = heading_v
        self._kappa_v = kappa_v
        # Python floats per segment for scalar work (numpy scalar indexing costs ~100x a list lookup).
        self._scalars = list(zip(self._seg_start[:, 0].tolist(), self._seg_start[:, 1].tolist(),
                                 self._seg_dir[:, 0].tolist(), self._seg_dir[:, 1].tolist(),
                                 self._seg_len.tolist(), heading_v[:-1].tolist(), heading_v[1:].tolist(),
                                 kappa_v[:-1].tolist(), kappa_v[1:].tolist(), self.cum_s_m[:-1].tolist(),
                                 strict=True))
        self._cell_m, self._grid = self._build_grid()
        self._packed: tuple | None = None
        self._cells: tuple[np.ndarray, tuple[np.ndarray, ...]] | None = None

    def _build_grid(self) -> tuple[float, dict[tuple[int, int], tuple[int, ...]]]:
        cell = max(2.0 * float(np.median(self._seg_len)), 1e-3)
        ends = self.points_m
        lo = np.minimum(ends[:-1], ends[1:]) - cell
        hi = np.maximum(ends[:-1], ends[1:]) + cell
        ilo = np.floor(lo / cell).astype(np.int64)
        ihi = np.floor(hi / cell).astype(np.int64)
        if int(np.max((ihi - ilo + 1).prod(axis=1))) > 4096:  # a very long segment: index not worth it
            return cell, {}
        grid: dict[tuple[int, int], list[int]] = {}
        for k in range(len(ilo)):
            for ix in range(int(ilo[k, 0]), int(ihi[k, 0]) + 1):
                for iy in range(int(ilo[k, 1]), int(ihi[k, 1]) + 1):
                    grid.setdefault((ix, iy), []).append(k)
        return cell, {key: tuple(v) for key, v in grid.items()}

    # ------------------------------------------------------------------ queries
    def project(self, x_m: float, y_m: float) -> Projection:
        """Closest point on the polyline and the smoothed Frenet quantities there."""
        x_m, y_m = float(x_m), float(y_m)
        cell = self._cell_m
        candidates = self._grid.get((math.floor(x_m / cell), math.floor(y_m / cell)))
        if candidates:
            best, best_d2 = -1, math.inf
            scal = self._scalars
            for k in candidates:
                sx, sy, ux, uy, seg_len = scal[k][:5]
                rx, ry = x_m - sx, y_m - sy
                t = rx * ux + ry * uy
                t = 0.0 if t < 0.0 else seg_len if t > seg_len else t
                dx, dy = rx - t * ux, ry - t * uy
                d2 = dx * dx + dy * dy
                if d2 < best_d2:
                    best, best_d2 = k, d2
            if best_d2 <= cell * cell:
                return self._frenet_on_segment(best, x_m, y_m)
        return self._frenet_on_segment(self._nearest_segment_exhaustive(x_m, y_m), x_m, y_m)

    def project_many(self, x_m: np.ndarray, y_m: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`project` for 1-D arrays of points, in one vectorised pass: ``(s, d, heading, curvature,
        segment)`` arrays, each element equal (bit for bit) to what :meth:`project` gives for that point.

        The same grid and the same arithmetic in the same order, only over arrays: each point's cell's
        segments as (point, segment) pairs, the first nearest of each point's pairs (as the scalar loop's
        strict ``<``), and the exhaustive search, point by point, for the points the grid does not decide
        (far from the road: rare)."""
        x = np.asarray(x_m, dtype=np.float64).reshape(-1)
        y = np.asarray(y_m, dtype=np.float64).reshape(-1)
        n = len(x)
        if not (np.isfinite(x).all() and np.isfinite(y).all()):
            raise ValueError("cannot project a non-finite point")  # (project: math.floor raises)
        table, keys, _, _, cell, _ = self.packed()
        if n and len(keys):
            fx, fy = np.floor(x / cell), np.floor(y / cell)
            # (A cell too far out for the key encoding is in no grid: those points go exhaustive.)
            far = max(float(np.abs(fx).max()), float(np.abs(fy).max())) >= GRID_KEY_LIMIT
            if far:
                inside = (np.abs(fx) < GRID_KEY_LIMIT) & (np.abs(fy) < GRID_KEY_LIMIT)
                fx, fy = np.where(inside, fx, 0.0), np.where(inside, fy, 0.0)
            key = fx.astype(np.int64) * GRID_KEY_BASE + fy.astype(np.int64)
            pos = np.minimum(np.searchsorted(keys, key), len(keys) - 1)
            found = keys[pos] == key
            if far:
                found &= inside
            # Each point's cell's segments as one row of the padded cell table (the last row: no cell), so
            # the first nearest is an argmin along the row (the scalar loop's strict "<" keeps the first);
            # a padding entry is a segment at 1e150 m, never nearer than a real one.
            cell_seg, (sx, sy, ux, uy, seg_len) = self._cell_table()
            j = np.where(found, pos, len(keys))
            sx, sy, ux, uy, seg_len = sx[j], sy[j], ux[j], uy[j], seg_len[j]
            rx = x[:, None] - sx
            ry = y[:, None] - sy
            t = rx * ux + ry * uy
            # (the scalar clamp; it can differ only in the sign of a zero t, which d2 does not see)
            t = np.minimum(np.maximum(t, 0.0), seg_len)
            dx, dy = rx - t * ux, ry - t * uy
            d2 = dx * dx + dy * dy
            k = np.argmin(d2, axis=1)
            at = np.arange(n)
            best = cell_seg[j, k]
            best[d2[at, k] > cell * cell] = -1
        else:
            best = np.full(n, -1, dtype=np.int64)
        for i in np.flatnonzero(best < 0).tolist():
            best[i] = self._nearest_segment_exhaustive(float(x[i]), float(y[i]))
        # _frenet_on_segment, over arrays
        row = table[best]
        sx, sy, ux, uy, seg_len = row[:, 0], row[:, 1], row[:, 2], row[:, 3], row[:, 4]
        along = (x - sx) * ux + (y - sy) * uy
        along_c = np.minimum(np.maximum(along, 0.0), seg_len)
        d = -(x - sx) * uy + (y - sy) * ux
        f = along_c / seg_len
        heading = row[:, 5] + f * (row[:, 6] - row[:, 5])
        kappa = row[:, 7] + f * (row[:, 8] - row[:, 7])
        s = row[:, 9] + along_c
        if not self.closed:
            last = len(table) - 1
            extrapolate = ((best == 0) & (along < 0.0)) | ((best == last) & (along > seg_len))
            s[extrapolate] = row[extrapolate, 9] + along[extrapolate]
        heading = np.mod(heading + math.pi, 2.0 * math.pi) - math.pi  # wrap_angle
        return s, d, heading, kappa, best

    def _nearest_segment_exhaustive(self, x_m: float, y_m: float) -> int:
        rel_x = x_m - self._seg_start[:, 0]
        rel_y = y_m - self._seg_start[:, 1]
        along = rel_x * self._seg_dir[:, 0] + rel_y * self._seg_dir[:, 1]
        np.clip(along, 0.0, self._seg_len, out=along)
        dx = rel_x - along * self._seg_dir[:, 0]
        dy = rel_y - along * self._seg_dir[:, 1]
        return int(np.argmin(dx * dx + dy * dy))

    def _frenet_on_segment(self, i: int, x_m: float, y_m: float) -> Projection:
        sx, sy, ux, uy, seg_len, h0, h1, k0, k1, s0 = self._scalars[i]
        along = (x_m - sx) * ux + (y_m - sy) * uy
        along_c = min(max(along, 0.0), seg_len)
        # Signed offset: the cross product with the segment direction (left positive). Beyond the ends
        # of an open path the offset is still measured perpendicular to the end segment.
        d = -(x_m - sx) * uy + (y_m - sy) * ux
        f = along_c / seg_len
        heading = h0 + f * (h1 - h0)
        kappa = k0 + f * (k1 - k0)
        # Past an open path's ends, s keeps counting (negative before the start) so callers can tell.
        extrapolate = not self.closed and (
            (i == 0 and along < 0.0) or (i == len(self._scalars) - 1 and along > seg_len))
        s = s0 + (along if extrapolate else along_c)
        return Projection(s_m=s, d_m=d, heading_rad=wrap_angle(heading), curvature_1pm=kappa, segment=i)

    def pose_at(self, s_m: float, d_m: float = 0.0) -> tuple[float, float, float]:
        """World ``(x_m, y_m, heading_rad)`` of the Frenet point ``(s, d)``; ``s`` wraps on a loop."""
        if self.closed:
            s_m = s_m % self.length_m
        s_c = min(max(s_m, 0.0), self.length_m)
        i = int(np.searchsorted(self.cum_s_m, s_c, side="right") - 1)
        i = min(max(i, 0), len(self._seg_len) - 1)
        along = s_m - float(self.cum_s_m[i])  # may run past an open path's ends: extrapolate
        ux, uy = self._seg_dir[i]
        sx, sy = self._seg_start[i]
        f = min(max(along / float(self._seg_len[i]), 0.0), 1.0)
        heading = self._heading_v[i] + f * (self._heading_v[i + 1] - self._heading_v[i])
        nx, ny = -math.sin(heading), math.cos(heading)
        return (sx + along * ux + d_m * nx, sy + along * uy + d_m * ny, wrap_angle(float(heading)))

    def poses_at(self, s_m: np.ndarray, d_m: np.ndarray | float = 0.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`pose_at` for arrays of Frenet points (any shape; ``d_m`` broadcasts): world x, y, heading.

        One vectorised pass (the gatekeeper predicts whole trajectories along the road at once). Beyond an
        open path's ends the end segments are extrapolated, as in :meth:`pose_at`."""
        s = np.asarray(s_m, dtype=np.float64)
        if self.closed:
            s = np.mod(s, self.length_m)
        # np.minimum/np.maximum: np.clip's dispatch costs more than the work on arrays this small.
        i = np.minimum(np.maximum(np.searchsorted(self.cum_s_m, s, side="right") - 1, 0),
                       len(self._seg_len) - 1)
        along = s - self.cum_s_m[i]
        f = np.minimum(np.maximum(along / self._seg_len[i], 0.0), 1.0)
        heading = self._heading_v[i] + f * (self._heading_v[i + 1] - self._heading_v[i])
        d = np.asarray(d_m, dtype=np.float64)
        x = self._seg_start[i, 0] + along * self._seg_dir[i, 0] - d * np.sin(heading)
        y = self._seg_start[i, 1] + along * self._seg_dir[i, 1] + d * np.cos(heading)
        return x, y, heading

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool, float]:
        """``(segment starts, unit directions, lengths, vertex headings, cumulative s, closed, length)``: the
        path as plain arrays for compiled code (``revision_worker.gatekeeper_kernel``)."""
        return (self._seg_start, self._seg_dir, self._seg_len, self._heading_v, self.cum_s_m, self.closed,
                self.length_m)

    def packed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, bool]:
        """``(table, grid keys, grid starts, grid items, cell, closed)``: :meth:`project`'s data as plain
        arrays for compiled code (``revision_worker.road_kernel``), built on first use and kept.

        ``table`` is (n_seg, 10): per segment start x, y, unit direction x, y, length, vertex headings at
        its two ends, vertex curvatures at its two ends, arc length at its start (the ``_scalars`` rows).
        The grid as sorted keys ``ix * GRID_KEY_BASE + iy`` (no grid: empty keys, every query exhaustive)
        with the cell's segments ``items[starts[j]:starts[j + 1]]`` in ascending order, as in ``_grid``."""
        if self._packed is None:
            table = np.array(self._scalars, dtype=np.float64).reshape(-1, 10)
            cells = sorted(self._grid.items())
            if cells and max(max(abs(ix), abs(iy)) for (ix, iy), _ in cells) >= GRID_KEY_LIMIT:
                cells = []  # coordinates too far out for the key encoding: exhaustive search
            keys = np.array([ix * GRID_KEY_BASE + iy for (ix, iy), _ in cells], dtype=np.int64)
            starts = np.zeros(len(cells) + 1, dtype=np.int64)
            starts[1:] = np.cumsum([len(v) for _, v in cells])
            items = np.array([k for _, v in cells for k in v], dtype=np.int64)
            self._packed = (table, keys, starts, items, float(self._cell_m), self.closed)
        return self._packed

    def _cell_table(self) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """:meth:`packed`'s grid as (cells + 1, most segments in a cell) tables, built on first use and
        kept: the segment indices (-1 padded; cells in the order of the packed keys, segments ascending as
        in ``_grid``; the last row empty) and, gathered the same way, each segment's start x, y, direction
        x, y and length (padding: a point segment at x = y = 1e150 m: squared, still finite)."""
        if self._cells is None:
            table, keys, starts, items, _, _ = self.packed()
            counts = np.diff(starts)
            width = int(counts.max()) if len(keys) else 0
            seg = np.full((len(keys) + 1, width), -1, dtype=np.int64)  # + a last row: no cell
            for j in range(len(keys)):
                seg[j, :counts[j]] = items[starts[j]:starts[j + 1]]
            pad = seg < 0
            cols = []
            for c, fill in ((0, 1e150), (1, 1e150), (2, 0.0), (3, 0.0), (4, 0.0)):
                col = table[np.maximum(seg, 0), c] if len(table) else np.zeros(seg.shape)
                col[pad] = fill
                cols.append(np.ascontiguousarray(col))
            self._cells = (seg, tuple(cols))
        return self._cells

    def offset_polyline(self, d_m: float) -> np.ndarray:
        """The polyline shifted laterally by ``d_m`` (left positive), e.g. a road edge for drawing."""
        nx = -np.sin(self._heading_v)
        ny = np.cos(self._heading_v)
        return self.points_m + d_m * np.stack([nx, ny], axis=1)
