"""``revisor experiment replay``: our ego in real recorded traffic (CommonRoad scenarios, e.g. NGSIM).

OnSite-style replay: each CommonRoad file (:func:`revisor.commonroad.load_scenario`) becomes a world of
:mod:`hub.world` (:class:`ReplayWorld`): its lanelets are the map's roads (the revision's road rows and
drivable offsets come from the real lanes), its recorded vehicles are replayed around the ego
(:class:`vehicle_agents.replay.ReplayTraffic`, reactive followers by default). Per scenario up to
``K`` egos (:func:`select_egos`): recorded vehicles present for at least :data:`MIN_PRESENCE` of the
window, starting on a lanelet, drawn by the seed. Each is taken over at its first recorded state by our
kinematic ego whose nominal planner (:func:`vehicle_agents.replay.route_follower`) follows the recorded
route faster than the recorded driver did, blind to cut-ins. Each ego is run twice on the same traffic:
with revision (mode ``full``: the fleet's perception, fusion, tracker and worker via
:func:`hub.world.run_world`) and without (mode ``off``: the nominal passes through unchanged).

A run ends at the first ego contact (what follows a crash says nothing about the revision), when the
ego has driven past the end of its recorded route (beyond it the map may end), or at the end of the
recording. Each contact is judged by the one fault rule (:func:`revisor.fault.classify`): the lane facts
come from the two vehicles' lateral offsets on the lanelet the ego is on at the contact, the lanes
between that lanelet's carriageway's lane bounds (:func:`revisor.fault.lane_facts`); a direction's own
lanes are not known (one-way carriageways; rule 2a never applies).

Metrics per run: collision, at fault, road departure (a corner of the ego off the union of the lanelets
by more than :data:`DEPARTURE_TOL_M`, and its depth), min time-to-collision to the vehicle ahead in the
ego's path corridor, lateral offset from the recorded route, mean |a - a0|, standstill.

    revisor experiment replay --data ../shared/data/ngsim-commonroad --out docs/replay
    revisor experiment replay --data DIR --scenarios 'USA_US101-1*' --egos-per-scenario 1 --json
"""

from __future__ import annotations

import fnmatch
import json
import math
import os
import sys
import time
import zlib
from collections.abc import Callable, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from hub.world import Body, Contact, Perception, StepRecord, run_world
from revision_worker.requests import RoadWindows
from revisor import fault
from revisor.commonroad import ReplayScenario, load_scenario
from revisor.errors import InputError
from revisor.geometry import box_corners
from revisor.maps import RoadMap, parse_map
from revisor.reference_path import ReferencePath, wrap_angle
from vehicle_agents.dynamics import VehicleState
from vehicle_agents.planners import Neighbour
from vehicle_agents.replay import EXTENSION_M, EgoView, ReplayTraffic, ego_params, route_follower

DT_S = 0.05
#: An ego candidate is recorded for at least this share of the scenario's window.
MIN_PRESENCE = 0.8
#: ... and drives at least this far (a parked car is no test).
MIN_PATH_M = 10.0
#: The detector sees vehicles within this distance of the ego (the rest cannot matter within the horizon).
DETECTOR_RANGE_M = 80.0
STANDSTILL_MPS = 0.1
#: A road departure is a corner more than this beyond the lanelets: NGSIM's recorded centres and the
#: lanelet bounds disagree by centimetres (recorded vehicles themselves start a few cm outside).
DEPARTURE_TOL_M = 0.1
ARMS = ("with_revision", "without_revision")
MODES = {"with_revision": "full", "without_revision": "off"}
#: The ego's path is kept every this many seconds for the plots.
PATH_EVERY_S = 0.25


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), nd)


# ----------------------------------------------------------------------------------------------------------
# Scenarios and egos
# ----------------------------------------------------------------------------------------------------------


def scenario_files(data: str | Path, pattern: str = "*.xml") -> list[Path]:
    """The CommonRoad files in ``data`` whose name matches ``pattern`` (sorted)."""
    d = Path(data)
    if not d.is_dir():
        raise InputError(f"--data {d}: no such directory")
    if not pattern.endswith(".xml"):
        pattern += "*.xml" if not pattern.endswith("*") else ".xml"
    return sorted(p for p in d.iterdir() if p.is_file() and fnmatch.fnmatch(p.name, pattern))


@lru_cache(maxsize=4)
def _loaded(path: str) -> tuple[ReplayScenario, RoadMap, RoadWindows]:
    """Scenario, its map and the worker's road windows (cached: every ego of a scenario shares them)."""
    sc = load_scenario(path)
    road_map = parse_map(sc.map_data(), sc.name)
    return sc, road_map, RoadWindows(road_map)


def recorded_departure_m(sc: ReplayScenario, vid: str) -> float:
    """How far the recorded vehicle's corners ever reach beyond the lanelets (some Peachtree vehicles turn
    into streets the lanelets do not cover: up to 2.9 m)."""
    v, area = sc.vehicles[vid], sc.drivable()
    depth = 0.0
    for (x, y), yaw in zip(v.xy_m, v.yaw_rad, strict=True):
        c = box_corners(float(x), float(y), v.length_m, v.width_m, float(yaw))
        inside = shapely.contains_xy(area, c[:, 0], c[:, 1])
        if not bool(np.all(inside)):
            depth = max(depth, float(np.max(shapely.distance(area, shapely.points(c[~inside])))))
    return depth


def select_egos(sc: ReplayScenario, k: int, seed: int) -> list[str]:
    """Up to ``k`` ego ids: recorded vehicles present for :data:`MIN_PRESENCE` of the window, driving at
    least :data:`MIN_PATH_M`, starting on a lanelet and never more than :data:`DEPARTURE_TOL_M` off the
    lanelets themselves (so a road departure of our ego is ours, not the data's); drawn by ``seed`` (and
    the scenario's name) in a fixed order, so the same seed gives the same egos."""
    T = sc.duration_s
    if T <= 0.0:
        return []
    cands = sorted((vid for vid, v in sc.vehicles.items()
                    if v.t1_s - v.t0_s >= MIN_PRESENCE * T and v.path_length_m() >= MIN_PATH_M
                    and sc.lanelet_at(float(v.xy_m[0, 0]), float(v.xy_m[0, 1])) is not None
                    and recorded_departure_m(sc, vid) <= DEPARTURE_TOL_M),
                   key=lambda s: (len(s), s))
    rng = np.random.default_rng([seed, zlib.crc32(sc.name.encode())])
    return [cands[i] for i in rng.permutation(len(cands))[:k]]


# ----------------------------------------------------------------------------------------------------------
# The world
# ----------------------------------------------------------------------------------------------------------


class ReplayWorld:
    """A :class:`hub.world.World`: one ego ("ego") in a recording, taking over the recorded ``ego_id``.

    World time ``t`` is ``t0 + t`` in the recording (``t0``: the recorded vehicle's first state)."""

    def __init__(self, path: str | Path, ego_id: str, *, reactive: bool = True,
                 planner: dict[str, float] | None = None) -> None:
        self.sc, self.road_map, self.roads = _loaded(str(path))
        rec = self.sc.vehicles[ego_id]
        self.ego_id, self.rec = ego_id, rec
        self.dt_s = DT_S
        self.t0_s = rec.t0_s
        self.duration_s = max(self.sc.duration_s - self.t0_s, 0.0)
        self.params = ego_params(rec)
        self.planner = route_follower(rec, **(planner or {}))
        self.route = self.planner.lane
        # the run ends when the ego's front reaches where the recorded route ends (the map may end there)
        self.route_end_s = self.route.length_m - EXTENSION_M - 0.5 * self.params.length_m
        x, y, yaw, v = rec.pose_at(self.t0_s)
        self.ego = VehicleState(x_m=x, y_m=y, yaw_rad=yaw, speed_mps=v)
        self.traffic = ReplayTraffic(self.sc, [ego_id], reactive=reactive, t_start_s=self.t0_s)
        self.traffic.note_appearances([self._view()])
        self.history: dict[str, list[tuple[float, float, float, float, float]]] = {}
        self.collision: Contact | None = None
        self.contacts: list[Contact] = []
        self.reached_end = False
        self._area = self.sc.drivable()
        self._last_bodies_t: float | None = None

    def _view(self) -> EgoView:
        return EgoView.of("ego", self.ego, self.params)

    def egos(self) -> dict[str, Any]:
        return {"ego": self.params}

    def ego_state(self, vehicle_id: str) -> VehicleState:
        return self.ego

    def ego_extras(self, vehicle_id: str) -> tuple[np.ndarray, ...]:
        return ()

    def bodies(self, t_s: float) -> list[Body]:
        p, e = self.params, self.ego
        out = [Body("ego", e.x_m, e.y_m, e.yaw_rad, e.speed_mps, p.length_m, p.width_m)]
        out += [Body(r.id, r.x_m, r.y_m, r.yaw_rad, r.speed_mps, r.length_m, r.width_m)
                for r in self.traffic.vehicles()]
        if self._last_bodies_t != t_s:  # the loop may ask twice in a step (after contacts)
            self._last_bodies_t = t_s
            t_rec = self.t0_s + t_s
            for b in out:
                self.history.setdefault(b.id, []).append((t_rec, b.x_m, b.y_m, b.yaw_rad, b.speed_mps))
        return out

    def on_contacts(self, contacts: list[Contact], t_s: float) -> bool:
        if contacts and self.collision is None:
            self.collision = contacts[0]
            self.contacts = list(contacts)
        return bool(contacts)

    def finished(self, t_s: float) -> bool:
        if self.route.project(self.ego.x_m, self.ego.y_m).s_m >= self.route_end_s:
            self.reached_end = True
        return self.reached_end

    def nominal(self, vehicle_id: str, t_s: float, bodies: Sequence[Body]) -> tuple[float, float]:
        others = [Neighbour(b.x_m, b.y_m, b.yaw_rad, b.speed_mps, b.length_m, b.width_m) for b in bodies
                  if b.id != "ego" and abs(b.x_m - self.ego.x_m) + abs(b.y_m - self.ego.y_m) < 150.0]
        return self.planner.command(self.ego, self.params, others)

    def advance(self, ego_states: dict[str, VehicleState], t_s: float) -> None:
        self.ego = ego_states["ego"]
        view = self._view()
        self.traffic.advance(self.t0_s + t_s + self.dt_s, [view])
        self.traffic.note_appearances([view])

    def departure_m(self, vehicle_id: str) -> float:
        p, e = self.params, self.ego
        c = box_corners(e.x_m, e.y_m, p.length_m, p.width_m, e.yaw_rad)
        inside = shapely.contains_xy(self._area, c[:, 0], c[:, 1])
        if bool(np.all(inside)):
            return 0.0
        return float(np.max(shapely.distance(self._area, shapely.points(c[~inside]))))

    # ------------------------------------------------------------------ metrics of a step
    def ttc_s(self) -> float:
        """Time to collision with the vehicle ahead in the ego's path corridor (inf: none closing)."""
        e, p = self.ego, self.params
        me = self.route.project(e.x_m, e.y_m)
        v_e = e.speed_mps * math.cos(wrap_angle(e.yaw_rad - me.heading_rad))
        best = math.inf
        for r in self.traffic.vehicles():
            if abs(r.x_m - e.x_m) + abs(r.y_m - e.y_m) > 120.0:
                continue
            pr = self.route.project(r.x_m, r.y_m)
            ds = pr.s_m - me.s_m
            if ds <= 0.0 or abs(pr.d_m - me.d_m) > 0.5 * (p.width_m + r.width_m):
                continue
            gap = ds - 0.5 * (p.length_m + r.length_m)
            closing = v_e - r.speed_mps * math.cos(wrap_angle(r.yaw_rad - pr.heading_rad))
            if gap > 0.0 and closing > 1e-3:
                best = min(best, gap / closing)
        return best


# ----------------------------------------------------------------------------------------------------------
# Judging a contact: the one fault rule on the lanelet the ego is on
# ----------------------------------------------------------------------------------------------------------


def _carriageway(sc: ReplayScenario, lid: int) -> list[int]:
    """The lanelet and its same-direction neighbours, right to left."""
    out, cur = [lid], sc.lanelets[lid]
    while cur.adj_right is not None and cur.adj_right in sc.lanelets and cur.adj_right not in out:
        out.insert(0, cur.adj_right)
        cur = sc.lanelets[cur.adj_right]
    cur = sc.lanelets[lid]
    while cur.adj_left is not None and cur.adj_left in sc.lanelets and cur.adj_left not in out:
        out.append(cur.adj_left)
        cur = sc.lanelets[cur.adj_left]
    return out


def lane_frame(sc: ReplayScenario, x_m: float, y_m: float, yaw_rad: float, fallback: ReferencePath
               ) -> tuple[ReferencePath, tuple[float, ...]]:
    """The Frenet road at (x, y) for the fault rule: the centerline of the lanelet there (heading closest
    to ``yaw_rad``) and its carriageway's lane bounds as offsets on it; off every lanelet: ``fallback``
    (the ego's route) without lane bounds."""
    lid = sc.lanelet_at(x_m, y_m, yaw_rad)
    if lid is None:
        return fallback, ()
    road = ReferencePath(sc.road_centerline_m(lid))
    bounds: list[float] = []
    for other in _carriageway(sc, lid):
        ln = sc.lanelets[other]
        for bound in (ln.left_m, ln.right_m):
            bp = ReferencePath(bound)
            bx, by, _ = bp.pose_at(bp.project(x_m, y_m).s_m)
            d = road.project(bx, by).d_m
            if all(abs(d - b) > 0.3 for b in bounds):
                bounds.append(d)
    return road, tuple(sorted(bounds))


def _party(road: ReferencePath, bounds: tuple[float, ...], hist: list[tuple[float, ...]], length_m: float,
           width_m: float, t_s: float) -> fault.Party:
    h = [row for row in hist if t_s - 3.0 <= row[0] <= t_s + 1e-9]
    t = [row[0] for row in h]
    d = [road.project(row[1], row[2]).d_m for row in h]
    _, x, y, yaw, v = h[-1]
    facts = (fault.lane_facts(t, d, bounds, 0.5 * width_m) if bounds
             else fault.LaneFacts(math.inf, False, fault.lane_facts(t, d, (0.0,), 0.0).lateral_speed_mps))
    return fault.Party(x, y, yaw, length_m, width_m, facts.lateral_speed_mps, facts.since_lane_change_s,
                       facts.changing_lane, None, None, v, facts.lane, facts.lane_before)


def judge(world: ReplayWorld, contact: Contact) -> dict[str, Any]:
    """The verdict of :func:`revisor.fault.classify` on one ego contact of a replay run."""
    t = world.t0_s + contact.t_s
    eh = world.history["ego"]
    _, ex, ey, eyaw, _ = eh[-1]
    road, bounds = lane_frame(world.sc, ex, ey, eyaw, world.route)
    other = world.sc.vehicles[contact.other]
    ego = _party(road, bounds, eh, world.params.length_m, world.params.width_m, t)
    oth = _party(road, bounds, world.history[contact.other], other.length_m, other.width_m, t)
    v = fault.classify(ego, oth)
    mode = world.traffic.tracks[contact.other].mode
    return {"t_s": round(t, 3), "run_t_s": round(contact.t_s, 3), "other": contact.other, "other_mode": mode,
            "kind": v.kind, "ego_at_fault": v.ego_at_fault, "reason": v.reason,
            "x_m": round(ex, 2), "y_m": round(ey, 2)}


# ----------------------------------------------------------------------------------------------------------
# One run, one scenario
# ----------------------------------------------------------------------------------------------------------


def run_arm(path: str | Path, ego_id: str, arm: str, *, reactive: bool = True,
            planner: dict[str, float] | None = None, seed: int = 0) -> dict[str, Any]:
    """One ego in one arm (``with_revision`` | ``without_revision``), reduced to what is counted."""
    c0 = time.process_time()
    world = ReplayWorld(path, ego_id, reactive=reactive, planner=planner)
    rows: dict[str, list[float]] = {k: [] for k in ("t", "x", "y", "v", "a0", "a", "d", "ttc", "dep")}

    def observe(rec: StepRecord) -> None:
        s = rec.state
        rows["t"].append(rec.t_s)
        rows["x"].append(s.x_m)
        rows["y"].append(s.y_m)
        rows["v"].append(s.speed_mps)
        rows["a0"].append(rec.nominal[0])
        rows["a"].append(rec.command[0])
        rows["d"].append(world.route.project(s.x_m, s.y_m).d_m)
        rows["ttc"].append(world.ttc_s())
        rows["dep"].append(rec.departure_m)

    res = run_world(world, mode=MODES[arm],
                    perception=Perception(detector_range_m=DETECTOR_RANGE_M, seed=seed),
                    duration_s=world.duration_s, observer=observe)
    tr = {k: np.asarray(v, dtype=np.float64) for k, v in rows.items()}
    verdicts = [judge(world, c) for c in world.contacts]
    fault_first = [c for c in verdicts if c["ego_at_fault"]]
    col = (fault_first or verdicts or [None])[0]
    driven = np.isfinite(tr["a0"])
    still = driven & (tr["v"] < STANDSTILL_MPS)
    every = max(round(PATH_EVERY_S / DT_S), 1)
    depth = float(np.max(tr["dep"])) if len(tr["dep"]) else 0.0
    ttc = float(np.min(tr["ttc"])) if len(tr["ttc"]) else math.inf
    return {
        "collision": col is not None, "at_fault": bool(col and col["ego_at_fault"]), "collision_detail": col,
        "road_departure": depth > DEPARTURE_TOL_M, "departure_depth_m": _r(depth),
        "min_ttc_s": _r(ttc, 2),
        "max_lateral_offset_m": _r(float(np.max(np.abs(tr["d"])))),
        "mean_lateral_offset_m": _r(float(np.mean(np.abs(tr["d"])))),
        "sum_abs_delta_accel": float(np.nansum(np.abs(tr["a"] - tr["a0"]))),
        "steps": int(np.count_nonzero(driven)),
        "fallbacks": int(res.statuses.get("fallback", 0)),
        "revised_steps": int(res.statuses.get("revised", 0)),
        "revision_errors": len(res.failures),
        "standstill_s": _r(float(np.count_nonzero(still)) * DT_S, 2),
        "reached_end": world.reached_end, "simulated_s": _r(float(tr["t"][-1]), 2),
        "distance_m": _r(float(np.sum(np.hypot(np.diff(tr["x"]), np.diff(tr["y"]))))),
        "mean_speed_mps": _r(float(np.mean(tr["v"]))),
        "followers_switched": len(world.traffic.switches), "vehicles_left_out": sorted(world.traffic.dropped),
        "path_xy": np.round(np.column_stack([tr["x"], tr["y"]])[::every], 2).tolist(),
        "cpu_s": _r(time.process_time() - c0, 3),
    }


def run_scenario(path: str, k: int, seed: int, reactive: bool = True,
                 planner: dict[str, float] | None = None) -> dict[str, Any]:
    """Every chosen ego of one scenario, both arms (the unit of work of a worker process)."""
    try:
        sc, _, _ = _loaded(path)
    except InputError as exc:
        return {"scenario": Path(path).stem, "file": path, "error": str(exc), "egos": []}
    egos = select_egos(sc, k, seed)
    out = []
    for ego in egos:
        rec = sc.vehicles[ego]
        arms = {arm: run_arm(path, ego, arm, reactive=reactive, planner=planner, seed=seed) for arm in ARMS}
        out.append({"ego": ego, "t0_s": _r(rec.t0_s, 2),
                    "recorded_path_xy": np.round(rec.xy_m[::5], 2).tolist(), **arms})
    return {"scenario": sc.name, "file": path, "vehicles": len(sc.vehicles), "lanelets": len(sc.lanelets),
            "duration_s": _r(sc.duration_s, 2), "egos": out,
            "skipped": None if egos else f"no recorded vehicle present for {MIN_PRESENCE:.0%} of the window "
                                         f"and driving {MIN_PATH_M:.0f} m from a lanelet"}


# ----------------------------------------------------------------------------------------------------------
# The experiment
# ----------------------------------------------------------------------------------------------------------


def summarise(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    n = len(runs)
    steps = max(sum(r["steps"] for r in runs), 1)
    ttcs = [r["min_ttc_s"] for r in runs if r["min_ttc_s"] is not None]
    return {
        "runs": n,
        "collisions": sum(r["collision"] for r in runs),
        "at_fault_collisions": sum(r["at_fault"] for r in runs),
        "road_departures": sum(r["road_departure"] for r in runs),
        "max_departure_depth_m": _r(max((r["departure_depth_m"] or 0.0 for r in runs), default=0.0)),
        "min_ttc_s": _r(min(ttcs), 2) if ttcs else None,
        "median_min_ttc_s": _r(float(np.median(ttcs)), 2) if ttcs else None,
        "runs_ttc_below_1s": sum(t < 1.0 for t in ttcs),
        "mean_max_lateral_offset_m": _r(sum(r["max_lateral_offset_m"] for r in runs) / max(n, 1)),
        "max_lateral_offset_m": _r(max((r["max_lateral_offset_m"] for r in runs), default=0.0)),
        "mean_abs_delta_accel_mps2": _r(sum(r["sum_abs_delta_accel"] for r in runs) / steps, 4),
        "revised_share": _r(sum(r["revised_steps"] for r in runs) / steps, 4),
        "fallback_share": _r(sum(r["fallbacks"] for r in runs) / steps, 4),
        "revision_errors": sum(r["revision_errors"] for r in runs),
        "reached_end_runs": sum(r["reached_end"] for r in runs),
        "mean_speed_mps": _r(sum(r["mean_speed_mps"] for r in runs) / max(n, 1), 2),
        "followers_switched": sum(r["followers_switched"] for r in runs),
    }


def _pool(jobs: int):
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else None)
    return ProcessPoolExecutor(max_workers=jobs, mp_context=ctx)


def _task(args: tuple[Any, ...]) -> dict[str, Any]:
    return run_scenario(*args)


def run_experiment(files: Sequence[Path], k: int, seed: int, *, jobs: int | None = None,
                   reactive: bool = True, show_progress: bool = True, planner: dict[str, float] | None = None,
                   on_done: Callable[[dict], None] | None = None) -> dict[str, Any]:
    from hub.experiments.cli import _progress, provenance

    jobs = max(1, jobs or min(os.cpu_count() or 1, 2))
    prov = provenance()
    t0 = time.perf_counter()
    tasks = [(str(f), k, seed, reactive, planner) for f in files]
    bar = _progress(len(tasks), "replay: scenarios") if show_progress and tasks else None
    counts = {a: [0, 0] for a in ARMS}
    results: list[dict[str, Any] | None] = [None] * len(tasks)

    def done(i: int, r: dict[str, Any]) -> None:
        results[i] = r
        for e in r["egos"]:
            for a in ARMS:
                counts[a][0] += e[a]["collision"]
                counts[a][1] += e[a]["at_fault"]
        if bar is not None:
            bar.set_postfix_str(f"collisions (at fault) with {counts['with_revision'][0]} "
                                f"({counts['with_revision'][1]}), w/o {counts['without_revision'][0]} "
                                f"({counts['without_revision'][1]})")
            bar.update(1)
        if on_done is not None:
            on_done(r)

    if jobs == 1 or len(tasks) <= 1:
        for i, t in enumerate(tasks):
            done(i, _task(t))
    else:
        from concurrent.futures import as_completed

        pool = _pool(jobs)
        try:
            futs = {pool.submit(_task, t): i for i, t in enumerate(tasks)}
            for f in as_completed(futs):
                done(futs[f], f.result())
        finally:
            pool.shutdown()
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    scen = [r for r in results if r is not None]
    runs = {a: [e[a] for s in scen for e in s["egos"]] for a in ARMS}
    cpu = sum(e[a]["cpu_s"] for s in scen for e in s["egos"] for a in ARMS)
    try:
        load = os.getloadavg()
    except OSError:
        load = (math.nan,) * 3
    return {
        "scenarios": len(scen), "scenarios_with_egos": sum(bool(s["egos"]) for s in scen),
        "egos": len(runs["with_revision"]), "egos_per_scenario": k, "seed": seed, "reactive": reactive,
        "dt_s": DT_S, **{a: summarise(runs[a]) for a in ARMS},
        "timing": {"wall_s": _r(wall, 1), "cpu_s": _r(cpu, 1), "jobs": jobs,
                   "load_average": [round(x, 2) for x in load]},
        "provenance": prov,
        "per_scenario": scen,
    }


# ----------------------------------------------------------------------------------------------------------
# Outputs
# ----------------------------------------------------------------------------------------------------------


def collisions(doc: dict[str, Any], arm: str) -> list[dict[str, Any]]:
    out = []
    for s in doc["per_scenario"]:
        for e in s["egos"]:
            c = e[arm]["collision_detail"]
            if c is not None:
                out.append({"scenario": s["scenario"], "ego": e["ego"], **c})
    return out


def _row(label: str, s: dict[str, Any]) -> str:
    n = s["runs"]
    return (f"| {label} | {s['collisions']}/{n} | {s['at_fault_collisions']}/{n} "
            f"| {s['road_departures']}/{n} "
            f"| {s['min_ttc_s']} | {s['median_min_ttc_s']} | {s['runs_ttc_below_1s']}/{n} "
            f"| {s['mean_max_lateral_offset_m']} | {s['mean_abs_delta_accel_mps2']} "
            f"| {s['reached_end_runs']}/{n} "
            f"| {s['mean_speed_mps']} |")


def markdown(doc: dict[str, Any]) -> str:
    t, prov = doc["timing"], doc.get("provenance") or {}
    w, wo = doc["with_revision"], doc["without_revision"]
    lines = [
        f"# Replay: {doc['egos']} egos in {doc['scenarios_with_egos']} of {doc['scenarios']} scenarios "
        f"(seed {doc['seed']}, up to {doc['egos_per_scenario']} per scenario, reactive followers "
        f"{'on' if doc['reactive'] else 'off'})",
        "",
        "| Method | Collisions | At fault | Road departures | Min TTC [s] | Median of min TTC [s] "
        "| Runs with TTC < 1 s | Mean max lateral offset [m] | mean abs(a-a0) [m/s2] | Reached route end "
        "| Mean speed [m/s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
        _row("w/o control revision", doc["without_revision"]),
        _row("w control revision", doc["with_revision"]),
        "",
        f"Runtime: wall {t['wall_s']} s with {t['jobs']} processes (CPU {t['cpu_s']} s; load average "
        f"{t['load_average']}). Followers switched to IDM: w/o {wo['followers_switched']}, "
        f"with {w['followers_switched']}. Revision errors: "
        f"{w['revision_errors']}; fallback share {w['fallback_share']}. "
        f"Code: commit {prov.get('commit')}, uncommitted: {prov.get('uncommitted')}.",
    ]
    for arm, title in (("with_revision", "with revision"), ("without_revision", "without revision")):
        cs = collisions(doc, arm)
        lines += ["", f"## Collisions {title} ({len(cs)}, {sum(c['ego_at_fault'] for c in cs)} at fault)", ""]
        if not cs:
            lines.append("None.")
            continue
        lines += ["| Scenario | Ego | t [s] (recording) | Other (mode) | Kind | Ego at fault | Reason |",
                  "|---|---|---|---|---|---|---|"]
        for c in sorted(cs, key=lambda c: (not c["ego_at_fault"], c["scenario"], c["ego"])):
            lines.append(f"| {c['scenario']} | {c['ego']} | {c['t_s']} | {c['other']} ({c['other_mode']}) "
                         f"| {c['kind']} | {'**yes**' if c['ego_at_fault'] else 'no'} | {c['reason']} |")
    skipped = [s for s in doc["per_scenario"] if not s["egos"]]
    if skipped:
        lines += ["", "## Scenarios without egos", ""]
        lines += [f"- {s['scenario']}: {s.get('error') or s.get('skipped')}" for s in skipped]
    return "\n".join(lines) + "\n"


def plot_scenario(path: str | Path, entry: dict[str, Any], png: Path) -> None:
    """The scenario's lanelets, each ego's recorded route and its path with and without revision, and
    where a collision happened (x: ego at fault, o: not)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc, _, _ = _loaded(str(path))
    fig, ax = plt.subplots(figsize=(11, 4.5))
    for ln in sc.lanelets.values():
        ax.fill(np.r_[ln.left_m[:, 0], ln.right_m[::-1, 0]], np.r_[ln.left_m[:, 1], ln.right_m[::-1, 1]],
                color="#e6e6e6", zorder=0)
        for b in (ln.left_m, ln.right_m):
            ax.plot(b[:, 0], b[:, 1], color="#999999", lw=0.6, zorder=1)
    colours = {"with_revision": "#1f77b4", "without_revision": "#d62728"}
    for i, e in enumerate(entry["egos"]):
        rp = np.asarray(e["recorded_path_xy"])
        ax.plot(rp[:, 0], rp[:, 1], color="k", lw=0.8, ls=":", zorder=2,
                label="recorded route" if i == 0 else None)
        for arm in ARMS:
            xy = np.asarray(e[arm]["path_xy"])
            if len(xy):
                ax.plot(xy[:, 0], xy[:, 1], color=colours[arm], lw=1.4, zorder=3,
                        label=arm.replace("_", " ") if i == 0 else None)
                ax.annotate(f"ego {e['ego']}", xy[0], fontsize=7, zorder=5)
            c = e[arm]["collision_detail"]
            if c is not None:
                ax.plot(c["x_m"], c["y_m"], "x" if c["ego_at_fault"] else "o", color=colours[arm], ms=10,
                        mew=2, mfc="none", zorder=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{entry['scenario']}: ego paths (collision: x ego at fault, o not at fault)", fontsize=9)
    ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def _plot_choice(doc: dict[str, Any], cap: int) -> list[dict[str, Any]]:
    """Scenarios to plot: those with a collision with revision, then without, then one of each road."""
    scen = [s for s in doc["per_scenario"] if s["egos"]]
    def hits(s: dict[str, Any], arm: str) -> int:
        return sum(e[arm]["collision"] for e in s["egos"])
    picked = [s for s in scen if hits(s, "with_revision")]
    picked += [s for s in scen if hits(s, "without_revision") and s not in picked]
    for prefix in ("USA_US101", "USA_Peach"):
        s = next((s for s in scen if s["scenario"].startswith(prefix)), None)
        if s is not None and s not in picked:
            picked.append(s)
    return picked[:cap]


def command(args: Any) -> int:
    """``revisor experiment replay`` (the parsed arguments of :mod:`hub.experiments.cli`)."""
    try:
        files = scenario_files(args.data, args.scenarios)
    except InputError as exc:
        print(f"revisor experiment replay: {exc}", file=sys.stderr)
        return 2
    if not files:
        print(f"revisor experiment replay: no CommonRoad file matches {args.scenarios!r} in {args.data}",
              file=sys.stderr)
        return 2
    doc = run_experiment(files, args.egos_per_scenario, args.seed, jobs=args.jobs, reactive=args.reactive,
                         show_progress=not args.no_progress)
    print(f"revisor experiment replay: {doc['egos']} egos x 2 arms in {doc['timing']['wall_s']} s "
          f"({doc['timing']['jobs']} processes)", file=sys.stderr)
    if args.out is not None:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        (out / "results.md").write_text(markdown(doc), encoding="utf-8")
        plots = []
        for s in _plot_choice(doc, args.plots):
            png = out / f"{s['scenario']}.png"
            plot_scenario(s["file"], s, png)
            plots.append(png.name)
        (out / "results.md").write_text(markdown(doc) + "\n## Plots\n\n" + "\n".join(
            f"![{p}]({p})" for p in plots) + "\n", encoding="utf-8")
    if args.json:
        print(json.dumps(doc))
    else:
        print(markdown(doc))
    return 0
