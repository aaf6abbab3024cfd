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
   ``(di, dj)`` with ``di^2 + dj^2 <= (t / res)^2``. When few cells survive step 1 (the usual case:
   "their density and numbers would not be large"), the edges come straight from the sorted cell
   list (one ``searchsorted`` per offset) and a vectorised union-find labels them; when many
   survive (OGM-only input), OpenCV's connected components give the 4-/8-neighbourhood part on the
   image and offsets further out merge whole components. Default ``t = 1.01 * sqrt(2) * res``: the
   8-neighbourhood, nothing further. Distances at exact ties are decided in float arithmetic.
3. **Convex hull per cluster over the cells' full extent** (cell corners, not centres), so the hull
   covers every cell square of the cluster. The paper uses Graham scan; we use OpenCV's hull
   (Sklansky) on integer lattice points, which is exact. Only the hull vertices of the cells'
   lower-left corners can generate hull vertices of the squares, so those get their four corners.
4. **Minimum-area rectangle** among the rectangles that share an edge with the hull (the paper
   enumerates them; the optimum always shares an edge, Freeman & Shapira 1975). Computed in
   float64 by projecting each hull onto every one of its edge directions, batched over clusters.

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
from itertools import pairwise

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
    """Set to False, in place, every cell of ``occ`` (C-contiguous) that a box overlaps with positive area.

    Separating-axis test of each cell square against each box, evaluated row by row for all boxes at
    once: for a fixed cell row, each of the four strict SAT conditions is an open interval of the
    cell-centre x, so the covered cells of one (box, row) pair are one run of columns. The runs are
    turned into flat indices with no Python loop over boxes, rows or cells.
    """
    n_rows, n_cols = occ.shape
    if boxes.shape[0] == 0 or occ.size == 0:
        return
    h = 0.5 * res
    bx, by = boxes[:, 0], boxes[:, 1]
    hl, hw = 0.5 * boxes[:, 2], 0.5 * boxes[:, 3]
    c, s = np.cos(boxes[:, 4]), np.sin(boxes[:, 4])
    ac, as_ = np.abs(c), np.abs(s)
    ex = hl * ac + hw * as_  # half extents of the box's axis-aligned bound: grid-axis SAT tests
    ey = hl * as_ + hw * ac
    reach = h * (ac + as_)  # half extent of a cell square projected on either box axis
    # Candidate rows, one extra each side; the strict row test below decides exactly.
    r_lo = np.clip(np.floor((by - ey - y0) / res) - 1.0, 0, n_rows).astype(np.int64)
    r_hi = np.clip(np.ceil((by + ey - y0) / res) + 1.0, 0, n_rows).astype(np.int64)
    n_r = np.maximum(r_hi - r_lo, 0)
    total = int(n_r.sum())
    if total == 0:
        return
    bi = np.repeat(np.arange(boxes.shape[0]), n_r)
    first = np.cumsum(n_r) - n_r
    rows = r_lo[bi] + (np.arange(total) - first[bi])
    dy = y0 + (rows + 0.5) * res - by[bi]
    cb, sb, A, B = c[bi], s[bi], hl[bi] + reach[bi], hw[bi] + reach[bi]
    ok = np.abs(dy) < h + ey[bi]  # grid-y axis
    lo = -(h + ex[bi])  # grid-x axis: |dx| < h + ex
    hi = -lo
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # Length axis: |dx*c + dy*s| < A  <=>  dx*c in (-A - dy*s, A - dy*s).
        p1, p2 = (-A - dy * sb) / cb, (A - dy * sb) / cb
        zero = cb == 0.0
        lo = np.where(zero, lo, np.maximum(lo, np.minimum(p1, p2)))
        hi = np.where(zero, hi, np.minimum(hi, np.maximum(p1, p2)))
        ok &= ~zero | (np.abs(dy * sb) < A)
        # Width axis: |dy*c - dx*s| < B  <=>  dx*s in (dy*c - B, dy*c + B).
        q1, q2 = (dy * cb - B) / sb, (dy * cb + B) / sb
        zero = sb == 0.0
        lo = np.where(zero, lo, np.maximum(lo, np.minimum(q1, q2)))
        hi = np.where(zero, hi, np.minimum(hi, np.maximum(q1, q2)))
        ok &= ~zero | (np.abs(dy * cb) < B)
        # Columns whose centre offset dx_j = x0 + (j + 0.5) res - bx lies strictly inside (lo, hi).
        # (An empty row can have lo = +inf from a near-zero divisor; the clip below absorbs it.)
        j_lo = np.floor((lo + bx[bi] - x0) / res - 0.5) + 1.0
        j_hi = np.ceil((hi + bx[bi] - x0) / res - 0.5) - 1.0
    j_lo = np.clip(j_lo, 0, n_cols).astype(np.int64)
    j_hi = np.clip(j_hi, -1, n_cols - 1).astype(np.int64)
    n = np.where(ok, np.maximum(j_hi - j_lo + 1, 0), 0)
    total = int(n.sum())
    if total == 0:
        return
    start = rows * n_cols + j_lo - (np.cumsum(n) - n)
    occ.reshape(-1)[np.repeat(start, n) + np.arange(total)] = False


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


def _link_offsets(t_cells: float) -> list[tuple[int, int]]:
    """Half-plane of lattice offsets (di, dj) != 0 with di^2 + dj^2 <= t_cells^2."""
    r = math.floor(t_cells) + 1
    t2 = t_cells * t_cells
    return [
        (di, dj)
        for di in range(0, r + 1)
        for dj in range(-r, r + 1)
        if not (di == 0 and dj <= 0) and di * di + dj * dj <= t2
    ]


def _components(n: int, a: NDArray[np.int64], b: NDArray[np.int64]) -> NDArray[np.int64]:
    """Connected components of the graph on nodes 0..n-1 with edges (a[e], b[e]): a root id per node.

    Vectorised union-find: hook every larger root onto the smallest root it shares an edge with,
    then shortcut all paths to their roots; the number of roots at least halves per round while
    edges still cross components, so rounds are O(log n).
    """
    parent = np.arange(n, dtype=np.int64)
    while a.size:
        pa, pb = parent[a], parent[b]
        cross = pa != pb
        if not cross.any():
            break
        pa, pb = pa[cross], pb[cross]
        a, b = a[cross], b[cross]
        np.minimum.at(parent, np.maximum(pa, pb), np.minimum(pa, pb))
        while True:  # shortcut to stars: parent[x] is a root for every x
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent = grand
    return parent


def _lattice_edges(
    rows: NDArray[np.int64], cols: NDArray[np.int64], offsets: list[tuple[int, int]], r_max: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Pairs (i, j) of listed cells (row-major order) whose index offset is in ``offsets``."""
    # Row-major order = sorted keys; the padded row width keeps column shifts from wrapping rows.
    width = int(cols.max()) + 2 * r_max + 1
    keys = rows * width + cols
    n = keys.size
    ea, eb = [], []
    for di, dj in offsets:
        q = keys + (di * width + dj)
        pos = np.searchsorted(keys, q)
        pos[pos == n] = 0
        hit = keys[pos] == q
        ea.append(np.flatnonzero(hit))
        eb.append(pos[hit])
    return np.concatenate(ea), np.concatenate(eb)


def _cluster_cells(
    occ: NDArray[np.bool_], rows: NDArray[np.int64], cols: NDArray[np.int64], t_cells: float
) -> tuple[NDArray[np.int64], int]:
    """Cluster id (0..k-1) per occupied cell; ``rows, cols`` list the cells of ``occ`` in row-major order.

    The link graph has an edge between two cells iff their lattice offset (di, dj) satisfies
    di^2 + dj^2 <= t_cells^2; clusters are its connected components (= single linkage cut at
    t_cells), numbered by their first cell in row-major order.
    """
    n = rows.size
    if t_cells < 1.0:
        # No two distinct cells are within the threshold: every cell is its own cluster.
        return np.arange(n, dtype=np.int64), n
    offsets = _link_offsets(t_cells)
    r_max = math.floor(t_cells) + 1
    if 16 * n > occ.size:
        # Dense: OpenCV's connected components give the 4-/8-neighbourhood part of the graph on
        # the image; offsets further out only merge whole components.
        if t_cells >= math.sqrt(2.0):
            connectivity, base = 8, {(0, 1), (1, -1), (1, 0), (1, 1)}
        else:
            connectivity, base = 4, {(0, 1), (1, 0)}
        n_lab, labels = cv2.connectedComponents(
            occ.view(np.uint8), connectivity=connectivity, ltype=cv2.CV_32S
        )
        lab = labels[rows, cols].astype(np.int64)
        extra = [o for o in offsets if o not in base]
        if extra and n_lab > 2:
            ea, eb = _lattice_edges(rows, cols, extra, r_max)
            lab = _components(n_lab, lab[ea], lab[eb])[lab]
    else:
        # Sparse (the usual case: few cells survive the deletion): edges straight from the cell list.
        ea, eb = _lattice_edges(rows, cols, offsets, r_max)
        lab = _components(n, ea, eb)
    # Renumber 0..k-1 by first appearance, independent of how the components were numbered.
    uniq, first, inverse = np.unique(lab, return_index=True, return_inverse=True)
    rank = np.empty(uniq.size, dtype=np.int64)
    rank[np.argsort(first)] = np.arange(uniq.size)
    return rank[inverse.reshape(-1)], int(uniq.size)


def _occupied_cells(occ: NDArray[np.bool_]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(rows, cols) of the set cells in row-major order; cv2.findNonZero is ~20x faster than np.nonzero."""
    pts = cv2.findNonZero(occ.view(np.uint8))
    if pts is None:
        empty = np.empty(0, dtype=np.int64)
        return empty, empty
    pts = pts.reshape(-1, 2).astype(np.int64)
    return pts[:, 1], pts[:, 0]


def label_clusters(
    occupied: ArrayLike, resolution_m: float, link_distance_m: float | None = None
) -> tuple[NDArray[np.int32], int]:
    """Label image of the single-linkage clusters of the occupied cells.

    Two cells are linked iff their centre distance is ``<= link_distance_m`` (default: the
    8-neighbourhood, see the module docstring). Returns ``(labels, k)``: ``labels`` is 0 on empty
    cells and ``1..k`` on occupied ones, numbered by each cluster's first cell in row-major order.
    """
    occ = np.ascontiguousarray(_as_grid(occupied))
    res = _as_resolution(resolution_m)
    t_cells = _as_link_distance(link_distance_m, res) / res
    labels = np.zeros(occ.shape, dtype=np.int32)
    if occ.size == 0:
        return labels, 0
    rows, cols = _occupied_cells(occ)
    if rows.size == 0:
        return labels, 0
    lab, k = _cluster_cells(occ, rows, cols, t_cells)
    labels[rows, cols] = lab + 1
    return labels, k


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
    if p.shape[0] == 1:
        return float(p[0, 0]), float(p[0, 1]), 0.0, 0.0, 0.0
    cx, cy, length, width, yaw = _min_area_rectangles(p[None]).tolist()[0]
    return cx, cy, length, width, yaw


def _min_area_rectangles(p: NDArray[np.float64]) -> NDArray[np.float64]:
    """Batched :func:`min_area_rectangle`: ``p`` (K, H, 2) hulls, each padded by repeating its first
    vertex; returns (K, 5) ``[cx, cy, length, width, yaw]``. One set of numpy calls for all hulls,
    since per-hull calls would be dominated by numpy's per-call overhead on tiny arrays.
    """
    k, h, _ = p.shape
    # Work relative to a vertex so large world coordinates do not cost precision.
    q = p - p[:, :1, :]
    e = np.concatenate((q[:, 1:], q[:, :1]), axis=1) - q  # edge i: vertex i -> i + 1 (padding: zero)
    norm = np.hypot(e[..., 0], e[..., 1])
    valid = norm > 0.0
    u = e / np.where(valid, norm, 1.0)[..., None]  # (K, H, 2) candidate length directions
    # Columns 0..H-1: projections on the edge directions u; H..2H-1: on their normals (-uy, ux).
    axes = np.empty((k, 2, 2 * h))
    axes[:, :, :h] = u.transpose(0, 2, 1)
    axes[:, 0, h:] = -u[..., 1]
    axes[:, 1, h:] = u[..., 0]
    proj = q @ axes  # (K, H, 2H)
    lo, hi = proj.min(axis=1), proj.max(axis=1)
    span = hi - lo
    area = np.where(valid, span[:, :h] * span[:, h:], np.inf)
    i = np.argmin(area, axis=1)
    rows = np.arange(k)
    ux, uy = u[rows, i, 0], u[rows, i, 1]
    su, sv = span[rows, i], span[rows, h + i]
    mu = 0.5 * (hi[rows, i] + lo[rows, i])
    mv = 0.5 * (hi[rows, h + i] + lo[rows, h + i])
    out = np.empty((k, 5))
    out[:, 0] = p[:, 0, 0] + mu * ux - mv * uy
    out[:, 1] = p[:, 0, 1] + mu * uy + mv * ux
    along_u = su >= sv  # length along the edge direction, else along its normal (-uy, ux)
    out[:, 2] = np.where(along_u, su, sv)
    out[:, 3] = np.where(along_u, sv, su)
    yaw = np.where(along_u, np.arctan2(uy, ux), np.arctan2(ux, -uy))
    yaw = np.mod(yaw + 0.5 * np.pi, np.pi) - 0.5 * np.pi
    out[:, 4] = np.where(yaw >= 0.5 * np.pi, yaw - np.pi, yaw)  # mod can round up to pi
    return out


_CORNERS = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.int32)


def _cell_hull(rows: NDArray[np.int64], cols: NDArray[np.int64]) -> NDArray[np.int32]:
    """Hull vertices (lattice units, x = col, y = row) of the union of the cells' squares.

    ``rows, cols`` must be in row-major order. Cell (r, c) is the square [c, c+1] x [r, r+1].
    conv(union of squares) = conv(hull vertices of the lower-left corners + the 4 square corners):
    hull the corners first, then give only the hull vertices their four corners. Integer input
    keeps both hulls exact.
    """
    n = rows.size
    if n > 2:
        # Only the first and last cell of each row run can be a hull vertex: drop the rest before
        # the O(n log n) hull (large clusters of OGM-only input have ~10x more cells than extremes).
        keep = np.ones(n, dtype=np.bool_)
        keep[1:-1] = (rows[1:-1] != rows[:-2]) | (rows[1:-1] != rows[2:])
        rows, cols = rows[keep], cols[keep]
    pts = np.stack([cols, rows], axis=1).astype(np.int32)
    if pts.shape[0] > 2:
        pts = cv2.convexHull(pts).reshape(-1, 2)
    return cv2.convexHull((pts[:, None, :] + _CORNERS[None, :, :]).reshape(-1, 2)).reshape(-1, 2)


def _boxes_of_hulls(
    hulls: list[NDArray[np.int32]], row0: int, col0: int, res: float, x0: float, y0: float
) -> BoxArray:
    """World boxes of lattice hulls whose lattice origin is cell (row0, col0)."""
    h = max(len(v) for v in hulls)
    p = np.empty((len(hulls), h, 2))
    for j, v in enumerate(hulls):
        p[j, : len(v)] = v
        p[j, len(v) :] = v[0]  # padding by the first vertex adds only zero-length edges
    out = _min_area_rectangles(p)
    out[:, 0] = x0 + (col0 + out[:, 0]) * res
    out[:, 1] = y0 + (row0 + out[:, 1]) * res
    out[:, 2:4] *= res
    return out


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
    order = np.lexsort((c, r))  # row-major, as _cell_hull expects
    hull = _cell_hull(r[order] - r0, c[order] - c0)
    cx, cy, length, width, yaw = _boxes_of_hulls([hull], r0, c0, res, x0, y0)[0]
    return float(cx), float(cy), float(length), float(width), float(yaw)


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
    # Our own contiguous copy: deletion is in place and the caller's grid must stay untouched.
    occ = np.array(occ, dtype=np.bool_, order="C", copy=True)
    if cv2.countNonZero(occ.view(np.uint8)) == 0:
        return np.empty((0, 5), dtype=np.float64)
    _clear_covered(occ, arr, res, x0, y0)
    rows, cols = _occupied_cells(occ)
    if rows.size == 0:
        return np.empty((0, 5), dtype=np.float64)
    # Crop to the bounding window of what is left before the image-wide connected components.
    r_lo, c_lo = int(rows.min()), int(cols.min())
    crop = occ[r_lo : int(rows.max()) + 1, c_lo : int(cols.max()) + 1]
    lab, k = _cluster_cells(np.ascontiguousarray(crop), rows - r_lo, cols - c_lo, t_cells)
    # Hull per cluster (cv2, exact on the lattice), then all rectangles in one batched pass.
    order = np.argsort(lab, kind="stable")
    bounds = np.searchsorted(lab[order], np.arange(k + 1))
    r_rel, c_rel = rows - r_lo, cols - c_lo
    hulls = [_cell_hull(r_rel[order[a:b]], c_rel[order[a:b]]) for a, b in pairwise(bounds.tolist())]
    out = _boxes_of_hulls(hulls, r_lo, c_lo, res, x0, y0)
    return out
