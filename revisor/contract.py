"""The integration contract: key expressions, message types, codecs, schema version.

Every Revisor process (and any outside planner) speaks only what is defined here. Key expressions in flow
order, all under the prefix ``revisor/``:

=========================================  =========  =====================================================
key expression                             codec      what
=========================================  =========  =====================================================
``revisor/map``                            JSON       the road map (queryable on the hub, for late joiners)
``revisor/vehicle/{id}/state``             JSON       true pose + actuator state, published by the vehicle
``revisor/perception/{camera}/boxes``      array      detector boxes (N, 8) f8 ``BOX_COLUMNS`` (poses, sizes
                                                      only: vx = vy = 0, labels ""), meta "pos_sigma_m"
``revisor/perception/{camera}/grid``       array      occupancy grid (H, W) uint8, meta: resolution, origin
``revisor/perception/{camera}/supplementary``  array  supplementary boxes (K, 5) float64 (paper III-A)
``revisor/scene/obstacles``                array      fused, tracked obstacles (M, 12) ``SCENE_COLUMNS``,
                                                      meta "labels" (track ids "t17")
``revisor/vehicle/{id}/cmd/nominal``       JSON       the planner's command (built-in or external)
``revisor/vehicle/{id}/cmd/revised``       JSON       the revised command + telemetry (status, barriers...)
``revisor/control/worker/mode``            JSON       ``{"mode": "off"|"obstacles"|"full"}`` (run-time switch)
``revisor/status/worker/mode``             JSON       each worker's current mode ``{"mode", "shard", ...}``
``revisor/control/sim``                    JSON       ``{"command": "pause"|"resume"}`` or ``{"command":
                                                      "disturb", "vehicle": id, "kind": "brake"|"cut_in"}``
``revisor/status/worker/heartbeat/{name}``  JSON      a pool worker's heartbeat, every 40 ms
``revisor/alive/{role}/{name}``            —          liveliness tokens of every process
``revisor/fleet/{group}/state``            batch      the states of one cycle of a vehicle process (group)
``revisor/fleet/{group}/cmd/nominal``      batch      its built-in planners' nominals of one cycle
``revisor/fleet/{group}/cmd/revised``      batch      a worker's revised commands of one cycle for the group
=========================================  =========  =====================================================

Batches ("batch" codec, :mod:`revisor.batch`): a process hosting many vehicles (``revisor vehicles``,
group = its ``--name``) publishes its vehicles' states (and nominals) of one cycle as ONE message, a JSON
object ``{"schema": 1, "stamp_ns", "seq", "items": {vehicle id: <the per-vehicle message>}}`` whose items
are byte for byte what the per-vehicle key would carry; each item is decoded and validated (or rejected,
logged, alone) exactly as a per-vehicle message. One zenoh put and one subscriber callback per process and
cycle instead of one per vehicle (at 200 vehicles x 20-50 Hz the per-message Python cost dominated).
The per-vehicle keys stay the contract for everyone else, unchanged: a single vehicle or an outside planner
publishes ``vehicle/{id}/...`` and gets ``vehicle/{id}/cmd/revised``. Reply rule of the worker: a vehicle
whose newest nominal came in group G's batch is answered in G's batch (``fleet/G/cmd/revised``, one message
per worker and cycle); a vehicle whose nominal came on its own key is answered on its own key. A vehicle
process publishes per-vehicle keys for its vehicles driven by an outside planner (the planner reads its
vehicle's state there) and listens on both revised keys of its vehicles. Observers (dashboard, recorder,
perception) read both forms.

JSON messages carry the field names of the revision core's request/response plus ``id`` (vehicle id),
``stamp_ns`` (UNIX time in ns from ``time.time_ns()``, the clock all processes share), ``seq`` (per
publisher, increasing) and ``schema`` (= ``SCHEMA_VERSION``).

Array messages ("array" codec) are compact binary, little-endian::

    bytes 0..3   magic b"RVA1"
    bytes 4..5   uint16 n = length of the header
    bytes 6..6+n UTF-8 JSON header: {"schema", "dtype" (numpy str, e.g. "<f8"), "shape", "stamp_ns", "seq",
                 ...metadata such as "camera", "resolution_m", "origin_xy_m"}
    rest         the array's bytes in C order

A planner in another language needs only a JSON library and, for arrays, the 6-byte prefix above.

Metadata of the perception arrays: every camera message has ``camera``, ``stamp_ns`` (when the frame was
taken), ``seq`` (per camera frame; boxes, supplementary and grid of one frame share it), ``published_ns``;
boxes add ``labels``; supplementary and grid add ``resolution_m``; the grid adds ``origin_xy_m`` (world
corner of cell (0, 0); rows grow along +y). The scene adds ``camera_stamps`` {camera: stamp_ns} of the
frames it fused, ``dropped`` (stale cameras), ``fused_ns`` and ``resolution_m``; its ``stamp_ns`` is the
oldest camera frame used. The revised command adds to the core's response ``mode``, ``solve_us``,
``perception_stamp_ns`` (the scene's stamp), ``scene_seq``, ``nominal_seq``, ``nominal_stamp_ns``,
``nominal`` {accel_mps2, steer_rad} and ``worker`` (the shard).
"""

from __future__ import annotations

import json
import math
import struct
import time
from typing import Any

import msgspec
import numpy as np

from revisor import messages
from revisor.errors import InputError

SCHEMA_VERSION = 1
PREFIX = "revisor"

# Columns of a box row on ``.../boxes``: BOX_COLUMNS (a camera measures poses and sizes, not velocities:
# vx = vy = 0). ``scene/obstacles`` rows: SCENE_COLUMNS = BOX_COLUMNS + MOTION_COLUMNS, with the hub
# tracker's velocity, acceleration and their 1-sigma. ``kind`` is KIND_DETECTED (a detector box) or
# KIND_SUPPLEMENTARY (from the occupancy grid, paper III-A). The header's "labels" list gives, row by
# row, the track id ("t17"); the worker recognises each ego in its own scene by its footprint.
# (Defined in revisor.geometry, the one box type; re-exported here as part of the wire contract.)
# Revision modes, as sent on ``revisor/control/worker/mode`` and reported in every revised command:
# "off" (the unrevised baseline), "obstacles" (obstacle rows only), "full" (obstacles + road), in that
# order (weakest first: the order of every table and menu).
MODES = ("off", "obstacles", "full")

_MAGIC = b"RVA1"
_HDR = struct.Struct("<4sH")


# ---------------------------------------------------------------- key expressions
def key_map() -> str:
    return f"{PREFIX}/map"


def key_state(vehicle_id: str) -> str:
    return f"{PREFIX}/vehicle/{vehicle_id}/state"


def key_nominal(vehicle_id: str) -> str:
    return f"{PREFIX}/vehicle/{vehicle_id}/cmd/nominal"


def key_revised(vehicle_id: str) -> str:
    return f"{PREFIX}/vehicle/{vehicle_id}/cmd/revised"


def key_boxes(camera: str) -> str:
    return f"{PREFIX}/perception/{camera}/boxes"


def key_grid(camera: str) -> str:
    return f"{PREFIX}/perception/{camera}/grid"


def key_supplementary(camera: str) -> str:
    return f"{PREFIX}/perception/{camera}/supplementary"


def key_scene() -> str:
    return f"{PREFIX}/scene/obstacles"


def key_worker_mode() -> str:
    return f"{PREFIX}/control/worker/mode"


def key_worker_status() -> str:
    """Where every worker (shard) publishes its current mode, on change and once a second."""
    return f"{PREFIX}/status/worker/mode"


def key_worker_heartbeat(name: str) -> str:
    """Where a worker of the pool beats every 40 ms (``revision_worker.pool``: a frozen one stops)."""
    return f"{PREFIX}/status/worker/heartbeat/{name}"


def key_sim_control() -> str:
    return f"{PREFIX}/control/sim"


def key_alive(role: str, name: str) -> str:
    return f"{PREFIX}/alive/{role}/{name}"


def key_batch_states(group: str) -> str:
    """One message per cycle with the states of every vehicle of process ``group`` (:mod:`revisor.batch`)."""
    return f"{PREFIX}/fleet/{group}/state"


def key_batch_nominals(group: str) -> str:
    return f"{PREFIX}/fleet/{group}/cmd/nominal"


def key_batch_revised(group: str) -> str:
    """A worker's revised commands of one cycle for the vehicles of ``group`` whose nominals came batched."""
    return f"{PREFIX}/fleet/{group}/cmd/revised"


# Wildcards for subscribers.
ALL_STATES = f"{PREFIX}/vehicle/*/state"
ALL_NOMINAL = f"{PREFIX}/vehicle/*/cmd/nominal"
ALL_REVISED = f"{PREFIX}/vehicle/*/cmd/revised"
ALL_BOXES = f"{PREFIX}/perception/*/boxes"
ALL_GRIDS = f"{PREFIX}/perception/*/grid"
ALL_SUPPLEMENTARY = f"{PREFIX}/perception/*/supplementary"
ALL_ALIVE = f"{PREFIX}/alive/**"
# One token per simulated vehicle, declared by the process that runs it: who exists (an invented id has none).
ALL_VEHICLES_ALIVE = f"{PREFIX}/alive/vehicle/*"
ALL_WORKERS_ALIVE = f"{PREFIX}/alive/worker/*"
ALL_WORKER_HEARTBEATS = f"{PREFIX}/status/worker/heartbeat/*"
ALL_BATCH_STATES = f"{PREFIX}/fleet/*/state"
ALL_BATCH_NOMINAL = f"{PREFIX}/fleet/*/cmd/nominal"
ALL_BATCH_REVISED = f"{PREFIX}/fleet/*/cmd/revised"


def is_key_chunk(name: str) -> bool:
    """Whether ``name`` can be one chunk of a key expression (a vehicle id, a group, a worker name)."""
    return (0 < len(name) <= 256 and name.isprintable() and not any(c in name for c in "/*$#?")
            and not name.startswith("@"))


def group_of(key: str) -> str:
    """``revisor/fleet/{group}/...`` -> ``group``; ``ValueError`` for any other key."""
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != PREFIX or parts[1] != "fleet":
        raise ValueError(f"not a batch key: {key!r}")
    return parts[2]


def vehicle_id_of(key: str) -> str:
    """``revisor/vehicle/{id}/...`` -> ``id``; ``ValueError`` for any other key."""
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != PREFIX or parts[1] != "vehicle":
        raise ValueError(f"not a vehicle key: {key!r}")
    return parts[2]


def camera_of(key: str) -> str:
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != PREFIX or parts[1] != "perception":
        raise ValueError(f"not a perception key: {key!r}")
    return parts[2]


# ---------------------------------------------------------------- JSON messages
MAX_JSON_BYTES = 1 << 20
# An array message's cap: a sandbox camera grid is ~105 kB, a full-size one ~1 MB, a 200-vehicle scene 20 kB.
MAX_ARRAY_BYTES = 8 << 20
# The dtypes an array message may carry (what the cameras and the hub send, and plain numeric kin); numpy
# would also build object, datetime or zero-size void arrays from a header, which no consumer expects.
ARRAY_DTYPES = frozenset({"<f8", "<f4", "|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "|b1"})


def stamp(msg: dict[str, Any], seq: int, vehicle_id: str | None = None) -> dict[str, Any]:
    """Add the envelope fields (``schema``, ``stamp_ns``, ``seq``, ``id``) to a message in place."""
    msg["schema"] = SCHEMA_VERSION
    msg["stamp_ns"] = time.time_ns()
    msg["seq"] = int(seq)
    if vehicle_id is not None:
        msg["id"] = vehicle_id
    return msg


_FAST_JSON = msgspec.json.Encoder()


def encode_json(msg: dict[str, Any]) -> bytes:
    """Compact JSON of a message; ``ValueError`` for NaN or infinity (not JSON, and a NaN must never leave
    a process silently).

    msgspec's encoder (about 10x the standard library's speed on a revised command: every vehicle's
    state and command goes through here 20-50 times a second) writes NaN and infinity as ``null``, so when
    its output has a ``null`` (a None field, or a NaN) the message's numbers are checked, and one that is
    not finite sends it through ``json.dumps(allow_nan=False)``, which raises; so does anything msgspec
    cannot encode.
    """
    try:
        out = _FAST_JSON.encode(msg)
    except (TypeError, OverflowError, msgspec.EncodeError):
        out = None
    if out is None or (b"null" in out and not _all_finite(msg)):
        return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
    return out


_LEAVES = frozenset({str, int, bool, type(None)})  # JSON values that hold no float


def _all_finite(obj: Any) -> bool:
    """No NaN or infinity anywhere in a JSON-shaped object (floats in dicts, lists, tuples)."""
    stack = [obj]
    while stack:
        o = stack.pop()
        t = type(o)
        if t is float:
            if o - o != 0.0:  # NaN and +-inf (inf - inf is NaN); cheaper than a math.isfinite call
                return False
        elif t is dict:
            # A message's own fields first, without the stack: a state or command is a flat dict of ~30
            # numbers, strings and None (every None sends the encoder's output here; docs/performance.md).
            for v in o.values():
                tv = type(v)
                if tv is float:
                    if v - v != 0.0:
                        return False
                elif tv not in _LEAVES:
                    stack.append(v)
        elif t in _LEAVES:
            continue
        elif t is list or t is tuple:
            stack.extend(o)
        elif isinstance(o, float) and not math.isfinite(o):  # float subclasses (numpy scalars)
            return False
        elif isinstance(o, dict):
            stack.extend(o.values())
        elif isinstance(o, list | tuple):
            stack.extend(o)
    return True


def decode_json(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    """Parse a JSON message; ``InputError`` for anything that is not a JSON object.

    Untyped (for the map and free-form messages); the typed messages of :mod:`revisor.messages` are
    decoded with :func:`revisor.messages.decode` instead. Oversized or deeply nested payloads are
    rejected, never a crash.
    """
    if len(payload) > MAX_JSON_BYTES:
        raise InputError(f"JSON message of {len(payload)} bytes > {MAX_JSON_BYTES}")
    try:
        msg = json.loads(bytes(payload))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise InputError(f"malformed JSON: {type(exc).__name__}: {exc}") from None
    if not isinstance(msg, dict):
        raise InputError(f"expected a JSON object, got {type(msg).__name__}")
    return msg


def parse_polygons(raw: Any, what: str = "polygons") -> tuple[np.ndarray, ...]:
    """A list of polygons (``extras`` of a state: a load, an open door; debris) as (K, 2) float arrays.

    ``None`` is no polygon; ``InputError`` naming ``what[i]`` for anything else malformed.
    """
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise InputError(f"{what} must be a list of polygons")
    out = []
    for i, poly in enumerate(raw):
        try:
            arr = np.asarray(poly, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{what}[{i}] is not a list of [x, y] points") from None
        if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) < 3 or not np.isfinite(arr).all():
            raise InputError(f"{what}[{i}] must be >= 3 finite [x, y] points, got shape {arr.shape}")
        out.append(arr)
    return tuple(out)


# ---------------------------------------------------------------- binary arrays
def encode_array(array: np.ndarray, **meta: Any) -> bytes:
    """Pack an array and its metadata (``stamp_ns``, ``seq``, ``camera``, ``resolution_m``, ...)."""
    arr = np.ascontiguousarray(array)
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    header = {"schema": SCHEMA_VERSION, "dtype": arr.dtype.str, "shape": list(arr.shape), **meta}
    head = json.dumps(header, separators=(",", ":"), allow_nan=False).encode()
    return _HDR.pack(_MAGIC, len(head)) + head + arr.tobytes()


def decode_array(payload: bytes | bytearray | memoryview) -> tuple[np.ndarray, dict[str, Any]]:
    """Inverse of :func:`encode_array`; ``InputError`` on a malformed payload. The array is read-only.

    Hostile input is cut off early: the size first (:data:`MAX_ARRAY_BYTES`), then the header through the
    typed :class:`revisor.messages.ArrayHeader` (bounded shape, labels matching the rows, finite numbers,
    recursion-safe), then the dtype against :data:`ARRAY_DTYPES` (no object, datetime or void arrays).
    """
    if len(payload) > MAX_ARRAY_BYTES:
        raise InputError(f"array message of {len(payload)} bytes > {MAX_ARRAY_BYTES}")
    buf = bytes(payload)
    if len(buf) < _HDR.size:
        raise InputError("array message shorter than its prefix")
    magic, n = _HDR.unpack_from(buf)
    if magic != _MAGIC:
        raise InputError(f"bad array magic {magic!r}")
    head = buf[_HDR.size:_HDR.size + n]
    if len(head) != n:
        raise InputError(f"array header cut short: {len(head)} of {n} bytes")
    typed = messages.decode(head, messages.ArrayHeader)  # InputError naming the field
    try:
        header = msgspec.json.decode(head)
    except (msgspec.MsgspecError, RecursionError) as exc:  # (the typed decode already passed)
        raise InputError(f"bad array header: {exc}") from None
    if not isinstance(header, dict):
        raise InputError("array header must be a JSON object")
    if typed.dtype not in ARRAY_DTYPES:
        raise InputError(f"array dtype {typed.dtype!r} not one of {sorted(ARRAY_DTYPES)}")
    dtype = np.dtype(typed.dtype)
    shape = tuple(typed.shape)
    body = buf[_HDR.size + n:]
    expected = dtype.itemsize * math.prod(shape)
    if len(body) != expected:
        raise InputError(f"array body has {len(body)} bytes, shape {shape} of {dtype} needs {expected}")
    return np.frombuffer(body, dtype=dtype).reshape(shape), header
