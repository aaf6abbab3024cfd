"""Junk for every key the fleet listens on: random and structured malformed messages (pure, seeded).

:func:`families` gives one :class:`Family` per input key family (state, nominal, revised, the camera
arrays, the scene, the control keys, the worker status): each ``next()`` returns ``(key, payload)``. What
is sent on a *real* vehicle's or camera's key is always invalid (a required field broken, the framing
broken, or a stale stamp on top), so a process that accepts any of it has a hole; what goes to *invented*
ids and camera names may also be well-formed but hostile (a state with ``x_m = 1e6``, a valid frame of
camera ``camZ``), which must be detected or ignored, never crash or blank anyone.

The mutations (``MUTATIONS`` for JSON, ``ARRAY_MUTATIONS`` for arrays) are those of issue 10: random bytes,
truncated JSON, wrong types, NaN as a string and as a bare token, 1e308, 401-digit numbers, negative
sizes, megabyte payloads, deep nesting, non-UTF-8 bytes, array headers with wrong shapes / dtypes /
lengths, invented camera names, huge ``x_m`` on made-up ids; and on the batch keys (``revisor/fleet/{group}/
state|cmd/nominal|cmd/revised``, :mod:`revisor.batch`) broken envelopes (not JSON, ``items`` not an object,
too many items, deep nesting, a wrong schema) and well-framed batches whose items are the mutations above
(plus ids that are no key chunk). Big payloads are rare (``BIG_P``) so a run
at 1000 msg/s stays within what a 2-core box can carry besides the fleet.
"""

from __future__ import annotations

import json
import random
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from revisor import contract

__all__ = ["ARRAY_MUTATIONS", "MUTATIONS", "Family", "families"]

BIG_P = 0.003  # probability of a megabyte payload per message
_DEEP = 100_000  # nesting depth of the deep payloads
_MB = 1_200_000  # a "megabyte" payload: just above the 1 MiB cap of the JSON decoders
_401 = "9" * 401

Json = dict[str, Any]


def _stale_ns() -> int:
    return time.time_ns() - 10_000_000_000  # 10 s old: rejected as stale even if it were well-formed


def _template(kind: str, vid: str) -> Json:
    now = _stale_ns()
    env = {"id": vid, "stamp_ns": now, "seq": 1, "schema": 1}
    if kind == "state":
        return {**env, "x_m": 1.0, "y_m": 1.0, "yaw_rad": 0.0, "speed_mps": 0.5, "length_m": 0.45,
                "width_m": 0.18, "wheelbase_m": 0.27,
                "limits": {"accel_min_mps2": -3.0, "accel_max_mps2": 1.5, "steer_max_rad": 0.5}}
    if kind == "nominal":
        return {**env, "accel_mps2": 1.5, "steer_rad": 0.5}
    if kind == "revised":
        return {**env, "accel_mps2": 1.5, "steer_rad": 0.5, "status": "revised", "worker": "fuzz"}
    if kind == "mode":
        return {**env, "mode": "off"}
    if kind == "sim":
        return {**env, "command": "pause"}
    if kind == "status":
        return {**env, "mode": "full", "shard": "0/1", "vehicles": 3}
    raise ValueError(kind)


# The fields each kind cannot do without: a mutation aims at one of these, so the result is invalid.
_REQUIRED = {"state": ["x_m", "y_m", "yaw_rad", "speed_mps", "length_m", "width_m", "wheelbase_m"],
             "nominal": ["accel_mps2", "steer_rad"], "revised": ["accel_mps2", "steer_rad", "status"],
             "mode": ["mode"], "sim": ["command"], "status": ["mode"]}
_SIZES = {"state": ["length_m", "width_m", "wheelbase_m"]}


def _dump(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


def _with(msg: Json, field_: str, raw: str) -> bytes:
    """``msg`` as JSON with ``field_``'s value replaced by the literal JSON text ``raw``."""
    marker = "__FUZZ__"
    return _dump({**msg, field_: marker}).replace(f'"{marker}"'.encode(), raw.encode())


def _m_random(rng: random.Random, msg: Json, kind: str) -> bytes:
    return rng.randbytes(rng.randrange(0, 600))


def _m_truncated(rng: random.Random, msg: Json, kind: str) -> bytes:
    b = _dump(msg)
    return b[:rng.randrange(1, len(b) - 1)]


def _m_wrong_type(rng: random.Random, msg: Json, kind: str) -> bytes:
    f = rng.choice(_REQUIRED[kind])
    return _dump({**msg, f: rng.choice(["1.0", [1.0], {"v": 1}, None, True, "", [[[]]]])})


def _m_nan_string(rng: random.Random, msg: Json, kind: str) -> bytes:
    value = rng.choice(["NaN", "nan", "Infinity", "-inf", "1e999"])
    return _dump({**msg, rng.choice(_REQUIRED[kind]): value})


def _m_bare_nan(rng: random.Random, msg: Json, kind: str) -> bytes:
    return _with(msg, rng.choice(_REQUIRED[kind]), rng.choice(["NaN", "Infinity", "-Infinity"]))


def _m_1e308(rng: random.Random, msg: Json, kind: str) -> bytes:
    return _with(msg, rng.choice(_REQUIRED[kind]), rng.choice(["1e308", "-1e308", "1.7976931348623157e308"]))


def _m_401_digits(rng: random.Random, msg: Json, kind: str) -> bytes:
    f = rng.choice([*_REQUIRED[kind], "seq", "stamp_ns"])
    if f in ("seq", "stamp_ns"):
        return _with({**msg, "stamp_ns": "x"}, f, rng.choice([_401, "-" + _401]))  # stamp broken too
    if rng.random() < 0.25:  # a 401-digit fraction is a fine number (~1.0): parsed, then schema 2 rejects it
        return _with({**msg, "schema": 2}, f, "0." + _401)
    return _with(msg, f, rng.choice([_401, "-" + _401, _401 + ".5"]))


def _m_negative(rng: random.Random, msg: Json, kind: str) -> bytes:
    f = rng.choice(_SIZES.get(kind) or _REQUIRED[kind])
    return _with(msg, f, rng.choice(["-1", "-0.45", "-1e6", "0", "\"-1\""])) if kind == "state" else \
        _dump({**msg, "seq": -rng.randrange(1, 1 << 62), f: [-1]})


def _m_big(rng: random.Random, msg: Json, kind: str) -> bytes:
    if rng.random() < 0.5:
        return _dump({**msg, rng.choice(_REQUIRED[kind]): "x" * _MB})
    return b'{"pad": "' + b"y" * (_MB + rng.randrange(1000)) + b'"}'


def _m_deep(rng: random.Random, msg: Json, kind: str) -> bytes:
    f = rng.choice(_REQUIRED[kind])
    opener, closer = rng.choice([("[", "]"), ('{"a":', "}")])
    return _with(msg, f, opener * _DEEP + "1" + closer * _DEEP)


def _m_non_utf8(rng: random.Random, msg: Json, kind: str) -> bytes:
    f = rng.choice(_REQUIRED[kind])
    return _dump({**msg, f: "__FUZZ__"}).replace(b'"__FUZZ__"', rng.choice([b'"\xff\xfe"', b'"\xc3("',
                                                                           b'"\xed\xa0\x80"']))


def _m_not_object(rng: random.Random, msg: Json, kind: str) -> bytes:
    return rng.choice([b"[]", b"null", b"1", b'"state"', b"[" + _dump(msg) + b"]", b"", b" "])


def _m_schema(rng: random.Random, msg: Json, kind: str) -> bytes:
    return _dump({**msg, "schema": rng.choice([0, 2, 99, -1, "1"])})


MUTATIONS: dict[str, Callable[[random.Random, Json, str], bytes]] = {
    "random_bytes": _m_random, "truncated_json": _m_truncated, "wrong_type": _m_wrong_type,
    "nan_string": _m_nan_string, "bare_nan": _m_bare_nan, "1e308": _m_1e308, "401_digits": _m_401_digits,
    "negative_size": _m_negative, "deep_nesting": _m_deep, "non_utf8": _m_non_utf8,
    "not_an_object": _m_not_object, "bad_schema": _m_schema,
}


# ---------------------------------------------------------------- arrays
def _array(header: Json | bytes, body: bytes) -> bytes:
    head = header if isinstance(header, bytes) else _dump(header)
    return struct.pack("<4sH", b"RVA1", len(head) & 0xFFFF) + head + body


def _good_header(kind: str, camera: str) -> tuple[Json, int]:
    cols = {"boxes": 8, "supplementary": 5, "grid": 4, "scene": 12}[kind]
    h: Json = {"schema": 1, "dtype": "<f8" if kind != "grid" else "|u1", "shape": [3, cols],
               "stamp_ns": time.time_ns(), "seq": 1, "camera": camera}
    if kind in ("boxes", "scene"):
        h["labels"] = ["", "", ""]
    if kind in ("supplementary", "grid", "scene"):
        h["resolution_m"] = 0.02
    return h, (3 * cols * (8 if kind != "grid" else 1))


def _a_random(rng, kind, camera):
    return rng.randbytes(rng.randrange(0, 600))


def _a_bad_magic(rng, kind, camera):
    h, n = _good_header(kind, camera)
    return b"RVA2" + _array(h, bytes(n))[4:]


def _a_header_len(rng, kind, camera):
    h, n = _good_header(kind, camera)
    head = _dump(h)
    return struct.pack("<4sH", b"RVA1", rng.choice([len(head) + 7, 0xFFFF, 1])) + head + bytes(n)


def _a_deep_header(rng, kind, camera):
    depth = 30_000  # the uint16 header length allows up to 65535 bytes
    head = b'{"schema":1,"dtype":"<f8","shape":[0],"x":' + b"[" * depth + b"]" * depth + b"}"
    return _array(head, b"")


def _a_not_object(rng, kind, camera):
    return _array(rng.choice([b"[1,2]", b"null", b"\xff\xfe", b'{"schema":1', b"7"]), b"")


def _a_dtype(rng, kind, camera):
    h, n = _good_header(kind, camera)
    h["dtype"] = rng.choice(["O", "<M8[ns]", "V0", "|S8", ">f8", "<c16", "float", 5, ["<f8"], "<U9999999"])
    return _array(h, bytes(n))


def _a_shape(rng, kind, camera):
    h, n = _good_header(kind, camera)
    h["shape"] = rng.choice([[-3, 8], [3.5, 8], [10 ** 30], [1, 1, 1, 1, 1], "3x8", [_401], [3, 7], [], None,
                             [1 << 24, 1 << 24]])
    if h["shape"] == [_401]:
        return _array(_with(h, "shape", f"[{_401}]"), bytes(n))
    return _array(h, bytes(n))


def _a_length(rng, kind, camera):
    h, n = _good_header(kind, camera)
    return _array(h, bytes(max(0, n + rng.choice([-1, 1, -8, 8, 1000, -n]))))


def _a_labels(rng, kind, camera):
    h, n = _good_header(kind, camera)
    h["labels"] = rng.choice([["a"], "abc", [1, 2, 3], [None] * 3, {"0": "a"}, ["x" * 300] * 3])
    return _array(h, bytes(n))


def _a_nan_rows(rng, kind, camera):
    h, n = _good_header(kind, camera)
    if h["dtype"] != "<f8":
        h["resolution_m"] = rng.choice(["NaN", -1, 0, 1e308, [0.02]])
        return _array(h, bytes(n))
    rows = np.full(n // 8, rng.choice([np.nan, np.inf, -np.inf]))
    return _array(h, rows.tobytes())


def _a_stamps(rng, kind, camera):
    h, n = _good_header(kind, camera)
    if rng.random() < 0.5:  # seq broken too, now and then
        h["seq"] = rng.choice([-1, "1", 1.5, [1]])
    if rng.random() < 0.5:
        return _array(_with(h, "stamp_ns", rng.choice([_401, "-1", "1e308", '"now"', "NaN"])), bytes(n))
    h["stamp_ns"] = rng.choice([-1, "1", None, 1.5, [1], True])
    return _array(h, bytes(n))


def _a_big(rng, kind, camera):
    h, _ = _good_header(kind, camera)
    return _array(h, bytes(_MB + rng.randrange(1000)))


ARRAY_MUTATIONS: dict[str, Callable[[random.Random, str, str], bytes]] = {
    "random_bytes": _a_random, "bad_magic": _a_bad_magic, "header_length": _a_header_len,
    "deep_header": _a_deep_header, "header_not_object": _a_not_object, "wrong_dtype": _a_dtype,
    "wrong_shape": _a_shape, "wrong_length": _a_length, "bad_labels": _a_labels, "nan_rows": _a_nan_rows,
    "bad_stamps": _a_stamps,
}


# ---------------------------------------------------------------- the families
@dataclass
class Family:
    """Junk for one key family: ``next()`` -> (key, payload); ``counts`` per mutation."""

    name: str
    make: Callable[[random.Random], tuple[str, bytes, str]]
    rng: random.Random
    counts: dict[str, int] = field(default_factory=dict)
    sent: int = 0

    def next(self) -> tuple[str, bytes]:
        key, payload, mutation = self.make(self.rng)
        self.counts[mutation] = self.counts.get(mutation, 0) + 1
        self.sent += 1
        return key, payload


def _json_maker(kind: str, keys: list[tuple[str, str]], hostile: Callable[[random.Random], tuple[str, bytes]]
                | None = None, big_p: float = BIG_P):
    names = list(MUTATIONS)

    def make(rng: random.Random) -> tuple[str, bytes, str]:
        if hostile is not None and rng.random() < 0.1:
            key, payload = hostile(rng)
            return key, payload, "hostile_valid"
        key, vid = rng.choice(keys)
        msg = _template(kind, vid)
        if rng.random() < big_p:
            return key, _m_big(rng, msg, kind), "megabyte"
        name = rng.choice(names)
        return key, MUTATIONS[name](rng, msg, kind), name

    return make


def _array_maker(kind: str, keys: list[tuple[str, str]],
                 hostile: Callable[[random.Random], tuple[str, bytes]] | None = None, big_p: float = BIG_P):
    names = list(ARRAY_MUTATIONS)

    def make(rng: random.Random) -> tuple[str, bytes, str]:
        if hostile is not None and rng.random() < 0.1:
            key, payload = hostile(rng)
            return key, payload, "hostile_valid"
        key, camera = rng.choice(keys)
        if rng.random() < big_p:
            return key, _a_big(rng, kind, camera), "megabyte"
        name = rng.choice(names)
        return key, ARRAY_MUTATIONS[name](rng, kind, camera), name

    return make


def _batch_envelope(rng: random.Random, items: list[tuple[str, bytes]]) -> bytes:
    """A batch whose framing is broken (its items cannot be told apart: rejected as a whole)."""
    good = b"{" + b",".join(_dump(v) + b":" + p for v, p in items) + b"}"
    return rng.choice([
        b'{"schema":1,"items":' + good[:-1],  # cut short
        b'{"schema":1,"items":[' + b",".join(p for _, p in items) + b"]}",  # a list, not an object
        b'{"schema":2,"items":' + good + b"}",
        b'{"schema":1,"items":' + b"[" * _DEEP + b"]" * _DEEP + b"}",
        b'{"schema":1,"items":{' + b",".join(_dump(f"fz{i}") + b":{}" for i in range(5000)) + b"}}",
        b'{"items":' + good + b"}",  # no schema
        b"[" + good + b"]", b"\xff\xfe" + good, rng.randbytes(rng.randrange(0, 600)),
    ])


def _batch_maker(keys: list[tuple[str, str]], vids: list[str], big_p: float = BIG_P):
    """Junk on batch keys (``keys``: (key, kind)): broken envelopes, or valid envelopes of mutated items
    (every item invalid, each under a real or invented id, or under an id that is not a key chunk)."""
    names = list(MUTATIONS)
    bad_ids = ["a/b", "*", "**", "", "$x", "x" * 300, "@/x"]

    def make(rng: random.Random) -> tuple[str, bytes, str]:
        key, kind = rng.choice(keys)
        items = []
        for vid in rng.sample(vids, min(len(vids), rng.randrange(1, 5))):
            item = MUTATIONS[rng.choice(names)](rng, _template(kind, vid), kind)
            try:  # only JSON-shaped items keep the envelope well-formed (the others: see _batch_envelope)
                json.loads(item)
            except (ValueError, RecursionError):
                item = _dump({**_template(kind, vid), "schema": 2})
            items.append((rng.choice(bad_ids) if rng.random() < 0.1 else vid, item))
        if rng.random() < big_p:
            return key, b'{"schema":1,"items":{"fz0":"' + b"y" * _MB + b'"}}', "megabyte"
        if rng.random() < 0.3:
            return key, _batch_envelope(rng, items), "batch_envelope"
        body = b",".join(_dump(v) + b":" + p for v, p in items)
        return key, b'{"schema":1,"stamp_ns":%d,"seq":1,"items":{%s}}' % (_stale_ns(), body), "batch_items"

    return make


def _made_up_id(rng: random.Random) -> str:
    return f"fz{rng.randrange(1 << 20):x}"


def _hostile_state(rng: random.Random) -> tuple[str, bytes]:
    """A well-formed state of a made-up vehicle, far away or in the middle of the map (the issue's
    "huge x_m on a made-up id"): no process may crash or stop seeing the real vehicles."""
    vid = _made_up_id(rng)
    msg = {**_template("state", vid), "stamp_ns": time.time_ns(),
           "x_m": rng.choice([1e6, -1e6, 999_999.9, 3.0]), "y_m": rng.choice([1e6, 2.0, -1e6])}
    return contract.key_state(vid), _dump(msg)


def _hostile_frame(kind: str, cameras: list[str]):
    def make(rng: random.Random) -> tuple[str, bytes]:
        camera = f"camZ{rng.randrange(1 << 16)}"
        h, n = _good_header(kind, camera)
        key = {"boxes": contract.key_boxes, "supplementary": contract.key_supplementary,
               "grid": contract.key_grid}[kind](camera)
        return key, _array(h, bytes(n))
    return make


def families(vehicle_ids: list[str], cameras: list[str], seed: int = 0, big_p: float = BIG_P,
             groups: list[str] | None = None) -> list[Family]:
    """One :class:`Family` per input key family; real ids and cameras plus invented ones. ``groups``: the
    vehicle processes' names (their batch keys; default the launcher's ``g0`` and a lone process's
    ``grp-<first id>``), plus invented ones."""
    real = list(vehicle_ids) or ["v0"]
    invented = [f"fz{i}" for i in range(8)]
    vids = real + invented
    cams = list(cameras) or ["cam0"]
    fake_cams = ["camX", "cam/../x", "camera-9", "c" * 200]

    def vkeys(fn: Callable[[str], str]) -> list[tuple[str, str]]:
        return [(fn(v), v) for v in vids]

    group_names = list(groups) if groups else ["g0", f"grp-{real[0]}"]
    batch_kinds = (("state", contract.key_batch_states), ("nominal", contract.key_batch_nominals),
                   ("revised", contract.key_batch_revised))
    bkeys = [(key_of(g), kind) for g in [*group_names, "fzg0", "fzg1"] for kind, key_of in batch_kinds]

    def ckeys(fn: Callable[[str], str]) -> list[tuple[str, str]]:
        return [(fn(c), c) for c in cams + fake_cams if "/" not in c] + [(fn("camX") + "/extra", "camX")]

    specs: list[tuple[str, Callable[[random.Random], tuple[str, bytes, str]]]] = [
        ("state", _json_maker("state", vkeys(contract.key_state), _hostile_state, big_p)),
        ("nominal", _json_maker("nominal", vkeys(contract.key_nominal), None, big_p)),
        ("revised", _json_maker("revised", vkeys(contract.key_revised), None, big_p)),
        ("control/worker/mode", _json_maker("mode", [(contract.key_worker_mode(), "")], None, big_p)),
        ("control/sim", _json_maker("sim", [(contract.key_sim_control(), "")], None, big_p)),
        ("status/worker/mode", _json_maker("status", [(contract.key_worker_status(), "")], None, big_p)),
        ("perception/boxes", _array_maker("boxes", ckeys(contract.key_boxes), _hostile_frame("boxes", cams),
                                          big_p)),
        ("perception/supplementary", _array_maker("supplementary", ckeys(contract.key_supplementary),
                                                  _hostile_frame("supplementary", cams), big_p)),
        ("perception/grid", _array_maker("grid", ckeys(contract.key_grid), _hostile_frame("grid", cams),
                                         big_p)),
        ("scene/obstacles", _array_maker("scene", [(contract.key_scene(), "")], None, big_p)),
        ("fleet batches", _batch_maker(bkeys, vids, big_p)),
    ]
    out = [Family(name, make, random.Random()) for name, make in specs]
    for i, fam in enumerate(out):
        fam.rng.seed(seed * 1000 + i)
    return out
