"""Batched messages: the per-vehicle messages of one cycle of a process as ONE zenoh message.

Keys (``revisor.contract``): ``revisor/fleet/{group}/state``, ``.../cmd/nominal`` (a vehicle process,
group = its name) and ``.../cmd/revised`` (a worker, for that group's vehicles). The payload is a JSON
object::

    {"schema": 1, "stamp_ns": <when the batch was sent>, "seq": <per publisher>,
     "items": {"<vehicle id>": <the per-vehicle message, byte for byte>, ...}}

Why this shape (measured, see docs/performance.md): the items stay the documented per-vehicle JSON
messages, so every consumer decodes and validates an item with the decoder of the per-vehicle key and
rejects a bad item *alone*, with its reason, while its siblings are served; a consumer that knows only the
per-vehicle keys (a recorder, a test) turns a batch back into per-vehicle samples with
:func:`per_vehicle`. The envelope is parsed with ``msgspec.Raw`` items (the bytes of each item are found,
not decoded): ~1 us per item, against ~50 us of Python zenoh ``put`` and ~10-20 us of subscriber callback
per message that the batch saves. Binary arrays would be cheaper still to decode but would fork the
contract in two (a JSON message and a row layout to keep in step) for a few us per item.

A malformed envelope (not JSON, not an object, ``items`` not an object, too many items, too large) is
rejected as a whole with :class:`revisor.errors.InputError` (its items cannot be told apart); an item
under an id that is not a key chunk is rejected alone (:func:`split` lists it with its reason).

Pure: no zenoh; the publishers and subscribers are the roles' own.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Annotated, Any, TypeVar

import msgspec

from revisor import contract
from revisor.errors import InputError
from revisor.messages import Count, Stamp
from revisor.messages import decode as decode_message

__all__ = ["KINDS", "MAX_BATCH_BYTES", "MAX_ITEMS", "Batch", "decode_items", "encode", "kind_of",
           "per_vehicle", "split"]

# One batch message is at most this long: a cycle of more is sent as several batches (a state is
# ~0.6 kB, a revised command ~0.5 kB: 400+ vehicles per message). Far below every receiver's cap
# (revisor.transport.RX_MAX_MESSAGE_BYTES, 1.06 MiB), which the decoder enforces too.
MAX_BATCH_BYTES = 256 << 10
MAX_RX_BATCH_BYTES = 1 << 20
MAX_ITEMS = 4096  # per message (the worker keeps at most 8192 vehicles in all)

# kind -> (per-vehicle key of an id, batch key of a group)
KINDS = {
    "state": (contract.key_state, contract.key_batch_states),
    "nominal": (contract.key_nominal, contract.key_batch_nominals),
    "revised": (contract.key_revised, contract.key_batch_revised),
}
_SUFFIX = {"state": ("state",), "nominal": ("cmd", "nominal"), "revised": ("cmd", "revised")}


class Batch(msgspec.Struct, kw_only=True):
    """The envelope of a batch; ``items`` maps a vehicle id to the raw bytes of its message."""

    schema: int
    stamp_ns: Stamp | None = None
    seq: Count | None = None
    items: Annotated[dict[str, msgspec.Raw], msgspec.Meta(max_length=MAX_ITEMS)]

    def __post_init__(self) -> None:
        if self.schema != contract.SCHEMA_VERSION:
            raise ValueError(f"unsupported schema {self.schema}, expected {contract.SCHEMA_VERSION}")


_DECODER = msgspec.json.Decoder(Batch)
_ENCODER = msgspec.json.Encoder()
_EMPTY_LEN = len(b'{"schema":1,"stamp_ns":0000000000000000000,"seq":00000000000000000000,"items":{}}')


def encode(items: Mapping[str, bytes], seq: int) -> list[bytes]:
    """The batch message(s) for ``items`` (vehicle id -> its encoded per-vehicle message): one message, or
    several if they would exceed :data:`MAX_BATCH_BYTES` (each a valid batch on its own). ``seq`` is the
    publisher's counter; every message of the call carries it."""
    out: list[bytes] = []
    chunk: dict[str, msgspec.Raw] = {}
    size = _EMPTY_LEN
    for vid, payload in items.items():
        n = len(payload) + len(vid) + 4
        if chunk and (size + n > MAX_BATCH_BYTES or len(chunk) >= MAX_ITEMS):
            out.append(_encode_one(chunk, seq))
            chunk, size = {}, _EMPTY_LEN
        chunk[vid] = msgspec.Raw(payload)
        size += n
    if chunk:
        out.append(_encode_one(chunk, seq))
    return out


def _encode_one(chunk: dict[str, msgspec.Raw], seq: int) -> bytes:
    return _ENCODER.encode({"schema": contract.SCHEMA_VERSION, "stamp_ns": time.time_ns(), "seq": int(seq),
                            "items": chunk})


def split(payload: bytes | bytearray | memoryview) -> tuple[list[tuple[str, bytes]], list[tuple[str, str]]]:
    """A batch's items as ``[(vehicle id, message bytes)]`` (in the order sent) and the items rejected
    alone as ``[(id, reason)]``; :class:`InputError` (with the reason) for a malformed envelope.

    The items are not decoded here: each goes through its per-vehicle key's decoder at the consumer."""
    if len(payload) > MAX_RX_BATCH_BYTES:
        raise InputError(f"batch of {len(payload)} bytes > {MAX_RX_BATCH_BYTES}")
    try:
        batch = _DECODER.decode(payload)
    except msgspec.MsgspecError as exc:
        raise InputError(f"malformed batch: {exc}") from None
    except RecursionError:
        raise InputError("malformed batch: nested too deeply") from None
    good: list[tuple[str, bytes]] = []
    bad: list[tuple[str, str]] = []
    for vid, raw in batch.items.items():
        if contract.is_key_chunk(vid):
            good.append((vid, bytes(raw)))
        else:
            bad.append((vid[:64], "not a vehicle id (empty, too long, or a key-expression character)"))
    return good, bad


M = TypeVar("M", bound=msgspec.Struct)
_TYPED: dict[type, msgspec.json.Decoder] = {}


def decode_items(payload: bytes | bytearray | memoryview, kind: type[M]
                 ) -> tuple[list[tuple[str, M | InputError]], list[tuple[str, str]]]:
    """A batch's items decoded as ``kind`` messages: ``[(vehicle id, message, or the InputError its
    decode raised)]`` in the order sent, and the items under ids that are not vehicle ids as ``[(id,
    reason)]`` (as :func:`split`); :class:`InputError` for a malformed envelope.

    The same result as :func:`split` then :func:`revisor.messages.decode` of each item, in one typed
    decode of the whole batch when every item is good (the common case: one call instead of one per
    item); if any item is not (the typed decode fails), item by item, so a bad item is rejected alone
    with its own reason. (Every item fits the per-message size bound: the batch as a whole does.)"""
    if len(payload) > MAX_RX_BATCH_BYTES:
        raise InputError(f"batch of {len(payload)} bytes > {MAX_RX_BATCH_BYTES}")
    dec = _TYPED.get(kind)
    if dec is None:
        typed: Any = msgspec.defstruct(f"{kind.__name__}Batch", [
            ("schema", int), ("stamp_ns", Stamp | None, None), ("seq", Count | None, None),
            ("items", Annotated[dict[str, kind], msgspec.Meta(max_length=MAX_ITEMS)])], kw_only=True)
        dec = _TYPED[kind] = msgspec.json.Decoder(typed)
    try:
        whole = dec.decode(payload)
    except (msgspec.MsgspecError, RecursionError):
        whole = None
    if whole is not None and whole.schema == contract.SCHEMA_VERSION:
        good: list[tuple[str, M | InputError]] = []
        bad: list[tuple[str, str]] = []
        for vid, msg in whole.items.items():
            if contract.is_key_chunk(vid):
                good.append((vid, msg))
            else:
                bad.append((vid[:64], "not a vehicle id (empty, too long, or a key-expression character)"))
        return good, bad
    items, bad = split(payload)
    good = []
    for vid, item in items:
        try:
            good.append((vid, decode_message(item, kind)))
        except InputError as exc:
            good.append((vid, exc))
    return good, bad


def kind_of(key: str) -> tuple[str, str] | None:
    """``(kind, group)`` of a batch key (``revisor/fleet/g0/state`` -> ``("state", "g0")``), else None."""
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != contract.PREFIX or parts[1] != "fleet":
        return None
    tail = tuple(parts[3:])
    for kind, suffix in _SUFFIX.items():
        if tail == suffix:
            return kind, parts[2]
    return None


def per_vehicle(key: str, payload: bytes | bytearray | memoryview) -> list[tuple[str, bytes]]:
    """A batch sample as the per-vehicle samples it stands for: ``[(per-vehicle key, message bytes)]``;
    ``[]`` for a key that is not a batch key; :class:`InputError` for a malformed batch. Items under an
    id that is not a key chunk are left out (a consumer that must say so uses :func:`split`)."""
    what = kind_of(key)
    if what is None:
        return []
    key_of = KINDS[what[0]][0]
    good, _ = split(payload)
    return [(key_of(vid), item) for vid, item in good]
