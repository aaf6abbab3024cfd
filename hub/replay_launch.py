"""`revisor up --replay FILE.xml`: the fleet around a CommonRoad recording instead of a fleet scenario.

The same roles as :mod:`hub.launcher` starts, with the scenario's lanelets as the map (the hub serves them:
``revisor hub --map FILE.xml``; the cameras tile the map, the worker builds its road windows from them, the
dashboard draws them) and one ``revisor replay`` process instead of the vehicle processes: the recorded
traffic in real time (role ``replayed``) and the ego that took over ``--ego`` (its built-in planner, or an
``--external`` one's nominal). ``--loop`` starts the recording over at its end.
"""

from __future__ import annotations

import argparse
import threading
import time
from typing import Any

from revisor.commonroad import load_map_any
from revisor.errors import InputError

DASHBOARD_START_S = 30.0


def run(args: argparse.Namespace, launcher: Any, stop: threading.Event, say: Any) -> int:
    from vehicle_agents.replay_process import EGO

    try:
        road_map = load_map_any(args.replay)
    except InputError as exc:
        say(str(exc))
        return 2
    hub = launcher.spawn("hub", ["hub", "--listen", args.listen, "--map", args.replay], capture=True)
    endpoint = launcher.wait_hub(hub, 30.0)  # a CommonRoad file takes a few seconds to read
    if endpoint is None:
        say(f"the hub did not come up (is {args.listen} in use?)")
        return 1
    connect = ["--connect", endpoint]
    say(f"hub at {endpoint} (replay {road_map.name})")
    layout = []
    cameras = [str(c["id"]) for c in road_map.cameras]
    if not args.no_perception:
        n = max(1, min(args.bridges, len(cameras) or 1))
        for i in range(n):
            part = cameras[i::n]
            launcher.spawn("perception", ["perception", *connect, "--cameras", ",".join(part),
                                          "--seed", str(args.seed + i), "--name", f"bridge{i}"])
            layout.append(f"perception bridge{i}: cameras {','.join(part)}")
    if not args.no_worker:
        launcher.spawn("worker", ["worker", *connect])
        layout.append("worker: 1 process")
    ego = args.ego or (args.external[0] if args.external else None)
    rargs = ["replay", *connect, "--scenario", args.replay]
    if ego is not None:
        rargs += ["--ego", ego]
    if args.external:
        rargs.append("--external")
    if args.loop:
        rargs.append("--loop")
    launcher.spawn("replay", rargs)
    layout.append(f"replay: {road_map.name}, ego id {EGO!r} takes over {ego or 'the longest-present vehicle'}"
                  + (" (external nominal)" if args.external else "") + (", looping" if args.loop else ""))
    dash = None
    if not args.no_dashboard:
        dash = launcher.spawn("dashboard", ["dashboard", *connect, "--port", str(args.dashboard_port)],
                              capture=True)
    for line in layout:
        say(line)
    url = None
    if dash is not None:
        line = launcher.wait_line(dash, "dashboard: http", DASHBOARD_START_S, abort=stop)
        url = line.split(" ", 1)[1] if line else f"(not up after {DASHBOARD_START_S:g} s)"
    say(f"endpoint {endpoint}" + (f"  dashboard {url}" if url else "")
        + ("" if args.duration is None else f"  (stopping after {args.duration:g} s)") + "; Ctrl-C stops")
    t_end = None if args.duration is None else time.monotonic() + args.duration
    while not stop.wait(0.2):
        launcher.check_children()
        if t_end is not None and time.monotonic() >= t_end:
            break
    return 0
