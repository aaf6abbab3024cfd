"""Getting the road map in a role process: ask the hub (``revisor/map``), else load a local map file.

Consumes the hub's map queryable (JSON map + the contract's envelope) or ``revisor/maps/{name}.json``.
Produces a validated :class:`revisor.maps.RoadMap`. A role on another machine thus needs no map files: the hub
is the one source of truth. ``--map NAME`` forces the local file (tests, offline use).
"""

from __future__ import annotations

import logging

import zenoh

from revisor import contract
from revisor.errors import InputError
from revisor.maps import DEFAULT_MAP, RoadMap, load_map, parse_map

log = logging.getLogger("revisor.map")

_ENVELOPE = ("schema_envelope", "stamp_ns", "seq", "id")


def map_from_message(payload: bytes) -> RoadMap:
    """The map from a ``revisor/map`` reply (``InputError``/``InputError`` if malformed)."""
    msg = contract.decode_json(payload)
    for key in _ENVELOPE:  # the envelope's schema equals the map file's schema (1): keep that one
        msg.pop(key, None)
    return parse_map(msg, "revisor/map")


def fetch_map(session: zenoh.Session, local: str | None = None, timeout_s: float = 3.0) -> RoadMap:
    """``local`` (a map name or file) if given, else the hub's map; the default map if the hub is silent."""
    if local:
        return load_map(local)
    try:
        for reply in session.get(contract.key_map(), timeout=timeout_s):
            ok = getattr(reply, "ok", None)
            if ok is None:
                continue
            try:
                return map_from_message(ok.payload.to_bytes())
            except InputError as exc:
                log.warning("hub sent a bad map (%s); trying the next reply", exc)
    except zenoh.ZError as exc:
        log.warning("map query failed: %s", exc)
    log.warning("no map from the hub within %.1f s: using the local default %r", timeout_s, DEFAULT_MAP)
    return load_map(DEFAULT_MAP)
