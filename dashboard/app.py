"""`revisor dashboard`: the viser web dashboard process (the only dashboard module that imports zenoh).

``revisor dashboard --connect ENDPOINT [--port 8080] [--host 127.0.0.1]`` serves the page and prints the
URL actually bound (viser moves to the next free port when the one asked for is busy; ``--port 0`` picks
any). Zenoh side: a client session that subscribes to every state, command and perception key with
callbacks that only store the newest payload (plus every revised command, for the rates), queries the
road map from the hub, and publishes nothing but the user's control messages (worker mode, pause / resume,
disturbances) and its liveliness token. The render loop runs on its own thread at ``--rate-hz``: it drains
the inbox into :class:`dashboard.model.FleetModel` and pushes one atomic update to the browsers. A slow or
absent browser therefore only delays this loop, never a zenoh callback or another process's command.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import viser
import zenoh

from dashboard.barrier_outline import barrier_ellipses, polylines_to_segments
from dashboard.model import FleetModel, Frame, Grid, MapGeometry
from dashboard.render import Controls, Panels, SceneLayer, top_down_camera
from revisor import batch, contract
from revisor.errors import InputError
from revisor.reject_log import RejectLog
from revisor.transport import (
    RX_MAX_FRAME_MESSAGE_BYTES,
    add_config_flag,
    add_connect_flag,
    config_from_file,
    connect_endpoints,
    open_client,
    setup_logging,
    stop_on_signals,
)

log = logging.getLogger("revisor.dashboard")

BARRIER_RADIUS_LENGTHS = 8.0  # obstacles within this many ego lengths get a barrier outline
BARRIER_MAX_OBSTACLES = 6
PANEL_PX = 400.0  # width of viser's "large" control panel, for fitting the map beside it


class Inbox:
    """Filled by zenoh callbacks (short: store and return), drained by the render loop."""

    def __init__(self, revised_capacity: int = 100_000) -> None:
        self._lock = threading.Lock()
        self._latest: dict[tuple[str, str], tuple[bytes, int]] = {}
        self._revised: deque[tuple[str, bytes, int]] = deque(maxlen=revised_capacity)
        self._worker: deque[bytes] = deque(maxlen=1000)

    def put(self, kind: str, name: str, payload: bytes) -> None:
        item = (payload, time.time_ns())
        with self._lock:
            self._latest[(kind, name)] = item

    def put_revised(self, vehicle_id: str, payload: bytes) -> None:
        item = (vehicle_id, payload, time.time_ns())
        with self._lock:
            self._revised.append(item)

    def put_worker(self, payload: bytes) -> None:
        # Every report: the shards share one key, so "latest per key" would hide all but one of them.
        with self._lock:
            self._worker.append(payload)

    def drain(self) -> tuple[dict[tuple[str, str], tuple[bytes, int]], list[tuple[str, bytes, int]],
                             list[bytes]]:
        with self._lock:
            latest, self._latest = self._latest, {}
            revised = list(self._revised)
            self._revised.clear()
            worker = list(self._worker)
            self._worker.clear()
        return latest, revised, worker


class FleetLink:
    """The dashboard's zenoh session: subscriptions into an :class:`Inbox`, control publishers."""

    def __init__(self, connect: list[str], inbox: Inbox, name: str = "dashboard",
                 config: str | None = None) -> None:
        self.inbox = inbox
        # --config: the operator's credential (`revisor up --secure` writes dashboard.json5).
        self.session = zenoh.open(config_from_file(config, connect)) if config else \
            open_client(connect, max_message_bytes=RX_MAX_FRAME_MESSAGE_BYTES)  # it shows the camera grids
        self._subs: list[Any] = []
        for key, kind, parse in (
            (contract.ALL_STATES, "state", contract.vehicle_id_of),
            (contract.ALL_NOMINAL, "nominal", contract.vehicle_id_of),
            (contract.ALL_BOXES, "boxes", contract.camera_of),
            (contract.ALL_GRIDS, "grid", contract.camera_of),
            (contract.ALL_SUPPLEMENTARY, "supplementary", contract.camera_of),
            (contract.key_scene(), "scene", None),
            (contract.key_map(), "map", None),
        ):
            self._subs.append(self.session.declare_subscriber(key, self._store(kind, parse)))
        self._subs.append(self.session.declare_subscriber(contract.ALL_REVISED, self._on_revised))
        # The vehicle processes' and workers' batches (revisor.batch): each item as its per-vehicle message.
        self._rejects = RejectLog(log)
        for key in (contract.ALL_BATCH_STATES, contract.ALL_BATCH_NOMINAL, contract.ALL_BATCH_REVISED):
            self._subs.append(self.session.declare_subscriber(key, self._on_batch))
        self._subs.append(self.session.declare_subscriber(
            contract.key_worker_status(), lambda sample: inbox.put_worker(sample.payload.to_bytes())))
        # Control messages are rare and must arrive: BLOCK + real-time priority, express (not batched).
        self._control = {
            key: self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                priority=zenoh.Priority.REAL_TIME, express=True)
            for key in (contract.key_worker_mode(), contract.key_sim_control())}
        self._seq = 0
        self._token = self.session.liveliness().declare_token(contract.key_alive("dashboard", name))

    def _store(self, kind: str, parse: Any):
        inbox = self.inbox

        def callback(sample: zenoh.Sample) -> None:
            try:
                name = parse(str(sample.key_expr)) if parse else ""
            except ValueError:
                return
            inbox.put(kind, name, sample.payload.to_bytes())
        return callback

    def _on_revised(self, sample: zenoh.Sample) -> None:
        try:
            vid = contract.vehicle_id_of(str(sample.key_expr))
        except ValueError:
            return
        self.inbox.put_revised(vid, sample.payload.to_bytes())

    def _on_batch(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        what = batch.kind_of(key)
        if what is None:
            return
        try:
            items, _ = batch.split(sample.payload.to_bytes())
        except InputError as exc:
            self._rejects.reject(f"batch on {key}", str(exc))
            return
        kind = what[0]
        if kind == "revised":
            for vid, payload in items:
                self.inbox.put_revised(vid, payload)
        else:
            for vid, payload in items:
                self.inbox.put(kind, vid, payload)

    def request_map(self, timeout_s: float = 2.0) -> bytes | None:
        """Ask the hub's queryable for the map (late joiner)."""
        try:
            for reply in self.session.get(contract.key_map(), timeout=timeout_s):
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes()
        except zenoh.ZError as exc:
            log.warning("map query failed: %s", exc)
        return None

    def publish_control(self, key: str, msg: dict[str, Any]) -> None:
        self._seq += 1
        self._control[key].put(contract.encode_json(contract.stamp(msg, self._seq)))
        log.info("sent %s %s", key, msg)

    def close(self) -> None:
        for entity in [*self._subs, *self._control.values(), self._token]:
            try:
                entity.undeclare()
            except Exception as exc:  # closing must go on even if one entity is already gone
                log.debug("undeclare: %s", exc)
        self.session.close()


@dataclass(frozen=True)
class _ReplayItem:
    t_ns: int
    frame: Frame
    selected: str | None
    barrier: np.ndarray
    grids: dict[str, Grid] | None  # only when they changed


class Dashboard:
    """The render loop: inbox -> model -> viser, at ``rate_hz``; grids and panels at lower rates."""

    def __init__(self, server: viser.ViserServer, link: FleetLink | None, inbox: Inbox, *,
                 rate_hz: float = 20.0, grid_hz: float = 5.0, panel_hz: float = 4.0,
                 replay_dir: Path = Path("replays"), replay_max_s: float = 120.0,
                 select: str | None = None) -> None:
        self.server = server
        self.link = link
        self.inbox = inbox
        self.model = FleetModel(t0_ns=time.time_ns())
        self.rate_hz = float(rate_hz)
        self.grid_period_ns = int(1e9 / max(grid_hz, 0.1))
        self.panel_period_ns = int(1e9 / max(panel_hz, 0.1))
        self.replay_dir = Path(replay_dir)
        self.replay_max_s = float(replay_max_s)
        self._replay: deque[_ReplayItem] = deque()
        self._replay_lock = threading.Lock()
        self._stop = threading.Event()
        self._map_ok = False
        self._last_map_query_ns = 0
        self._last_grid_ns = 0
        self._last_panel_ns = 0
        self._last_collision_ns = 0
        self._tick_times: deque[float] = deque(maxlen=200)
        self._tick_ms: deque[float] = deque(maxlen=200)
        self._tick_cpu_ms: deque[float] = deque(maxlen=200)  # the render thread's own CPU time
        self.frames = 0
        self._initial_select = select
        self.scene = SceneLayer(server, MapGeometry(), vehicle_width_m=0.2)
        self.panels = Panels(server, Controls(self._set_mode, self._pause, self._resume, self._disturb,
                                              self.save_replay), self.scene)
        self.scene.on_fleet_created = self._wire_fleet_click  # type: ignore[method-assign]
        server.on_client_connect(self._on_client)

    # ------------------------------------------------------------ controls (GUI thread)
    def _set_mode(self, mode: str) -> None:
        if self.link:
            self.link.publish_control(contract.key_worker_mode(), {"mode": mode})

    def _pause(self) -> None:
        if self.link:
            self.link.publish_control(contract.key_sim_control(), {"command": "pause"})

    def _resume(self) -> None:
        if self.link:
            self.link.publish_control(contract.key_sim_control(), {"command": "resume"})

    def _disturb(self, vehicle_id: str, kind: str) -> None:
        if self.link:
            self.link.publish_control(contract.key_sim_control(),
                                      {"command": "disturb", "vehicle": vehicle_id, "kind": kind})

    # ------------------------------------------------------------ camera
    def _bounds(self) -> tuple[float, float, float, float] | None:
        rm = self.model.road_map
        return rm.bounds_m if rm is not None else self.model.map.bounds_m()

    def _fit_view(self, client: viser.ClientHandle) -> None:
        bounds = self._bounds()
        if bounds is None:
            return
        position, look_at = top_down_camera(bounds, float(client.camera.image_width) or 1280.0,
                                            float(client.camera.image_height) or 800.0,
                                            float(client.camera.fov) or 1.0, PANEL_PX)
        with client.atomic():
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.position = position
            client.camera.look_at = look_at

    def _on_client(self, client: viser.ClientHandle) -> None:
        self._fit_view(client)

    def _follow(self, frame: Frame) -> None:
        sel = self.panels.selected
        if not self.panels.follow.value or sel not in frame.ids:
            return
        x, y, _ = frame.poses[frame.ids.index(sel)]
        height = 14.0 * float(frame.sizes_m[frame.ids.index(sel)][0])
        for client in self.server.get_clients().values():
            # Keep the vehicle in the middle of the part of the view the panel leaves free.
            m_per_px = 2.0 * height * math.tan(0.5 * (float(client.camera.fov) or 1.0)) / (
                float(client.camera.image_height) or 800.0)
            look_x = float(x) + 0.5 * PANEL_PX * m_per_px
            client.camera.position = (look_x, float(y) - 1e-3 * height, height)
            client.camera.look_at = (look_x, float(y), 0.0)

    def _wire_fleet_click(self, handle: viser.BatchedMeshHandle) -> None:
        @handle.on_click
        def _(event: viser.SceneNodePointerEvent) -> None:
            # Batched meshes report no instance index: intersect the ray with the boxes' mid-plane and take
            # the nearest vehicle.
            ox, oy, oz = event.ray_origin
            dx, dy, dz = event.ray_direction
            if abs(dz) < 1e-9:
                return
            t = (0.5 * self.scene.box_height_m - oz) / dz
            px, py = ox + t * dx, oy + t * dy
            frame = self._last_frame
            if frame is None or not frame.ids:
                return
            i = int(np.argmin(np.hypot(frame.poses[:, 0] - px, frame.poses[:, 1] - py)))
            self.panels.select(frame.ids[i])

    # ------------------------------------------------------------ loop
    _last_frame: Frame | None = None

    def _ingest(self, now_ns: int) -> None:
        latest, revised, worker = self.inbox.drain()
        m = self.model
        for (kind, name), (payload, arrival_ns) in latest.items():
            if kind == "state":
                m.ingest_state(name, payload)
            elif kind == "nominal":
                m.ingest_nominal(name, payload, arrival_ns)
            elif kind == "boxes":
                m.ingest_boxes(name, payload)
            elif kind == "grid":
                m.ingest_grid(name, payload)
            elif kind == "supplementary":
                m.ingest_supplementary(name, payload)
            elif kind == "scene":
                m.ingest_scene(payload)
            elif kind == "map":
                self._apply_map(payload)
        if worker and sum(m.ingest_worker_mode(payload) for payload in worker):
            self.panels.update_worker_mode(m.worker_mode)
        for vid, payload, arrival_ns in revised:
            m.ingest_revised(vid, payload, arrival_ns)
        if not self._map_ok and self.link and now_ns - self._last_map_query_ns > 2e9:
            self._last_map_query_ns = now_ns
            payload = self.link.request_map(timeout_s=1.0)
            if payload is not None:
                self._apply_map(payload)

    def _apply_map(self, payload: bytes) -> None:
        if not self.model.ingest_map(payload):
            log.warning("map rejected: %s", self.model.last_rejection)
            return
        self._map_ok = True
        rm = self.model.road_map
        if rm is not None:
            self.scene.width_m = rm.vehicle.width_m
            self.scene.box_height_m = 0.5 * rm.vehicle.width_m
        self.scene.set_map(self.model.map)
        bounds = self._bounds()
        if bounds is not None:  # also what the viewer's "reset view" returns to
            cam = self.server.initial_camera
            cam.position, cam.look_at = top_down_camera(bounds, 1280.0, 800.0, cam.fov, PANEL_PX)
            cam.up = (0.0, 0.0, 1.0)
        for client in self.server.get_clients().values():
            self._fit_view(client)
        g = self.model.map
        log.info("map %s: %d edges, %d lane lines, %d virtual boundaries", g.name, len(g.edges),
                 len(g.lane_lines), len(g.virtual_boundaries))

    def _barrier(self, frame: Frame, now_ns: int) -> np.ndarray:
        sel = self.panels.selected
        entry = self.model.vehicles.get(sel) if sel else None
        if entry is None or sel not in frame.ids:
            return np.zeros((0, 2, 2))
        s = entry.state
        obstacles = self.model.obstacles_near(sel, now_ns, BARRIER_RADIUS_LENGTHS * s.length_m)
        try:
            outlines, _ = barrier_ellipses(s.x_m, s.y_m, s.yaw_rad, s.length_m, s.width_m,
                                           obstacles[:BARRIER_MAX_OBSTACLES])
        except ValueError:
            return np.zeros((0, 2, 2))
        return polylines_to_segments(outlines)

    def tick(self) -> None:
        t_start = time.perf_counter()
        cpu_start = time.thread_time()
        now_ns = time.time_ns()
        self._ingest(now_ns)
        m = self.model
        if now_ns - self._last_collision_ns >= 1e8:  # 10 Hz is plenty to count collisions
            self._last_collision_ns = now_ns
            m.update_collisions(now_ns)
        frame = m.frame(now_ns)
        self._last_frame = frame
        if self._initial_select and self._initial_select in frame.ids:
            self.panels.set_vehicle_ids(frame.ids)
            self.panels.select(self._initial_select)
            self._initial_select = None
        barrier = self._barrier(frame, now_ns)
        grids_changed: dict[str, Grid] | None = None
        with self.server.atomic():
            self.scene.apply(frame, self.panels.selected, barrier)
            if now_ns - self._last_grid_ns >= self.grid_period_ns:
                self._last_grid_ns = now_ns
                self.scene.apply_grids(m.grids)
                grids_changed = dict(m.grids)
            self._follow(frame)
        if now_ns - self._last_panel_ns >= self.panel_period_ns:
            self._last_panel_ns = now_ns
            self.panels.set_vehicle_ids(frame.ids)
            self.panels.update_fleet(m.stats(now_ns), self.display_hz(), self.tick_ms(), self.tick_cpu_ms())
            self.panels.update_vehicle(m, now_ns)
            self.panels.update_plots(m)
        self._remember(_ReplayItem(now_ns, frame, self.panels.selected, barrier, grids_changed))
        self.frames += 1
        self._tick_times.append(time.perf_counter())
        self._tick_ms.append((time.perf_counter() - t_start) * 1e3)
        self._tick_cpu_ms.append((time.thread_time() - cpu_start) * 1e3)

    def display_hz(self) -> float:
        if len(self._tick_times) < 2:
            return 0.0
        return (len(self._tick_times) - 1) / max(1e-9, self._tick_times[-1] - self._tick_times[0])

    def tick_ms(self) -> float:
        return float(np.mean(self._tick_ms)) if self._tick_ms else 0.0

    def tick_cpu_ms(self) -> float:
        return float(np.mean(self._tick_cpu_ms)) if self._tick_cpu_ms else 0.0

    def run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.perf_counter()
        while not self._stop.is_set():
            try:
                self.tick()
            except Exception:  # one bad frame must not stop the dashboard
                log.exception("render tick failed")
            next_t += period
            delay = next_t - time.perf_counter()
            if delay < -period:  # fell behind (slow machine): do not try to catch up in a burst
                next_t = time.perf_counter()
                delay = 0.0
            self._stop.wait(max(0.0, delay))

    def stop(self) -> None:
        self._stop.set()

    # ------------------------------------------------------------ replay
    def _remember(self, item: _ReplayItem) -> None:
        with self._replay_lock:
            self._replay.append(item)
            horizon = item.t_ns - int(self.replay_max_s * 1e9)
            while self._replay and self._replay[0].t_ns < horizon:
                self._replay.popleft()

    def save_replay(self, seconds: float) -> str:
        """Write the last ``seconds`` as a self-contained HTML replay; returns the file's path."""
        if not (math.isfinite(seconds) and seconds > 0):
            raise ValueError(f"seconds must be > 0, got {seconds}")
        with self._replay_lock:
            items = list(self._replay)
        if not items:
            raise ValueError("nothing recorded yet")
        horizon = items[-1].t_ns - int(seconds * 1e9)
        items = [it for it in items if it.t_ns >= horizon]
        html = build_replay_html(items, self.model.map, self.scene.width_m, dict(self.scene.visible),
                                 self._bounds())
        self.replay_dir.mkdir(parents=True, exist_ok=True)
        path = (self.replay_dir / time.strftime("revisor-replay-%Y%m%d-%H%M%S.html")).resolve()
        path.write_text(html)
        log.info("replay of %.1f s (%d frames) saved to %s", seconds, len(items), path)
        return str(path)


def build_replay_html(items: list[_ReplayItem], geometry: MapGeometry, vehicle_width_m: float,
                      layers: dict[str, bool], bounds_m: tuple[float, float, float, float] | None) -> str:
    """Replay frames into a client-less viser server's scene serializer -> one self-contained HTML page."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        if bounds_m is not None:  # the replay opens on the same top-down view (no panel there)
            cam = server.initial_camera
            cam.position, cam.look_at = top_down_camera(bounds_m, 1280.0, 800.0, cam.fov)
            cam.up = (0.0, 0.0, 1.0)
        layer = SceneLayer(server, geometry, vehicle_width_m)
        layer.visible.update(layers)
        layer.set_map(geometry)
        grids = next((it.grids for it in items if it.grids), None)
        layer.apply(items[0].frame, items[0].selected, items[0].barrier)
        if grids:
            layer.apply_grids(grids)
        serializer = server.get_scene_serializer()
        for prev, item in itertools.pairwise(items):
            serializer.insert_sleep(max(0.0, (item.t_ns - prev.t_ns) * 1e-9))
            layer.apply(item.frame, item.selected, item.barrier)
            if item.grids:
                layer.apply_grids(item.grids)
        return serializer.as_html()
    finally:
        server.stop()


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="revisor dashboard", description=__doc__.split("\n\n")[0])
    add_connect_flag(p)
    add_config_flag(p)
    p.add_argument("--host", default="127.0.0.1", help="address to serve the page on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080, help="HTTP port (default 8080; 0 = any free port)")
    p.add_argument("--rate-hz", type=float, default=20.0, help="scene updates per second (default 20)")
    p.add_argument("--grid-hz", type=float, default=5.0, help="occupancy grid texture updates per second")
    p.add_argument("--replay-dir", default="replays", help="where 'Save replay' writes (default ./replays)")
    p.add_argument("--select", default=None, metavar="ID", help="vehicle selected at start")
    p.add_argument("--duration", type=float, default=0.0, help="stop after S seconds (0 = run until Ctrl-C)")
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    setup_logging(args.log_level)
    if not (args.rate_hz > 0 and args.grid_hz > 0):
        print("revisor dashboard: --rate-hz and --grid-hz must be > 0")
        return 2
    stop = stop_on_signals()
    inbox = Inbox()
    try:
        link = FleetLink(connect_endpoints(args) if args.connect or not args.config else [], inbox,
                         config=args.config)
    except zenoh.ZError as exc:
        print(f"revisor dashboard: cannot connect to {connect_endpoints(args)}: {exc}", flush=True)
        return 1
    server = viser.ViserServer(host=args.host, port=args.port, verbose=False)
    dash = Dashboard(server, link, inbox, rate_hz=args.rate_hz, grid_hz=args.grid_hz,
                     replay_dir=Path(args.replay_dir), select=args.select)
    thread = threading.Thread(target=dash.run, name="dashboard-render", daemon=True)
    thread.start()
    # The port actually bound: viser silently moves to the next one when the requested port is busy.
    print(f"dashboard: http://{args.host}:{server.get_port()}", flush=True)
    t_end = time.monotonic() + args.duration if args.duration > 0 else math.inf
    try:
        while not stop.wait(0.5) and time.monotonic() < t_end:
            pass
    finally:
        dash.stop()
        thread.join(timeout=5.0)
        print(f"dashboard: {dash.frames} frames, {dash.display_hz():.1f} Hz, {dash.tick_ms():.2f} ms/frame "
              f"({dash.tick_cpu_ms():.2f} ms CPU)", flush=True)
        link.close()
        server.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
