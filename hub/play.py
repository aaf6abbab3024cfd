"""`revisor play`: republish a recording (``revisor record``) in real time, faster or as fast as possible.

``revisor play FILE.mcap --connect EP [--speed X] [--only EXPR ...] [--skip EXPR ...] [--restamp]``
puts every recorded message on its key, spaced as recorded divided by ``--speed`` (1 = real time, 4 = four
times faster, 0 = no waiting). ``--only`` / ``--skip`` filter keys with shell-style patterns
(``revisor/vehicle/*/cmd/revised``). By default the payloads are the recorded bytes, bit for bit, so their
stamps are those of the recording: a live worker or vehicle judges them stale (200 ms), a dashboard shows
them as they were. ``--restamp`` shifts every ``*_ns`` stamp (JSON fields, array headers, the scene's
``camera_stamps``) by the time since the recording, so a live consumer takes them as fresh.

Prints ``play: N messages in S s (recorded span T s)`` at the end.
"""

from __future__ import annotations

import argparse
import fnmatch
import sys
import time
from typing import Any

import zenoh

from revisor import contract
from revisor.errors import InputError
from revisor.recording import ENCODING_ARRAY, read_recording
from revisor.transport import add_config_flag, add_connect_flag, open_role_session, stop_on_signals

__all__ = ["main", "restamp"]


def _shift(obj: Any, offset_ns: int) -> Any:
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if isinstance(v, int) and not isinstance(v, bool) and (k.endswith("_ns")) and v > 0:
                out[k] = v + offset_ns
            elif k in ("camera_stamps", "dropped") and isinstance(v, dict):
                out[k] = {c: (s + offset_ns if isinstance(s, int) else s) for c, s in v.items()}
            else:
                out[k] = _shift(v, offset_ns) if isinstance(v, dict) else v
        return out
    return obj


def restamp(key: str, payload: bytes, encoding: str, offset_ns: int) -> bytes:
    """``payload`` with its stamps moved by ``offset_ns`` (unchanged if it does not decode)."""
    try:
        if encoding == ENCODING_ARRAY:
            arr, header = contract.decode_array(payload)
            header = _shift(header, offset_ns)
            meta = {k: v for k, v in header.items() if k not in ("schema", "dtype", "shape")}
            return contract.encode_array(arr, **meta)
        return contract.encode_json(_shift(contract.decode_json(payload), offset_ns))
    except (InputError, ValueError, TypeError):
        return payload


def _wanted(key: str, only: list[str], skip: list[str]) -> bool:
    if only and not any(fnmatch.fnmatchcase(key, p) for p in only):
        return False
    return not any(fnmatch.fnmatchcase(key, p) for p in skip)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="revisor play", description=__doc__.split("\n\n")[0])
    p.add_argument("file", metavar="FILE.mcap")
    add_connect_flag(p)
    add_config_flag(p)
    p.add_argument("--speed", type=float, default=1.0, help="1 = real time, 4 = 4x faster, 0 = no waiting")
    p.add_argument("--only", action="append", default=[], metavar="PATTERN", help="play only these keys")
    p.add_argument("--skip", action="append", default=[], metavar="PATTERN", help="do not play these keys")
    p.add_argument("--restamp", action="store_true", help="shift the stamps (live consumers: fresh)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if not args.speed >= 0:
        print("revisor play: --speed must be >= 0", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    session = open_role_session("play", args)
    if session is None:
        return 1
    pubs: dict[str, zenoh.Publisher] = {}
    sent = 0
    first_ns = last_ns = None
    t0 = time.monotonic()
    try:
        for rec in read_recording(args.file):
            if stop.is_set():
                break
            if first_ns is None:
                first_ns = rec.log_time_ns
            last_ns = rec.log_time_ns
            if not _wanted(rec.key, args.only, args.skip):
                continue
            if args.speed > 0:
                delay = t0 + (rec.log_time_ns - first_ns) * 1e-9 / args.speed - time.monotonic()
                if delay > 0:
                    stop.wait(delay)
            pub = pubs.get(rec.key)
            if pub is None:
                pub = pubs[rec.key] = session.declare_publisher(
                    rec.key, congestion_control=zenoh.CongestionControl.BLOCK)  # a replay loses nothing
            payload = rec.payload
            if args.restamp:
                # As old now as it was when the recorder got it: shift by (now - its arrival then).
                payload = restamp(rec.key, payload, rec.encoding, time.time_ns() - rec.log_time_ns)
            pub.put(payload)
            sent += 1
    finally:
        for pub in pubs.values():
            pub.undeclare()
        session.close()
    span = 0.0 if first_ns is None or last_ns is None else (last_ns - first_ns) * 1e-9
    print(f"play: {sent} messages in {time.monotonic() - t0:.2f} s (recorded span {span:.2f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
