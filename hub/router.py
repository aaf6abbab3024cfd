"""`revisor hub`: the embedded Zenoh router and the hub services (the MCCT "cloud").

Runs a Python Zenoh session in ``router`` mode (no external ``zenohd``) listening on ``--listen`` (default
``tcp/127.0.0.1:7447``; port 0 picks a free port, reported on stdout and in the admin space), multicast
scouting off. On top of the router it serves:

* ``revisor/map`` — a queryable answering with the road map JSON (``revisor.maps``), for late joiners;
* the scene fusion (``hub.fusion_service.start_fusion(session, cameras, rate_hz)``), so the cloud fuses the
  cameras into ``revisor/scene/obstacles`` as in MCCT (``--no-fusion``: without it);
* its liveliness token ``revisor/alive/hub/router``.

Prints one line ``hub: listening on <endpoint> ...`` once ready (the launcher and tests read it).
Stops on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
from typing import Any

import zenoh

from revisor import contract
from revisor.commonroad import load_map_any
from revisor.errors import InputError
from revisor.maps import DEFAULT_MAP, RoadMap, list_maps
from revisor.transport import (
    DEFAULT_ENDPOINT,
    router_config,
    router_config_from_file,
    setup_logging,
    stop_on_signals,
)

log = logging.getLogger("revisor.hub")


def listening_endpoints(session: zenoh.Session, timeout_s: float = 2.0) -> list[str]:
    """The endpoints this router really listens on (from its admin space; resolves port 0)."""
    zid = str(session.zid())
    for reply in session.get(f"@/{zid}/router", timeout=timeout_s):
        try:
            info = json.loads(reply.ok.payload.to_string())
        except (AttributeError, ValueError, TypeError):
            continue
        locators = info.get("locators") if isinstance(info, dict) else None
        if locators:
            return [str(loc) for loc in locators]
    return []


def map_message(road_map: RoadMap, seq: int = 0) -> bytes:
    """The map as served on ``revisor/map``: the map file's JSON plus the contract's envelope."""
    return contract.encode_json(contract.stamp(dict(road_map.raw), seq))


class Hub:
    """The running hub: router session, map queryable, fusion, liveliness. ``close()`` stops it all."""

    def __init__(self, listen: str, road_map: RoadMap, cameras: list[str] | None = None,
                 fusion_hz: float = 20.0, fusion: bool = True, config: zenoh.Config | None = None) -> None:
        self.road_map = road_map
        self.session = zenoh.open(config if config is not None else router_config(listen))
        self._payload = map_message(road_map)
        self._queryable = self.session.declare_queryable(contract.key_map(), self._on_map_query,
                                                         complete=True)
        self._token = self.session.liveliness().declare_token(contract.key_alive("hub", "router"))
        self.endpoints = listening_endpoints(self.session) or [listen]
        self.fusion: Any = None
        if fusion:
            cams = cameras if cameras else [str(c["id"]) for c in road_map.cameras]
            self.fusion = _start_fusion(self.session, cams, fusion_hz)

    def _on_map_query(self, query: zenoh.Query) -> None:
        # Short and non-blocking: this runs on a zenoh callback thread.
        try:
            query.reply(contract.key_map(), self._payload)
        except Exception as exc:  # a caller that went away must not take the hub down
            log.warning("map query reply failed: %s", exc)

    def close(self) -> None:
        if self.fusion is not None:
            try:
                self.fusion.close()
            except Exception as exc:
                log.warning("fusion close failed: %s", exc)
            self.fusion = None
        for entity in (self._queryable, self._token):
            with contextlib.suppress(Exception):
                entity.undeclare()
        self.session.close()


def _start_fusion(session: zenoh.Session, cameras: list[str], rate_hz: float) -> Any:
    """Start the scene fusion (imported here: a ``--no-fusion`` hub does not load the fusion and shapely)."""
    from hub.fusion_service import start_fusion

    try:
        handle = start_fusion(session, cameras, rate_hz)
    except Exception as exc:
        log.error("scene fusion failed to start: %s", exc)
        return None
    log.info("scene fusion running for cameras %s at %.1f Hz", ",".join(cameras), rate_hz)
    return handle


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="revisor hub", description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", default=DEFAULT_ENDPOINT, metavar="ENDPOINT",
                   help=f"endpoint to listen on (default {DEFAULT_ENDPOINT}; port 0 = any free port)")
    p.add_argument("--map", default=DEFAULT_MAP,
                   help=f"road map name, file, or a CommonRoad .xml (known: {', '.join(list_maps())})")
    p.add_argument("--cameras", default="", help="comma-separated camera ids to fuse (default: the map's)")
    p.add_argument("--fusion-hz", type=float, default=20.0, help="scene fusion rate (Hz, default 20)")
    p.add_argument("--no-fusion", action="store_true", help="do not run the scene fusion in the hub")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="router config file (JSON5), e.g. the hub.json5 of `revisor up --secure`: users, "
                        "access control, TLS; --listen replaces its endpoints")
    p.add_argument("--log-level", default="INFO")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    setup_logging(args.log_level)
    try:
        road_map = load_map_any(args.map)  # a CommonRoad .xml: its lanelets (`revisor up --replay`)
    except InputError as exc:
        print(f"revisor hub: {exc}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    cameras = [c for c in args.cameras.split(",") if c]
    try:
        config = router_config_from_file(args.config, [args.listen]) if args.config else None
        hub = Hub(args.listen, road_map, cameras, args.fusion_hz, fusion=not args.no_fusion, config=config)
    except (zenoh.ZError, OSError, ValueError) as exc:
        print(f"revisor hub: cannot listen on {args.listen}: {exc}", file=sys.stderr)
        return 1
    print(f"hub: listening on {' '.join(hub.endpoints)} map={road_map.name}", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        hub.close()
        log.info("hub stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
