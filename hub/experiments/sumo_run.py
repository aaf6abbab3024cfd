"""One run of the SUMO traffic-flow experiment (the paper's Table I), with or without control revision.

The run is a world of :mod:`hub.world` (:class:`SumoWorld`): SUMO and the world loop run in lock-step
through libsumo, in-process, and everything between SUMO's traffic and the ego's wheels is the fleet's own
code. Per step of ``step_s``:

1. **Truth** from SUMO's vehicle states within ``perception_range_m`` of the ego, the ego included.
2. **Perception** as the fleet's (:func:`hub.world.perceive`): detector boxes labelled with vehicle ids,
   each vehicle missed with probability ``miss_prob`` per frame (seeded), its pose off by ``pos_sigma_m`` /
   ``yaw_sigma_rad`` of Gaussian noise (0 by default: exact poses), plus an occupancy grid around
   the ego (``grid_half_m``, ``grid_res_m``) rasterised by the fleet's camera from *every* footprint,
   converted by ``perception_bridge`` into supplementary boxes (static: a grid carries no velocity) and
   fused by the hub's fusion. A missed vehicle is seen only as a static supplementary box.
3. **Nominal command from SUMO's own driver model** (the planning backbone). Longitudinal: SUMO's
   car-following model of the ego's vType (Krauss) via ``vehicle.getFollowSpeed`` toward the leader in
   the ego's lane (and, during a lane change, also the leader in the target lane), capped by the allowed
   speed; ``accel = (v_follow - v) / step_s``. The planner assumes a leader brakes at most with its
   vType's ordinary ``decel``. Lateral: SUMO's lane-change model (``getLaneChangeState``, the state SUMO
   would act on: a wish to the left/right that is not blocked) picks the target lane; pure pursuit on the
   target lane's centerline (continued through the junction along the route) gives the front-wheel angle.
4. **Revision** by the fleet's worker cycle (:class:`revision_worker.cycle.WorkerCycle`) in mode ``full``
   (the arm "without revision": mode ``off``, the nominal passes): its ego exclusion, its obstacle
   selection (the scene within reach of the ego in ``horizon_s``), its stale rules and fallback. The road
   (:class:`SumoRoads`, the worker's ``road_for``) is the ego's current lane: centerline of the lane chain
   along the route and signed offsets to the outer borders of the edge (on junction-internal lanes: the
   internal lane and the layout of the edge it leads to). A revision that fails is a failure of the run,
   listed with its request saved (``RunConfig.failure_dir``), never a silent nominal.
5. **Ego motion** by ``vehicle_agents.dynamics.step`` (kinematic bicycle, actuator lag), written back
   into SUMO with ``moveToXY(keepRoute=2)`` and ``setSpeed`` so SUMO's traffic reacts to the ego.
6. **Collisions** are detected geometrically by the world loop (separating-axis overlap) between the
   ego's footprint and every vehicle; each first contact with a vehicle is one ego collision, classified
   by the one fault rule :mod:`revisor.fault`. The other vehicle is then removed (towed) and the run
   continues.
   Background-background collisions reported by SUMO remove both vehicles.

Aggressive traffic: the vTypes of :mod:`hub.experiments.network` plus scripted disturbances aimed at
the ego, one every ``U(event_gap_s)`` seconds (seeded), drawn from
- ``cut_in``: a vehicle in an adjacent lane, between abreast and 12 m ahead of the ego's front, is
  forced (lane-change mode 0: ignore safety) into the ego's lane and, 1 s later, brakes to 40-80 % of its
  speed; if there is none, one is inserted 4-10 m ahead in the adjacent lane and forced 0.5 s later;
- ``brake``: the ego's leader (<= 40 m) brakes at 6-9 m/s^2 for 1.5 s, holds for 1-3 s, then resumes;
- ``side_swipe``: a vehicle abreast of the ego in an adjacent lane is forced into the ego's lane;
- ``tailgate``: the ego's follower (<= 30 m) gets tau 0.1 s, minGap 0.3 m and speed factor 1.4.
Every cross-street vehicle ignores right of way at the junction (speed mode 23) with probability
``junction_violation_prob``. Lane changes take ``lanechange_duration_s`` (SUMO ``--lanechange.duration``),
so a cut-in is a continuous lateral motion the ego can react to, not a teleport.
"""

from __future__ import annotations

import contextlib
import math
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hub.closed_loop import STANDSTILL_MPS
from hub.experiments.network import EGO_ROUTE, build_network, sumo_binary, write_routes
from hub.world import Body, Contact, GridWindow, Perception, StepRecord, run_world
from perception_bridge.camera import DetectorNoise
from revisor import fault
from revisor.reference_path import ReferencePath
from vehicle_agents.dynamics import VehicleParams, VehicleState
from vehicle_agents.planners import pure_pursuit_steer

EGO = "ego"
LCA_LEFT, LCA_RIGHT = 2, 4
LCA_BLOCKED = 268459520
LCA_REASONS = 8 | 16 | 32 | 64  # strategic, cooperative, speed gain, keep right
ASSUMED_LEADER_DECEL_MPS2 = 4.5  # what the nominal planner assumes a leader can brake at
SUMO_DEFAULT_LANE_CHANGE_MODE = 0b011001010101  # 1621: SUMO's own default (TraCI setLaneChangeMode)


@dataclass(frozen=True)
class RunConfig:
    seed: int = 1
    revision: bool = True
    duration_s: float = 120.0  # of ego driving, after the warm-up
    warmup_s: float = 40.0  # background traffic fills the network before the ego starts
    step_s: float = 0.05
    perception_range_m: float = 40.0
    grid_half_m: float = 24.0
    grid_res_m: float = 0.4
    miss_prob: float = 0.1
    # The detector's position and heading noise, 1 sigma (0: exact poses, the published Table I). With
    # noise the tracker's filter is tuned to it (hub.world.perception_tracker), as the fleet's hub is.
    pos_sigma_m: float = 0.0
    yaw_sigma_rad: float = 0.0
    event_gap_s: tuple[float, float] = (1.5, 4.0)
    event_weights: tuple[tuple[str, float], ...] = (
        ("cut_in", 0.4), ("brake", 0.3), ("side_swipe", 0.15), ("tailgate", 0.15))
    junction_violation_prob: float = 0.4
    lanechange_duration_s: float = 1.5
    lc_cooldown_s: float = 4.0
    ego: VehicleParams = field(default_factory=lambda: VehicleParams(
        length_m=4.6, width_m=1.9, wheelbase_m=2.8, accel_min_mps2=-8.0, accel_max_mps2=3.0,
        steer_max_rad=0.5, steer_rate_max_radps=1.0, speed_max_mps=25.0, actuator_tau_s=0.15))
    keep_trajectory: bool = True
    failure_dir: str | None = None  # failed revisions' requests are saved here as JSON


@dataclass
class Collision:
    t_s: float
    other: str
    kind: str
    ego_at_fault: bool
    reason: str
    ego_speed_mps: float
    other_speed_mps: float
    x_m: float
    y_m: float
    edge: str
    # the nominal planner wished to change into the other's lane (the ego's Party.changing_lane also needs
    # the ego moving sideways toward it): kept so a report can say how many contacts came with that wish
    ego_lane_change_intended: bool = False


@dataclass
class RunResult:
    seed: int
    revision: bool
    collisions: list[Collision]
    distance_m: float
    reached_goal: bool
    sim_s: float
    wall_s: float
    steps: int
    revised_steps: int
    fallback_steps: int
    revision_errors: int  # failed revisions (each listed in ``failures`` with its saved request)
    offroad_s: float
    max_road_excursion_m: float
    events: dict[str, int]
    bg_collisions: int
    trajectory_xy: list[list[float]]
    failures: list[dict[str, Any]] = field(default_factory=list)
    standstill_s: float = 0.0  # ego below STANDSTILL_MPS
    held_standstill_s: float = 0.0  # ... while its nominal asked to accelerate

    @property
    def accident(self) -> bool:
        return bool(self.collisions)

    @property
    def at_fault(self) -> bool:
        return any(c.ego_at_fault for c in self.collisions)

    def to_json(self, with_trajectory: bool = False) -> dict[str, Any]:
        d = asdict(self)
        d["accident"], d["at_fault"] = self.accident, self.at_fault
        if not with_trajectory:
            d.pop("trajectory_xy")
        return d


class _Veh:
    """What we read from SUMO about one background vehicle this step (centre of the rectangle)."""

    __slots__ = ("lane", "lat", "length", "speed", "vid", "width", "x", "y", "yaw")

    def __init__(self, vid, x, y, yaw, length, width, speed, lane, lat):
        self.vid, self.x, self.y, self.yaw = vid, x, y, yaw
        self.length, self.width, self.speed, self.lane, self.lat = length, width, speed, lane, lat


# ----------------------------------------------------------------------------------------- the run
class SumoRoads:
    """The worker's road lookup in SUMO: the lane SUMO maps the ego onto (``moveToXY`` put it at (x, y)),
    or its last lane on the route when it is off the network."""

    def __init__(self, run: SumoWorld) -> None:
        self.run = run

    def road_for(self, x_m: float, y_m: float) -> dict[str, Any]:
        lane = self.run._lane or self.run._last_lane
        pp = self.run._path_of(lane)
        if pp is None:
            raise ValueError(f"no lane path for {lane!r}")
        return {"centerline": pp[0], "left_m": pp[1], "right_m": pp[2], "road_id": lane,
                "lane_lines_m": self.run._lane_lines_of(lane)}


class SumoWorld:
    """One run: SUMO as a :class:`hub.world.World` (the ego's lane, driver model, disturbances, towing)."""

    def __init__(self, cfg: RunConfig, work_dir: Path) -> None:
        import libsumo

        self.ls = libsumo
        self.cfg = cfg
        self.rng = np.random.default_rng([cfg.seed, 7])  # disturbances: identical stream in both arms
        self.net = build_network(work_dir)
        end_s = cfg.warmup_s + cfg.duration_s + 30.0
        self.routes = write_routes(work_dir, end_s)
        self.dt = self.dt_s = cfg.step_s
        self._dims: dict[str, tuple[float, float]] = {}
        self._lane_paths: dict[str, tuple[ReferencePath, float, float] | None] = {}
        self._lane_chain: dict[str, list[str]] = {}
        self._lane_lines: dict[str, tuple[float, ...]] = {}
        self._lc: dict[str, tuple[str, int, float]] = {}  # vid -> (edge, lane index, t of last change)
        self._lane_before: dict[str, str] = {}  # vid -> the lane it left in its last lane change
        self._prio: dict[str, bool] = {}  # vid -> hasPrio of its approach link at the next junction
        self._prev_xy: dict[str, tuple[float, float]] = {}
        self._pending: list[tuple[float, str, tuple]] = []  # (t, action, args)
        self._released: set[str] = set()
        self.events: dict[str, int] = {}

    # ------------------------------------------------------------------ SUMO plumbing
    def _start(self) -> None:
        self.ls.start([
            sumo_binary("sumo"), "-n", str(self.net), "-r", str(self.routes),
            "--step-length", f"{self.dt}", "--seed", str(self.cfg.seed),
            "--lanechange.duration", f"{self.cfg.lanechange_duration_s}",
            "--collision.action", "warn", "--collision.check-junctions", "true",
            "--collision.mingap-factor", "0", "--no-step-log", "true", "--no-warnings", "true",
            "--time-to-teleport", "-1", "--default.action-step-length", f"{self.dt}",
        ])

    def _dim(self, vid: str) -> tuple[float, float]:
        d = self._dims.get(vid)
        if d is None:
            d = self._dims[vid] = (self.ls.vehicle.getLength(vid), self.ls.vehicle.getWidth(vid))
        return d

    def _read(self, vid: str) -> _Veh:
        v = self.ls.vehicle
        fx, fy = v.getPosition(vid)
        yaw = math.radians(90.0 - v.getAngle(vid))
        length, width = self._dim(vid)
        cx, cy = fx - 0.5 * length * math.cos(yaw), fy - 0.5 * length * math.sin(yaw)
        return _Veh(vid, cx, cy, yaw, length, width, v.getSpeed(vid), v.getLaneID(vid),
                    v.getLateralLanePosition(vid))

    def _lane_chain_of(self, lane_id: str) -> list[str]:
        """The lane and its continuation along the ego route (internal lanes included), ~3 lanes."""
        chain = self._lane_chain.get(lane_id)
        if chain is not None:
            return chain
        chain, cur = [lane_id], lane_id
        for _ in range(4):
            links = self.ls.lane.getLinks(cur)
            nxt = None
            for link in links:
                to_edge = link[0].rsplit("_", 1)[0]
                if to_edge in EGO_ROUTE:
                    nxt = link
                    break
            if nxt is None:
                break
            if not cur.startswith(":") and nxt[4]:
                chain.append(nxt[4])  # the internal (junction) lane
            chain.append(nxt[0])
            cur = nxt[0]
            if sum(1 for c in chain if not c.startswith(":")) >= 3:
                break
        self._lane_chain[lane_id] = chain
        return chain

    def _ego_lane(self) -> str:
        """The ego's SUMO lane if it lies on the ego route, else "" (off the network, or mapped by
        moveToXY onto a lane that leaves the route, e.g. the right-turn lane inside the junction)."""
        lane = self.ls.vehicle.getLaneID(EGO)
        if not lane:
            return ""
        if lane.startswith(":"):
            links = self.ls.lane.getLinks(lane)
            return lane if links and links[0][0].rsplit("_", 1)[0] in EGO_ROUTE else ""
        return lane if lane.rsplit("_", 1)[0] in EGO_ROUTE else ""

    def _dead_end(self, lane_id: str) -> bool:
        """True for a lane that does not continue along the ego route (not on the last edge)."""
        edge = lane_id.rsplit("_", 1)[0]
        return edge != EGO_ROUTE[-1] and len(self._lane_chain_of(lane_id)) == 1

    def _path_of(self, lane_id: str) -> tuple[ReferencePath, float, float] | None:
        """Pure-pursuit path along the lane chain and the road offsets of the lane's edge."""
        if lane_id in self._lane_paths:
            return self._lane_paths[lane_id]
        pts: list[tuple[float, float]] = []
        for lid in self._lane_chain_of(lane_id):
            for p in self.ls.lane.getShape(lid):
                if not pts or math.hypot(p[0] - pts[-1][0], p[1] - pts[-1][1]) > 0.2:
                    pts.append((p[0], p[1]))
        if len(pts) < 2:
            self._lane_paths[lane_id] = None
            return None
        # Drivable area = the edge of the lane; a junction-internal lane takes the layout of the edge
        # it leads to (its successor in the chain).
        chain = self._lane_chain_of(lane_id)
        normal = [c for c in chain if not c.startswith(":")]
        ref = normal[0] if normal else None
        left = right = 0.0
        if ref is not None:
            edge, idx = ref.rsplit("_", 1)
            n = self.ls.edge.getLaneNumber(edge)
            widths = [self.ls.lane.getWidth(f"{edge}_{i}") for i in range(n)]
            i = int(idx)
            left = 0.5 * widths[i] + sum(widths[i + 1:])
            right = -(0.5 * widths[i] + sum(widths[:i]))
            self._lane_lines[lane_id] = tuple(right + sum(widths[:j]) for j in range(1, n))
        res = (ReferencePath(pts), left, right)
        self._lane_paths[lane_id] = res
        return res

    def _lane_lines_of(self, lane_id: str) -> tuple[float, ...]:
        """The lane lines of the edge of :meth:`_path_of`'s lane, as offsets from that lane's centre."""
        self._path_of(lane_id)
        return self._lane_lines.get(lane_id, ())

    def _approach_prio(self, vid: str, lane: str) -> None:
        if not lane or lane.startswith(":"):
            return
        v = self.ls.vehicle
        route = v.getRoute(vid)
        i = v.getRouteIndex(vid)
        if i + 1 >= len(route):
            return
        for link in self.ls.lane.getLinks(lane):
            if link[0].rsplit("_", 1)[0] == route[i + 1]:
                self._prio[vid] = bool(link[1])
                return

    def _track_lane(self, vid: str, lane: str, t: float) -> None:
        if not lane or lane.startswith(":"):
            return
        edge, idx = lane.rsplit("_", 1)
        old = self._lc.get(vid)
        if old is None or old[0] != edge:
            self._lc[vid] = (edge, int(idx), -math.inf if old is None else old[2])
        elif old[1] != int(idx):
            self._lc[vid] = (edge, int(idx), t)
            self._lane_before[vid] = f"{edge}_{old[1]}"  # fault.Party.lane_before

    # ------------------------------------------------------------------ disturbances
    def _disturb(self, t: float, ego_lane: str) -> None:
        ls = self.ls
        for item in [p for p in self._pending if p[0] <= t]:
            self._pending.remove(item)
            _, action, args = item
            vid = args[0]
            if vid not in self._alive:
                if action == "change" and vid.startswith("cut"):
                    # a spawned cut-in that SUMO could not insert in time: drop it
                    with contextlib.suppress(self.ls.TraCIException):
                        ls.vehicle.remove(vid)
                continue
            if action == "change":
                ls.vehicle.setLaneChangeMode(vid, 0)
                ls.vehicle.changeLane(vid, args[1], 5.0)
                self._pending.append((t + 0.8, "brake", (vid, float(self.rng.uniform(0.2, 0.6)),
                                                         float(self.rng.uniform(5.0, 8.0)))))
            elif action == "brake":
                # sudden braking to args[1] x the current speed at args[2] m/s^2
                v0 = ls.vehicle.getSpeed(vid)
                ls.vehicle.setDecel(vid, 9.0)
                ls.vehicle.slowDown(vid, v0 * args[1], max(v0 * (1.0 - args[1]) / args[2], 0.1))
                self._pending.append((t + float(self.rng.uniform(2.0, 4.0)), "release", (vid,)))
            elif action == "release":
                ls.vehicle.setSpeed(vid, -1.0)
                ls.vehicle.setDecel(vid, 5.0)
                # The disturbance is over: the driver changes lanes on its own again. A forced cut-in
                # left with lane changing off stayed in the lane it was pushed into for good, even one
                # that ends (seed 50: pushed into the ego's acceleration lane, it stood at the lane's
                # end for the rest of the run, and the ego behind it for 61 s).
                ls.vehicle.setLaneChangeMode(vid, SUMO_DEFAULT_LANE_CHANGE_MODE)
        if t < self._next_event_t or not ego_lane or ego_lane.startswith(":"):
            return
        self._next_event_t = t + float(self.rng.uniform(*self.cfg.event_gap_s))
        names = [n for n, _ in self.cfg.event_weights]
        w = np.array([p for _, p in self.cfg.event_weights])
        kind = str(self.rng.choice(names, p=w / w.sum()))
        edge, idx_s = ego_lane.rsplit("_", 1)
        idx, n_lanes = int(idx_s), ls.edge.getLaneNumber(edge)
        ego_front = ls.vehicle.getLanePosition(EGO)
        ego_len = self.cfg.ego.length_m
        ego_speed = ls.vehicle.getSpeed(EGO)
        sides = [s for s in (-1, 1) if 0 <= idx + s < n_lanes]
        if kind == "brake":
            lead = ls.vehicle.getLeader(EGO, 40.0)
            if lead and lead[0]:
                self._pending.append((t, "brake", (lead[0], float(self.rng.uniform(0.0, 0.3)),
                                                  float(self.rng.uniform(6.0, 9.0)))))
                self._count("brake")
                return
            kind = "cut_in"
        if kind == "tailgate":
            fol = ls.vehicle.getFollower(EGO, 30.0)
            if fol and fol[0]:
                f = fol[0]
                ls.vehicle.setTau(f, 0.1)
                ls.vehicle.setMinGap(f, 0.3)
                ls.vehicle.setSpeedFactor(f, 1.4)
                self._count("tailgate")
                return
            kind = "cut_in"
        if not sides:
            return
        cands = []
        for s in sides:
            for vid in ls.lane.getLastStepVehicleIDs(f"{edge}_{idx + s}"):
                front = ls.vehicle.getLanePosition(vid)
                rear = front - self._dim(vid)[0]
                if kind == "side_swipe":
                    if rear < ego_front and front > ego_front - ego_len:
                        cands.append(vid)
                elif -1.0 <= rear - ego_front <= 8.0:
                    cands.append(vid)
        cands.sort()
        if cands:
            vid = str(self.rng.choice(cands))
            self._pending.append((t, "change", (vid, idx)))
            self._count(kind)
            return
        if kind == "side_swipe":
            return
        # Nobody to cut in: insert one in an adjacent lane just ahead of the ego, forced in 0.5 s later.
        s = int(self.rng.choice(sides))
        vid = f"cut{int(t * 100)}"
        remaining = list(EGO_ROUTE[EGO_ROUTE.index(edge):]) if edge in EGO_ROUTE else None
        if remaining is None:
            return
        rid = f"r_{edge}"
        if rid not in self._routes_added:
            ls.route.add(rid, remaining)
            self._routes_added.add(rid)
        pos = ego_front + float(self.rng.uniform(1.0, 6.0)) + 4.5
        if pos > ls.lane.getLength(f"{edge}_{idx + s}") - 30.0:
            return
        try:
            ls.vehicle.add(vid, rid, typeID="car", departLane=str(idx + s), departPos=f"{pos:.2f}",
                           departSpeed=f"{max(ego_speed, 1.0):.2f}")
        except self.ls.TraCIException:
            return
        self._pending.append((t + 0.3, "change", (vid, idx)))
        self._count("cut_in_spawned")

    def _count(self, name: str) -> None:
        self.events[name] = self.events.get(name, 0) + 1

    # ------------------------------------------------------------------ nominal (SUMO driver model)
    def _nominal(self, ego: VehicleState, lane: str, t: float) -> tuple[float, float, str]:
        ls, p = self.ls, self.cfg.ego
        v = ego.speed_mps
        # off the network (revision pushed the ego off the road): the last lane's speed limit
        v_target = ls.vehicle.getAllowedSpeed(EGO) if lane else ls.lane.getMaxSpeed(self._last_lane)
        leaders = []
        lead = ls.vehicle.getLeader(EGO, 100.0)
        if lead and lead[0]:
            leaders.append(lead)
        # lane-change intention of SUMO's lane-change model
        if lane and not lane.startswith(":"):
            edge, idx = lane.rsplit("_", 1)
            if self._target is not None and self._target.rsplit("_", 1)[0] != edge:
                # edge changed during a lane change: continue on the target's successor on this edge
                chain = [c for c in self._lane_chain_of(self._target) if c.startswith(edge + "_")]
                self._target = chain[0] if chain else None
            if self._target == lane:
                self._target = None
                self._last_lc_t = t
            if self._target is None and t - self._last_lc_t >= self.cfg.lc_cooldown_s:
                for d, bit in ((1, LCA_LEFT), (-1, LCA_RIGHT)):
                    state = ls.vehicle.getLaneChangeState(EGO, d)[0]
                    cand = f"{edge}_{int(idx) + d}"
                    if not 0 <= int(idx) + d < ls.edge.getLaneNumber(edge):
                        continue
                    if state & bit and state & LCA_REASONS and not state & LCA_BLOCKED \
                            and not self._dead_end(cand):
                        self._target = cand
                        self._lc_count += 1
                        break
                else:
                    if self._dead_end(lane) and int(idx) + 1 < ls.edge.getLaneNumber(edge):
                        # on a lane that ends (the acceleration lane): the strategic change is a must
                        self._target = f"{edge}_{int(idx) + 1}"
                        self._lc_count += 1
            if self._target is not None:
                mode = 0b011 if int(self._target.rsplit("_", 1)[1]) > int(idx) else 0b010
                for nb in ls.vehicle.getNeighbors(EGO, mode):
                    leaders.append(nb)
        for lid, gap in leaders:
            if not lid:
                continue
            vf = ls.vehicle.getFollowSpeed(EGO, v, max(gap, 0.0), ls.vehicle.getSpeed(lid),
                                           ASSUMED_LEADER_DECEL_MPS2, lid)
            v_target = min(v_target, vf)
        accel = min(max((v_target - v) / self.dt, p.accel_min_mps2), p.accel_max_mps2)
        if lane:
            self._last_lane = lane
        path_lane = self._target or lane or self._last_lane
        pp = self._path_of(path_lane)
        steer = 0.0
        if pp is not None:
            lookahead = min(max(4.0 + 0.9 * v, 6.0), 25.0)
            steer = pure_pursuit_steer(ego, pp[0], p.wheelbase_m, lookahead)
        return accel, steer, path_lane

    # ------------------------------------------------------------------ the World of hub.world
    def _insert_ego(self) -> VehicleState:
        ls = self.ls
        ls.vehicle.add(EGO, "main", typeID="ego", departLane="1", departPos="20", departSpeed="10")
        for _ in range(int(20.0 / self.dt)):
            ls.simulationStep()
            if EGO in ls.vehicle.getIDList():
                break
        else:
            raise RuntimeError("the ego could not be inserted")
        ls.vehicle.setSpeedMode(EGO, 32)
        ls.vehicle.setLaneChangeMode(EGO, 0)
        e = self._read(EGO)
        return VehicleState(e.x, e.y, e.yaw, e.speed)

    def begin(self) -> None:
        """Warm-up, then the ego enters; the world's clock starts (t = 0)."""
        ls, cfg = self.ls, self.cfg
        for _ in range(round(cfg.warmup_s / self.dt)):
            ls.simulationStep()
        self.ego = self._insert_ego()
        self.t0 = ls.simulation.getTime()
        self._next_event_t = 3.0
        self._target: str | None = None
        self._last_lane = ls.vehicle.getLaneID(EGO)
        self._last_lc_t = -math.inf
        self._lc_count = 0
        self._routes_added: set[str] = set()
        self._alive: set[str] = set(ls.vehicle.getIDList())
        self._near: list[_Veh] = []
        self._refreshed_t = -math.inf
        self._disturbed_t = -math.inf
        self._in_contact: set[str] = set()
        self.collisions: list[Collision] = []
        self.traj: list[list[float]] = []
        self.distance = 0.0
        self.bg_coll = 0
        self.reached = False
        self._goal_lane_len = ls.lane.getLength(f"{EGO_ROUTE[-1]}_0")
        self.roads = SumoRoads(self)

    def egos(self) -> dict[str, VehicleParams]:
        return {EGO: self.cfg.ego}

    def ego_state(self, vehicle_id: str) -> VehicleState:
        return self.ego

    def ego_extras(self, vehicle_id: str) -> tuple[np.ndarray, ...]:
        return ()

    def _sim_t(self) -> float:
        """SUMO's clock since the ego started: the time of the disturbances, lane changes and contacts
        (the world loop's ``t_s`` is the same instant, counted in steps)."""
        return self.ls.simulation.getTime() - self.t0

    def _refresh(self, t_s: float) -> None:
        """Read SUMO once per step: the vehicles within perception range, their lanes and priorities."""
        ls = self.ls
        self._refreshed_t = t_s
        t = self._sim_t()
        self._alive = set(ls.vehicle.getIDList())
        self._prev_xy = {o.vid: (o.x, o.y) for o in self._near}
        r2 = self.cfg.perception_range_m ** 2
        near: list[_Veh] = []
        for vid in self._alive:
            if vid == EGO:
                continue
            fx, fy = ls.vehicle.getPosition(vid)
            if (fx - self.ego.x_m) ** 2 + (fy - self.ego.y_m) ** 2 <= r2:
                o = self._read(vid)
                near.append(o)
                self._track_lane(vid, o.lane, t)
                self._approach_prio(vid, o.lane)
        near.sort(key=lambda o: o.vid)
        self._near = near
        self._lane = self._ego_lane()
        self._track_lane(EGO, self._lane, t)
        self._approach_prio(EGO, self._lane)

    def bodies(self, t_s: float) -> list[Body]:
        if t_s != self._refreshed_t:
            self._refresh(t_s)
        p, e = self.cfg.ego, self.ego
        return [Body(EGO, e.x_m, e.y_m, e.yaw_rad, e.speed_mps, p.length_m, p.width_m)] + [
            Body(o.vid, o.x, o.y, o.yaw, o.speed, o.length, o.width) for o in self._near]

    def on_contacts(self, contacts: list[Contact], t_s: float) -> bool:
        """Each first contact is one ego collision (classified); the other vehicle is towed away."""
        now = {c.other for c in contacts}
        by_id = {o.vid: o for o in self._near}
        for vid in sorted(now - self._in_contact):
            o = by_id[vid]
            self.collisions.append(self._classify(self.ego, o, self._lane, self._sim_t(), self.dt))
            self.ls.vehicle.remove(vid)
            self._alive.discard(vid)  # gone before this step's disturbances act
        self._in_contact = now
        self._near = [o for o in self._near if o.vid not in now]
        return False

    def finished(self, t_s: float) -> bool:
        if self.reached:
            return True
        lane = self._lane
        if lane.startswith(EGO_ROUTE[-1] + "_") and \
                self.ls.vehicle.getLanePosition(EGO) > self._goal_lane_len - 15.0:
            self.reached = True
        return self.reached

    def nominal(self, vehicle_id: str, t_s: float, bodies: Any) -> tuple[float, float]:
        t = self._sim_t()
        if t_s != self._disturbed_t:
            self._disturbed_t = t_s
            self._disturb(t, self._lane)
        a, s, _ = self._nominal(self.ego, self._lane, t)
        return a, s

    def advance(self, ego_states: dict[str, VehicleState], t_s: float) -> None:
        ls, p = self.ls, self.cfg.ego
        prev = self.ego
        ego = self.ego = ego_states[EGO]
        self.distance += math.hypot(ego.x_m - prev.x_m, ego.y_m - prev.y_m)
        fx = ego.x_m + 0.5 * p.length_m * math.cos(ego.yaw_rad)
        fy = ego.y_m + 0.5 * p.length_m * math.sin(ego.yaw_rad)
        ls.vehicle.moveToXY(EGO, "", -1, fx, fy, 90.0 - math.degrees(ego.yaw_rad), keepRoute=2)
        ls.vehicle.setSpeed(EGO, ego.speed_mps)
        ls.simulationStep()
        self.steps += 1
        if self.cfg.keep_trajectory and self.steps % 10 == 0:
            self.traj.append([round(ego.x_m, 2), round(ego.y_m, 2)])
        if EGO not in ls.vehicle.getIDList():
            self.reached = True  # SUMO let the ego arrive at the end of its route
            return
        # background-background collisions: tow both away
        for c in ls.simulation.getCollisions():
            if EGO in (c.collider, c.victim):
                continue
            self.bg_coll += 1
            for vid in (c.collider, c.victim):
                if vid in ls.vehicle.getIDList():
                    ls.vehicle.remove(vid)

    def departure_m(self, vehicle_id: str) -> float:
        """The ego's excursion beyond the edge of its current lane's edge (half width, not corners)."""
        pp = self._path_of(self._lane or self._last_lane)
        if pp is None:
            return 0.0
        d = pp[0].project(self.ego.x_m, self.ego.y_m).d_m
        hw = 0.5 * self.cfg.ego.width_m
        return max(d + hw - pp[1], pp[2] - (d - hw), 0.0)

    # ------------------------------------------------------------------ main loop
    def run(self) -> RunResult:
        t_wall = time.perf_counter()
        self._start()
        try:
            return self._run(t_wall)
        finally:
            self.ls.close()

    def _run(self, t_wall: float) -> RunResult:
        cfg = self.cfg
        self.steps = 0
        self.begin()
        grid = GridWindow(cfg.grid_res_m, cfg.grid_half_m)
        misses = DetectorNoise(pos_sigma_m=cfg.pos_sigma_m, yaw_sigma_rad=cfg.yaw_sigma_rad,
                               miss_prob=cfg.miss_prob)
        perception = Perception(detector_range_m=cfg.perception_range_m, noise=misses, grid=grid,
                                seed=cfg.seed)
        excursion = {"max": 0.0, "offroad_s": 0.0, "supp": 0, "still": 0.0, "held": 0.0}

        def observe(rec: StepRecord) -> None:
            if rec.body is None and math.isnan(rec.command[0]):
                return  # the final record: no step was driven
            excursion["max"] = max(excursion["max"], rec.departure_m)
            if rec.departure_m > 0.3:
                excursion["offroad_s"] += self.dt
            excursion["supp"] += rec.n_supplementary
            if rec.state.speed_mps < STANDSTILL_MPS:
                excursion["still"] += self.dt
                if rec.nominal[0] > 0.0:
                    excursion["held"] += self.dt

        arm = "with" if cfg.revision else "without"
        res = run_world(self, mode="full" if cfg.revision else "off", perception=perception,
                        duration_s=cfg.duration_s, failure_dir=cfg.failure_dir,
                        failure_tag=f"seed{cfg.seed}_{arm}_", observer=observe)
        events = dict(self.events)
        events["ego_lane_changes"] = self._lc_count
        events["supplementary_boxes"] = excursion["supp"]
        return RunResult(
            seed=cfg.seed, revision=cfg.revision, collisions=self.collisions,
            distance_m=round(self.distance, 2), reached_goal=self.reached,
            sim_s=round(self.ls.simulation.getTime() - self.t0, 2),
            wall_s=round(time.perf_counter() - t_wall, 2), steps=self.steps,
            revised_steps=res.statuses.get("revised", 0), fallback_steps=res.statuses.get("fallback", 0),
            revision_errors=len(res.failures), offroad_s=round(excursion["offroad_s"], 2),
            max_road_excursion_m=round(excursion["max"], 3), events=events, bg_collisions=self.bg_coll,
            trajectory_xy=self.traj, failures=[f.to_json() for f in res.failures],
            standstill_s=round(excursion["still"], 2), held_standstill_s=round(excursion["held"], 2))

    def _classify(self, ego: VehicleState, o: _Veh, ego_lane: str, t: float, dt: float) -> Collision:
        p = self.cfg.ego
        # lane frame at the ego: heading of its lane (ego heading on junction lanes)
        pp = None if not ego_lane or ego_lane.startswith(":") else self._path_of(ego_lane)
        heading = pp[0].project(ego.x_m, ego.y_m).heading_rad if pp is not None else ego.yaw_rad
        nx, ny = -math.sin(heading), math.cos(heading)
        ego_lat_v = ego.speed_mps * (math.cos(ego.yaw_rad) * nx + math.sin(ego.yaw_rad) * ny)
        px, py = self._prev_xy.get(o.vid, (o.x - o.speed * math.cos(o.yaw) * dt,
                                          o.y - o.speed * math.sin(o.yaw) * dt))
        o_lat_v = ((o.x - px) * nx + (o.y - py) * ny) / dt
        at_junction = ego_lane.startswith(":") or o.lane.startswith(":") or not ego_lane

        def party(vid, x, y, yaw, length, width, lat_v, changing, lane):
            since = t - self._lc.get(vid, ("", 0, -math.inf))[2]
            normal = bool(lane) and not lane.startswith(":")  # junction lanes: no lane to compare
            return fault.Party(x, y, yaw, length, width, lat_v, since, changing,
                               self._prio.get(vid) if at_junction else None,
                               lane=lane if normal else None, lane_before=self._lane_before.get(vid))

        # Mid lane change (fault.Party.changing_lane) is what the ego's body does, as in the Frenet worlds
        # (fault.lane_facts): its body straddles a lane line of its lane (fault.straddles_line) while it
        # moves sideways faster than fault.LATERAL_SPEED_MPS toward a vehicle in the lane it is changing
        # into. The nominal's wish alone is not a lane change: a revised ego held (or stopped) short of
        # the target lane is not cutting in, however long its planner keeps asking, and neither is one
        # drifting toward the line inside its own lane (seed 23: the ego's body 0.1 m short of the line,
        # a follower in its lane swerving out to pass it clipped its rear corner; SUMO had just switched
        # the follower's lane index to the target lane, and the contact was called the ego's cut-in).
        intended = self._target is not None and o.lane == self._target
        d_lat_o = (o.x - ego.x_m) * nx + (o.y - ego.y_m) * ny
        ego_toward_mps = ego_lat_v * (1.0 if d_lat_o > 0.0 else -1.0)
        lines = self._lane_lines_of(ego_lane) if pp is not None else ()
        straddling = True  # no lane geometry (a junction lane): the sideways motion alone, as before
        if lines:
            straddling = fault.straddles_line(pp[0].project(ego.x_m, ego.y_m).d_m, 0.5 * p.width_m, lines)
        ego_changing = intended and straddling and ego_toward_mps > fault.LATERAL_SPEED_MPS
        ego_p = party(EGO, ego.x_m, ego.y_m, ego.yaw_rad, p.length_m, p.width_m, ego_lat_v, ego_changing,
                      ego_lane)
        o_p = party(o.vid, o.x, o.y, o.yaw, o.length, o.width, o_lat_v, abs(o.lat) > 0.3, o.lane)
        verdict = fault.classify(ego_p, o_p)
        return Collision(t_s=round(t, 2), other=o.vid, kind=verdict.kind, ego_at_fault=verdict.ego_at_fault,
                         reason=verdict.reason, ego_speed_mps=round(ego.speed_mps, 2),
                         other_speed_mps=round(o.speed, 2), x_m=round(ego.x_m, 1), y_m=round(ego.y_m, 1),
                         edge=ego_lane, ego_lane_change_intended=intended)


def run_isolated(cfg: RunConfig, work_dir: Path) -> RunResult | None:
    """:func:`run_once` in a forked child process; ``None`` if SUMO crashed the child.

    libsumo runs SUMO inside the Python process, and SUMO itself can segfault (seen: the ego leaving the
    network straight out of a junction's internal lane under ``moveToXY(keepRoute=2)``, SUMO 1.28). A
    crash must cost one run, recorded as crashed, not the whole experiment.
    """
    import multiprocessing

    ctx = multiprocessing.get_context("fork")  # the parent never starts SUMO, so forking is safe
    parent, child = ctx.Pipe(duplex=False)

    def target() -> None:
        child.send(run_once(cfg, work_dir))
        child.close()

    proc = ctx.Process(target=target, daemon=True)
    proc.start()
    child.close()
    try:
        result = parent.recv()
    except EOFError:  # the child died before sending: a crash
        result = None
    proc.join()
    return result if proc.exitcode == 0 else None


def run_once(cfg: RunConfig, work_dir: Path | None = None) -> RunResult:
    """One run in ``work_dir`` (a fresh temporary directory if None)."""
    if work_dir is not None:
        return SumoWorld(cfg, work_dir).run()
    with tempfile.TemporaryDirectory(prefix="revisor-sumo-") as tmp:
        return SumoWorld(cfg, Path(tmp)).run()
