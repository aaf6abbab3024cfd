"""The dashboard's scene model: the latest value of everything the fleet publishes, as plain data.

Consumes decoded-or-raw payloads handed over by the process module (``dashboard.app``), never a zenoh
object: vehicle states, nominal and revised commands, detector / supplementary / fused boxes, occupancy
grids, the worker's current mode and the road map. Produces :class:`Frame` snapshots (numpy arrays ready to
draw), :class:`FleetStats` (revisions per second, fallbacks, collisions, latency p99) and per-vehicle
:class:`RingBuffer` histories for the live plots. Everything here is pure and single-threaded: the process
module's zenoh callbacks only store the newest payloads, and the render loop feeds them in here.

Bad input never raises out of an ``ingest_*`` method: a malformed message is counted in
``FleetModel.rejected`` (with the last reason in ``last_rejection``) and the previous value is kept.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from revisor.contract import decode_array, decode_json
from revisor.errors import InputError
from revisor.geometry import KIND_SUPPLEMENTARY, box_corners, boxes_corners, overlapping_pairs
from revisor.maps import RoadMap
from revisor.maps import parse_map as parse_road_map
from revisor.messages import Nominal, Revised, State, WorkerStatus, decode

# ---------------------------------------------------------------- statuses and their colours
PASSTHROUGH = "passthrough"
REVISED = "revised"
FALLBACK = "fallback"
WATCHDOG = "watchdog"
NO_COMMAND = "no command"  # a vehicle whose revised command is missing or older than the stale limit
STATUSES = (PASSTHROUGH, REVISED, FALLBACK, WATCHDOG, NO_COMMAND)

# Saturated, well separated colours so the browser test can find each one by pixel search.
# These are the colours as they appear on screen (the renderer compensates for the viewer's tone mapping).
STATUS_COLORS_RGB: dict[str, tuple[int, int, int]] = {
    PASSTHROUGH: (40, 160, 70),
    REVISED: (205, 140, 20),
    FALLBACK: (205, 35, 35),
    WATCHDOG: (135, 60, 190),
    NO_COMMAND: (150, 150, 150),
}



# ---------------------------------------------------------------- views of the latest messages
@dataclass(frozen=True)
class VehicleView:
    """The latest state of one vehicle (its true pose, as the vehicle publishes it)."""

    id: str
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    accel_mps2: float
    steer_rad: float
    length_m: float
    width_m: float
    wheelbase_m: float
    watchdog: bool
    stamp_ns: int


@dataclass(frozen=True)
class CommandView:
    """A nominal or revised command with the revision telemetry (absent fields are NaN / empty)."""

    accel_mps2: float
    steer_rad: float
    stamp_ns: int
    status: str = ""
    min_h: float = math.nan
    barriers: tuple[float, ...] = ()
    road_barriers: tuple[float, ...] = ()
    active: tuple[str, ...] = ()
    reason: str = ""
    solve_time_ms: float = math.nan
    latency_ms: float = math.nan
    # The nominal command the worker revised (its telemetry echoes it), NaN when not given.
    nominal_accel_mps2: float = math.nan
    nominal_steer_rad: float = math.nan


def decode_state(vehicle_id: str, payload: bytes) -> VehicleView:
    """A ``revisor/vehicle/{id}/state`` message -> :class:`VehicleView` (the one typed decoder,
    :class:`revisor.messages.State`: no default size, no guessed wheelbase); ``InputError`` if malformed."""
    msg = decode(payload, State)
    return VehicleView(id=vehicle_id, x_m=msg.x_m, y_m=msg.y_m, yaw_rad=msg.yaw_rad, speed_mps=msg.speed_mps,
                       accel_mps2=msg.accel_mps2, steer_rad=msg.steer_rad, length_m=msg.length_m,
                       width_m=msg.width_m, wheelbase_m=msg.wheelbase_m, watchdog=msg.watchdog,
                       stamp_ns=msg.stamp_ns or 0)


def decode_nominal(payload: bytes, arrival_ns: int) -> CommandView:
    """A ``.../cmd/nominal`` message -> :class:`CommandView`; ``InputError`` if malformed."""
    msg = decode(payload, Nominal)
    return CommandView(accel_mps2=msg.accel_mps2, steer_rad=msg.steer_rad,
                       stamp_ns=msg.stamp_ns or arrival_ns)


def decode_revised(payload: bytes, arrival_ns: int) -> CommandView:
    """A ``.../cmd/revised`` message -> :class:`CommandView` with its telemetry; ``InputError`` if malformed.

    Latency: perception frame -> arrival (the fleet's end-to-end figure) when the command says which frame
    it used, else the last hop from its own stamp.
    """
    msg = decode(payload, Revised)
    since = msg.perception_stamp_ns or msg.stamp_ns
    return CommandView(
        accel_mps2=msg.accel_mps2,
        steer_rad=msg.steer_rad,
        stamp_ns=msg.stamp_ns or arrival_ns,
        status=msg.status,
        min_h=math.nan if msg.min_h is None else msg.min_h,
        barriers=tuple(msg.barriers),
        road_barriers=tuple(msg.road_barriers),
        active=tuple(msg.active),
        reason=msg.reason or "",
        solve_time_ms=math.nan if msg.solve_us is None else msg.solve_us * 1e-3,
        latency_ms=(arrival_ns - since) * 1e-6 if since else math.nan,
        nominal_accel_mps2=msg.nominal.accel_mps2 if msg.nominal else math.nan,
        nominal_steer_rad=msg.nominal.steer_rad if msg.nominal else math.nan,
    )


# ---------------------------------------------------------------- map geometry
@dataclass(frozen=True)
class MapGeometry:
    """Polylines to draw: road edges, lane lines and virtual boundaries, each a list of (K, 2) arrays."""

    edges: tuple[np.ndarray, ...] = ()
    lane_lines: tuple[np.ndarray, ...] = ()
    virtual_boundaries: tuple[np.ndarray, ...] = ()
    name: str = ""
    cameras: tuple[tuple[float, float, float, float], ...] = ()  # fields of view: x_min, y_min, x_max, y_max
    static_objects: tuple[np.ndarray, ...] = ()  # closed polygons (debris...), world frame

    def bounds_m(self) -> tuple[float, float, float, float] | None:
        """(x_min, y_min, x_max, y_max) of everything, or None for an empty map."""
        lines = [*self.edges, *self.lane_lines, *self.virtual_boundaries]
        if not lines:
            return None
        pts = np.concatenate(lines)
        return float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max())


def map_geometry(road_map: RoadMap, step_m: float | None = None) -> MapGeometry:
    """Drawable polylines of a validated map (:mod:`revisor.maps`).

    Road edges follow each road's drivable-area offsets along the centerline, including the zones that
    move them (an on-ramp's merge widens the right edge); a ``virtual_boundary`` zone is drawn as its own
    line instead, since the road's painted edge is still there. Lane lines divide each road evenly among
    the lanes the map puts on it. ``step_m`` (default: a quarter lane width) is the sampling along s.
    """
    step = float(step_m) if step_m else max(1e-3, 0.25 * road_map.lane_width_m)
    edges: list[np.ndarray] = []
    lanes: list[np.ndarray] = []
    virtual: list[np.ndarray] = []
    for road in road_map.roads.values():
        path = road.path
        s = np.linspace(0.0, path.length_m, max(2, math.ceil(path.length_m / step) + 1))
        painted = [z for z in road.zones if z.kind != "virtual_boundary"]

        def offsets(s_m: float, zones: list = painted, road: Any = road) -> tuple[float, float]:
            left, right = road.left_m, road.right_m
            for z in zones:
                if z.s_from_m <= s_m <= z.s_to_m:
                    left = z.left_m if z.left_m is not None else left
                    right = z.right_m if z.right_m is not None else right
            return left, right

        lr = np.array([offsets(float(si)) for si in s])
        for side in (0, 1):
            edges.append(np.array([path.pose_at(float(si), float(d))[:2]
                                   for si, d in zip(s, lr[:, side], strict=True)]))
        n_lanes = sum(1 for lane in road_map.lanes.values() if lane.road == road.id)
        for i in range(1, max(1, n_lanes)):
            d = road.right_m + (road.left_m - road.right_m) * i / n_lanes
            lanes.append(np.array([path.pose_at(float(si), d)[:2] for si in s]))
        for z in road.zones:
            if z.kind != "virtual_boundary":
                continue
            zs = np.linspace(z.s_from_m, z.s_to_m, max(2, math.ceil((z.s_to_m - z.s_from_m) / step) + 1))
            for d in (z.right_m, z.left_m):
                if d is not None:
                    virtual.append(np.array([path.pose_at(float(si), d)[:2] for si in zs]))
    statics = []
    for so in getattr(road_map, "static_objects", ()):
        poly = np.asarray(so["polygon"], dtype=np.float64)
        statics.append(np.concatenate([poly, poly[:1]]))
    return MapGeometry(tuple(edges), tuple(lanes), tuple(virtual), road_map.name,
                       tuple(tuple(float(c[k]) for k in ("x_min_m", "y_min_m", "x_max_m", "y_max_m"))
                             for c in road_map.cameras), tuple(statics))


# ---------------------------------------------------------------- geometry helpers (vectorised)


def outline_segments(corners: np.ndarray) -> np.ndarray:
    """(N, 4, 2) corners -> (4N, 2, 2) closed-outline segments."""
    if len(corners) == 0:
        return np.zeros((0, 2, 2))
    return np.stack([corners, np.roll(corners, -1, axis=1)], axis=2).reshape(-1, 2, 2)


def predict_endpoints(x_m: np.ndarray, y_m: np.ndarray, yaw_rad: np.ndarray, speed_mps: np.ndarray,
                      wheelbase_m: np.ndarray, accel_mps2: np.ndarray, steer_rad: np.ndarray,
                      horizon_s: float, steps: int = 8) -> np.ndarray:
    """(N, 2) where each vehicle would be after ``horizon_s`` holding a command (kinematic bicycle,
    no reversing). Drawn as the command's arrow: a braking command gives a short arrow, a steering one
    a bent-away tip, so nominal and revised commands can be compared at a glance."""
    x, y, yaw, v = (np.array(a, dtype=np.float64) for a in (x_m, y_m, yaw_rad, speed_mps))
    tan_d = np.tan(np.clip(steer_rad, -1.2, 1.2))
    dt = horizon_s / steps
    for _ in range(steps):
        v_next = np.maximum(v + accel_mps2 * dt, 0.0)
        v_mid = 0.5 * (v + v_next)
        yaw_mid = yaw + 0.5 * v_mid * tan_d / wheelbase_m * dt
        x = x + v_mid * np.cos(yaw_mid) * dt
        y = y + v_mid * np.sin(yaw_mid) * dt
        yaw = yaw + v_mid * tan_d / wheelbase_m * dt
        v = v_next
    return np.stack([x, y], axis=1)


# ---------------------------------------------------------------- ring buffer for plots
class RingBuffer:
    """A fixed-capacity ring of rows of floats; :meth:`arrays` returns the columns oldest first."""

    def __init__(self, capacity: int, columns: int) -> None:
        if capacity < 1 or columns < 1:
            raise ValueError("capacity and columns must be positive")
        self._data = np.full((capacity, columns), np.nan)
        self._next = 0
        self._count = 0

    def __len__(self) -> int:
        return self._count

    @property
    def capacity(self) -> int:
        return len(self._data)

    def append(self, row: tuple[float, ...] | list[float] | np.ndarray) -> None:
        self._data[self._next] = row
        self._next = (self._next + 1) % len(self._data)
        self._count = min(self._count + 1, len(self._data))

    def arrays(self) -> tuple[np.ndarray, ...]:
        if self._count < len(self._data):
            ordered = self._data[: self._count]
        else:
            ordered = np.roll(self._data, -self._next, axis=0)
        return tuple(ordered[:, i].copy() for i in range(self._data.shape[1]))


# Columns of a vehicle's plot history.
HISTORY_COLUMNS = ("t_s", "nominal_accel_mps2", "revised_accel_mps2", "nominal_steer_rad",
                   "revised_steer_rad", "min_h")


# ---------------------------------------------------------------- snapshots for the renderer
@dataclass(frozen=True)
class Grid:
    """One camera's occupancy grid: cells, resolution and the world position of cell (0, 0)'s corner."""

    cells: np.ndarray  # (H, W) uint8, row index -> +y, column index -> +x
    resolution_m: float
    origin_xy_m: tuple[float, float]
    stamp_ns: int
    seq: int

    @property
    def size_m(self) -> tuple[float, float]:
        h, w = self.cells.shape
        return w * self.resolution_m, h * self.resolution_m

    @property
    def center_m(self) -> tuple[float, float]:
        w, h = self.size_m
        return self.origin_xy_m[0] + 0.5 * w, self.origin_xy_m[1] + 0.5 * h


@dataclass(frozen=True)
class Frame:
    """Everything the scene shows at one instant, as arrays (N = vehicles)."""

    t_s: float  # seconds since the model started
    ids: tuple[str, ...]
    poses: np.ndarray  # (N, 3) x_m, y_m, yaw_rad
    sizes_m: np.ndarray  # (N, 2) length, width
    statuses: tuple[str, ...]
    colors: np.ndarray  # (N, 3) uint8
    nominal_arrows: np.ndarray  # (A, 2, 2) start/end, only vehicles with a fresh nominal
    revised_arrows: np.ndarray  # (B, 2, 2)
    detected_outlines: np.ndarray  # (4M, 2, 2) segments
    supplementary_outlines: np.ndarray  # (4K, 2, 2)


@dataclass(frozen=True)
class FleetStats:
    vehicles: int
    commands_per_s: float  # revised-command messages per second (all statuses)
    revisions_per_s: float  # commands the worker actually changed (status revised) per second
    fallbacks_total: int
    fallback_now: int
    collisions_now: int  # overlapping pairs in the latest states
    collisions_total: int  # pairs that started to overlap since the dashboard started
    latency_p99_ms: float
    worker_mode: str
    rejected: int


# ---------------------------------------------------------------- the model
@dataclass
class _Vehicle:
    state: VehicleView
    nominal: CommandView | None = None
    revised: CommandView | None = None
    history: RingBuffer = field(default_factory=lambda: RingBuffer(600, len(HISTORY_COLUMNS)))


class FleetModel:
    """Latest-value model of the fleet. Feed it with ``ingest_*``; read :meth:`frame` and :meth:`stats`.

    Parameters: ``stale_s`` — a state or command older than this is not shown as current (vehicle hidden,
    status "no command"); ``window_s`` — the window of the per-second rates and of the latency p99;
    ``arrow_horizon_s`` — how far ahead the command arrows predict; ``history_len`` — samples per vehicle
    kept for the plots.
    """

    def __init__(self, *, t0_ns: int, stale_s: float = 1.0, window_s: float = 5.0,
                 arrow_horizon_s: float = 1.0, history_len: int = 600) -> None:
        self.t0_ns = int(t0_ns)
        self.stale_s = float(stale_s)
        self.window_s = float(window_s)
        self.arrow_horizon_s = float(arrow_horizon_s)
        self.history_len = int(history_len)
        self.vehicles: dict[str, _Vehicle] = {}
        self.map = MapGeometry()
        self.road_map: RoadMap | None = None
        self.worker_modes: dict[str, str] = {}  # shard -> mode
        self.boxes: dict[str, tuple[np.ndarray, int]] = {}  # camera -> ((N, >=5) rows, stamp_ns)
        self.supplementary: dict[str, tuple[np.ndarray, int]] = {}
        self.scene: tuple[np.ndarray, list[str], int] | None = None  # fused obstacles, labels, stamp
        self.grids: dict[str, Grid] = {}
        self.rejected = 0
        self.last_rejection = ""
        self.fallbacks_total = 0
        self.collisions_total = 0
        self._overlapping: set[tuple[str, str]] = set()
        self._events: deque[tuple[int, bool]] = deque()  # (arrival_ns, status == revised)
        self._latencies: deque[tuple[int, float]] = deque()

    # ------------------------------------------------------------ ingestion (never raises on bad input)
    def _reject(self, what: str, exc: Exception) -> None:
        self.rejected += 1
        self.last_rejection = f"{what}: {exc}"

    def _t_s(self, ns: int) -> float:
        return (ns - self.t0_ns) * 1e-9

    def ingest_state(self, vehicle_id: str, payload: bytes) -> bool:
        try:
            view = decode_state(vehicle_id, payload)
        except InputError as exc:
            self._reject(f"state {vehicle_id}", exc)
            return False
        entry = self.vehicles.get(vehicle_id)
        if entry is None:
            history = RingBuffer(self.history_len, len(HISTORY_COLUMNS))
            self.vehicles[vehicle_id] = _Vehicle(view, history=history)
        else:
            entry.state = view
        return True

    def ingest_nominal(self, vehicle_id: str, payload: bytes, arrival_ns: int) -> bool:
        entry = self.vehicles.get(vehicle_id)
        try:
            cmd = decode_nominal(payload, arrival_ns)
        except InputError as exc:
            self._reject(f"nominal {vehicle_id}", exc)
            return False
        if entry is None:  # a command for a vehicle we have no state of yet: nothing to draw it on
            return False
        entry.nominal = cmd
        return True

    def ingest_revised(self, vehicle_id: str, payload: bytes, arrival_ns: int) -> bool:
        """Every revised message (not only the latest) should come through here: it feeds the rates."""
        try:
            cmd = decode_revised(payload, arrival_ns)
        except InputError as exc:
            self._reject(f"revised {vehicle_id}", exc)
            return False
        self._events.append((arrival_ns, cmd.status == REVISED))
        if cmd.status == FALLBACK:
            self.fallbacks_total += 1
        if math.isfinite(cmd.latency_ms):
            self._latencies.append((arrival_ns, cmd.latency_ms))
        entry = self.vehicles.get(vehicle_id)
        if entry is None:
            return False
        entry.revised = cmd
        # Plot the nominal this very command revised when the worker echoes it, else the latest one seen.
        nominal = entry.nominal
        a_nom, d_nom = cmd.nominal_accel_mps2, cmd.nominal_steer_rad
        if not math.isfinite(a_nom) and nominal is not None:
            a_nom, d_nom = nominal.accel_mps2, nominal.steer_rad
        entry.history.append((self._t_s(arrival_ns), a_nom, cmd.accel_mps2, d_nom, cmd.steer_rad, cmd.min_h))
        return True

    def _ingest_rows(self, what: str, payload: bytes, min_cols: int) -> tuple[np.ndarray, dict] | None:
        try:
            rows, header = decode_array(payload)
            if rows.ndim != 2 or (rows.shape[0] and rows.shape[1] < min_cols):
                raise InputError(f"expected (N, >={min_cols}) rows, got shape {rows.shape}")
            rows = np.asarray(rows, dtype=np.float64)
            if not np.all(np.isfinite(rows[:, :5])):
                raise InputError("non-finite box")
        except (InputError, ValueError, TypeError) as exc:
            self._reject(what, exc)
            return None
        return rows, header

    def ingest_boxes(self, camera: str, payload: bytes) -> bool:
        got = self._ingest_rows(f"boxes {camera}", payload, 5)
        if got is None:
            return False
        self.boxes[camera] = (got[0], int(got[1].get("stamp_ns", 0) or 0))
        return True

    def ingest_supplementary(self, camera: str, payload: bytes) -> bool:
        got = self._ingest_rows(f"supplementary {camera}", payload, 5)
        if got is None:
            return False
        self.supplementary[camera] = (got[0], int(got[1].get("stamp_ns", 0) or 0))
        return True

    def ingest_scene(self, payload: bytes) -> bool:
        got = self._ingest_rows("scene", payload, 5)
        if got is None:
            return False
        labels = got[1].get("labels")
        labels = [str(v) for v in labels] if isinstance(labels, list) else [""] * len(got[0])
        self.scene = (got[0], labels, int(got[1].get("stamp_ns", 0) or 0))
        return True

    def ingest_grid(self, camera: str, payload: bytes) -> bool:
        try:
            cells, header = decode_array(payload)
            if cells.ndim != 2 or cells.size == 0:
                raise InputError(f"grid must be a non-empty 2-D array, got shape {cells.shape}")
            res = float(header.get("resolution_m", math.nan))
            origin = header.get("origin_xy_m")
            ox, oy = math.nan, math.nan
            if isinstance(origin, list) and len(origin) == 2:
                ox, oy = float(origin[0]), float(origin[1])
            if not (res > 0 and math.isfinite(res) and math.isfinite(ox) and math.isfinite(oy)):
                raise InputError(f"grid needs resolution_m > 0 and origin_xy_m, got {res}, {origin}")
        except (InputError, ValueError, TypeError) as exc:
            self._reject(f"grid {camera}", exc)
            return False
        self.grids[camera] = Grid(cells, res, (ox, oy), int(header.get("stamp_ns", 0) or 0),
                                  int(header.get("seq", 0) or 0))
        return True

    def ingest_worker_mode(self, payload: bytes) -> bool:
        """A worker's report of its current mode (``revisor/status/worker/mode``, one per shard)."""
        try:
            msg = decode(payload, WorkerStatus)
        except InputError as exc:
            self._reject("worker mode", exc)
            return False
        self.worker_modes[msg.shard] = msg.mode
        return True

    @property
    def worker_mode(self) -> str:
        """The workers' mode: "?" before any report, the common mode, or "mixed: ..." while shards differ."""
        modes = sorted(set(self.worker_modes.values()))
        if not modes:
            return "?"
        return modes[0] if len(modes) == 1 else "mixed: " + ", ".join(modes)

    def ingest_map(self, payload: bytes) -> bool:
        try:
            msg = decode_json(payload)
            for envelope in ("stamp_ns", "seq", "id"):  # the contract's envelope is not part of the map
                msg.pop(envelope, None)
            road_map = parse_road_map(msg, "revisor/map")
            geometry = map_geometry(road_map)
        except (InputError, ValueError, TypeError) as exc:
            self._reject("map", exc)
            return False
        self.road_map = road_map
        self.map = geometry
        return True

    # ------------------------------------------------------------ reading
    def fresh_vehicles(self, now_ns: int) -> list[_Vehicle]:
        """Vehicles whose state is younger than ``stale_s``, sorted by id (a stable draw order)."""
        limit = self.stale_s * 1e9
        return [self.vehicles[k] for k in sorted(self.vehicles)
                if now_ns - self.vehicles[k].state.stamp_ns <= limit]

    def status_of(self, entry: _Vehicle, now_ns: int) -> str:
        if entry.state.watchdog:
            return WATCHDOG
        cmd = entry.revised
        if cmd is None or (now_ns - cmd.stamp_ns) > self.stale_s * 1e9 or cmd.status not in STATUSES:
            return NO_COMMAND
        return cmd.status

    def _boxes_rows(self, now_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Detector boxes and supplementary boxes to outline, from every fresh camera message."""
        limit = self.stale_s * 1e9
        det, sup = [], []
        for rows, stamp_ns in self.boxes.values():
            if now_ns - stamp_ns > limit or len(rows) == 0:
                continue
            kind = rows[:, 7] if rows.shape[1] > 7 else np.zeros(len(rows))
            det.append(rows[kind != KIND_SUPPLEMENTARY, :5])
            sup.append(rows[kind == KIND_SUPPLEMENTARY, :5])
        for rows, stamp_ns in self.supplementary.values():
            if now_ns - stamp_ns <= limit and len(rows):
                sup.append(rows[:, :5])
        empty = np.zeros((0, 5))
        return (np.concatenate(det) if det else empty), (np.concatenate(sup) if sup else empty)

    def frame(self, now_ns: int) -> Frame:
        vs = self.fresh_vehicles(now_ns)
        n = len(vs)
        poses = np.array([(e.state.x_m, e.state.y_m, e.state.yaw_rad) for e in vs]).reshape(n, 3)
        sizes = np.array([(e.state.length_m, e.state.width_m) for e in vs]).reshape(n, 2)
        statuses = tuple(self.status_of(e, now_ns) for e in vs)
        colors = np.array([STATUS_COLORS_RGB[s] for s in statuses], dtype=np.uint8).reshape(n, 3)
        arrows = {}
        for which in ("nominal", "revised"):
            sel = [i for i, e in enumerate(vs) if (c := getattr(e, which)) is not None
                   and now_ns - c.stamp_ns <= self.stale_s * 1e9]
            if not sel:
                arrows[which] = np.zeros((0, 2, 2))
                continue
            cmds = [getattr(vs[i], which) for i in sel]
            st = [vs[i].state for i in sel]
            start = poses[sel, :2]
            end = predict_endpoints(
                start[:, 0], start[:, 1], poses[sel, 2],
                np.array([s.speed_mps for s in st]), np.array([s.wheelbase_m for s in st]),
                np.array([c.accel_mps2 for c in cmds]), np.array([c.steer_rad for c in cmds]),
                self.arrow_horizon_s)
            arrows[which] = np.stack([start, end], axis=1)
        det, sup = self._boxes_rows(now_ns)
        return Frame(
            t_s=self._t_s(now_ns),
            ids=tuple(e.state.id for e in vs),
            poses=poses,
            sizes_m=sizes,
            statuses=statuses,
            colors=colors,
            nominal_arrows=arrows["nominal"],
            revised_arrows=arrows["revised"],
            detected_outlines=outline_segments(boxes_corners(det)),
            supplementary_outlines=outline_segments(boxes_corners(sup)),
        )

    def update_collisions(self, now_ns: int) -> int:
        """Check the latest states for overlapping rectangles; returns the pairs overlapping now.

        States of different vehicles are stamped up to one vehicle period apart, so each is first carried
        forward to ``now_ns`` along its heading (otherwise two cars in a tight queue would seem to touch).
        """
        vs = self.fresh_vehicles(now_ns)
        if len(vs) < 2:
            self._overlapping = set()
            return 0
        dt = np.array([max(0.0, (now_ns - e.state.stamp_ns) * 1e-9) for e in vs])
        yaw = np.array([e.state.yaw_rad for e in vs])
        v = np.array([e.state.speed_mps for e in vs])
        x = np.array([e.state.x_m for e in vs]) + v * np.cos(yaw) * dt
        y = np.array([e.state.y_m for e in vs]) + v * np.sin(yaw) * dt
        corners = box_corners(x, y, np.array([e.state.length_m for e in vs]),
                              np.array([e.state.width_m for e in vs]), yaw)
        now = {(vs[i].state.id, vs[j].state.id) for i, j in overlapping_pairs(corners)}
        self.collisions_total += len(now - self._overlapping)
        self._overlapping = now
        return len(now)

    def stats(self, now_ns: int) -> FleetStats:
        horizon = now_ns - int(self.window_s * 1e9)
        while self._events and self._events[0][0] < horizon:
            self._events.popleft()
        while self._latencies and self._latencies[0][0] < horizon:
            self._latencies.popleft()
        span_s = self.window_s
        if self._events:
            # Before a full window has passed, divide by the time actually observed.
            span_s = min(self.window_s, max(1e-3, (now_ns - max(self.t0_ns, horizon)) * 1e-9))
        vs = self.fresh_vehicles(now_ns)
        latencies = np.array([lat for _, lat in self._latencies])
        return FleetStats(
            vehicles=len(vs),
            commands_per_s=len(self._events) / span_s,
            revisions_per_s=sum(1 for _, r in self._events if r) / span_s,
            fallbacks_total=self.fallbacks_total,
            fallback_now=sum(1 for e in vs if self.status_of(e, now_ns) == FALLBACK),
            collisions_now=len(self._overlapping),
            collisions_total=self.collisions_total,
            latency_p99_ms=float(np.percentile(latencies, 99)) if len(latencies) else math.nan,
            worker_mode=self.worker_mode,
            rejected=self.rejected,
        )

    def history(self, vehicle_id: str) -> tuple[np.ndarray, ...] | None:
        entry = self.vehicles.get(vehicle_id)
        return entry.history.arrays() if entry is not None else None

    def obstacles_near(self, vehicle_id: str, now_ns: int, radius_m: float) -> list[dict[str, float]]:
        """The obstacles the worker would consider for ``vehicle_id``: the fused scene minus the ego when
        present (its label, or, the hub's rows being track ids, a row centred on the ego's own body), else
        the other vehicles' states; within ``radius_m``, nearest first."""
        entry = self.vehicles.get(vehicle_id)
        if entry is None:
            return []
        ego = entry.state
        out: list[dict[str, float]] = []
        if self.scene is not None and now_ns - self.scene[2] <= self.stale_s * 1e9:
            rows, labels, _ = self.scene
            c, sn = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
            for row, label in zip(rows, labels + [""] * (len(rows) - len(labels)), strict=False):
                dx, dy = row[0] - ego.x_m, row[1] - ego.y_m
                lon, lat = dx * c + dy * sn, dy * c - dx * sn
                own = (label not in self.vehicles  # a track (or an unlabelled row) where the ego's body is
                       and abs(lon) < 0.25 * ego.length_m and abs(lat) < 0.5 * ego.width_m)
                if label == vehicle_id or own:
                    continue
                out.append({"x_m": row[0], "y_m": row[1], "length_m": row[2], "width_m": row[3],
                            "yaw_rad": row[4]})
        else:
            for other in self.fresh_vehicles(now_ns):
                if other.state.id == vehicle_id:
                    continue
                s = other.state
                out.append({"x_m": s.x_m, "y_m": s.y_m, "length_m": s.length_m, "width_m": s.width_m,
                            "yaw_rad": s.yaw_rad})
        out = [o for o in out if math.hypot(o["x_m"] - ego.x_m, o["y_m"] - ego.y_m) <= radius_m]
        out.sort(key=lambda o: math.hypot(o["x_m"] - ego.x_m, o["y_m"] - ego.y_m))
        return [{k: float(v) for k, v in o.items()} for o in out]
