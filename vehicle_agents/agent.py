"""One simulated mini-vehicle: planner, disturbances, revised-command intake, watchdog, physics.

Pure logic, no middleware and no clock of its own: the process (:mod:`vehicle_agents.process`) passes the
monotonic time ``now_s`` and the messages it received. Per vehicle:

* **planner** (the "backbone", :mod:`vehicle_agents.planners`): ``lane_follower`` (IDM on the in-lane leader,
  blind to cut-ins, + pure pursuit), ``pure_pursuit`` (tracks the lane at the desired speed, ignores
  everyone), ``stopped`` (a broken-down car), ``external`` (no built-in planner: an outside process
  publishes the nominal command). :meth:`VehicleAgent.nominal` gives the nominal ``(accel, steer)``.
* **disturbances** from the scenario schedule or on demand (:meth:`VehicleAgent.disturb`), run by
  :mod:`vehicle_agents.disturbances` (the library the in-process scenarios share): ``brake`` (the nominal
  becomes hard braking for ``duration_s``), ``cut_in`` (abrupt change to the neighbouring lane with a short
  look-ahead, blind to the vehicles there), ``swerve`` (a sinusoidal lateral excursion and back). The agent
  picks the cut-in's target lane and switches to it; the library says what to steer at and whether to
  force an acceleration, and when the disturbance is over.
* **revised commands** (:meth:`VehicleAgent.on_revised`): validated (finite numbers, right id, not older
  than the watchdog time); the latest one is applied.
* **watchdog**: when no valid revised command arrived for ``watchdog_s`` (default 0.2 s), the vehicle
  brakes at full braking (``accel_min_mps2``), holding the wheel, until it stops; ``watchdog`` is true in
  its state meanwhile. A vehicle with ``revised=False`` applies its own nominal and has no watchdog.
* **physics**: :func:`vehicle_agents.dynamics.step` (kinematic bicycle, actuator lag and limits) at the
  process rate (~50 Hz); ``paused`` freezes motion.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Mapping
from typing import Any

from revisor.errors import InputError
from revisor.fleet_scenarios import DisturbanceSpec, VehicleSpec
from revisor.maps import RoadMap
from revisor.messages import Revised, as_message
from revisor.reference_path import ReferencePath
from vehicle_agents.disturbances import FLEET_DEFAULT_DURATION_S, KINDS, Disturbance, effect, from_fleet_spec
from vehicle_agents.dynamics import VehicleParams, VehicleState, step
from vehicle_agents.planners import IdmParams, LaneFollower, Neighbour, pure_pursuit_steer

WATCHDOG_S = 0.2  # no revised command for this long -> brake to a stop


class VehicleAgent:
    """State and behaviour of one vehicle (see the module docstring)."""

    def __init__(self, spec: VehicleSpec, road_map: RoadMap, start_s: float,
                 params: VehicleParams | None = None, watchdog_s: float = WATCHDOG_S) -> None:
        self.spec = spec
        self.id = spec.id
        self.road_map = road_map
        self.params = params or road_map.vehicle
        self.watchdog_s = watchdog_s
        self.start_s = start_s
        self.lane_id = spec.lane
        x, y, yaw = road_map.lanes[spec.lane].path.pose_at(spec.s_m, 0.0)
        self.state = VehicleState(x_m=x, y_m=y, yaw_rad=yaw, speed_mps=spec.speed_mps)
        self.idm = IdmParams(desired_speed_mps=spec.planner.desired_speed_mps,
                             time_headway_s=spec.planner.time_headway_s, min_gap_m=spec.planner.min_gap_m,
                             accel_mps2=spec.planner.accel_mps2,
                             comfort_decel_mps2=spec.planner.comfort_decel_mps2)
        self._followers: dict[str, LaneFollower] = {}
        self.revised: Revised | None = None  # latest valid revised command
        self.revised_rx_s = -math.inf  # when it arrived (monotonic)
        self.nominal_cmd: tuple[float, float] | None = None  # own latest nominal (built-in planners)
        self.applied: tuple[float, float] = (0.0, 0.0)
        self.watchdog = spec.revised  # no revised command yet: hold still
        self.disturbance: Disturbance | None = None
        self._next_scripted = [d.at_s for d in spec.disturbances]
        self.rejected = 0

    # ------------------------------------------------------------------ planning
    @property
    def lane(self) -> ReferencePath:
        return self.road_map.lanes[self.lane_id].path

    def _follower(self) -> LaneFollower:
        f = self._followers.get(self.lane_id)
        if f is None:
            p = self.spec.planner
            f = LaneFollower(lane=self.lane, idm=self.idm, lookahead_time_s=p.lookahead_time_s,
                             min_lookahead_m=p.min_lookahead_m, leader_window_m=p.leader_window_m,
                             horizon_m=self.neighbour_radius_m())
            self._followers[self.lane_id] = f
        return f

    def neighbour_radius_m(self) -> float:
        """Only vehicles this close can be the planner's leader (keeps the leader search cheap)."""
        # IDM's interaction term (s*/gap)^2 is small beyond ~3 s* (s* ~ min gap + headway x speed).
        return max(10.0 * self.params.length_m, 3.5 * self.spec.planner.desired_speed_mps)

    def _advance_lane(self) -> None:
        """At the end of an open lane (the on-ramp) continue on the lane it leads into."""
        lane = self.road_map.lanes[self.lane_id]
        if lane.path.closed or lane.next is None:
            return
        pr = lane.path.project(self.state.x_m, self.state.y_m)
        if pr.s_m >= lane.path.length_m - max(self.spec.planner.min_lookahead_m, 0.5 * self.state.speed_mps):
            self.lane_id = lane.next

    def neighbour_lane(self) -> str | None:
        """The other closed lane of the same road nearest to the vehicle (the cut-in target)."""
        here = self.road_map.lanes[self.lane_id]
        best, best_d = None, math.inf
        for lid, ln in self.road_map.lanes.items():
            if lid == self.lane_id or ln.road != here.road or not ln.path.closed:
                continue
            d = abs(ln.path.project(self.state.x_m, self.state.y_m).d_m)
            if d < best_d:
                best, best_d = lid, d
        return best

    def nominal(self, now_s: float, neighbours: Iterable[Neighbour]) -> tuple[float, float] | None:
        """The built-in planner's nominal ``(accel_mps2, steer_rad)``; ``None`` for an external vehicle."""
        kind = self.spec.planner.kind
        if kind == "external":
            return None
        self._update_disturbance(now_s)
        self._advance_lane()
        p = self.params
        dist = self.disturbance
        if kind == "stopped":
            cmd = (0.5 * p.accel_min_mps2 if self.state.speed_mps > 0.0 else 0.0, 0.0)
        elif kind == "pure_pursuit":
            pl = self.spec.planner
            accel = pl.speed_gain_1ps * (pl.desired_speed_mps - self.state.speed_mps)
            steer = pure_pursuit_steer(self.state, self.lane, p.wheelbase_m, self._lookahead_m())
            cmd = (accel, steer)
        else:
            cmd = self._follower().command(self.state, p, neighbours)
        if dist is not None:
            e = effect(dist, now_s, self.state.speed_mps)
            if e.accel_mps2 is not None:
                cmd = (e.accel_mps2, cmd[1])
            if e.offset_m is not None:  # steer at the offset from the (new) lane, look-ahead as it says
                steer = pure_pursuit_steer(self.state, self.lane, p.wheelbase_m,
                                           e.lookahead_scale * self._lookahead_m(), e.offset_m)
                cmd = (cmd[0], steer)
        cmd = (min(max(cmd[0], p.accel_min_mps2), p.accel_max_mps2),
               min(max(cmd[1], -p.steer_max_rad), p.steer_max_rad))
        self.nominal_cmd = cmd
        return cmd

    def _lookahead_m(self) -> float:
        pl = self.spec.planner
        return max(pl.min_lookahead_m, pl.lookahead_time_s * self.state.speed_mps)

    # ------------------------------------------------------------------ disturbances
    def _update_disturbance(self, now_s: float) -> None:
        # A fleet disturbance lasts [start_s, end_s): dropped at its end (the library's effect would still
        # hold at exactly end_s, its interval being closed for the in-process scenarios).
        if self.disturbance is not None and now_s >= self.disturbance.end_s:
            self.disturbance = None
        t = now_s - self.start_s
        for i, spec in enumerate(self.spec.disturbances):
            if t >= self._next_scripted[i]:
                self._next_scripted[i] = (self._next_scripted[i] + spec.every_s) if spec.every_s else math.inf
                self._start(spec, now_s)

    def _start(self, spec: DisturbanceSpec, now_s: float) -> None:
        from_offset_m = 0.0  # relative to the lane the vehicle steers along
        if spec.kind == "cut_in":
            target = spec.to_lane or self.neighbour_lane()
            if target is None or target == self.lane_id:
                return
            self.lane_id = target
            from_offset_m = self.lane.project(self.state.x_m, self.state.y_m).d_m
        self.disturbance = from_fleet_spec(spec, now_s, self.params, from_offset_m=from_offset_m)

    def disturb(self, kind: str, now_s: float) -> str | None:
        """Start a disturbance on demand (``revisor/control/sim``); returns a rejection reason or None."""
        if self.spec.planner.kind == "external":
            return f"{self.id} is external: its planner is outside"
        if kind not in KINDS:
            return f"unknown disturbance kind {kind!r} ({', '.join(KINDS)})"
        self._start(DisturbanceSpec(kind=kind, at_s=0.0, duration_s=FLEET_DEFAULT_DURATION_S[kind],
                                    every_s=None, accel_mps2=None, to_lane=None,
                                    amplitude_m=0.5 * self.road_map.lane_width_m), now_s)
        return None

    # ------------------------------------------------------------------ revised commands
    def on_revised(self, msg: Revised | Mapping[str, Any] | bytes, now_s: float,
                   now_ns: int | None = None) -> str | None:
        """Take a revised command (decoded at the edge, or raw: it meets the same typed checks);
        returns the rejection reason (the command is then ignored) or None."""
        try:
            cmd = as_message(msg, Revised)
            if cmd.id is not None and cmd.id != self.id:
                raise InputError(f"revised command for {cmd.id!r} on {self.id}'s key")
            if cmd.stamp_ns is None:
                raise InputError("revised command without stamp_ns: its age is unknown")
            age = ((time.time_ns() if now_ns is None else now_ns) - cmd.stamp_ns) * 1e-9
            if age > self.watchdog_s:
                raise InputError(f"stale revised command ({age * 1e3:.0f} ms old)")
        except InputError as exc:
            self.rejected += 1
            return str(exc)
        self.revised = cmd
        self.revised_rx_s = now_s
        return None

    def command(self, now_s: float) -> tuple[float, float]:
        """What reaches the actuators now (updates ``watchdog``)."""
        if not self.spec.revised:
            self.watchdog = False
            return self.nominal_cmd or (self.params.accel_min_mps2, self.state.steer_rad)
        if self.revised is None or now_s - self.revised_rx_s > self.watchdog_s:
            self.watchdog = True
            return self.params.accel_min_mps2, self.state.steer_rad
        self.watchdog = False
        return self.revised.accel_mps2, self.revised.steer_rad

    # ------------------------------------------------------------------ physics and state
    def step(self, now_s: float, dt_s: float, paused: bool = False) -> None:
        cmd = self.command(now_s)
        self.applied = cmd
        if paused or dt_s <= 0.0:
            return
        self.state = step(self.state, self.params, cmd[0], cmd[1], dt_s)

    def state_message(self, paused: bool = False) -> dict[str, Any]:
        """The state as published on ``revisor/vehicle/{id}/state`` (before the envelope)."""
        s, p = self.state, self.params
        msg: dict[str, Any] = {
            "x_m": s.x_m, "y_m": s.y_m, "yaw_rad": s.yaw_rad, "speed_mps": s.speed_mps,
            "length_m": p.length_m, "width_m": p.width_m, "wheelbase_m": p.wheelbase_m,
            "accel_mps2": s.accel_mps2, "steer_rad": s.steer_rad,
            "watchdog": bool(self.watchdog), "paused": bool(paused), "planner": self.spec.planner.kind,
            "lane": self.lane_id, "role": self.spec.role, "revised": self.spec.revised,
            "disturbance": self.disturbance.kind if self.disturbance else None,
            "cmd_status": "watchdog" if self.watchdog else (self.revised.status if self.revised else None),
            "limits": {"accel_min_mps2": p.accel_min_mps2, "accel_max_mps2": p.accel_max_mps2,
                       "steer_max_rad": p.steer_max_rad},
        }
        if self.spec.extras:
            msg["extras"] = [[list(pt) for pt in poly] for poly in self.spec.extras]
        return msg

    def as_neighbour(self) -> Neighbour:
        s, p = self.state, self.params
        return Neighbour(s.x_m, s.y_m, s.yaw_rad, s.speed_mps, p.length_m, p.width_m)
