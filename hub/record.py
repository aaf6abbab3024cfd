"""`revisor record`: record every message of a running fleet into an MCAP file.

``revisor record --connect EP --out FILE.mcap [--seconds S] [--keys EXPR] [--config FILE]`` subscribes to
``revisor/**`` (every key of the contract), asks the hub for ``revisor/map`` once (so a replay has the map)
and writes each sample's exact payload bytes with its arrival time (:mod:`revisor.recording`). Stops after
``--seconds`` or on Ctrl-C / SIGTERM and prints ``record: N messages on K keys -> FILE``.

``revisor play FILE.mcap`` (:mod:`hub.play`) republishes a recording; ``revisor worker --replay FILE.mcap``
(:mod:`revision_worker.replay`) re-runs a worker's cycle on the recorded inputs, offline.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time

import zenoh

from revisor import contract
from revisor.recording import RecordingWriter
from revisor.transport import add_config_flag, add_connect_flag, open_role_session, stop_on_signals

__all__ = ["Recorder", "main"]


def _router_time_ns(sample: zenoh.Sample) -> int | None:
    ts = sample.timestamp  # the router stamps samples (timestamping on in the hub)
    if ts is None:
        return None
    try:
        return int(ts.get_time_as_ntp64().as_nanos())
    except Exception:  # an older binding, an odd timestamp: the arrival time will do
        return None


class Recorder:
    """Records ``keys`` (default ``revisor/**``) from ``session`` into ``writer`` until :meth:`close`."""

    def __init__(self, session: zenoh.Session, writer: RecordingWriter, keys: str = f"{contract.PREFIX}/**",
                 with_map: bool = True) -> None:
        self.writer = writer
        if with_map:
            with contextlib.suppress(Exception):
                for reply in session.get(contract.key_map(), timeout=3.0):
                    with contextlib.suppress(Exception):
                        writer.write(contract.key_map(), reply.ok.payload.to_bytes(), time.time_ns())
                        break
        self._sub = session.declare_subscriber(keys, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        # Short: the bytes and two clocks; the writer compresses in chunks.
        self.writer.write(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns(),
                          _router_time_ns(sample))

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="revisor record", description=__doc__.split("\n\n")[0])
    add_connect_flag(p)
    add_config_flag(p)
    p.add_argument("--out", required=True, metavar="FILE.mcap", help="the MCAP file to write")
    p.add_argument("--seconds", type=float, default=None, help="stop after S seconds (default: Ctrl-C)")
    p.add_argument("--keys", default=f"{contract.PREFIX}/**", help="key expression to record (default all)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    stop = stop_on_signals()
    session = open_role_session("record", args)
    if session is None:
        return 1
    writer = RecordingWriter(args.out)
    recorder = Recorder(session, writer, args.keys)
    print(f"record: recording {args.keys} -> {args.out}" +
          ("" if args.seconds is None else f" for {args.seconds:g} s"), flush=True)
    t_end = None if args.seconds is None else time.monotonic() + args.seconds
    try:
        while not stop.wait(0.1):
            if t_end is not None and time.monotonic() >= t_end:
                break
    finally:
        recorder.close()
        session.close()
        writer.close()
    print(f"record: {writer.count} messages on {len(writer.keys)} keys -> {args.out}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
