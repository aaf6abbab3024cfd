"""Perception data conversion: occupancy-grid cells the boxes miss become supplementary boxes.

Implements the paper's section "Perception Data Conversion" (label ``section percetpion conversion``)
of *generalized-control-revision*: the occupancy grid map (OGM) supplements the vectorised bounding
boxes of eq. ``(bounding box def)``, ``obs = [[x_i, y_i, l_i, w_i, theta_i], ...]``.

Algorithm (one call per frame, pure numpy/OpenCV, no middleware):

1. **Delete covered cells.** A cell counts as covered by a box iff the closed cell square and the
   box overlap with positive area (separating-axis test on the four axes: grid x, grid y, box
   length axis, box width axis, with strict inequalities). A cell only *partly* under a box is
   therefore deleted: a grid marks every cell an object touches, so keeping partial cells would
   leave a ring of phantom obstacles around every detected car. A cell that only touches a box
   along an edge or at a corner (zero-area contact) is *not* covered; when the contact is exact
   to within floating-point rounding (~1e-12 m) either outcome can occur. A zero-width box
   (segment) deletes the cells whose interior it crosses.
2. **Cluster the remaining cells** by single-linkage hierarchical clustering with a distance
   threshold instead of a preset cluster count. Two cells are *linked* iff the Euclidean distance
   between their centres is ``<= link_distance_m``; clusters are the classes of the transitive
   closure of links. Single linkage cut at height ``t`` (scipy ``fcluster(criterion="distance")``)
   is exactly this: its clusters are the connected components of the graph "distance <= t". We use
   that equivalence: on the integer lattice the link graph is fixed by the set of cell offsets
   ``(di, dj)`` with ``res * hypot(di, dj) <= t``; OpenCV's connected components give the 4- or
   8-neighbourhood part, and offsets further out merge those components with a union-find.
   Default ``t = 1.01 * sqrt(2) * res``: the 8-neighbourhood, nothing further.
3. **Convex hull per cluster over the cells' full extent** (cell corners, not centres), so the hull
   covers every cell square of the cluster. Only each row's leftmost and rightmost cells can
   contribute hull vertices, so only their corners are passed to the hull (integer lattice points:
   the hull is exact).
4. **Minimum-area rectangle** among the rectangles that share an edge with the hull (the paper
   enumerates them; the optimum always shares an edge, Freeman & Shapira 1975). Computed in
   float64 by projecting the hull onto every edge direction.

Box convention (input and output): ``[x_m, y_m, length_m, width_m, yaw_rad]`` in the world frame;
``(x_m, y_m)`` is the centre, ``yaw_rad`` is the direction of the *length* side, counter-clockwise
from +x. Input boxes may have any yaw and either side longer. Output boxes have
``length_m >= width_m`` and ``yaw_rad`` in ``[-pi/2, pi/2)`` (a rectangle is symmetric under a half
turn). Output boxes are ordered by their cluster's first cell in row-major order.

Grid convention: ``grid[row, col]`` non-zero means occupied (NaN counts as occupied: unknown is not
free). Cell ``(row, col)`` covers ``x in [x0 + col*res, x0 + (col+1)*res)`` and
``y in [y0 + row*res, y0 + (row+1)*res)`` with ``(x0, y0) = origin_xy_m``: rows grow along +y.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "DEFAULT_LINK_FACTOR",
    "box_of_cells",
    "covered_mask",
    "label_clusters",
    "min_area_rectangle",
    "supplement",
]

#: Default link distance in cells: just over one cell diagonal, i.e. the 8-neighbourhood. The 1 %
#: margin keeps the diagonal link robust to rounding while staying far below the next lattice
#: distance (2 cells).
DEFAULT_LINK_FACTOR = 1.01 * math.sqrt(2.0)

BoxArray = NDArray[np.float64]


# --------------------------------------------------------------------------------------------
# Input validation: every message names the argument and the problem.
# --------------------------------------------------------------------------------------------


def _as_boxes(boxes: ArrayLike) -> BoxArray:
    try:
        arr = np.asarray(boxes, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"boxes: cannot be read as a float array of shape (N, 5): {exc}") from exc
    if arr.shape in ((0,), (0, 5)):
        # [] and np.empty((0, 5)) both mean "no detections" (OGM-only input).
        return np.empty((0, 5), dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 5:
        raise ValueError(
            f"boxes: expected shape (N, 5) of [x_m, y_m, length_m, width_m, yaw_rad], got {arr.shape}"
        )
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"boxes: non-finite value (NaN or inf) at row {bad[0]}, column {bad[1]}")
    if (arr[:, 2:4] < 0.0).any():
        bad = int(np.argwhere((arr[:, 2:4] < 0.0).any(axis=1))[0, 0])
        raise ValueError(f"boxes: negative length_m or width_m in row {bad}: {arr[bad, 2:4].tolist()}")
    return arr


def _as_grid(grid: ArrayLike) -> NDArray[np.bool_]:
    arr = np.asarray(grid)
    if arr.ndim != 2:
        raise ValueError(f"grid: expected a 2-D array (rows, cols), got {arr.ndim}-D shape {arr.shape}")
    if arr.dtype == np.bool_:
        return arr
    if not (np.issubdtype(arr.dtype, np.number)):
        raise ValueError(f"grid: expected a boolean or numeric array, got dtype {arr.dtype}")
    return arr != 0  # NaN != 0 is True: unknown cells stay occupied (the safe side)


def _as_resolution(resolution_m: float) -> float:
    try:
        res = float(resolution_m)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"resolution_m: expected a positive finite number, got {resolution_m!r}") from exc
    if not math.isfinite(res) or res <= 0.0:
        raise ValueError(f"resolution_m: expected a positive finite number, got {res}")
    return res


def _as_origin(origin_xy_m: ArrayLike) -> tuple[float, float]:
    try:
        arr = np.asarray(origin_xy_m, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"origin_xy_m: expected two finite numbers (x0, y0): {exc}") from exc
    if arr.shape != (2,):
        raise ValueError(f"origin_xy_m: expected shape (2,) as (x0_m, y0_m), got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"origin_xy_m: expected finite values, got {arr.tolist()}")
    return float(arr[0]), float(arr[1])


def _as_link_distance(link_distance_m: float | None, res: float) -> float:
    if link_distance_m is None:
        return DEFAULT_LINK_FACTOR * res
    try:
        t = float(link_distance_m)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"link_distance_m: expected None or a finite number >= 0, got {link_distance_m!r}"
        ) from exc
    if not math.isfinite(t) or t < 0.0:
        raise ValueError(f"link_distance_m: expected None or a finite number >= 0, got {t}")
    return t


# --------------------------------------------------------------------------------------------
# Step 1: delete the cells any box touches.
# --------------------------------------------------------------------------------------------


def _clear_covered(occ: NDArray[np.bool_], boxes: BoxArray, res: float, x0: float, y0: float) -> None:
    """Set to False, in place, every cell of ``occ`` that overlaps a box with positive area."""
    n_rows, n_cols = occ.shape
    half_cell = 0.5 * res
    for bx, by, length, width, yaw in boxes:
        c, s = math.cos(yaw), math.sin(yaw)
        hl, hw = 0.5 * length, 0.5 * width
        ac, as_ = abs(c), abs(s)
        # Half extents of the box's axis-aligned bounding box: the grid-x / grid-y separating axes.
        ex = hl * ac + hw * as_
        ey = hl * as_ + hw * ac
        # Candidate window, one cell wider each side than needed; the strict 1-D tests below decide
        # exactly, so rounding in floor/ceil cannot lose a cell.
        c_lo = max(math.floor((bx - ex - x0) / res) - 1, 0)
        c_hi = min(math.ceil((bx + ex - x0) / res) + 1, n_cols)
        r_lo = max(math.floor((by - ey - y0) / res) - 1, 0)
        r_hi = min(math.ceil((by + ey - y0) / res) + 1, n_rows)
        if c_lo >= c_hi or r_lo >= r_hi:
            continue
        # Cell centres relative to the box centre (1-D: the grid axes are separable).
        dx = x0 + (np.arange(c_lo, c_hi) + 0.5) * res - bx
        dy = y0 + (np.arange(r_lo, r_hi) + 0.5) * res - by
        kx = np.abs(dx) < half_cell + ex
        ky = np.abs(dy) < half_cell + ey
        if not kx.any() or not ky.any():
            continue
        # Trim the window to the cells passing the grid-axis tests before the 2-D work.
        ix = np.flatnonzero(kx)
        iy = np.flatnonzero(ky)
        cx0, cx1 = ix[0], ix[-1] + 1
        ry0, ry1 = iy[0], iy[-1] + 1
        dx = dx[cx0:cx1]
        dy = dy[ry0:ry1]
        window = occ[r_lo + ry0 : r_lo + ry1, c_lo + cx0 : c_lo + cx1]
        if not window.any():
            continue
        # Box-axis tests: the cell square projects onto a unit axis (a, b) with half-extent
        # half_cell * (|a| + |b|); the same for both box axes since they are perpendicular.
        reach = half_cell * (ac + as_)
        du = dx[None, :] * c + dy[:, None] * s
        dv = dy[:, None] * c - dx[None, :] * s
        hit = (np.abs(du) < hl + reach) & (np.abs(dv) < hw + reach)
        window &= ~hit


def covered_mask(
    shape: tuple[int, int], resolution_m: float, origin_xy_m: ArrayLike, boxes: ArrayLike
) -> NDArray[np.bool_]:
    """Boolean mask of the grid cells that any box overlaps with positive area (step 1's rule)."""
    res = _as_resolution(resolution_m)
    x0, y0 = _as_origin(origin_xy_m)
    arr = _as_boxes(boxes)
    free = np.ones(tuple(int(n) for n in shape), dtype=np.bool_)
    _clear_covered(free, arr, res, x0, y0)
    return ~free


# --------------------------------------------------------------------------------------------
# Step 2: single-linkage clustering at a distance threshold, as connected components.
# --------------------------------------------------------------------------------------------


def _link_offsets(t_cells: float, max_di: int, max_dj: int) -> list[tuple[int, int]]:
    """Half-plane of lattice offsets (di, dj) != 0 with hypot(di, dj) <= t_cells, within the window."""
    r = math.floor(t_cells) + 1
    out = []
    t2 = t_cells * t_cells
    for di in range(0, min(r, max_di) + 1):
        for dj in range(-min(r, max_dj), min(r, max_dj) + 1):
            if (di == 0 and dj <= 0) or di * di + dj * dj > t2:
                continue
            out.append((di, dj))
    return out


def label_clusters(
    occupied: ArrayLike, resolution_m: float, link_distance_m: float | None = None
) -> tuple[NDArray[np.int32], int]:
    """Label image of the single-linkage clusters of the occupied cells.

    Two cells are linked iff their centre distance is ``<= link_distance_m`` (default: the
    8-neighbourhood, see the module docstring). Returns ``(labels, k)``: ``labels`` is 0 on empty
    cells and ``1..k`` on occupied ones, numbered by each cluster's first cell in row-major order.
    """
    occ = _as_grid(occupied)
    res = _as_resolution(resolution_m)
    t_cells = _as_link_distance(link_distance_m, res) / res
    labels, k, _ = _label_clusters(occ, t_cells)
    return labels, k


def _label_clusters(
    occ: NDArray[np.bool_], t_cells: float
) -> tuple[NDArray[np.int32], int, NDArray[np.int64]]:
    """``(labels, k, windows)``; ``windows[j] = (row_lo, col_lo, row_hi, col_hi)`` (exclusive hi)."""
    n_rows, n_cols = occ.shape
    if occ.size == 0 or not occ.any():
        return np.zeros(occ.shape, dtype=np.int32), 0, np.zeros((1, 4), dtype=np.int64)
    if t_cells < 1.0:
        # No two distinct cells are within the threshold: every cell is its own cluster.
        labels = np.zeros(occ.shape, dtype=np.int32)
        rr, cc = np.nonzero(occ)
        labels[rr, cc] = np.arange(1, rr.size + 1, dtype=np.int32)
        win = np.zeros((rr.size + 1, 4), dtype=np.int64)
        win[1:] = np.stack([rr, cc, rr + 1, cc + 1], axis=1)
        return labels, int(rr.size), win
    img = np.ascontiguousarray(occ).view(np.uint8)
    if t_cells >= math.sqrt(2.0):
        connectivity, base = 8, {(0, 1), (1, -1), (1, 0), (1, 1)}
    else:
        connectivity, base = 4, {(0, 1), (1, 0)}
    n, labels, stats, _ = cv2.connectedComponentsWithStats(img, connectivity=connectivity, ltype=cv2.CV_32S)
    left = stats[:, cv2.CC_STAT_LEFT].astype(np.int64)
    top = stats[:, cv2.CC_STAT_TOP].astype(np.int64)
    win = np.stack(
        [top, left, top + stats[:, cv2.CC_STAT_HEIGHT], left + stats[:, cv2.CC_STAT_WIDTH]], axis=1
    )
    k = n - 1
    extra = [o for o in _link_offsets(t_cells, n_rows - 1, n_cols - 1) if o not in base]
    if not extra or k <= 1:
        return labels, k, win
    # Offsets beyond the OpenCV neighbourhood only merge whole components: collect the pairs of
    # distinct components they link, then union-find over component ids (few of them).
    pairs = []
    for di, dj in extra:
        a = labels[: n_rows - di, max(0, -dj) : n_cols - max(0, dj)]
        b = labels[di:, max(0, dj) : n_cols - max(0, -dj)]
        m = (a != b) & (a > 0) & (b > 0)
        if m.any():
            pairs.append(np.unique(np.stack([a[m], b[m]], axis=1), axis=0))
    if not pairs:
        return labels, k, win
    parent = list(range(n))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in np.unique(np.concatenate(pairs), axis=0).tolist():
        ra, rb = find(a), find(b)
        if ra != rb:
            # The smaller id wins: a root is its set's first component in row-major order.
            parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([find(i) for i in range(n)], dtype=np.int64)
    uniq, inverse = np.unique(roots, return_inverse=True)  # uniq[0] == 0: background stays 0
    lut = inverse.astype(np.int32)
    merged = np.empty((uniq.size, 4), dtype=np.int64)
    merged[:, :2] = np.iinfo(np.int64).max
    merged[:, 2:] = np.iinfo(np.int64).min
    np.minimum.at(merged[:, 0], lut, win[:, 0])
    np.minimum.at(merged[:, 1], lut, win[:, 1])
    np.maximum.at(merged[:, 2], lut, win[:, 2])
    np.maximum.at(merged[:, 3], lut, win[:, 3])
    return lut[labels], int(uniq.size - 1), merged


# --------------------------------------------------------------------------------------------
# Steps 3 and 4: hull over cell corners, minimum-area rectangle sharing a hull edge.
# --------------------------------------------------------------------------------------------


def min_area_rectangle(hull_xy: ArrayLike) -> tuple[float, float, float, float, float]:
    """Minimum-area rectangle of a convex polygon, among those sharing an edge with it.

    ``hull_xy``: (H, 2) vertices of a convex polygon in boundary order (CW or CCW; collinear and
    repeated vertices are fine), H >= 1. Returns ``(cx, cy, length, width, yaw_rad)`` with
    ``length >= width``, ``yaw_rad`` the direction of the length side in ``[-pi/2, pi/2)``.
    """
    p = np.asarray(hull_xy, dtype=np.float64).reshape(-1, 2)
    if p.shape[0] == 0 or not np.isfinite(p).all():
        raise ValueError("hull_xy: expected (H, 2) finite vertices with H >= 1")
    # Work relative to a vertex so large world coordinates do not cost precision.
    ref = p[0].copy()
    q = p - ref
    e = np.roll(q, -1, axis=0) - q
    norm = np.hypot(e[:, 0], e[:, 1])
    keep = norm > 0.0
    if not keep.any():  # a single point
        return float(ref[0]), float(ref[1]), 0.0, 0.0, 0.0
    u = e[keep] / norm[keep, None]  # (E, 2) candidate length directions
    pu = q @ u.T  # (H, E) projections on the edge directions
    pv = q @ np.stack([-u[:, 1], u[:, 0]], axis=1).T  # on their normals
    umin, umax = pu.min(axis=0), pu.max(axis=0)
    vmin, vmax = pv.min(axis=0), pv.max(axis=0)
    i = int(np.argmin((umax - umin) * (vmax - vmin)))
    ux, uy = float(u[i, 0]), float(u[i, 1])
    su, sv = float(umax[i] - umin[i]), float(vmax[i] - vmin[i])
    mu, mv = 0.5 * float(umax[i] + umin[i]), 0.5 * float(vmax[i] + vmin[i])
    cx = ref[0] + mu * ux - mv * uy
    cy = ref[1] + mu * uy + mv * ux
    if su >= sv:
        length, width, yaw = su, sv, math.atan2(uy, ux)
    else:
        length, width, yaw = sv, su, math.atan2(ux, -uy)  # the normal (-uy, ux)
    yaw = (yaw + 0.5 * math.pi) % math.pi - 0.5 * math.pi
    if yaw >= 0.5 * math.pi:  # the modulo can round up to exactly pi/2
        yaw -= math.pi
    return float(cx), float(cy), float(length), float(width), float(yaw)


def _box_of_component(
    sub: NDArray[np.bool_], row0: int, col0: int, res: float, x0: float, y0: float
) -> tuple[float, float, float, float, float]:
    """World box of the cells set in ``sub`` (a window whose top-left cell is (row0, col0))."""
    rows_any = sub.any(axis=1)
    r = np.flatnonzero(rows_any)
    s = sub[r]
    left = np.argmax(s, axis=1)
    right = s.shape[1] - np.argmax(s[:, ::-1], axis=1)  # one past the last cell: its right edge
    # Corners in lattice units (x = col, y = row); only row extremes can be hull vertices.
    pts = np.empty((4 * r.size, 2), dtype=np.int32)
    pts[0::4, 0] = left
    pts[0::4, 1] = r
    pts[1::4, 0] = left
    pts[1::4, 1] = r + 1
    pts[2::4, 0] = right
    pts[2::4, 1] = r
    pts[3::4, 0] = right
    pts[3::4, 1] = r + 1
    hull = cv2.convexHull(pts).reshape(-1, 2)  # integer input: exact
    cx, cy, length, width, yaw = min_area_rectangle(hull)
    return x0 + (col0 + cx) * res, y0 + (row0 + cy) * res, length * res, width * res, yaw


def box_of_cells(
    rows: Sequence[int] | NDArray[np.integer],
    cols: Sequence[int] | NDArray[np.integer],
    resolution_m: float,
    origin_xy_m: ArrayLike,
) -> tuple[float, float, float, float, float]:
    """Steps 3-4 for one cluster given by its cell indices: minimum-area box over the cells' squares."""
    res = _as_resolution(resolution_m)
    x0, y0 = _as_origin(origin_xy_m)
    r = np.asarray(rows, dtype=np.int64)
    c = np.asarray(cols, dtype=np.int64)
    if r.shape != c.shape or r.ndim != 1 or r.size == 0:
        raise ValueError("rows, cols: expected two non-empty 1-D index arrays of equal length")
    r0, c0 = int(r.min()), int(c.min())
    sub = np.zeros((int(r.max()) - r0 + 1, int(c.max()) - c0 + 1), dtype=np.bool_)
    sub[r - r0, c - c0] = True
    return _box_of_component(sub, r0, c0, res, x0, y0)


# --------------------------------------------------------------------------------------------
# The whole conversion.
# --------------------------------------------------------------------------------------------


def supplement(
    boxes: ArrayLike,
    grid: ArrayLike,
    resolution_m: float,
    origin_xy_m: ArrayLike,
    *,
    link_distance_m: float | None = None,
) -> BoxArray:
    """Supplementary boxes for the occupied grid cells that no detected box covers.

    ``boxes``: (N, 5) ``[x_m, y_m, length_m, width_m, yaw_rad]`` (N may be 0, ``[]`` accepted).
    ``grid``: 2-D, non-zero = occupied. ``resolution_m``: cell side. ``origin_xy_m``: world (x, y)
    of the corner of cell (0, 0). ``link_distance_m``: cells whose centres are at most this far apart
    are linked (single linkage); default ``1.01 * sqrt(2) * resolution_m`` (8-neighbourhood).
    Returns (K, 5) float64 boxes in the same form (see the module docstring for conventions).
    Raises ``ValueError`` naming the argument on malformed input.
    """
    arr = _as_boxes(boxes)
    occ = _as_grid(grid)
    res = _as_resolution(resolution_m)
    x0, y0 = _as_origin(origin_xy_m)
    t_cells = _as_link_distance(link_distance_m, res) / res
    if occ.size == 0:
        return np.empty((0, 5), dtype=np.float64)
    # Our own copy: deletion is in place and the caller's grid must stay untouched.
    occ = np.array(occ, dtype=np.bool_, copy=True)
    _clear_covered(occ, arr, res, x0, y0)

    # Crop to the bounding window of what is left: later steps scale with it, not with the grid.
    rows_any = occ.any(axis=1)
    if not rows_any.any():
        return np.empty((0, 5), dtype=np.float64)
    r_idx = np.flatnonzero(rows_any)
    r_lo, r_hi = int(r_idx[0]), int(r_idx[-1]) + 1
    band = occ[r_lo:r_hi]
    c_idx = np.flatnonzero(band.any(axis=0))
    c_lo, c_hi = int(c_idx[0]), int(c_idx[-1]) + 1
    crop = np.ascontiguousarray(band[:, c_lo:c_hi])

    labels, k, win = _label_clusters(crop, t_cells)
    out = np.empty((k, 5), dtype=np.float64)
    for j in range(1, k + 1):
        r0, c0, r1, c1 = (int(v) for v in win[j])
        # Mask by label, not by occupancy: windows of neighbouring clusters may overlap.
        sub = labels[r0:r1, c0:c1] == j
        out[j - 1] = _box_of_component(sub, r_lo + r0, c_lo + c0, res, x0, y0)
    return out
    # Per-cluster bounding windows in one pass, so each hull only looks at its own cells.
    rr, cc = np.nonzero(labels)
    lab = labels[rr, cc]
    rmin = np.full(k + 1, np.iinfo(np.int64).max)
    cmin = rmin.copy()
    rmax = np.full(k + 1, -1)
    cmax = rmax.copy()
    np.minimum.at(rmin, lab, rr)
    np.minimum.at(cmin, lab, cc)
    np.maximum.at(rmax, lab, rr)
    np.maximum.at(cmax, lab, cc)
    for j in range(1, k + 1):
        sub = labels[rmin[j] : rmax[j] + 1, cmin[j] : cmax[j] + 1] == j
        out[j - 1] = _box_of_component(sub, r_lo + int(rmin[j]), c_lo + int(cmin[j]), res, x0, y0)
    return out
