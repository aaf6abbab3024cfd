"""viser scene and GUI of the dashboard: builds the nodes once, then applies model snapshots to them.

Consumes :class:`dashboard.model.Frame` / :class:`FleetStats` snapshots and the model's histories; produces
viser scene nodes (map lines, one batched mesh for the whole fleet, labels, outlines, arrows, grid
textures, the barrier outline) and GUI panels. User actions are handed to a :class:`Controls` object given
by the process module, so this module never touches zenoh. :class:`SceneLayer` works on any
``ViserServer`` (the live one, or a client-less one used to record an HTML replay).

Top-down view: +x right, +y up; z only separates layers (grid < road lines < boxes < arrows).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import viser
import viser.uplot

from dashboard.model import (
    FALLBACK,
    NO_COMMAND,
    PASSTHROUGH,
    REVISED,
    STATUS_COLORS_RGB,
    WATCHDOG,
    CommandView,
    FleetModel,
    FleetStats,
    Frame,
    Grid,
    MapGeometry,
    outline_segments,
)
from revisor.contract import MODES
from revisor.geometry import box_corners

# Layer colours (RGB). Kept away from the status colours so a pixel search for those finds the vehicles.
EDGE_RGB = (70, 70, 70)
LANE_RGB = (165, 165, 165)
VIRTUAL_RGB = (0, 150, 170)
CAMERA_RGB = (200, 200, 225)
STATIC_RGB = (120, 80, 30)
DETECTED_RGB = (0, 110, 230)
SUPPLEMENTARY_RGB = (230, 0, 190)
NOMINAL_RGB = (150, 150, 150)
REVISED_RGB = (20, 20, 20)
BARRIER_RGB = (160, 0, 70)
SELECTED_RGB = (0, 0, 0)
GRID_RGBA = (60, 60, 150, 70)

LABEL_PERIOD_S = 0.1  # vehicle id labels follow their boxes at 10 Hz (see _set_labels)

LAYERS = ("Road", "Vehicle ids", "Detector boxes", "Supplementary boxes", "Occupancy grid", "Commands",
          "Barrier outline", "Camera views")

_UNIT_BOX_VERTICES = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)],
                              dtype=np.float32)
_UNIT_BOX_FACES = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                            [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
                           dtype=np.uint32)


# The viewer tone-maps lit materials: under the single ambient light used here (AMBIENT_INTENSITY, no
# directional lights, no environment map) an input channel value maps to the on-screen value below
# (measured in headless Chromium with viser 1.1's client). Vehicles are lit boxes, so their colours are
# passed through the inverse of this curve to appear on screen as the status colours the legend shows.
AMBIENT_INTENSITY = 2.0
_TONE_IN = np.array([0, 15, 30, 45, 60, 75, 90, 105, 120, 135, 150, 165, 180, 195, 210, 225, 240, 255.0])
_TONE_OUT = np.array([0, 38, 69, 93, 113, 129, 143, 154, 163, 172, 179, 185, 190, 195, 199, 202, 205, 208.0])


def screen_to_material_rgb(rgb: np.ndarray) -> np.ndarray:
    """On-screen colour (channels <= 208 reachable) -> the material colour that renders as it."""
    return np.interp(np.asarray(rgb, dtype=np.float64), _TONE_OUT, _TONE_IN).round().astype(np.uint8)


# Material colours that render exactly (±3) as the status colours, calibrated in headless Chromium by
# iterating on the curve's inverse (channels interact in the tone mapping, so the inverse alone is off by
# up to ~25 per channel).
STATUS_MATERIAL_RGB: dict[str, tuple[int, int, int]] = {
    PASSTHROUGH: (12, 117, 25),
    REVISED: (219, 83, 1),
    FALLBACK: (211, 13, 9),
    WATCHDOG: (84, 24, 189),
    NO_COMMAND: (100, 100, 100),
}


def fleet_material_rgb(frame: Frame) -> np.ndarray:
    """(N, 3) material colours of the fleet's boxes, from each vehicle's status."""
    out = screen_to_material_rgb(frame.colors)
    for i, status in enumerate(frame.statuses):
        if status in STATUS_MATERIAL_RGB:
            out[i] = STATUS_MATERIAL_RGB[status]
    return out


def yaw_to_wxyz(yaw_rad: np.ndarray) -> np.ndarray:
    """(N,) yaw about +z -> (N, 4) quaternions (w, x, y, z)."""
    half = 0.5 * np.asarray(yaw_rad, dtype=np.float64)
    out = np.zeros((len(half), 4))
    out[:, 0] = np.cos(half)
    out[:, 3] = np.sin(half)
    return out


def polylines_to_segments(lines: tuple[np.ndarray, ...] | list[np.ndarray],
                          dash_every: int = 0) -> np.ndarray:
    """Polylines -> (N, 2, 2) segments; ``dash_every`` > 0 keeps every other run of that many segments."""
    segs = []
    for line in lines:
        if len(line) < 2:
            continue
        s = np.stack([line[:-1], line[1:]], axis=1)
        if dash_every > 0:
            s = s[(np.arange(len(s)) // dash_every) % 2 == 0]
        segs.append(s)
    return np.concatenate(segs) if segs else np.zeros((0, 2, 2))


def grid_rgba(cells: np.ndarray, upscale: int = 1) -> np.ndarray:
    """Occupancy cells -> an RGBA texture: occupied cells tinted, free cells transparent.

    In viser's image plane (seen from +z) columns run along +x and rows along +y, the grid's own layout.
    """
    occupied = np.asarray(cells) > 0
    img = np.zeros((*occupied.shape, 4), dtype=np.uint8)
    img[occupied] = GRID_RGBA
    if upscale > 1:
        img = np.repeat(np.repeat(img, upscale, axis=0), upscale, axis=1)
    return img


def _to3(segs2d: np.ndarray, z_m: float) -> np.ndarray:
    out = np.zeros((len(segs2d), 2, 3), dtype=np.float32)
    out[:, :, :2] = segs2d
    out[:, :, 2] = z_m
    return out


def top_down_camera(bounds_m: tuple[float, float, float, float], width_px: float, height_px: float,
                    fov_rad: float, panel_px: float = 0.0) -> tuple[tuple[float, float, float],
                                                                   tuple[float, float, float]]:
    """(position, look_at) of a camera looking straight down that fits ``bounds_m`` into the view left of a
    ``panel_px`` wide panel (+x right, +y up). Exactly overhead is degenerate in viser (the view turns
    90 degrees), so the camera sits a hair towards -y."""
    x0, y0, x1, y1 = bounds_m
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    usable_px = max(0.4 * width_px, width_px - panel_px)
    px_per_m = min(usable_px / (1.06 * max(x1 - x0, 1e-3)), height_px / (1.12 * max(y1 - y0, 1e-3)))
    height_m = height_px / px_per_m / (2.0 * math.tan(0.5 * fov_rad))
    look_x = cx + 0.5 * (width_px - usable_px) / px_per_m
    return (look_x, cy - 1e-3 * height_m, height_m), (look_x, cy, 0.0)


@dataclass
class Controls:
    """What the GUI can ask of the fleet (implemented by the process module)."""

    set_mode: Callable[[str], None]
    pause: Callable[[], None]
    resume: Callable[[], None]
    disturb: Callable[[str, str], None]  # (vehicle id, kind)
    save_replay: Callable[[float], str]  # seconds -> path written (may raise)


class SceneLayer:
    """Scene nodes of the top-down view. ``vehicle_width_m`` sets arrow and label sizes."""

    def __init__(self, server: viser.ViserServer, geometry: MapGeometry, vehicle_width_m: float) -> None:
        self.server = server
        self.scene = server.scene
        self.width_m = max(1e-3, float(vehicle_width_m))
        self.box_height_m = 0.5 * self.width_m
        self._fleet: viser.BatchedMeshHandle | None = None
        self._fleet_n = -1
        self._labels: dict[str, viser.LabelHandle] = {}
        self._label_pos: dict[str, tuple[float, float]] = {}
        self._labels_moved_t_s = -math.inf
        self._lines: dict[str, viser.LineSegmentsHandle] = {}
        self._arrows: dict[str, viser.ArrowsHandle] = {}
        self._grids: dict[str, tuple[viser.ImageHandle, int, tuple]] = {}
        self.visible = dict.fromkeys(LAYERS, True)
        self.scene.set_up_direction("+z")
        self.scene.configure_environment_map(hdri=None)
        # A map, not a 3-D scene: flat ambient light only, so a box's colour does not depend on its heading.
        self.scene.configure_default_lights(False, cast_shadow=False)
        self.scene.add_light_ambient("/light", intensity=AMBIENT_INTENSITY)
        self.set_map(geometry)

    # ------------------------------------------------------------ map
    def set_map(self, geometry: MapGeometry) -> None:
        self.geometry = geometry
        self._set_lines("/road/edges", polylines_to_segments(geometry.edges), EDGE_RGB, 0.002, 2.5, "Road")
        self._set_lines("/road/lanes", polylines_to_segments(geometry.lane_lines, dash_every=2), LANE_RGB,
                        0.002, 1.5, "Road")
        self._set_lines("/road/virtual", polylines_to_segments(geometry.virtual_boundaries, dash_every=1),
                        VIRTUAL_RGB, 0.003, 3.0, "Road")
        self._set_lines("/road/static", polylines_to_segments(geometry.static_objects), STATIC_RGB, 0.003,
                        2.5, "Road")
        cams = [np.array([[a, b], [c, b], [c, d], [a, d], [a, b]]) for a, b, c, d in geometry.cameras]
        self._set_lines("/road/cameras", polylines_to_segments(cams, dash_every=3), CAMERA_RGB, 0.001, 1.0,
                        "Camera views")

    # ------------------------------------------------------------ primitives
    def _set_lines(self, name: str, segs2d: np.ndarray, rgb: tuple[int, int, int], z_m: float,
                   thickness_px: float, layer: str) -> None:
        pts = _to3(segs2d, z_m)
        handle = self._lines.get(name)
        show = self.visible.get(layer, True) and len(pts) > 0
        if len(pts) == 0:
            pts = np.zeros((1, 2, 3), dtype=np.float32)  # an empty node is not allowed: hide a dot instead
        if handle is None:
            self._lines[name] = self.scene.add_line_segments(
                name, pts, np.array(rgb, dtype=np.uint8), thickness=thickness_px, thickness_units="screen",
                visible=show)
            return
        if handle.points.shape != pts.shape or not np.array_equal(handle.points, pts):
            handle.points = pts
        if handle.visible != show:
            handle.visible = show

    def _set_arrows(self, name: str, arrows2d: np.ndarray, rgb: tuple[int, int, int], z_m: float) -> None:
        pts = _to3(arrows2d, z_m)
        show = self.visible["Commands"] and len(pts) > 0
        if len(pts) == 0:
            pts = np.zeros((1, 2, 3), dtype=np.float32)
            pts[0, 1, 0] = 1e-3
        handle = self._arrows.get(name)
        if handle is None:
            w = self.width_m
            self._arrows[name] = self.scene.add_arrows(
                name, pts, np.array(rgb, dtype=np.uint8), shaft_radius=0.08 * w, head_radius=0.22 * w,
                head_length=0.35 * w, visible=show)
            return
        handle.points = pts
        if handle.visible != show:
            handle.visible = show

    def _set_fleet(self, frame: Frame) -> None:
        n = len(frame.ids)
        positions = np.zeros((n, 3), dtype=np.float32)
        positions[:, :2] = frame.poses[:, :2]
        positions[:, 2] = 0.5 * self.box_height_m
        wxyz = yaw_to_wxyz(frame.poses[:, 2]).astype(np.float32)
        scales = np.ones((n, 3), dtype=np.float32)
        scales[:, :2] = frame.sizes_m
        scales[:, 2] = self.box_height_m
        if n == 0:
            if self._fleet is not None:
                self._fleet.visible = False
            return
        if self._fleet is None or self._fleet_n != n:
            if self._fleet is not None:
                self._fleet.remove()
            # One batched mesh for the whole fleet: one message per frame whatever the fleet size.
            self._fleet = self.scene.add_batched_meshes_simple(
                "/fleet", _UNIT_BOX_VERTICES, _UNIT_BOX_FACES, batched_wxyzs=wxyz,
                batched_positions=positions, batched_scales=scales,
                batched_colors=fleet_material_rgb(frame), flat_shading=True, cast_shadow=False,
                receive_shadow=False, lod="off")
            self._fleet_n = n
            self.on_fleet_created(self._fleet)
            return
        fleet = self._fleet
        fleet.batched_positions = positions
        fleet.batched_wxyzs = wxyz
        fleet.batched_scales = scales
        fleet.batched_colors = fleet_material_rgb(frame)
        if not fleet.visible:
            fleet.visible = True

    def on_fleet_created(self, handle: viser.BatchedMeshHandle) -> None:
        """Hook for the live dashboard (click-to-select); nothing for a replay."""

    def _set_labels(self, frame: Frame) -> None:
        show = self.visible["Vehicle ids"]
        seen = set(frame.ids)
        for vid in [v for v in self._labels if v not in seen]:
            self._labels.pop(vid).remove()
            self._label_pos.pop(vid, None)
        z = self.box_height_m * 1.5
        # Labels are one message each (the fleet's boxes are one for all), and each costs the browser a
        # re-layout: move them at most every LABEL_PERIOD_S, and only those that moved visibly.
        move = frame.t_s - self._labels_moved_t_s >= LABEL_PERIOD_S
        if move:
            self._labels_moved_t_s = frame.t_s
        min_move = 0.05 * self.width_m
        for vid, (x, y, _) in zip(frame.ids, frame.poses, strict=True):
            handle = self._labels.get(vid)
            if handle is None:
                self._labels[vid] = self.scene.add_label(
                    f"/labels/{vid}", vid, position=(float(x), float(y), z), anchor="bottom-center",
                    font_screen_scale=0.7, visible=show)
                self._label_pos[vid] = (float(x), float(y))
                continue
            px, py = self._label_pos[vid]
            if move and (abs(px - x) > min_move or abs(py - y) > min_move):
                handle.position = (float(x), float(y), z)
                self._label_pos[vid] = (float(x), float(y))
            if handle.visible != show:
                handle.visible = show

    # ------------------------------------------------------------ per frame
    def apply(self, frame: Frame, selected: str | None, barrier_segments: np.ndarray) -> None:
        """Apply one snapshot. Call inside ``server.atomic()`` so the browser gets it as one update."""
        self._set_fleet(frame)
        self._set_labels(frame)
        top = self.box_height_m * 1.2
        self._set_arrows("/cmd/nominal", frame.nominal_arrows, NOMINAL_RGB, top)
        self._set_arrows("/cmd/revised", frame.revised_arrows, REVISED_RGB, top + 0.01 * self.width_m)
        self._set_lines("/boxes/detected", frame.detected_outlines, DETECTED_RGB, self.box_height_m * 1.05,
                        1.5, "Detector boxes")
        self._set_lines("/boxes/supplementary", frame.supplementary_outlines, SUPPLEMENTARY_RGB,
                        self.box_height_m * 1.1, 3.5, "Supplementary boxes")
        self._set_lines("/barrier", barrier_segments, BARRIER_RGB, 0.004, 2.0, "Barrier outline")
        sel = np.zeros((0, 2, 2))
        if selected in frame.ids:
            i = frame.ids.index(selected)
            pose, size = frame.poses[i], frame.sizes_m[i] + 0.25 * self.width_m
            sel = outline_segments(box_corners(pose[:1], pose[1:2], size[:1], size[1:2], pose[2:3]))
        self._set_lines("/selected", sel, SELECTED_RGB, self.box_height_m * 1.02, 3.0, "Road")

    def apply_grids(self, grids: dict[str, Grid]) -> None:
        show = self.visible["Occupancy grid"]
        for cam, grid in grids.items():
            known = self._grids.get(cam)
            key = (grid.cells.shape, grid.resolution_m, grid.origin_xy_m)
            w_m, h_m = grid.size_m
            cx, cy = grid.center_m
            if known is not None and known[1] == grid.seq and known[2] == key:
                if known[0].visible != show:
                    known[0].visible = show
                continue
            # Small grids are upscaled so the browser's texture filter keeps cells crisp.
            upscale = max(1, min(4, 512 // max(grid.cells.shape)))
            img = grid_rgba(grid.cells, upscale)
            if known is None or known[2] != key:
                if known is not None:
                    known[0].remove()
                handle = self.scene.add_image(f"/grid/{cam}", img, render_width=w_m, render_height=h_m,
                                              position=(cx, cy, 0.001), format="png", cast_shadow=False,
                                              receive_shadow=False, visible=show)
            else:
                handle = known[0]
                handle.image = img
                if handle.visible != show:
                    handle.visible = show
            self._grids[cam] = (handle, grid.seq, key)

    def set_layer(self, layer: str, visible: bool) -> None:
        self.visible[layer] = visible
        if layer == "Road":
            for name in ("/road/edges", "/road/lanes", "/road/virtual", "/road/static"):
                self._lines[name].visible = visible
        elif layer == "Camera views":
            self._lines["/road/cameras"].visible = visible
        elif layer == "Occupancy grid":
            for handle, _, _ in self._grids.values():
                handle.visible = visible
        # The per-frame layers follow self.visible on the next frame.


def _fmt(value: float, digits: int = 2, unit: str = "") -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value:.{digits}f}{unit}"


def _command_row(name: str, cmd: CommandView | None) -> str:
    if cmd is None:
        return f"| {name} | — | — |"
    return f"| {name} | {_fmt(cmd.accel_mps2)} | {_fmt(cmd.steer_rad, 3)} |"


class Panels:
    """The GUI: fleet panel, controls, selected vehicle, plots, layers, replay."""

    def __init__(self, server: viser.ViserServer, controls: Controls, scene: SceneLayer) -> None:
        gui = server.gui
        self.server = server
        self.controls = controls
        self.scene = scene
        self.selected: str | None = None
        self._suppress_mode_update = False
        self._mode_synced = False
        gui.configure_theme(show_share_button=False, control_width="large", dark_mode=False)

        self.fleet_md = gui.add_markdown("**Fleet** — waiting for vehicles…")
        legend = " ".join(f"<span style='color:rgb{c}'>■</span> {s}" for s, c in STATUS_COLORS_RGB.items())
        gui.add_markdown(legend)

        with gui.add_folder("Controls"):
            self.mode = gui.add_dropdown("Revision mode", MODES, initial_value="full")
            self.mode_md = gui.add_markdown("worker reports: —")
            self.pause_btn = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.resume_btn = gui.add_button("Resume", icon=viser.Icon.PLAYER_PLAY)
            self.disturb_kind = gui.add_dropdown("Disturbance", ("brake", "cut_in"), initial_value="brake")
            self.disturb_btn = gui.add_button("Trigger disturbance", icon=viser.Icon.ALERT_TRIANGLE)
            self.action_md = gui.add_markdown("")

        with gui.add_folder("Selected vehicle"):
            self.vehicle = gui.add_dropdown("Vehicle", ("—",), initial_value="—")
            self.follow = gui.add_checkbox("Follow", initial_value=False)
            self.vehicle_md = gui.add_markdown("")
            x_scale = {"x": viser.uplot.Scale(time=False, auto=True)}
            empty = np.zeros(2)
            self.accel_plot = gui.add_uplot(
                (empty, empty, empty),
                (viser.uplot.Series(label="t [s]"),
                 viser.uplot.Series(label="nominal a [m/s²]", stroke="#999999", width=2),
                 viser.uplot.Series(label="revised a [m/s²]", stroke="#e08000", width=2)),
                scales=x_scale, title="Acceleration", aspect=2.0)
            self.steer_plot = gui.add_uplot(
                (empty, empty, empty),
                (viser.uplot.Series(label="t [s]"),
                 viser.uplot.Series(label="nominal δ [rad]", stroke="#999999", width=2),
                 viser.uplot.Series(label="revised δ [rad]", stroke="#e08000", width=2)),
                scales=x_scale, title="Steering", aspect=2.0)
            self.h_plot = gui.add_uplot(
                (empty, empty),
                (viser.uplot.Series(label="t [s]"),
                 viser.uplot.Series(label="min h", stroke="#a00046", width=2)),
                scales=x_scale, title="min h (≥ 0: safe)", aspect=2.0)

        with gui.add_folder("Layers", expand_by_default=False):
            self.layer_boxes = {name: gui.add_checkbox(name, initial_value=True) for name in LAYERS}

        with gui.add_folder("Replay"):
            self.replay_s = gui.add_number("Seconds", initial_value=20.0, min=1.0, max=120.0, step=1.0)
            self.replay_btn = gui.add_button("Save replay", icon=viser.Icon.DEVICE_FLOPPY)
            self.replay_md = gui.add_markdown("")
        self._wire()

    def _wire(self) -> None:
        @self.mode.on_update
        def _(_event) -> None:
            if self._suppress_mode_update:
                return
            self.controls.set_mode(self.mode.value)
            self.action_md.content = f"mode → `{self.mode.value}` sent"

        @self.pause_btn.on_click
        def _(_event) -> None:
            self.controls.pause()
            self.action_md.content = "pause sent"

        @self.resume_btn.on_click
        def _(_event) -> None:
            self.controls.resume()
            self.action_md.content = "resume sent"

        @self.disturb_btn.on_click
        def _(_event) -> None:
            if self.selected is None:
                self.action_md.content = "select a vehicle first"
                return
            self.controls.disturb(self.selected, self.disturb_kind.value)
            self.action_md.content = f"disturbance `{self.disturb_kind.value}` sent to `{self.selected}`"

        @self.vehicle.on_update
        def _(_event) -> None:
            value = self.vehicle.value
            self.selected = value if value != "—" else None

        for name, box in self.layer_boxes.items():
            def toggle(_event, name: str = name, box: viser.GuiCheckboxHandle = box) -> None:
                self.scene.set_layer(name, box.value)
            box.on_update(toggle)

        @self.replay_btn.on_click
        def _(_event) -> None:
            self.replay_md.content = "saving…"
            try:
                path = self.controls.save_replay(float(self.replay_s.value))
            except Exception as exc:  # a failed save must not take the dashboard down
                self.replay_md.content = f"replay failed: {exc}"
                return
            self.replay_md.content = f"saved `{path}`"

    # ------------------------------------------------------------ updates
    def select(self, vehicle_id: str) -> None:
        if vehicle_id in self.vehicle.options:
            self.vehicle.value = vehicle_id
            self.selected = vehicle_id

    def set_vehicle_ids(self, ids: tuple[str, ...]) -> None:
        options = ids if ids else ("—",)
        if tuple(self.vehicle.options) != tuple(options):
            current = self.vehicle.value
            self.vehicle.options = options
            if current in options:
                self.vehicle.value = current
        if self.selected is None or self.selected not in ids:
            # Keep something selected so the panels and plots show a vehicle from the start.
            if ids:
                self.vehicle.value = ids[0]
                self.selected = ids[0]
            else:
                self.selected = None

    def update_worker_mode(self, mode: str) -> None:
        self.mode_md.content = f"worker reports: **{mode}**"
        if not self._mode_synced and mode in MODES:
            # The first report sets the dropdown (without sending it back to the worker).
            self._mode_synced = True
            self._suppress_mode_update = True
            try:
                self.mode.value = mode
            finally:
                self._suppress_mode_update = False

    def update_fleet(self, stats: FleetStats, display_hz: float, tick_ms: float, cpu_ms: float) -> None:
        self.fleet_md.content = (
            f"**Fleet** — {stats.vehicles} vehicles · worker mode **{stats.worker_mode}**\n\n"
            f"| | |\n|---|---|\n"
            f"| revisions/s | {stats.revisions_per_s:.1f} (of {stats.commands_per_s:.0f} commands/s) |\n"
            f"| fallbacks | {stats.fallbacks_total} total, {stats.fallback_now} now |\n"
            f"| collisions | {stats.collisions_now} now, {stats.collisions_total} total |\n"
            f"| latency p99 (perception → command) | {_fmt(stats.latency_p99_ms, 1, ' ms')} |\n"
            f"| display | {display_hz:.1f} Hz, {tick_ms:.1f} ms/frame ({cpu_ms:.1f} ms CPU) |\n"
            f"| rejected msgs | {stats.rejected} |")

    def update_vehicle(self, model: FleetModel, now_ns: int) -> None:
        entry = model.vehicles.get(self.selected) if self.selected else None
        if entry is None:
            self.vehicle_md.content = "no vehicle selected"
            return
        s, rev = entry.state, entry.revised
        status = model.status_of(entry, now_ns)
        color = STATUS_COLORS_RGB[status]
        active = ", ".join(rev.active) if rev and rev.active else "none"
        self.vehicle_md.content = (
            f"**{s.id}** <span style='color:rgb{color}'>■ {status}</span>"
            + (f" — {rev.reason}" if rev and rev.reason else "") + "\n\n"
            f"x {s.x_m:.2f} m, y {s.y_m:.2f} m, yaw {math.degrees(s.yaw_rad):.0f}°, "
            f"v {s.speed_mps:.2f} m/s, a {s.accel_mps2:.2f} m/s², δ {s.steer_rad:.3f} rad\n\n"
            "| command | a [m/s²] | δ [rad] |\n|---|---|---|\n"
            f"{_command_row('nominal', entry.nominal)}\n{_command_row('revised', rev)}\n\n"
            f"min h **{_fmt(rev.min_h if rev else math.nan, 3)}** · active: {active} · "
            f"solve {_fmt(rev.solve_time_ms if rev else math.nan, 2, ' ms')}")

    def update_plots(self, model: FleetModel) -> None:
        hist = model.history(self.selected) if self.selected else None
        if hist is None or len(hist[0]) < 2:
            return
        t, a_nom, a_rev, d_nom, d_rev, min_h = hist
        # uPlot draws NaN as gaps poorly in some versions: fill a missing nominal with the revised value.
        a_nom = np.where(np.isfinite(a_nom), a_nom, a_rev)
        d_nom = np.where(np.isfinite(d_nom), d_nom, d_rev)
        t_rel = t - t[-1]
        self.accel_plot.data = (t_rel, a_nom, a_rev)
        self.steer_plot.data = (t_rel, d_nom, d_rev)
        ok = np.isfinite(min_h)
        if ok.sum() >= 2:
            self.h_plot.data = (t_rel[ok], min_h[ok])
