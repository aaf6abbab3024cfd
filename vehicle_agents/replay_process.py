"""`revisor replay`: a CommonRoad recording played in real time over Zenoh, with our ego in it.

Consumes a CommonRoad file (``--scenario``), ``revisor/vehicle/ego/cmd/revised`` and, for an
``--external`` ego, nothing else: the outside planner publishes ``revisor/vehicle/ego/cmd/nominal``.
Produces ``revisor/vehicle/{id}/state`` for every recorded vehicle present (role ``replayed``, at
``--replay-hz``; ``planner`` says ``replay`` or ``idm`` once a follower switched, see
:mod:`vehicle_agents.replay`), the ego's state (role ``ego``, ``--state-hz``) and, unless external, its
built-in planner's nominal command (:func:`vehicle_agents.replay.route_follower`: the recorded route,
faster than recorded, blind to cut-ins; it sees the replayed vehicles' true states) at ``--nominal-hz``;
a liveliness token ``revisor/alive/replay/{name}``.

The ego (id ``ego``) takes over the recorded vehicle ``--ego`` (default: the one present longest) at its
first recorded state, and the recording runs from that moment in real time. The ego is a
kinematic bicycle at ``--physics-hz`` that applies only revised commands; with none for the watchdog time
it brakes at full braking (as every vehicle of the fleet). At the end of the recording ``--loop`` starts
over (ego and traffic back to the takeover); otherwise the replayed vehicles leave (no more states) and
the ego's planner brakes to a stop.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
from typing import Any

import zenoh

from revisor import contract
from revisor.commonroad import ReplayScenario, load_scenario
from revisor.errors import InputError
from revisor.messages import Revised, decode
from revisor.transport import (
    add_connect_flag,
    connect_endpoints,
    open_client_or_report,
    setup_logging,
    stop_on_signals,
)
from vehicle_agents.dynamics import VehicleState, step
from vehicle_agents.planners import Neighbour
from vehicle_agents.replay import EgoView, ReplayTraffic, ego_params, route_follower

log = logging.getLogger("revisor.replay")
EGO = "ego"
WATCHDOG_S = 0.2


def default_ego(sc: ReplayScenario) -> str:
    """The recorded vehicle present longest (ties: the smallest id): a takeover with the most to replay."""
    return min(sc.vehicles, key=lambda vid: (-(sc.vehicles[vid].t1_s - sc.vehicles[vid].t0_s), len(vid), vid))


def wire_id(recorded_id: str) -> str:
    """A recorded vehicle's id on the wire (``r`` + its CommonRoad id: never the ego's)."""
    return f"r{recorded_id}"


class ReplayProcess:
    def __init__(self, session: zenoh.Session, sc: ReplayScenario, ego_id: str, *, external: bool = False,
                 loop: bool = False, reactive: bool = True, name: str = "replay", physics_hz: float = 50.0,
                 state_hz: float = 50.0, replay_hz: float = 20.0, nominal_hz: float = 20.0) -> None:
        self.session, self.sc, self.ego_id = session, sc, ego_id
        self.external, self.loop, self.reactive = external, loop, reactive
        self.rec = sc.vehicles[ego_id]
        self.params = ego_params(self.rec)
        self.planner = route_follower(self.rec)
        self.dt_s = 1.0 / physics_hz
        self.periods = {"state": 1.0 / state_hz, "replay": 1.0 / replay_hz, "nominal": 1.0 / nominal_hz}
        self._seq = 0
        self._inbox: Revised | None = None
        self._revised: Revised | None = None
        self._revised_rx_s = -math.inf
        self._lock = threading.Lock()
        self._log_budget: dict[str, float] = {}
        self.loops = 0

        def pub(key: str, prio: zenoh.Priority) -> zenoh.Publisher:
            return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                             priority=prio, express=False)

        self._ego_pub = pub(contract.key_state(EGO), zenoh.Priority.DATA_HIGH)
        self._nominal_pub = None if external else pub(contract.key_nominal(EGO), zenoh.Priority.REAL_TIME)
        self._pubs = {vid: pub(contract.key_state(wire_id(vid)), zenoh.Priority.DATA_HIGH)
                      for vid in sc.vehicles if vid != ego_id}
        self._sub = session.declare_subscriber(contract.key_revised(EGO), self._on_revised)
        self._token = session.liveliness().declare_token(contract.key_alive("replay", name))
        self._reset()

    def _reset(self) -> None:
        x, y, yaw, v = self.rec.pose_at(self.rec.t0_s)
        self.ego = VehicleState(x_m=x, y_m=y, yaw_rad=yaw, speed_mps=v)
        self.traffic = ReplayTraffic(self.sc, [self.ego_id], reactive=self.reactive, t_start_s=self.rec.t0_s)
        self.traffic.note_appearances([EgoView.of(EGO, self.ego, self.params)])
        self.ended = False

    # ------------------------------------------------------------------ zenoh callback (short)
    def _on_revised(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), Revised)
        except InputError as exc:
            self._warn("revised", f"rejected revised command: {exc}")
            return
        with self._lock:
            self._inbox = msg

    def _warn(self, key: str, text: str) -> None:
        now = time.monotonic()
        if now - self._log_budget.get(key, -math.inf) >= 1.0:
            self._log_budget[key] = now
            log.warning(text)

    # ------------------------------------------------------------------ the ego
    def _take_revised(self, now_s: float) -> None:
        with self._lock:
            msg, self._inbox = self._inbox, None
        if msg is None:
            return
        if msg.stamp_ns is None or (time.time_ns() - msg.stamp_ns) * 1e-9 > WATCHDOG_S:
            self._warn("stale", "rejected revised command: stale or without stamp_ns")
            return
        self._revised, self._revised_rx_s = msg, now_s

    def watchdog(self, now_s: float) -> bool:
        return self._revised is None or now_s - self._revised_rx_s > WATCHDOG_S

    def _nominal(self) -> tuple[float, float]:
        if self.ended:  # the recording is over and not looping: stop
            return self.params.accel_min_mps2 if self.ego.speed_mps > 0.0 else 0.0, 0.0
        others = [Neighbour(r.x_m, r.y_m, r.yaw_rad, r.speed_mps, r.length_m, r.width_m)
                  for r in self.traffic.vehicles()]
        return self.planner.command(self.ego, self.params, others)

    def _state_msg(self, now_s: float) -> dict[str, Any]:
        s, p = self.ego, self.params
        wd = self.watchdog(now_s)
        return {"x_m": s.x_m, "y_m": s.y_m, "yaw_rad": s.yaw_rad, "speed_mps": s.speed_mps,
                "length_m": p.length_m, "width_m": p.width_m, "wheelbase_m": p.wheelbase_m,
                "accel_mps2": s.accel_mps2, "steer_rad": s.steer_rad, "watchdog": wd, "paused": False,
                "planner": "external" if self.external else "route_follower", "role": "ego",
                "cmd_status": "watchdog" if wd else (self._revised.status if self._revised else None),
                "limits": {"accel_min_mps2": p.accel_min_mps2, "accel_max_mps2": p.accel_max_mps2,
                           "steer_max_rad": p.steer_max_rad}}

    def _put(self, pub: zenoh.Publisher, vid: str, msg: dict[str, Any]) -> None:
        self._seq += 1
        pub.put(contract.encode_json(contract.stamp(msg, self._seq, vid)))

    def _publish_replayed(self) -> None:
        if self.ended:
            return
        for r in self.traffic.vehicles():
            self._put(self._pubs[r.id], wire_id(r.id), {
                "x_m": r.x_m, "y_m": r.y_m, "yaw_rad": r.yaw_rad, "speed_mps": r.speed_mps,
                "length_m": r.length_m, "width_m": r.width_m, "wheelbase_m": 0.6 * r.length_m,
                "planner": r.mode, "role": "replayed"})

    # ------------------------------------------------------------------ the loop
    def run(self, stop: threading.Event, duration_s: float | None = None) -> None:
        t0 = start = last = time.monotonic()
        nxt = dict.fromkeys(("state", "replay", "nominal"), t0)
        next_tick = t0
        while not stop.is_set():
            now = time.monotonic()
            if duration_s is not None and now - t0 >= duration_s:
                break
            t_rec = self.rec.t0_s + (now - start)
            if t_rec > self.sc.duration_s and not self.ended:
                if self.loop:
                    self.loops += 1
                    log.info("recording %s ended: loop %d from the takeover", self.sc.name, self.loops)
                    self._reset()
                    start = now
                    t_rec = self.rec.t0_s
                else:
                    log.info("recording %s ended: the replayed vehicles leave, the ego stops", self.sc.name)
                    self.ended = True
            if not self.ended:
                self.traffic.advance(t_rec, [EgoView.of(EGO, self.ego, self.params)])
                self.traffic.note_appearances([EgoView.of(EGO, self.ego, self.params)])
            self._take_revised(now)
            if now >= nxt["nominal"]:
                nxt["nominal"] = max(nxt["nominal"] + self.periods["nominal"], now)
                if self._nominal_pub is not None:
                    try:
                        a, d = self._nominal()
                        self._put(self._nominal_pub, EGO, {"accel_mps2": a, "steer_rad": d,
                                                           "planner": "route_follower"})
                    except (ValueError, ArithmeticError) as exc:
                        self._warn("plan", f"planner failed ({exc}); no nominal this cycle")
            if self.watchdog(now):
                cmd = (self.params.accel_min_mps2, self.ego.steer_rad)
            else:
                assert self._revised is not None
                cmd = (self._revised.accel_mps2, self._revised.steer_rad)
            dt = min(now - last, 3.0 * self.dt_s)
            last = now
            self.ego = step(self.ego, self.params, cmd[0], cmd[1], dt)
            if now >= nxt["state"]:
                nxt["state"] = max(nxt["state"] + self.periods["state"], now)
                self._put(self._ego_pub, EGO, self._state_msg(now))
            if now >= nxt["replay"]:
                nxt["replay"] = max(nxt["replay"] + self.periods["replay"], now)
                self._publish_replayed()
            next_tick += self.dt_s
            delay = next_tick - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            else:
                next_tick = time.monotonic()

    def close(self) -> None:
        for entity in [self._sub, self._token, self._ego_pub, *self._pubs.values(),
                       *([self._nominal_pub] if self._nominal_pub is not None else [])]:
            try:
                entity.undeclare()
            except Exception as exc:  # closing must go on whatever one entity says
                log.debug("undeclare failed: %s", exc)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="revisor replay", description=__doc__.split("\n\n")[0])
    add_connect_flag(p)
    p.add_argument("--scenario", required=True, help="a CommonRoad XML file")
    p.add_argument("--ego", default=None, help="recorded vehicle id the ego takes over (default: the one "
                                               "present longest)")
    p.add_argument("--external", action="store_true", help="the ego's nominal comes from an outside planner")
    p.add_argument("--loop", action="store_true", help="start over at the end of the recording")
    p.add_argument("--reactive", action=argparse.BooleanOptionalAction, default=True,
                   help="followers whose recording would drive into the ego switch to IDM (default on)")
    p.add_argument("--name", default="replay", help="name of the liveliness token")
    p.add_argument("--physics-hz", type=float, default=50.0)
    p.add_argument("--state-hz", type=float, default=50.0, help="the ego's state rate (default 50)")
    p.add_argument("--replay-hz", type=float, default=20.0, help="the replayed vehicles' state rate (20)")
    p.add_argument("--nominal-hz", type=float, default=20.0)
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--seed", type=int, default=0, help="accepted for symmetry with `revisor up` (unused)")
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    setup_logging(args.log_level)
    try:
        sc = load_scenario(args.scenario)
    except InputError as exc:
        print(f"revisor replay: {exc}", file=sys.stderr)
        return 2
    if not sc.vehicles:
        print(f"revisor replay: {args.scenario} has no recorded vehicles", file=sys.stderr)
        return 2
    ego = args.ego or default_ego(sc)
    if ego not in sc.vehicles:
        print(f"revisor replay: no recorded vehicle {ego!r} in {sc.name} "
              f"(e.g. {', '.join(sorted(sc.vehicles)[:8])})", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    endpoints = connect_endpoints(args)
    session = open_client_or_report("replay", endpoints)
    if session is None:
        return 1
    proc = ReplayProcess(session, sc, ego, external=args.external, loop=args.loop, reactive=args.reactive,
                         name=args.name, physics_hz=args.physics_hz, state_hz=args.state_hz,
                         replay_hz=args.replay_hz, nominal_hz=args.nominal_hz)
    print(f"replay: running {sc.name} ({len(sc.vehicles) - 1} recorded vehicles as r<id>), ego takes over "
          f"{ego} at t={proc.rec.t0_s:.1f} s{' (external)' if args.external else ''} "
          f"via {' '.join(endpoints)}",
          flush=True)
    try:
        proc.run(stop, args.duration)
    finally:
        proc.close()
        session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
