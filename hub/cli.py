"""`revisor` command line: one entry point, one sub-command per role or tool.

Each sub-command lives in the module that owns it and exposes ``main(argv) -> int``; this file only
dispatches, so importing it stays cheap (no zenoh, no viser) and ``revisor --help`` is instant.
"""

from __future__ import annotations

import importlib
import sys

# sub-command -> (module, one-line help). Order = the data flow, then the tools.
COMMANDS: dict[str, tuple[str, str]] = {
    "up": ("hub.launcher", "start the whole fleet locally (router, cameras, worker, vehicles, dashboard)"),
    "hub": ("hub.router", "run the embedded Zenoh router and the hub services (map, fusion)"),
    "perception": ("perception_bridge.process", "run the simulated BEV cameras"),
    "worker": ("revision_worker.process", "run the revision worker (the CBF-QP per vehicle)"),
    "vehicles": ("vehicle_agents.process", "run simulated mini-vehicles"),
    "replay": ("vehicle_agents.replay_process", "play a CommonRoad recording in real time, an ego in it"),
    "dashboard": ("dashboard.app", "run the viser web dashboard"),
    "scenario": ("hub.scenario_cli", "list / run the paper's scenarios in-process"),
    "record": ("hub.record", "record every message of a running fleet into an MCAP file"),
    "play": ("hub.play", "republish an MCAP recording (real time, faster, or as fast as possible)"),
    "fuzz": ("hub.fuzz", "send random and malformed junk to every key the fleet listens on"),
    "experiment": ("hub.experiments.cli", "experiments: SUMO flow (Table I), encounters, replay"),
}


def _usage() -> str:
    lines = ["usage: revisor COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<11} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "`revisor COMMAND --help` for the options of one command."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else list(argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"revisor: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
