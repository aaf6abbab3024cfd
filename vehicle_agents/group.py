"""The vehicles of one process stepped together: their states as arrays, one vectorised pass per tick.

A vehicle process (:mod:`vehicle_agents.process`) runs ~50 :class:`~vehicle_agents.agent.VehicleAgent` s;
stepped one by one, their physics, lane-following planners and state messages cost ~130 us of Python per
vehicle and 20 Hz cycle (docs/performance.md, section 9), the largest role of the bench fleet. An
:class:`AgentGroup` does the same work over arrays:

* **physics**: every vehicle's command is the agent's own (:meth:`VehicleAgent.command`: the watchdog, the
  two-answers rule and everything else per vehicle stay the agent's, unchanged), then one
  :func:`~vehicle_agents.dynamics.step_many` moves them all;
* **planning**: the candidates (own vehicles, then the fused scene) are projected on each lane in use
  once (:meth:`ReferencePath.project_many`), not once per ego and neighbour; every lane follower's leader
  is one masked argmin (:func:`~vehicle_agents.planners.leaders_many`), its pure-pursuit target one
  :meth:`ReferencePath.poses_at`; the rest of the planner (IDM, the angle, disturbances, the other planner
  kinds) is the agent's scalar code on those numbers;
* **own rows**: which scene rows are one of the group's vehicles, for all of them at once.

Each result equals, bit for bit, what the agents compute one by one (``tests/test_vehicle_group.py``):
the same operations in the same order over arrays, and ``math``'s transcendental functions element by
element. The agents keep working on their own (tests, the in-process harnesses): an agent in a group reads
its :attr:`~VehicleAgent.state` from the group's arrays, and writing it writes them.

Pure: no middleware, no clock of its own.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from vehicle_agents.agent import OWN_MARGIN_M, VehicleAgent
from vehicle_agents.dynamics import ParamsArrays, VehicleState, step_many
from vehicle_agents.planners import Neighbour, leaders_many, steer_toward

__all__ = ["AgentGroup", "PlanError"]

# One nominal of :meth:`AgentGroup.nominals`: the command, None (an external vehicle), or the error.
Nominal = tuple[float, float] | None | Exception


class PlanError(Exception):
    """A vehicle's planner raised (``ValueError`` / ``ArithmeticError``): the cause is ``__cause__``."""


class AgentGroup:
    """Agents whose states live in one (N, 6) array (columns ``dynamics.STATE_COLUMNS``)."""

    def __init__(self, agents: list[VehicleAgent]) -> None:
        self.agents = list(agents)
        self.states = np.array([[a.state.x_m, a.state.y_m, a.state.yaw_rad, a.state.speed_mps,
                                 a.state.accel_mps2, a.state.steer_rad] for a in self.agents],
                               dtype=np.float64).reshape(-1, 6)
        for i, a in enumerate(self.agents):
            a._attach(self, i)
        params = [a.params for a in self.agents]
        self.params = ParamsArrays.of(params)
        self.length_m = np.array([p.length_m for p in params], dtype=np.float64)
        self.width_m = np.array([p.width_m for p in params], dtype=np.float64)
        self.radius_m = np.array([a.neighbour_radius_m() for a in self.agents], dtype=np.float64)
        self.index = np.arange(len(self.agents), dtype=np.float64)  # the candidates' own-index column
        self._extras = [(i, a._extras_boxes) for i, a in enumerate(self.agents) if a._extras_boxes]

    # ------------------------------------------------------------------ the agents' view
    def state_of(self, slot: int) -> VehicleState:
        return VehicleState(*self.states[slot].tolist())

    def set_state(self, slot: int, state: VehicleState) -> None:
        self.states[slot] = (state.x_m, state.y_m, state.yaw_rad, state.speed_mps, state.accel_mps2,
                             state.steer_rad)

    # ------------------------------------------------------------------ physics
    def step(self, now_s: float, dt_s: float, paused: bool = False) -> None:
        """:meth:`VehicleAgent.step` for every agent: each agent's command (and watchdog) as it says, one
        vectorised physics step for all."""
        steer = self.states[:, 5].tolist()
        cmds = [a.command(now_s, st) for a, st in zip(self.agents, steer, strict=True)]
        for a, cmd in zip(self.agents, cmds, strict=True):
            a.applied = cmd
        if paused or dt_s <= 0.0 or not cmds:
            return
        accel = np.array([c[0] for c in cmds], dtype=np.float64)
        steer_cmd = np.array([c[1] for c in cmds], dtype=np.float64)
        self.states = step_many(self.states, self.params, accel, steer_cmd, dt_s)
        for a in self.agents:
            a._state = None  # read from the arrays when asked for

    # ------------------------------------------------------------------ scene rows and candidates
    def own_rows(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        """Which scene rows (centres ``xs``, ``ys``) are one of the group's vehicles: the union of every
        agent's :meth:`VehicleAgent.own_rows`."""
        if not len(self.agents) or not len(xs):
            return np.zeros(len(xs), dtype=bool)
        x, y, yaw = self.states[:, 0], self.states[:, 1], self.states[:, 2]
        c = _map(math.cos, yaw)[:, None]
        s = _map(math.sin, yaw)[:, None]
        dx, dy = xs[None, :] - x[:, None], ys[None, :] - y[:, None]
        lon, lat = dx * c + dy * s, dy * c - dx * s
        own = (np.abs(lon) < (0.5 * self.length_m)[:, None]) & (np.abs(lat) < (0.5 * self.width_m)[:, None])
        m = OWN_MARGIN_M
        for i, boxes in self._extras:
            for x0, y0, x1, y1 in boxes:
                own[i] |= (lon[i] > x0 - m) & (lon[i] < x1 + m) & (lat[i] > y0 - m) & (lat[i] < y1 + m)
        return own.any(axis=0)

    def own_candidates(self) -> np.ndarray:
        """The group's vehicles as planner candidates: (N, 7) rows x, y, length, width, yaw, speed, index."""
        st = self.states
        return np.column_stack([st[:, 0], st[:, 1], self.length_m, self.width_m, st[:, 2], st[:, 3],
                                self.index])

    def near(self, cand: np.ndarray) -> np.ndarray:
        """(N, K): which candidates each agent's planner is given (``FleetProcess._neighbours``' test: within
        its radius, not behind it, not itself)."""
        x, y, yaw = self.states[:, 0], self.states[:, 1], self.states[:, 2]
        c = _map(math.cos, yaw)[:, None]
        s = _map(math.sin, yaw)[:, None]
        r = self.radius_m[:, None]
        dx, dy = cand[None, :, 0] - x[:, None], cand[None, :, 1] - y[:, None]
        return ((np.abs(dx) < r) & (np.abs(dy) < r) & (dx * c + dy * s > -self.length_m[:, None])
                & (cand[None, :, 6] != self.index[:, None]))

    # ------------------------------------------------------------------ planning
    def nominals(self, now_s: float, cand: np.ndarray,
                 neighbours: Callable[[int], list[Neighbour]]) -> list[Nominal]:
        """:meth:`VehicleAgent.nominal` for every agent (in order), given the candidates ``cand`` (K, 7)
        whose first N rows are :meth:`own_candidates`: the command, None for an external vehicle, or a
        :class:`PlanError` for a planner that raised. ``neighbours(i)``: agent i's neighbour list, only
        asked for if the vectorised lane-following pass cannot be used (then every lane follower plans
        one by one, as before)."""
        out: list[Nominal] = [None] * len(self.agents)
        planned: list[int] = []
        for i, a in enumerate(self.agents):
            if a.spec.planner.kind == "external":
                continue
            try:
                a.prepare_nominal(now_s)
            except (ValueError, ArithmeticError) as exc:
                out[i] = _failed(exc)
                continue
            planned.append(i)
        followers = [i for i in planned if self.agents[i].spec.planner.kind == "lane_follower"]
        try:
            lane_cmds = self._lane_commands(followers, cand)
        except (ValueError, ArithmeticError):
            lane_cmds = {}  # (a non-finite candidate, say): each one alone, as the agents would
        for i in planned:
            a = self.agents[i]
            cmd = lane_cmds.get(i)
            try:
                if cmd is None and a.spec.planner.kind == "lane_follower":
                    out[i] = a.plan_nominal(now_s, neighbours(i))
                else:
                    out[i] = a.plan_nominal(now_s, (), cmd)
            except (ValueError, ArithmeticError) as exc:
                out[i] = _failed(exc)
        return out

    def _lane_commands(self, followers: list[int], cand: np.ndarray) -> dict[int, tuple[float, float]]:
        """:meth:`LaneFollower.command` of every lane follower, lane by lane: the candidates projected on
        the lane once, the leaders as arrays, the IDM and the angle per vehicle (scalar: the planner's)."""
        if not followers:
            return {}
        by_lane: dict[str, list[int]] = {}
        for i in followers:
            by_lane.setdefault(self.agents[i].lane_id, []).append(i)
        near = self.near(cand)
        out: dict[int, tuple[float, float]] = {}
        for egos in by_lane.values():
            fol = [self.agents[i]._follower() for i in egos]
            lane = fol[0].lane
            idx = np.array(egos, dtype=np.int64)
            pair_ego, pair_cand = np.nonzero(near[idx])  # (ego by ego, candidates in order)
            # Only the egos themselves and the candidates some ego of the lane is given are projected.
            cols = np.union1d(pair_cand, idx)
            s_m, d_m, heading, _, _ = lane.project_many(cand[cols, 0], cand[cols, 1])
            at = np.searchsorted(cols, pair_cand)
            ego_s = s_m[np.searchsorted(cols, idx)]
            leader, gap = leaders_many(
                lane, ego_s, self.length_m[idx], np.array([f.horizon_m for f in fol]),
                np.array([f.leader_window_m for f in fol]), pair_ego, pair_cand, s_m[at], d_m[at],
                cand[pair_cand, 2], len(cand))
            lead_heading = np.zeros(len(cand))
            lead_heading[pair_cand] = heading[at]
            rows = self.states[idx].tolist()
            look = [f.lookahead_m(r[3]) for f, r in zip(fol, rows, strict=True)]
            tx, ty, _ = lane.poses_at(ego_s + np.array(look))
            lead_yaw, lead_speed_abs = cand[:, 4].tolist(), cand[:, 5].tolist()
            lead_heading = lead_heading.tolist()
            for i, f, (x, y, yaw, speed, _, _), k, g, t_x, t_y in zip(
                    egos, fol, rows, leader.tolist(), gap.tolist(), tx.tolist(), ty.tolist(), strict=True):
                if k >= 0:
                    lead_gap: float | None = g
                    lead_speed = lead_speed_abs[k] * math.cos(_wrap(lead_yaw[k] - lead_heading[k]))
                else:
                    lead_gap, lead_speed = None, 0.0
                p = self.agents[i].params
                steer = steer_toward(x, y, yaw, t_x, t_y, p.wheelbase_m)
                out[i] = f.finish(speed, p, lead_gap, lead_speed, steer)
        return out


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi  # revisor.reference_path.wrap_angle


def _map(fn: Callable[[float], float], values: np.ndarray) -> np.ndarray:
    return np.fromiter(map(fn, values.tolist()), dtype=np.float64, count=len(values))


def _failed(exc: Exception) -> PlanError:
    err = PlanError(str(exc))
    err.__cause__ = exc
    return err
