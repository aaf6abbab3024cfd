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
  than the watchdog time, not stamped more than ``MAX_AHEAD_S`` in the future by the worker's clock, and
  a revision whose nominal or camera frame is older than ``INPUT_STALE_S`` is refused as stale); the
  latest one is applied. **Two answers to one nominal** (a pool hand-over, a worker that wakes up from a
  freeze): while the applied command is live (younger than the watchdog time), a command is applied only
  if it answers a nominal at least as new *and* a perception frame at least as new, one of them newer:
  the first valid answer to given inputs wins, a second one (or one on older inputs) is dropped as
  ``superseded`` (not a fault: counted, not logged). After the watchdog fired, any valid command is taken
  (a planner restarted with another clock is not locked out).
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

import numpy as np

from revisor.errors import InputError
from revisor.fleet_scenarios import DisturbanceSpec, VehicleSpec
from revisor.maps import RoadMap
from revisor.messages import Revised, as_message
from revisor.reference_path import ReferencePath
from vehicle_agents.disturbances import FLEET_DEFAULT_DURATION_S, KINDS, Disturbance, effect, from_fleet_spec
from vehicle_agents.dynamics import VehicleParams, VehicleState, step
from vehicle_agents.planners import IdmParams, LaneFollower, Neighbour, pure_pursuit_steer

WATCHDOG_S = 0.2  # no revised command for this long -> brake to a stop
# A stamp this far ahead of the vehicle's clock is not believed: clocks are assumed synchronised (NTP) to
# better than this, and a worker whose clock runs ahead would otherwise hide that its commands are old.
MAX_AHEAD_S = 0.05
OWN_MARGIN_M = 0.04  # two cells of the sandbox grid: a grid box of a load is that much larger than the load
# A revision (not a fallback) on a nominal or a camera frame older than this on arrival is not applied: the
# worker answers inputs up to 200 ms old, + 100 ms for its cycle and the link. A worker that computed it
# before a freeze and sent it after is caught here. (Fallbacks brake along the road: always applied.)
INPUT_STALE_S = 0.3
SUPERSEDED = "superseded"  # prefix of the reason of a command dropped by the two-answers rule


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
        # Python floats (pose_at's are numpy scalars): msgspec encodes no numpy scalar, and a state that
        # held one went out through the slow json.dumps path on every publish.
        self._group: Any = None  # an AgentGroup (vehicle_agents.group) holding the state as arrays, or None
        self._slot = -1
        self._state: VehicleState | None = VehicleState(x_m=float(x), y_m=float(y), yaw_rad=float(yaw),
                                                        speed_mps=float(spec.speed_mps))
        self.idm = IdmParams(desired_speed_mps=spec.planner.desired_speed_mps,
                             time_headway_s=spec.planner.time_headway_s, min_gap_m=spec.planner.min_gap_m,
                             accel_mps2=spec.planner.accel_mps2,
                             comfort_decel_mps2=spec.planner.comfort_decel_mps2)
        self._followers: dict[str, LaneFollower] = {}
        self.revised: Revised | None = None  # latest valid revised command
        self.revised_rx_s = -math.inf  # when it arrived (monotonic)
        self.revised_rx_ns = 0  # ... and on the shared UNIX clock (published in the state)
        self.nominal_cmd: tuple[float, float] | None = None  # own latest nominal (built-in planners)
        self.applied: tuple[float, float] = (0.0, 0.0)
        self.watchdog = spec.revised  # no revised command yet: hold still
        self.disturbance: Disturbance | None = None
        self._next_scripted = [d.at_s for d in spec.disturbances]
        self.rejected = 0
        self.superseded = 0
        # The extras' extents in the vehicle frame (x0, y0, x1, y1), for recognising them in the scene.
        self._extras_boxes = [(min(p[0] for p in poly), min(p[1] for p in poly), max(p[0] for p in poly),
                               max(p[1] for p in poly)) for poly in spec.extras]

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> VehicleState:
        """Pose, speed, actuators. In a group (:class:`vehicle_agents.group.AgentGroup`) the group's arrays
        hold it (the group steps all its vehicles at once) and it is read from them when asked for."""
        st = self._state
        if st is None:
            st = self._state = self._group.state_of(self._slot)
        return st

    @state.setter
    def state(self, value: VehicleState) -> None:
        self._state = value
        if self._group is not None:
            self._group.set_state(self._slot, value)

    def _attach(self, group: Any, slot: int) -> None:
        """From now on row ``slot`` of ``group``'s arrays is this vehicle's state (the group copied it)."""
        self._group, self._slot = group, slot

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
        if self.spec.planner.kind == "external":
            return None
        self.prepare_nominal(now_s)
        return self.plan_nominal(now_s, neighbours)

    def prepare_nominal(self, now_s: float) -> None:
        """The first half of :meth:`nominal`: start or end disturbances, move on to the next lane."""
        self._update_disturbance(now_s)
        self._advance_lane()

    def plan_nominal(self, now_s: float, neighbours: Iterable[Neighbour],
                     lane_command: tuple[float, float] | None = None) -> tuple[float, float]:
        """The second half of :meth:`nominal` (after :meth:`prepare_nominal`). ``lane_command``: the lane
        follower's command, if the caller computed it already (:class:`vehicle_agents.group.AgentGroup`
        does, for all its lane followers at once); ``neighbours`` are then not looked at."""
        kind = self.spec.planner.kind
        p = self.params
        dist = self.disturbance
        if kind == "stopped":
            cmd = (0.5 * p.accel_min_mps2 if self.state.speed_mps > 0.0 else 0.0, 0.0)
        elif kind == "pure_pursuit":
            pl = self.spec.planner
            accel = pl.speed_gain_1ps * (pl.desired_speed_mps - self.state.speed_mps)
            steer = pure_pursuit_steer(self.state, self.lane, p.wheelbase_m, self._lookahead_m())
            cmd = (accel, steer)
        elif lane_command is not None:
            cmd = lane_command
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
            if age < -MAX_AHEAD_S:
                raise InputError(f"revised command stamped {-age * 1e3:.0f} ms in the future (clock skew)")
            if cmd.status != "fallback":
                now = time.time_ns() if now_ns is None else now_ns
                for what, stamp_ns in (("nominal", cmd.nominal_stamp_ns), ("frame", cmd.perception_stamp_ns)):
                    if stamp_ns is not None and (now - stamp_ns) * 1e-9 > INPUT_STALE_S:
                        raise InputError(f"revision on a {what} {(now - stamp_ns) * 1e-6:.0f} ms old (stale)")
        except InputError as exc:
            self.rejected += 1
            return str(exc)
        why = self._superseded_by_applied(cmd, now_s)
        if why is not None:
            self.superseded += 1
            return f"{SUPERSEDED}: {why}"
        self.revised = cmd
        self.revised_rx_s = now_s
        self.revised_rx_ns = time.time_ns() if now_ns is None else now_ns
        return None

    def _superseded_by_applied(self, cmd: Revised, now_s: float) -> str | None:
        """Why ``cmd`` must not replace the live applied command (the two-answers rule), or None."""
        last = self.revised
        if last is None or now_s - self.revised_rx_s > self.watchdog_s:
            return None
        if cmd.nominal_stamp_ns is None or last.nominal_stamp_ns is None:
            return None  # a fallback for a rejected nominal (braking) answers no nominal: always taken
        if cmd.nominal_stamp_ns < last.nominal_stamp_ns:
            return "answers an older nominal than the applied command"
        new_p, old_p = cmd.perception_stamp_ns or 0, last.perception_stamp_ns or 0
        if new_p < old_p:
            return "uses older perception than the applied command"
        if cmd.nominal_stamp_ns == last.nominal_stamp_ns and new_p == old_p:
            return f"second answer to the same nominal and frame (from {cmd.worker})"
        return None

    def watchdog_deadline_s(self) -> float:
        """When the watchdog fires if no valid command arrives before (monotonic s); inf if it cannot
        (already fired, or a vehicle without revision)."""
        if not self.spec.revised or self.watchdog or self.revised is None:
            return math.inf
        return self.revised_rx_s + self.watchdog_s

    def command(self, now_s: float, steer_rad: float | None = None) -> tuple[float, float]:
        """What reaches the actuators now (updates ``watchdog``). ``steer_rad``: the wheel's actual angle
        (held when braking), if the caller has it at hand (else read from the state)."""
        if not self.spec.revised:
            self.watchdog = False
            if self.nominal_cmd:
                return self.nominal_cmd
            return self.params.accel_min_mps2, self.state.steer_rad if steer_rad is None else steer_rad
        if self.revised is None or now_s - self.revised_rx_s > self.watchdog_s:
            self.watchdog = True
            return self.params.accel_min_mps2, self.state.steer_rad if steer_rad is None else steer_rad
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
        s = self.state
        return self.state_message_of(s.x_m, s.y_m, s.yaw_rad, s.speed_mps, s.accel_mps2, s.steer_rad, paused)

    def state_message_of(self, x_m: float, y_m: float, yaw_rad: float, speed_mps: float, accel_mps2: float,
                         steer_rad: float, paused: bool = False) -> dict[str, Any]:
        """:meth:`state_message` for the given state numbers (a group has them as arrays)."""
        p = self.params
        r = None if self.watchdog else self.revised
        msg: dict[str, Any] = {
            "x_m": x_m, "y_m": y_m, "yaw_rad": yaw_rad, "speed_mps": speed_mps,
            "length_m": p.length_m, "width_m": p.width_m, "wheelbase_m": p.wheelbase_m,
            "accel_mps2": accel_mps2, "steer_rad": steer_rad,
            "watchdog": bool(self.watchdog), "paused": bool(paused), "planner": self.spec.planner.kind,
            "lane": self.lane_id, "role": self.spec.role, "revised": self.spec.revised,
            "disturbance": self.disturbance.kind if self.disturbance else None,
            "cmd_status": "watchdog" if self.watchdog else (self.revised.status if self.revised else None),
            # Which command the wheels follow (who sent it, on which inputs, when it arrived): lets anyone
            # check from the states alone that no command was applied stale (docs/reliability.md).
            "cmd_worker": r.worker if r is not None else None,
            "cmd_nominal_stamp_ns": r.nominal_stamp_ns if r is not None else None,
            "cmd_frame_stamp_ns": r.perception_stamp_ns if r is not None else None,
            "cmd_rx_ns": self.revised_rx_ns if r is not None else None,
            "limits": {"accel_min_mps2": p.accel_min_mps2, "accel_max_mps2": p.accel_max_mps2,
                       "steer_max_rad": p.steer_max_rad},
        }
        if self.spec.extras:
            msg["extras"] = [[list(pt) for pt in poly] for poly in self.spec.extras]
        return msg

    def own_rows(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """Which scene rows (centres ``xs``, ``ys``) are this vehicle itself: centred on its body or on one
        of its ``extras`` (a load, an open door: the cameras' grid sees those as boxes of their own),
        each grown by two grid cells. Without the extras a vehicle with a load saw that load as a leader
        0.26 m ahead and its planner braked it to a standstill (``sandbox_fleet``'s b2)."""
        c, s = math.cos(self.state.yaw_rad), math.sin(self.state.yaw_rad)
        dx, dy = xs - self.state.x_m, ys - self.state.y_m
        lon, lat = dx * c + dy * s, dy * c - dx * s
        m = OWN_MARGIN_M
        half_l, half_w = 0.5 * self.params.length_m, 0.5 * self.params.width_m
        own = (np.abs(lon) < half_l) & (np.abs(lat) < half_w)
        for x0, y0, x1, y1 in self._extras_boxes:
            own |= (lon > x0 - m) & (lon < x1 + m) & (lat > y0 - m) & (lat < y1 + m)
        return own

    def as_neighbour(self) -> Neighbour:
        s, p = self.state, self.params
        return Neighbour(s.x_m, s.y_m, s.yaw_rad, s.speed_mps, p.length_m, p.width_m)
