"""Zenoh session configuration shared by every Revisor process.

One place decides how the fleet talks: the hub is a Python session in ``router`` mode (there is no
``zenohd`` here), every other process is a ``client`` with an explicit ``connect`` endpoint. Multicast
scouting is always off (it misbehaves in containers/CI and would let a process attach to a stranger's
router). The router's admin space is on, so a router listening on port 0 can report the port it got
(:func:`hub.router.listening_endpoints`).

Consumes: endpoint strings such as ``tcp/127.0.0.1:7447``. Produces: ``zenoh.Config`` objects.
Also defines the shared command-line flags (``--connect`` / ``--listen``) so every role parses them alike.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Iterable

import zenoh

from revisor.contract import MAX_ARRAY_BYTES, MAX_JSON_BYTES

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
# A client waits this long for the router at start-up instead of failing at once: the launcher starts all
# roles together, and a role started on its own may come up before the hub.
DEFAULT_CONNECT_TIMEOUT_MS = 10_000
# Liveliness lease: a frozen process's token disappears after about this long (default zenoh: 10 s).
DEFAULT_LEASE_MS = 2_000
RECONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}

# What zenoh itself lets through. Its defaults reassemble messages of up to 1 GiB, and on one host move every
# message > 3 KB through a shared-memory segment of the *sender*, which each receiver maps (+17 MB of RSS per
# 16 MiB segment seen; a hostile sender could also change a payload after it was validated). Under `revisor
# fuzz` that made every vehicle process grow ~17 MB/min (benchmarks/bench_fuzz.py measures it, with and
# without these limits, in one run). So shared memory is off (payloads go through the TCP link: a 105 kB grid
# at 20 Hz costs nothing) and a session drops a message larger than its cap while reassembling it, before
# any Python code sees it (the link stays up; zenoh only discards the fragments).
# The caps sit above the largest legitimate message each kind of receiver gets, with a margin for zenoh's
# own framing (key, encoding, attachment: < 1 KiB):
RX_MARGIN_BYTES = 64 << 10
# - clients that read no camera frame (vehicles, workers, bridges, planners, fuzz): the map reply (at most
#   MAX_JSON_BYTES = 1 MiB by the JSON decoder; the shipped maps are 23-62 kB), a scene (~100 B per obstacle:
#   20 kB at 200 vehicles; 1 MiB would be ~10 000 obstacles), states and commands (< 2 KiB). 1.06 MiB.
RX_MAX_MESSAGE_BYTES = MAX_JSON_BYTES + RX_MARGIN_BYTES
# - the router (it reassembles everything it forwards), the dashboard and the recorder, which carry camera
#   grids: 105 kB in the sandbox and full-size maps, 1.3 MB in long_loop at 0.2 m, and `--resolution-m` may
#   go up to the array decoder's MAX_ARRAY_BYTES = 8 MiB. 8.06 MiB.
RX_MAX_FRAME_MESSAGE_BYTES = MAX_ARRAY_BYTES + RX_MARGIN_BYTES
# Set to 1 to keep zenoh's own defaults (shared memory on, 1 GiB cap): only for measuring what the limits
# buy (bench_fuzz's baseline fleet in the same run); never in a deployment.
ZENOH_DEFAULT_LIMITS_ENV = "REVISOR_ZENOH_DEFAULT_LIMITS"


def transport_limits(max_message_bytes: int = RX_MAX_MESSAGE_BYTES) -> dict:
    """The ``transport`` settings above as a config fragment (for the files `revisor up --secure` writes)."""
    return {"link": {"rx": {"max_message_size": int(max_message_bytes)}}, "shared_memory": {"enabled": False}}


def _as_list(endpoints: str | Iterable[str] | None) -> list[str]:
    if endpoints is None:
        return []
    if isinstance(endpoints, str):
        return [endpoints]
    return [str(e) for e in endpoints]


def _common(cfg: zenoh.Config, lease_ms: int | None, max_message_bytes: int) -> None:
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    if lease_ms:
        cfg.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    if os.environ.get(ZENOH_DEFAULT_LIMITS_ENV) != "1":
        cfg.insert_json5("transport/link/rx/max_message_size", str(int(max_message_bytes)))
        cfg.insert_json5("transport/shared_memory/enabled", "false")


def client_config(connect: str | Iterable[str] = DEFAULT_ENDPOINT, *,
                  timeout_ms: int = DEFAULT_CONNECT_TIMEOUT_MS,
                  lease_ms: int | None = DEFAULT_LEASE_MS,
                  max_message_bytes: int = RX_MAX_MESSAGE_BYTES) -> zenoh.Config:
    """Config of a client that connects to the hub's router at ``connect`` (one or several endpoints); it
    receives messages of at most ``max_message_bytes`` (:data:`RX_MAX_FRAME_MESSAGE_BYTES` to read frames)."""
    endpoints = _as_list(connect)
    if not endpoints:
        raise ValueError("a client needs at least one connect endpoint")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps(endpoints))
    cfg.insert_json5("listen/endpoints", "[]")
    # Wait for the router at open() (retrying) rather than raising at once.
    cfg.insert_json5("connect/timeout_ms", str(int(timeout_ms)))
    cfg.insert_json5("connect/exit_on_failure", "true")
    # After the router went away (a hub restart), retry every 100 ms rising to 500 ms, not zenoh's 1 s
    # rising to 4 s: a client then rejoins a new hub within ~0.5 s instead of ~3.3 s (the vehicles stand on
    # their watchdogs meanwhile). One TCP SYN per retry on loopback/LAN costs nothing.
    cfg.insert_json5("connect/retry", json.dumps(RECONNECT_RETRY))
    _common(cfg, lease_ms, max_message_bytes)
    return cfg


def router_config(listen: str | Iterable[str] = DEFAULT_ENDPOINT, *,
                  lease_ms: int | None = DEFAULT_LEASE_MS, timestamping: bool = True) -> zenoh.Config:
    """Config of the hub's embedded router listening on ``listen`` (port 0 = any free port)."""
    endpoints = _as_list(listen)
    if not endpoints:
        raise ValueError("a router needs at least one listen endpoint")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"router"')
    cfg.insert_json5("listen/endpoints", json.dumps(endpoints))
    cfg.insert_json5("connect/endpoints", "[]")
    cfg.insert_json5("adminspace/enabled", "true")
    if timestamping:
        cfg.insert_json5("timestamping/enabled", "true")
    _common(cfg, lease_ms, RX_MAX_FRAME_MESSAGE_BYTES)
    return cfg


def add_connect_flag(parser: argparse.ArgumentParser) -> None:
    """``--connect ENDPOINT`` (repeatable), default the hub's default endpoint."""
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help=f"router endpoint to connect to (repeatable; default {DEFAULT_ENDPOINT})")


def connect_endpoints(args: argparse.Namespace) -> list[str]:
    """The endpoints given with :func:`add_connect_flag`, or the default."""
    return list(args.connect) if getattr(args, "connect", None) else [DEFAULT_ENDPOINT]


def open_client(connect: str | Iterable[str] = DEFAULT_ENDPOINT, **kwargs) -> zenoh.Session:
    """Open a client session (see :func:`client_config`)."""
    return zenoh.open(client_config(connect, **kwargs))


# ---------------------------------------------------------------- what every role's main() does first
LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"


def setup_logging(level: str) -> None:
    """Log lines of every role in one format, at ``--log-level``."""
    logging.basicConfig(level=level.upper(), format=LOG_FORMAT)


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM: a role's loop waits on it and then shuts down cleanly."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def add_config_flag(parser: argparse.ArgumentParser) -> None:
    """``--config FILE``: a Zenoh client config (JSON5) such as ``revisor up --secure`` writes per role."""
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="Zenoh client config file (JSON5: credentials, TLS, endpoints), e.g. one "
                             "written by `revisor up --secure`; --connect overrides its endpoints")


def config_from_file(path: str, connect: Iterable[str] | None = None) -> zenoh.Config:
    """A client config read with ``zenoh.Config.from_file`` (``connect`` replaces its endpoints if given)."""
    cfg = zenoh.Config.from_file(str(path))
    endpoints = _as_list(connect)
    if endpoints:
        cfg.insert_json5("connect/endpoints", json.dumps(endpoints))
    return cfg


def router_config_from_file(path: str, listen: Iterable[str] | None = None) -> zenoh.Config:
    """The hub's router config from a file (``revisor up --secure`` writes ``hub.json5``: credentials,
    access control); ``listen`` replaces its listen endpoints if given."""
    cfg = zenoh.Config.from_file(str(path))
    endpoints = _as_list(listen)
    if endpoints:
        cfg.insert_json5("listen/endpoints", json.dumps(endpoints))
    return cfg


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether ``tcp/127.0.0.1:7447``-like ``endpoint`` only listens on this host (127.x, ::1, localhost)."""
    try:
        address = endpoint.split("/", 1)[1].rsplit(":", 1)[0].strip("[]")
    except IndexError:
        return False
    return address.startswith("127.") or address in ("::1", "localhost")


# Roles that receive camera frames (grids) and so need the frame-sized receive cap.
FRAME_READING_ROLES = {"record": RX_MAX_FRAME_MESSAGE_BYTES, "dashboard": RX_MAX_FRAME_MESSAGE_BYTES}


def open_role_session(role: str, args: argparse.Namespace) -> zenoh.Session | None:
    """The session of a role's ``main()``: from ``--config FILE`` if given (``--connect`` overriding its
    endpoints), else a plain client of ``--connect``; prints why and returns None if it cannot open."""
    config = getattr(args, "config", None)
    if not config:
        return open_client_or_report(role, connect_endpoints(args), FRAME_READING_ROLES.get(role,
                                                                                           RX_MAX_MESSAGE_BYTES))
    try:
        return zenoh.open(config_from_file(config, getattr(args, "connect", None)))
    except (zenoh.ZError, OSError, ValueError) as exc:
        print(f"revisor {role}: cannot open a session with {config}: {exc}", file=sys.stderr)
        return None


def open_client_or_report(role: str, endpoints: list[str],
                          max_message_bytes: int = RX_MAX_MESSAGE_BYTES) -> zenoh.Session | None:
    """Open a client session; on failure print ``revisor ROLE: cannot connect to ...`` and return None."""
    try:
        return zenoh.open(client_config(endpoints, max_message_bytes=max_message_bytes))
    except zenoh.ZError as exc:
        print(f"revisor {role}: cannot connect to {endpoints}: {exc}", file=sys.stderr)
        return None
