"""Simulated bird's-eye-view cameras: true world state in, detector boxes and an occupancy grid out.

Consumes the true poses the vehicles publish (:func:`vehicle_truth_from_state` parses one state message)
and the map's static objects (debris: world-frame polygons). Produces, per camera and frame, a
:class:`CameraFrame`:

* ``boxes`` (N, 8) float64 in ``revisor.geometry.BOX_COLUMNS`` order, ``kind = KIND_DETECTED``: what a BEV
  detector + tracker reports, i.e. the **main body only** of every vehicle whose body overlaps the field of
  view (the tracker keeps the full box of a vehicle half out of view). Position noise ``N(0, pos_sigma_m)``
  on x and y, yaw noise ``N(0, yaw_sigma_rad)``, and a vehicle is missed with probability ``miss_prob``.
  A BEV camera measures poses and sizes, nothing else: ``vx_mps = vy_mps = 0`` and ``labels`` are empty
  strings (no vehicle ids); velocities and identities are the hub tracker's (:mod:`hub.tracking`). The
  frame keeps which vehicle each box shows in ``truth_labels``, for tests and metrics only (never
  published).
* ``grid`` (H, W) uint8, 1 = occupied: what is **really** there, including the irregular parts a detector
  misses: the ``extras`` polygons a vehicle state declares in its own frame (an opened door, a load sticking
  out of a truck) and debris. Rasterisation is exact: a cell is occupied iff an object overlaps the cell's
  square with positive area (separating-axis test), the same convention as
  :func:`perception_bridge.conversion.supplement` uses to delete covered cells, so a noise-free box deletes
  exactly the cells of its body. :func:`supplement_frame` runs the paper's conversion on a frame with the
  detector boxes grown by their noise for the deletion of covered cells (see :func:`cover_boxes`).

Grid layout (as in ``conversion``): cell ``(row, col)`` covers ``x in [x0 + col*res, x0 + (col+1)*res)``,
``y in [y0 + row*res, y0 + (row+1)*res)``, ``(x0, y0) = origin_xy_m`` = the camera's field-of-view corner.

Polygons must be convex (a door, a load, a rock); a non-convex one is replaced by its convex hull, which
over-approximates (safe side). Give a non-convex object as several convex parts to keep it exact.

Parameters: a camera's field of view (axis-aligned world rectangle, m) and ``resolution_m`` (cell side, m;
0.02 for the 1:10 sandbox); :class:`DetectorNoise` (``pos_sigma_m``, ``yaw_sigma_rad``, ``miss_prob``);
the RNG (seeded by the caller, one generator per camera for reproducible runs).
Pure numpy: no middleware, no clock.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from revisor.errors import InputError
from revisor.geometry import BOX_COLUMNS, KIND_DETECTED, box_corners
from revisor.messages import State

__all__ = [
    "CameraFrame",
    "CameraSpec",
    "DetectorNoise",
    "ObjectTruth",
    "cover_boxes",
    "default_cameras",
    "polygon_cells",
    "rasterise",
    "rectangle_cells",
    "render_frame",
    "supplement_frame",
    "vehicle_truth_from_state",
]

_N_COLS = len(BOX_COLUMNS)
_EPS = 1e-9
_NO_CELLS = (np.empty(0, np.intp), np.empty(0, np.intp))


@dataclass(frozen=True)
class CameraSpec:
    """One BEV camera: an axis-aligned field of view in world metres and the grid resolution."""

    name: str
    x_min_m: float
    y_min_m: float
    x_max_m: float
    y_max_m: float
    resolution_m: float = 0.02

    def __post_init__(self) -> None:
        vals = (self.x_min_m, self.y_min_m, self.x_max_m, self.y_max_m, self.resolution_m)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"camera {self.name!r}: non-finite field of view or resolution")
        if self.x_max_m <= self.x_min_m or self.y_max_m <= self.y_min_m:
            raise ValueError(f"camera {self.name!r}: empty field of view {vals[:4]}")
        if self.resolution_m <= 0:
            raise ValueError(f"camera {self.name!r}: resolution_m must be > 0, got {self.resolution_m}")

    @property
    def origin_xy_m(self) -> tuple[float, float]:
        return (self.x_min_m, self.y_min_m)

    @property
    def shape(self) -> tuple[int, int]:
        """Grid (rows, cols); the last row/column may reach slightly past the field of view."""
        res = self.resolution_m
        # The small tolerance keeps an extent that is an exact multiple of res from gaining a cell.
        rows = math.ceil((self.y_max_m - self.y_min_m) / res - 1e-9)
        cols = math.ceil((self.x_max_m - self.x_min_m) / res - 1e-9)
        return rows, cols


@dataclass(frozen=True)
class DetectorNoise:
    """The detector's imperfections. Defaults suit the 1:10 sandbox (5 mm, ~0.6 deg, 2 % misses)."""

    pos_sigma_m: float = 0.005
    yaw_sigma_rad: float = 0.01
    miss_prob: float = 0.02

    def __post_init__(self) -> None:
        if not (self.pos_sigma_m >= 0 and self.yaw_sigma_rad >= 0 and 0.0 <= self.miss_prob <= 1.0):
            raise ValueError(f"bad detector noise {self}")


@dataclass(frozen=True)
class ObjectTruth:
    """A vehicle as it really is: the body rectangle, its velocity and irregular parts (vehicle frame)."""

    label: str
    x_m: float
    y_m: float
    yaw_rad: float
    length_m: float
    width_m: float
    vx_mps: float = 0.0
    vy_mps: float = 0.0
    extras: tuple[NDArray[np.float64], ...] = field(default=())  # each (K, 2) in the vehicle frame

    def body_world(self) -> NDArray[np.float64]:
        return box_corners(self.x_m, self.y_m, self.length_m, self.width_m, self.yaw_rad)

    def extras_world(self) -> list[NDArray[np.float64]]:
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        rot = np.array([[c, s], [-s, c]])  # row vectors: p_world = p_local @ rot + t
        return [poly @ rot + (self.x_m, self.y_m) for poly in self.extras]


@dataclass(frozen=True)
class CameraFrame:
    """One camera's output for one frame."""

    camera: str
    boxes: NDArray[np.float64]  # (N, 8) BOX_COLUMNS
    labels: list[str]
    grid: NDArray[np.uint8]  # (H, W), 1 = occupied
    resolution_m: float
    origin_xy_m: tuple[float, float]
    truth_labels: tuple[str, ...] = ()  # the vehicle each box shows (simulation ground truth, not published)


# ------------------------------------------------------------------------------------------ geometry


def _convex(poly: NDArray[np.float64]) -> NDArray[np.float64]:
    """The polygon itself if convex, else its convex hull (float64, relative coordinates for precision)."""
    if len(poly) <= 3:
        return poly
    ref = poly[0]
    hull = cv2.convexHull((poly - ref).astype(np.float32)).reshape(-1, 2).astype(np.float64) + ref
    if len(hull) == len(poly):
        return poly  # already convex: keep the float64 vertices
    return hull


def polygon_cells(poly_xy_m: NDArray[np.float64], shape: tuple[int, int], resolution_m: float,
                  origin_xy_m: tuple[float, float], *, convex: bool = False
                  ) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Rows and columns of the grid cells a convex polygon overlaps with positive area (exact SAT).

    Cells outside ``shape`` are left out (the object is clipped to the field of view). ``convex=True``
    promises the polygon is convex (a rectangle) and skips the hull.
    """
    poly = np.asarray(poly_xy_m, dtype=np.float64).reshape(-1, 2)
    if not convex:
        poly = _convex(poly)
    res = resolution_m
    x0, y0 = origin_xy_m
    # Work in cell units relative to the grid origin: cell (r, c) is the square [c, c+1) x [r, r+1).
    p = (poly - (x0, y0)) / res
    n_rows, n_cols = shape
    (px_lo, py_lo), (px_hi, py_hi) = p.min(axis=0).tolist(), p.max(axis=0).tolist()
    # _EPS (in cells): a contact of zero area that rounding makes a hair positive does not count.
    c_lo = max(math.floor(px_lo + _EPS), 0)
    c_hi = min(math.ceil(px_hi - _EPS), n_cols)
    r_lo = max(math.floor(py_lo + _EPS), 0)
    r_hi = min(math.ceil(py_hi - _EPS), n_rows)
    if c_lo >= c_hi or r_lo >= r_hi:
        return _NO_CELLS  # out of view
    # No area (a segment or a point), nothing occupied: an object is a region, and a cell is occupied
    # only by an overlap of positive area.
    q = p - p[0]
    if 0.5 * abs(float(np.dot(q[:-1, 0], q[1:, 1]) - np.dot(q[1:, 0], q[:-1, 1]))) <= _EPS:
        return _NO_CELLS
    cx = np.arange(c_lo, c_hi, dtype=np.float64)[None, :] + 0.5  # cell centres
    cy = np.arange(r_lo, r_hi, dtype=np.float64)[:, None] + 0.5
    keep = None
    # The bounding-box range above already separates on the x and y axes; test the edge normals (once
    # per direction: a rectangle's opposite edges give the same axis).
    edges = np.roll(p, -1, axis=0) - p
    done: list[tuple[float, float]] = []
    for ex, ey in edges.tolist():
        length = math.hypot(ex, ey)
        if length <= 1e-12:
            continue
        nx, ny = -ey / length, ex / length
        if abs(nx) < 1e-12 or abs(ny) < 1e-12:
            continue  # axis-aligned edge: covered by the bounding-box range
        if any(abs(nx * ux + ny * uy) > 1.0 - 1e-12 for ux, uy in done):
            continue
        done.append((nx, ny))
        proj = p @ (nx, ny)
        pmin, pmax = float(proj.min()), float(proj.max())
        half = 0.5 * (abs(nx) + abs(ny))
        centre = cx * nx + cy * ny
        ok = (centre > pmin + _EPS - half) & (centre < pmax - _EPS + half)
        keep = ok if keep is None else keep & ok
    if keep is None:
        rr, cc = np.mgrid[r_lo:r_hi, c_lo:c_hi]
        return rr.ravel(), cc.ravel()
    rr, cc = np.nonzero(keep)
    return rr + r_lo, cc + c_lo


def rasterise(grid: NDArray[np.uint8], polygons: Iterable[NDArray[np.float64]], resolution_m: float,
              origin_xy_m: tuple[float, float]) -> None:
    """Mark every cell any of the polygons overlaps (in place)."""
    for poly in polygons:
        rr, cc = polygon_cells(poly, grid.shape, resolution_m, origin_xy_m)
        grid[rr, cc] = 1


# ------------------------------------------------------------------------------------------ cameras
def default_cameras(extent_xy_m: Sequence[float], *, n_x: int = 2, n_y: int = 2,
                    overlap_m: float | None = None, resolution_m: float = 0.02,
                    margin_m: float = 0.0) -> list[CameraSpec]:
    """Cameras tiling a map's extent ``(x_min, y_min, x_max, y_max)`` in an ``n_x`` x ``n_y`` grid.

    Neighbouring fields of view overlap by ``overlap_m`` (default: 15 % of the smaller tile side), so a
    vehicle on a seam is seen whole by at least one camera. ``margin_m`` grows the covered extent on
    every side. Names are ``cam0``.. row-major from the (x_min, y_min) corner.
    """
    x_min, y_min, x_max, y_max = (float(v) for v in extent_xy_m)
    x_min, y_min, x_max, y_max = x_min - margin_m, y_min - margin_m, x_max + margin_m, y_max + margin_m
    if not (x_max > x_min and y_max > y_min) or n_x < 1 or n_y < 1:
        raise ValueError(f"bad extent {extent_xy_m} or camera layout {n_x}x{n_y}")
    tile_x, tile_y = (x_max - x_min) / n_x, (y_max - y_min) / n_y
    ov = 0.15 * min(tile_x, tile_y) if overlap_m is None else float(overlap_m)
    cams = []
    for j in range(n_y):
        for i in range(n_x):
            # Each tile grows by half the overlap toward each inner neighbour, never past the extent.
            x0 = x_min + i * tile_x - (0.5 * ov if i > 0 else 0.0)
            x1 = x_min + (i + 1) * tile_x + (0.5 * ov if i < n_x - 1 else 0.0)
            y0 = y_min + j * tile_y - (0.5 * ov if j > 0 else 0.0)
            y1 = y_min + (j + 1) * tile_y + (0.5 * ov if j < n_y - 1 else 0.0)
            cams.append(CameraSpec(f"cam{j * n_x + i}", x0, y0, x1, y1, resolution_m))
    return cams


def rectangle_cells(boxes: NDArray[np.float64], shape: tuple[int, int], resolution_m: float,
                    origin_xy_m: tuple[float, float]
                    ) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]:
    """:func:`polygon_cells` for many rectangles ``[x, y, length, width, yaw]`` in one vectorised pass.

    Returns ``(owner, rows, cols)``: cell (rows[k], cols[k]) is overlapped by rectangle owner[k]. Same
    exact SAT test as :func:`polygon_cells` (bounding box for the grid axes, then the two box axes).
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    if len(b) == 0:
        return np.empty(0, np.intp), *_NO_CELLS
    res = resolution_m
    x0, y0 = origin_xy_m
    n_rows, n_cols = shape
    cx, cy = (b[:, 0] - x0) / res, (b[:, 1] - y0) / res  # cell units
    hl, hw = 0.5 * b[:, 2] / res, 0.5 * b[:, 3] / res
    ux, uy = np.cos(b[:, 4]), np.sin(b[:, 4])
    ext_x = np.abs(ux) * hl + np.abs(uy) * hw  # half extent of the rectangle along the grid axes
    ext_y = np.abs(uy) * hl + np.abs(ux) * hw
    c_lo = np.maximum(np.floor(cx - ext_x + _EPS), 0).astype(np.intp)
    c_hi = np.minimum(np.ceil(cx + ext_x - _EPS), n_cols).astype(np.intp)
    r_lo = np.maximum(np.floor(cy - ext_y + _EPS), 0).astype(np.intp)
    r_hi = np.minimum(np.ceil(cy + ext_y - _EPS), n_rows).astype(np.intp)
    ok = (c_lo < c_hi) & (r_lo < r_hi) & (4.0 * hl * hw > _EPS)  # no area (cells^2), no cells
    if not ok.any():
        return np.empty(0, np.intp), *_NO_CELLS
    idx = np.flatnonzero(ok)
    h_max = int((r_hi - r_lo)[idx].max())
    w_max = int((c_hi - c_lo)[idx].max())
    rr = r_lo[idx, None, None] + np.arange(h_max)[None, :, None]  # (K, H, 1)
    cc = c_lo[idx, None, None] + np.arange(w_max)[None, None, :]  # (K, 1, W)
    keep = (rr < r_hi[idx, None, None]) & (cc < c_hi[idx, None, None])
    # Cell centres relative to each rectangle's centre, projected on its length (u) and width (v) axes;
    # a cell square's half extent along a unit axis (nx, ny) is 0.5 (|nx| + |ny|).
    dx = cc + 0.5 - cx[idx, None, None]
    dy = rr + 0.5 - cy[idx, None, None]
    for (ax, ay), half_len in (((ux, uy), hl), ((-uy, ux), hw)):
        axk, ayk = ax[idx, None, None], ay[idx, None, None]
        centre = dx * axk + dy * ayk
        half = 0.5 * (np.abs(axk) + np.abs(ayk))
        reach = half_len[idx, None, None] - _EPS + half
        keep &= (centre > -reach) & (centre < reach)
    k, i, j = np.nonzero(keep)
    return idx[k], (r_lo[idx][k] + i), (c_lo[idx][k] + j)


def render_frame(camera: CameraSpec, objects: Sequence[ObjectTruth],
                 static_polygons: Sequence[NDArray[np.float64]] = (), *,
                 noise: DetectorNoise = DetectorNoise(),
                 rng: np.random.Generator | None = None) -> CameraFrame:
    """What ``camera`` sees of ``objects`` (vehicles) and ``static_polygons`` (debris, world frame)."""
    rng = np.random.default_rng() if rng is None else rng
    shape = camera.shape
    res, origin = camera.resolution_m, camera.origin_xy_m
    grid = np.zeros(shape, dtype=np.uint8)
    # Cull by a circle around each object first: most of a big map's fleet is out of any one view.
    fx0, fy0, fx1, fy1 = camera.x_min_m, camera.y_min_m, camera.x_max_m, camera.y_max_m
    near: list[ObjectTruth] = []
    for obj in objects:
        reach = 0.5 * math.hypot(obj.length_m, obj.width_m)
        for poly in obj.extras:
            reach = max(reach, float(np.hypot(poly[:, 0], poly[:, 1]).max()))
        if not (obj.x_m + reach <= fx0 or obj.x_m - reach >= fx1 or obj.y_m + reach <= fy0
                or obj.y_m - reach >= fy1):
            near.append(obj)
    bodies = np.array([[o.x_m, o.y_m, o.length_m, o.width_m, o.yaw_rad] for o in near]).reshape(-1, 5)
    owner, rr, cc = rectangle_cells(bodies, shape, res, origin)
    grid[rr, cc] = 1
    for obj in near:
        if obj.extras:
            rasterise(grid, obj.extras_world(), res, origin)
    rasterise(grid, static_polygons, res, origin)
    # The detector sees the vehicles whose body is in view (an extra part alone is only in the grid).
    seen = np.zeros(len(near), dtype=bool)
    seen[owner] = True
    vis = np.flatnonzero(seen)
    n = len(vis)
    # Noise is drawn for every vehicle in view, missed or not, so one vehicle's miss does not shift the
    # random stream of the others (reproducible runs compare like with like).
    d_pos = rng.normal(0.0, noise.pos_sigma_m, (n, 2)) if noise.pos_sigma_m > 0 else np.zeros((n, 2))
    d_yaw = rng.normal(0.0, noise.yaw_sigma_rad, n) if noise.yaw_sigma_rad > 0 else np.zeros(n)
    hit = rng.random(n) >= noise.miss_prob if noise.miss_prob > 0 else np.ones(n, dtype=bool)
    vis, d_pos, d_yaw = vis[hit], d_pos[hit], d_yaw[hit]
    boxes = np.empty((len(vis), _N_COLS))
    if len(vis):
        boxes[:, 0:2] = bodies[vis, 0:2] + d_pos
        boxes[:, 2:4] = bodies[vis, 2:4]
        boxes[:, 4] = np.remainder(bodies[vis, 4] + d_yaw + math.pi, math.tau) - math.pi
        boxes[:, 5:7] = 0.0  # a camera does not measure velocity
        boxes[:, 7] = KIND_DETECTED
    truth = tuple(near[i].label for i in vis)
    return CameraFrame(camera.name, boxes, [""] * len(vis), grid, res, origin, truth)


def cover_boxes(boxes: NDArray[np.float64], noise: DetectorNoise, sigmas: float = 2.0) -> NDArray[np.float64]:
    """Detector boxes ``[x, y, length, width, yaw]`` grown by their own uncertainty, for deleting cells.

    A noisy box misses a strip of its vehicle's cells (a few mm at 2 cm cells is a whole row), which the
    paper's conversion would turn into thin supplementary boxes along every car; such a strip can also join
    an opened door into one large box. Each side grows by ``sigmas`` standard deviations of the corner
    position: ``pos_sigma_m + 0.5 * length * yaw_sigma_rad``. The obstacle boxes themselves stay as
    detected; only the deletion of covered cells uses the grown ones.
    """
    b = np.array(boxes[:, :5], dtype=np.float64, copy=True)
    if len(b) == 0 or (noise.pos_sigma_m == 0 and noise.yaw_sigma_rad == 0):
        return b
    grow = sigmas * (noise.pos_sigma_m + 0.5 * b[:, 2] * noise.yaw_sigma_rad)
    b[:, 2:4] += 2.0 * grow[:, None]
    return b


def supplement_frame(frame: CameraFrame, noise: DetectorNoise) -> NDArray[np.float64]:
    """The paper's supplementary boxes of one frame (cells covered by the grown detector boxes removed)."""
    from perception_bridge.conversion import supplement

    return supplement(cover_boxes(frame.boxes, noise), frame.grid, frame.resolution_m, frame.origin_xy_m)


# ------------------------------------------------------------------------------------------ parsing
def vehicle_truth_from_state(state: State, vehicle_id: str) -> ObjectTruth:
    """An :class:`ObjectTruth` from a decoded vehicle state (:class:`revisor.messages.State`, already
    validated at the edge: finite pose, positive size, ``extras`` polygons in the vehicle frame)."""
    extras = tuple(np.asarray(poly, dtype=np.float64) for poly in state.extras or ())
    # A load or an open door sticks out of the body a little; a polygon reaching far beyond it would put
    # an obstacle over every camera's view (64 such polygons cost a bridge 0.4 s per frame: measured).
    reach_m = state.length_m + state.width_m
    for i, poly in enumerate(extras):
        if np.abs(poly).max() > reach_m:
            raise InputError(f"extras[{i}] reaches beyond {reach_m:g} m of the vehicle")
    return ObjectTruth(str(vehicle_id), state.x_m, state.y_m, state.yaw_rad, state.length_m, state.width_m,
                       state.speed_mps * math.cos(state.yaw_rad), state.speed_mps * math.sin(state.yaw_rad),
                       extras)
