"""Recorded traffic played back around controlled egos, and the egos' nominal planner on a recorded route.

Consumes a :class:`revisor.commonroad.ReplayScenario` (recorded vehicles), the ids taken over by egos and,
each step, the egos' states. Produces the replayed vehicles' poses at any recording time. Pure and
deterministic: the experiment (:mod:`hub.experiments.replay`) and the live fleet's replay process
(:mod:`vehicle_agents.replay_process`) both drive this one class.

**Takeover**: an ego replaces a recorded vehicle (removed from the recording) at its first recorded state.

**Replayed vehicles are non-reactive**: each sits where the recording has it, interpolated to our step.
The recording could not see our ego, which drives differently from the vehicle it replaced; so with
``reactive`` (the default) a follower whose recorded motion would drive into an ego is switched to a
car-following model from then on (:data:`SWITCH_HORIZON_S`): if the ego, holding its speed, would be
closer than :data:`SWITCH_MIN_GAP_M` to the follower's recorded position ``SWITCH_HORIZON_S`` ahead, and
the ego lies ahead in the follower's corridor (its recorded path, half the two widths plus
:data:`CORRIDOR_MARGIN_M` either side), the follower drives on along its recorded path with the IDM
(:func:`vehicle_agents.planners.idm_accel`; desired speed its highest recorded speed, braking up to
:data:`IDM_MAX_DECEL_MPS2`), following the nearest ego or other vehicle ahead in its corridor. Only
followers switch: a recorded vehicle that cuts in or side-swipes the ego stays as recorded (that is the
test). A vehicle whose first recorded pose overlaps an ego (the ego is now where the recording has it
appear) is left out of the run (:attr:`ReplayTraffic.dropped`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from revisor.commonroad import RecordedVehicle, ReplayScenario
from revisor.geometry import box_corners, rectangles_overlap
from revisor.reference_path import ReferencePath, wrap_angle
from vehicle_agents.dynamics import VehicleParams, VehicleState
from vehicle_agents.planners import IdmParams, LaneFollower, idm_accel

__all__ = ["CORRIDOR_MARGIN_M", "IDM_MAX_DECEL_MPS2", "SWITCH_HORIZON_S", "SWITCH_MIN_GAP_M", "EgoView",
           "ReplayTraffic", "Replayed", "ego_params", "route_follower", "route_path"]

SWITCH_HORIZON_S = 1.0
SWITCH_MIN_GAP_M = 1.0
CORRIDOR_MARGIN_M = 0.3
IDM_MAX_DECEL_MPS2 = 8.0
#: Straight road added past the end of a recorded path (the ego may drive further than the recording).
EXTENSION_M = 150.0


@lru_cache(maxsize=512)  # every ego's world of a scenario replays the same vehicles: build each path once
def route_path(rec: RecordedVehicle, extension_m: float = EXTENSION_M) -> ReferencePath:
    """The recorded vehicle's path (thinned recorded centres), extended straight along its last heading."""
    pts = rec.path_points_m()
    if len(pts) < 2:  # a standing vehicle: its recorded heading
        yaw = float(rec.yaw_rad[0])
        pts = np.vstack([pts[0], pts[0] + [math.cos(yaw), math.sin(yaw)]])
    d = pts[-1] - pts[-2]
    d = d / max(float(np.hypot(*d)), 1e-9)
    return ReferencePath(np.vstack([pts, pts[-1] + extension_m * d]))


def ego_params(rec: RecordedVehicle) -> VehicleParams:
    """A full-size car of the recorded vehicle's size (our car's actuators)."""
    return VehicleParams(length_m=rec.length_m, width_m=rec.width_m, wheelbase_m=0.6 * rec.length_m)


def route_follower(rec: RecordedVehicle, *, speed_factor: float = 1.5, speed_bonus_mps: float = 5.0,
                   time_headway_s: float = 0.5, brake_limit_mps2: float = 3.0,
                   leader_window_m: float = 0.5, horizon_m: float = 15.0) -> LaneFollower:
    """The ego's nominal planner, made to be a test: :class:`vehicle_agents.planners.LaneFollower` (pure
    pursuit + IDM on the in-lane leader, blind to cut-ins until their centre is within
    ``leader_window_m`` of the path) on the recorded vehicle's own route (its lane changes included: done
    blindly where the recording did them, but at our ego's time), at a desired speed well above the
    recorded vehicle's (``speed_factor`` x its highest recorded speed, at least ``speed_bonus_mps`` more),
    a short time headway, braking no harder than a comfort ACC (``brake_limit_mps2``) and seeing a leader
    only within ``horizon_m`` (a short-range sensor): in the recorded NGSIM traffic, with the defaults, it
    closes in on slower traffic faster than it can brake for it. With a 100 m horizon, 0.8 s headway and
    3.5 m/s^2 it rear-ended its leader in 1 of 72 US-101 runs: too tame a test (docs/replay)."""
    vmax = float(np.max(rec.speed_mps)) if len(rec.speed_mps) else 0.0
    idm = IdmParams(desired_speed_mps=max(speed_factor * vmax, vmax + speed_bonus_mps),
                    time_headway_s=time_headway_s, min_gap_m=2.0, accel_mps2=2.0, comfort_decel_mps2=2.5,
                    max_decel_mps2=brake_limit_mps2)
    return LaneFollower(lane=route_path(rec), idm=idm, lookahead_time_s=0.8, min_lookahead_m=4.0,
                        leader_window_m=leader_window_m, horizon_m=horizon_m)


@dataclass(frozen=True)
class EgoView:
    """What the traffic knows of an ego (its true state and size)."""

    id: str
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    length_m: float
    width_m: float

    @staticmethod
    def of(vid: str, s: VehicleState, p: VehicleParams) -> EgoView:
        return EgoView(vid, s.x_m, s.y_m, s.yaw_rad, s.speed_mps, p.length_m, p.width_m)


@dataclass(frozen=True)
class Replayed:
    """One replayed vehicle now: ``mode`` "replay" (as recorded) or "idm" (switched: reacts)."""

    id: str
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    length_m: float
    width_m: float
    mode: str


@lru_cache(maxsize=512)
def _recorded_s(rec: RecordedVehicle) -> np.ndarray:
    """Arc length on :func:`route_path` of each recorded state (a standing car's jitter never runs back)."""
    path = route_path(rec)
    s = np.array([path.project(float(x), float(y)).s_m for x, y in rec.xy_m])
    s = np.maximum.accumulate(s)
    s.setflags(write=False)
    return s


class _Track:
    __slots__ = ("idm", "mode", "path", "rec", "s_m", "s_rec", "speed_mps", "switched_t_s")

    def __init__(self, rec: RecordedVehicle) -> None:
        self.rec = rec
        self.path = route_path(rec)
        self.s_rec = _recorded_s(rec)
        self.mode = "replay"
        self.s_m = 0.0
        self.speed_mps = 0.0
        self.switched_t_s: float | None = None
        self.idm = IdmParams(desired_speed_mps=max(float(np.max(rec.speed_mps)), 1.0), time_headway_s=1.0,
                             min_gap_m=2.0, accel_mps2=1.5, comfort_decel_mps2=2.0,
                             max_decel_mps2=IDM_MAX_DECEL_MPS2)

    def s_at(self, t_s: float) -> float:
        """Recorded arc length at ``t_s`` (after the recording's end: on at the last speed)."""
        rec = self.rec
        u = (t_s - rec.t0_s) / rec.dt_s
        n = len(self.s_rec)
        if u <= 0.0:
            return float(self.s_rec[0])
        if u >= n - 1:
            return float(self.s_rec[-1]) + (t_s - rec.t1_s) * float(rec.speed_mps[-1])
        i = int(u)
        return float(self.s_rec[i] + (u - i) * (self.s_rec[i + 1] - self.s_rec[i]))


class ReplayTraffic:
    """The recorded vehicles minus the egos' (module docstring), at recording times that only increase."""

    def __init__(self, scenario: ReplayScenario, ego_ids: Iterable[str] = (), *, reactive: bool = True,
                 t_start_s: float | None = None) -> None:
        taken = set(ego_ids)
        self.scenario = scenario
        self.reactive = reactive
        self.tracks = {vid: _Track(rec) for vid, rec in scenario.vehicles.items() if vid not in taken}
        self.dropped: set[str] = set()
        self._seen: set[str] = set()
        self.switches: list[tuple[float, str]] = []  # (recording time, vehicle id)
        if t_start_s is None:
            t_start_s = min((scenario.vehicles[v].t0_s for v in taken if v in scenario.vehicles), default=0.0)
        self.t_s = t_start_s

    # ------------------------------------------------------------------ queries
    def _pose(self, tr: _Track, t_s: float) -> tuple[float, float, float, float] | None:
        if tr.mode == "idm":
            if tr.s_m > tr.path.length_m:
                return None  # drove off the end of its path (and of the map)
            x, y, yaw = tr.path.pose_at(tr.s_m)
            return x, y, yaw, tr.speed_mps
        if not tr.rec.present(t_s):
            return None
        return tr.rec.pose_at(t_s)

    def vehicles(self, t_s: float | None = None) -> list[Replayed]:
        """Every replayed vehicle present at ``t_s`` (default: the current time)."""
        t = self.t_s if t_s is None else t_s
        out = []
        for vid, tr in self.tracks.items():
            if vid in self.dropped:
                continue
            pose = self._pose(tr, t)
            if pose is None:
                continue
            out.append(Replayed(vid, pose[0], pose[1], pose[2], pose[3], tr.rec.length_m, tr.rec.width_m,
                                tr.mode))
        return out

    def note_appearances(self, egos: Sequence[EgoView]) -> None:
        """Leave out a vehicle whose first pose overlaps an ego (checked once, when it appears)."""
        for vid, tr in self.tracks.items():
            if vid in self._seen or not tr.rec.present(self.t_s):
                continue
            self._seen.add(vid)
            x, y, yaw, _ = tr.rec.pose_at(self.t_s)
            mine = box_corners(x, y, tr.rec.length_m + 1.0, tr.rec.width_m + 1.0, yaw)
            if any(rectangles_overlap(mine, box_corners(e.x_m, e.y_m, e.length_m, e.width_m, e.yaw_rad))
                   for e in egos):
                self.dropped.add(vid)

    # ------------------------------------------------------------------ stepping
    def _leader(self, tr: _Track, s_now: float, width_m: float, others: Iterable[tuple[Any, ...]]
                ) -> tuple[float | None, float, str | None]:
        """(gap, leader speed along the path, leader id) of the nearest body ahead in the corridor."""
        best: tuple[float, float, str] | None = None
        for oid, x, y, yaw, v, length, width in others:
            pr = tr.path.project(x, y)
            ds = pr.s_m - s_now
            if ds <= 0.0 or ds > 100.0 or abs(pr.d_m) > 0.5 * (width_m + width) + CORRIDOR_MARGIN_M:
                continue
            gap = ds - 0.5 * (tr.rec.length_m + length)
            if best is None or gap < best[0]:
                best = (gap, v * math.cos(wrap_angle(yaw - pr.heading_rad)), oid)
        return (None, 0.0, None) if best is None else best

    def _would_hit(self, tr: _Track, t_s: float, egos: Sequence[EgoView]) -> bool:
        s_now = tr.s_at(t_s)
        s_next = tr.s_at(t_s + SWITCH_HORIZON_S)
        for e in egos:
            pr = tr.path.project(e.x_m, e.y_m)
            ds = pr.s_m - s_now
            half = 0.5 * (tr.rec.length_m + e.length_m)
            if ds < half - 1.0 or ds > 100.0:  # not ahead (abreast: a side matter, not a follower's)
                continue
            if abs(pr.d_m) > 0.5 * (tr.rec.width_m + e.width_m) + CORRIDOR_MARGIN_M:
                continue
            ego_v = e.speed_mps * math.cos(wrap_angle(e.yaw_rad - pr.heading_rad))
            ego_s_next = ds + ego_v * SWITCH_HORIZON_S
            if (s_next - s_now) + SWITCH_MIN_GAP_M > ego_s_next - half:
                return True
        return False

    def advance(self, t_next_s: float, egos: Sequence[EgoView]) -> None:
        """Move to recording time ``t_next_s``, reacting to the egos as they are now (module docstring)."""
        t, dt = self.t_s, t_next_s - self.t_s
        if self.reactive:
            for vid, tr in self.tracks.items():
                if tr.mode == "replay" and vid not in self.dropped and tr.rec.present(t) and \
                        self._would_hit(tr, t, egos):
                    tr.mode, tr.s_m, tr.switched_t_s = "idm", tr.s_at(t), t
                    tr.speed_mps = tr.rec.pose_at(t)[3]
                    self.switches.append((round(t, 6), vid))
            idm = [(vid, tr) for vid, tr in self.tracks.items()
                   if tr.mode == "idm" and vid not in self.dropped]
            if idm:
                bodies = [(e.id, e.x_m, e.y_m, e.yaw_rad, e.speed_mps, e.length_m, e.width_m) for e in egos]
                bodies += [(r.id, r.x_m, r.y_m, r.yaw_rad, r.speed_mps, r.length_m, r.width_m)
                           for r in self.vehicles(t)]
                for vid, tr in idm:
                    others = (b for b in bodies if b[0] != vid)
                    gap, lead_v, _ = self._leader(tr, tr.s_m, tr.rec.width_m, others)
                    a = max(idm_accel(tr.speed_mps, gap, lead_v, tr.idm), -tr.idm.max_decel_mps2)
                    v = max(tr.speed_mps + a * dt, 0.0)
                    tr.s_m += 0.5 * (tr.speed_mps + v) * dt
                    tr.speed_mps = v
        self.t_s = t_next_s
