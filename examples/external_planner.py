"""An outside planner for one Revisor vehicle: reads its state and the scene, sends nominal commands.

Run against a fleet with an external vehicle::

    revisor up --scenario external_demo --external ext0        # terminal 1
    python examples/external_planner.py --id ext0               # terminal 2 (full throttle by default)

Deliberately written with nothing but ``zenoh``, ``json``, ``struct`` and ``math`` (no Revisor imports): this
is all a planner in any language needs. Flow (keys of the contract, ``hub/contract.py``):

1. ``revisor/map`` (query, JSON): lanes as polylines, to steer along the nearest lane (pure pursuit);
2. ``revisor/vehicle/{id}/state`` (JSON): its own pose, speed, size, actuator limits, watchdog flag;
3. ``revisor/scene/obstacles`` (binary array: ``b"RVA1"``, uint16 header length, JSON header, float64 rows
   ``x_m, y_m, length_m, width_m, yaw_rad, vx_mps, vy_mps, kind``): what the cameras see;
4. publishes ``revisor/vehicle/{id}/cmd/nominal`` (JSON ``accel_mps2``, ``steer_rad`` + ``id``,
   ``stamp_ns`` = ``time.time_ns()``, ``seq``, ``schema`` = 1) at 20 Hz;
5. reads ``revisor/vehicle/{id}/cmd/revised`` (JSON: ``accel_mps2``, ``steer_rad``, ``status``
   passthrough|revised|fallback, ``barriers``, ``solve_us``, ...) and prints what the safety layer changed.

The vehicle applies only the *revised* command; with no planner running it holds still (watchdog).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
import struct
import threading
import time

import zenoh

SCHEMA_VERSION = 1


def connect(endpoint: str | None, config: str | None = None) -> zenoh.Session:
    if config:  # `revisor up --secure` writes DIR/planner-<ID>.json5: endpoint and this planner's credential
        cfg = zenoh.Config.from_file(config)
        if endpoint:
            cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
        return zenoh.open(cfg)
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint or "tcp/127.0.0.1:7447"]))
    cfg.insert_json5("connect/timeout_ms", "10000")
    cfg.insert_json5("scouting/multicast/enabled", "false")
    # As every Revisor process (revisor/transport.py): no sender's shared-memory segments mapped, and a
    # message above 1 MiB + 64 KiB (far above any state, scene or command) dropped by zenoh unread.
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    cfg.insert_json5("transport/link/rx/max_message_size", str((1 << 20) + (64 << 10)))
    return zenoh.open(cfg)


def decode_rows(payload: bytes) -> tuple[list[list[float]], dict]:
    """The contract's binary array message -> (rows, header)."""
    magic, n = struct.unpack_from("<4sH", payload)
    if magic != b"RVA1":
        raise ValueError("not a Revisor array message")
    header = json.loads(payload[6:6 + n])
    body = payload[6 + n:]
    rows, cols = (header["shape"] + [1])[:2]
    values = struct.unpack(f"<{rows * cols}d", body) if header["dtype"] == "<f8" else ()
    return [list(values[i * cols:(i + 1) * cols]) for i in range(rows)], header


def pure_pursuit(state: dict, lane: list[list[float]], lookahead_m: float) -> float:
    """Front-wheel angle toward the lane point ``lookahead_m`` ahead of the nearest one."""
    x, y, yaw = state["x_m"], state["y_m"], state["yaw_rad"]
    i = min(range(len(lane)), key=lambda k: (lane[k][0] - x) ** 2 + (lane[k][1] - y) ** 2)
    travelled = 0.0
    j = i
    while travelled < lookahead_m:
        k = (j + 1) % len(lane)
        travelled += math.dist(lane[j], lane[k])
        j = k
        if j == i:
            break
    tx, ty = lane[j]
    alpha = math.atan2(ty - y, tx - x) - yaw
    alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
    return math.atan2(2.0 * state["wheelbase_m"] * math.sin(alpha), max(math.hypot(tx - x, ty - y), 1e-3))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="external planner for one Revisor vehicle")
    p.add_argument("--connect", default=None,
                   help="hub endpoint (default: the config's, else tcp/127.0.0.1:7447)")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="Zenoh client config with this planner's credential (`revisor up --secure` "
                        "writes planner-ID.json5)")
    p.add_argument("--id", default="ext0", help="the vehicle (started with `revisor up --external ID`)")
    p.add_argument("--accel", type=float, default=None, help="nominal acceleration (default: full throttle)")
    p.add_argument("--rate-hz", type=float, default=20.0)
    p.add_argument("--duration", type=float, default=0.0, help="stop after S seconds (0 = until Ctrl-C)")
    p.add_argument("--quiet", action="store_true", help="only the final summary line")
    args = p.parse_args(argv)

    session = connect(args.connect, args.config)
    lanes: list[list[list[float]]] = []
    for reply in session.get("revisor/map", timeout=3.0):
        if reply.ok is not None:
            lanes = [ln["polyline"] for ln in json.loads(reply.ok.payload.to_bytes())["lanes"]]
    latest: dict[str, dict] = {}
    scene_count = [0]
    summary = {"nominal_sent": 0, "revised_received": 0, "status": {}, "max_abs_change_mps2": 0.0}

    def on_state(sample: zenoh.Sample) -> None:
        with contextlib.suppress(ValueError):
            latest["state"] = json.loads(sample.payload.to_bytes())

    def on_scene(sample: zenoh.Sample) -> None:
        with contextlib.suppress(ValueError, KeyError, struct.error):  # a bad frame: keep the last count
            scene_count[0] = len(decode_rows(sample.payload.to_bytes())[0])

    def on_revised(sample: zenoh.Sample) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        latest["revised"] = msg
        summary["revised_received"] += 1
        status = str(msg.get("status"))
        summary["status"][status] = summary["status"].get(status, 0) + 1
        nominal = latest.get("nominal_accel")
        if nominal is not None and isinstance(msg.get("accel_mps2"), int | float):
            change = abs(nominal - msg["accel_mps2"])
            summary["max_abs_change_mps2"] = max(summary["max_abs_change_mps2"], change)

    subs = [session.declare_subscriber(f"revisor/vehicle/{args.id}/state", on_state),
            session.declare_subscriber("revisor/scene/obstacles", on_scene),
            session.declare_subscriber(f"revisor/vehicle/{args.id}/cmd/revised", on_revised)]
    pub = session.declare_publisher(f"revisor/vehicle/{args.id}/cmd/nominal",
                                    congestion_control=zenoh.CongestionControl.DROP,
                                    priority=zenoh.Priority.REAL_TIME, express=True)
    token = session.liveliness().declare_token(f"revisor/alive/planner/{args.id}")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    t_end = time.monotonic() + args.duration if args.duration > 0 else math.inf
    seq, last_print = 0, 0.0
    period = 1.0 / args.rate_hz
    while not stop.wait(period) and time.monotonic() < t_end:
        state = latest.get("state")
        if state is None:
            continue  # no state yet: the vehicle process is not up
        accel = args.accel if args.accel is not None else state["limits"]["accel_max_mps2"]
        here = (state["x_m"], state["y_m"])
        lane = min(lanes, key=lambda ln: min(math.dist(q, here) for q in ln)) if lanes else []
        # Look ahead about a car length, more when fast (works at 1:10 and at full size).
        lookahead_m = max(1.1 * state["length_m"], 0.6 * state["speed_mps"])
        steer = pure_pursuit(state, lane, lookahead_m) if lane else 0.0
        seq += 1
        latest["nominal_accel"] = accel
        pub.put(json.dumps({"accel_mps2": accel, "steer_rad": steer, "id": args.id,
                            "stamp_ns": time.time_ns(), "seq": seq, "schema": SCHEMA_VERSION}))
        summary["nominal_sent"] += 1
        now = time.monotonic()
        rev = latest.get("revised")
        if not args.quiet and rev and now - last_print >= 1.0:
            last_print = now
            print(f"{args.id}: speed {state['speed_mps']:.2f} m/s  nominal {accel:+.2f} -> revised "
                  f"{rev.get('accel_mps2', float('nan')):+.2f} m/s^2 ({rev.get('status')}, "
                  f"{rev.get('reason') or ''})  scene {scene_count[0]} obstacles", flush=True)
    print("summary " + json.dumps(summary), flush=True)
    for s in subs:
        s.undeclare()
    token.undeclare()
    pub.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
