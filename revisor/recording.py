"""Recordings of a fleet run as MCAP files (the container Foxglove and ROS 2 use), written and read here.

One MCAP *channel* per key expression (``topic`` = the key, e.g. ``revisor/vehicle/v0/state``), message
encoding ``json`` for the JSON messages and ``revisor-array`` for the ``RVA1`` arrays of
:mod:`revisor.contract` (perception, scene), no schema (the contract is the schema: README, "Integration
contract"). Each message keeps the exact payload bytes, ``log_time`` = when the recorder received it
(UNIX ns) and ``publish_time`` = the router's timestamp of the sample when it had one (else the same).

Why MCAP and the ``mcap`` package rather than our own framing: it is indexed (seek by time, by topic),
chunked and compressed (LZ4), and opens in Foxglove Studio and the ``mcap`` CLI as it is; the package is
small, pure Python and maintained by Foxglove.

Pure (files only): :mod:`hub.record` records from and plays into Zenoh, :mod:`revision_worker.replay`
feeds a worker's cycle from a file.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

__all__ = ["ENCODING_ARRAY", "ENCODING_JSON", "PROFILE", "Recorded", "RecordingWriter", "message_encoding",
           "read_recording", "unbatched"]

PROFILE = "revisor"
ENCODING_JSON = "json"
ENCODING_ARRAY = "revisor-array"


def message_encoding(key: str) -> str:
    """``revisor-array`` for the perception and scene keys, ``json`` for the others."""
    parts = str(key).split("/")
    return ENCODING_ARRAY if len(parts) > 1 and parts[1] in ("perception", "scene") else ENCODING_JSON


@dataclass(frozen=True)
class Recorded:
    """One recorded message."""

    key: str
    payload: bytes
    log_time_ns: int  # when the recorder received it (UNIX ns)
    publish_time_ns: int  # the router's timestamp of the sample, or log_time_ns
    encoding: str = ENCODING_JSON


class RecordingWriter:
    """An MCAP file being written; :meth:`write` is thread-safe (zenoh callbacks call it)."""

    def __init__(self, output: str | Path | IO[bytes]) -> None:
        self._own = not hasattr(output, "write")
        self._stream: Any = open(output, "wb") if self._own else output  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._stream, compression=CompressionType.LZ4)
        self._writer.start(profile=PROFILE, library="revisor")
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._lock = threading.Lock()
        self.count = 0
        self.closed = False

    def write(self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        with self._lock:
            if self.closed:
                return
            channel = self._channels.get(key)
            if channel is None:
                channel = self._channels[key] = self._writer.register_channel(key, message_encoding(key), 0)
            seq = self._seq[channel] = self._seq.get(channel, 0) + 1
            self._writer.add_message(channel, int(log_time_ns), bytes(payload),
                                     int(log_time_ns if publish_time_ns is None else publish_time_ns), seq)
            self.count += 1

    @property
    def keys(self) -> list[str]:
        return list(self._channels)

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._writer.finish()
            if self._own:
                self._stream.close()


def read_recording(path: str | Path, keys: Iterable[str] | None = None) -> Iterator[Recorded]:
    """The messages of an MCAP file in ``log_time`` order (only ``keys`` if given)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(topics=list(keys) if keys else None,
                                                              log_time_order=True):
            yield Recorded(channel.topic, bytes(message.data), int(message.log_time),
                           int(message.publish_time), channel.message_encoding)


def unbatched(records: Iterable[Recorded]) -> Iterator[Recorded]:
    """``records`` with every batch (``revisor/fleet/{group}/...``, :mod:`revisor.batch`) replaced by the
    per-vehicle messages it carried, at the batch's times; a malformed batch is left out (a replay sees
    what a live consumer would accept)."""
    from revisor import batch

    for rec in records:
        if batch.kind_of(rec.key) is None:
            yield rec
            continue
        try:
            items = batch.per_vehicle(rec.key, rec.payload)
        except ValueError:
            continue
        for key, payload in items:
            yield Recorded(key, payload, rec.log_time_ns, rec.publish_time_ns, rec.encoding)
