"""Every wire message as a typed struct, decoded strictly once at the edge of a process.

The JSON messages of :mod:`revisor.contract` (schema version 1, field names as documented in the README's
integration contract) as ``msgspec.Struct`` types:

=====================  ===================================================  =================================
struct                 key                                                  sent by
=====================  ===================================================  =================================
:class:`State`         ``revisor/vehicle/{id}/state``                       vehicle
:class:`Nominal`       ``revisor/vehicle/{id}/cmd/nominal``                 planner (built-in or outside)
:class:`Revised`       ``revisor/vehicle/{id}/cmd/revised``                 worker
:class:`ModeCommand`   ``revisor/control/worker/mode``                      operator, dashboard
:class:`SimControl`    ``revisor/control/sim``                              operator, dashboard
:class:`WorkerStatus`  ``revisor/status/worker/mode``                       worker
:class:`ArrayHeader`   header of every array message (boxes, grid, scene)   cameras, hub
=====================  ===================================================  =================================

Decoding (:func:`decode`) is strict where it matters and lenient where outside planners need room:

* every number is bounded (:data:`Finite`: |x| <= 1e6), so NaN, Infinity (not JSON anyway), 1e308 and
  401-digit numbers are rejected, each with the path of the failing field (``at $.accel_mps2``);
* sizes are positive, actuator limits ordered (``accel_min_mps2 < 0 < accel_max_mps2``), steering angles
  inside (-pi/2, pi/2), polygons at least three points;
* unknown fields are *ignored* (an outside planner may add its own), missing required ones rejected;
* a payload longer than :data:`MAX_PAYLOAD_BYTES` is rejected before it is parsed, and deep nesting
  cannot recurse (msgspec is not recursive on unknown input).

Every failure raises :class:`revisor.errors.InputError` (a ``ValueError``), the one validation error
type of Revisor. :func:`encode` is the matching encoder (it refuses NaN: it never leaves a process).
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal, TypeVar

import msgspec

from revisor.errors import InputError

__all__ = ["MAX_PAYLOAD_BYTES", "ArrayHeader", "Finite", "InputError", "LimitsMsg", "ModeCommand",
           "Nominal", "NominalEcho", "Revised", "SimControl", "State", "WorkerStatus", "as_message",
           "decode", "encode"]

MAX_PAYLOAD_BYTES = 1 << 20  # 1 MiB: far above any real message (a state with extras is < 2 KiB)

Finite = Annotated[float, msgspec.Meta(ge=-1e6, le=1e6)]  # NaN/inf/huge rejected (and named)
Positive = Annotated[float, msgspec.Meta(gt=0.0, le=1e4)]
Angle = Annotated[float, msgspec.Meta(gt=-0.5 * math.pi, lt=0.5 * math.pi)]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0, le=1e9)]
Stamp = Annotated[int, msgspec.Meta(ge=0, le=(1 << 63) - 1)]
Count = Annotated[int, msgspec.Meta(ge=0, le=(1 << 63) - 1)]
Name = Annotated[str, msgspec.Meta(max_length=256)]
Point = tuple[Finite, Finite]
Polygon = Annotated[list[Point], msgspec.Meta(min_length=3, max_length=256)]


class _Message(msgspec.Struct, kw_only=True, omit_defaults=False):
    """The envelope every JSON message carries (``id`` is the vehicle id where there is one)."""

    id: Name | None = None
    stamp_ns: Stamp | None = None
    seq: Count | None = None
    schema: int = 1

    def __post_init__(self) -> None:
        if self.schema != 1:
            raise ValueError(f"unsupported schema {self.schema}, expected 1")


class LimitsMsg(msgspec.Struct, kw_only=True):
    """A vehicle's actuator bounds, as its state declares them (the revision respects these)."""

    # Bounded beyond anything a road vehicle can do (a car brakes at ~ -10 m/s^2; 2 g = 20): a state
    # claiming -100 would otherwise make every fallback a -100 m/s^2 command.
    accel_min_mps2: Annotated[float, msgspec.Meta(ge=-20.0, lt=0.0)]
    accel_max_mps2: Annotated[float, msgspec.Meta(gt=0.0, le=20.0)]
    steer_max_rad: Annotated[float, msgspec.Meta(gt=0.0, lt=1.5)]  # as the revision core requires

    def __post_init__(self) -> None:
        if not self.accel_min_mps2 < 0.0 < self.accel_max_mps2:
            raise ValueError(f"limits need accel_min_mps2 < 0 < accel_max_mps2, got {self.accel_min_mps2}, "
                             f"{self.accel_max_mps2}")
        if self.steer_max_rad <= 0.0:
            raise ValueError(f"limits.steer_max_rad must be positive, got {self.steer_max_rad}")


class State(_Message, kw_only=True):
    """``revisor/vehicle/{id}/state``: pose (rectangle centre, yaw CCW from +x), size, actual actuators."""

    x_m: Finite
    y_m: Finite
    yaw_rad: Finite
    speed_mps: Finite
    length_m: Positive
    width_m: Positive
    wheelbase_m: Positive
    accel_mps2: Finite = 0.0
    steer_rad: Finite = 0.0
    watchdog: bool = False
    paused: bool = False
    planner: Name | None = None
    lane: Name | None = None
    role: Name | None = None
    disturbance: Name | None = None
    cmd_status: Name | None = None
    cmd_worker: Name | None = None  # the applied revised command: who sent it, on which inputs, arrival
    cmd_nominal_stamp_ns: Stamp | None = None
    cmd_frame_stamp_ns: Stamp | None = None
    cmd_rx_ns: Stamp | None = None
    limits: LimitsMsg | None = None
    extras: Annotated[list[Polygon], msgspec.Meta(max_length=64)] | None = None  # vehicle frame


class Nominal(_Message, kw_only=True):
    """``revisor/vehicle/{id}/cmd/nominal``: the planner's command (front-wheel angle ``steer_rad``)."""

    accel_mps2: Finite
    steer_rad: Angle


class NominalEcho(msgspec.Struct, kw_only=True):
    accel_mps2: Finite
    steer_rad: Finite


class Revised(_Message, kw_only=True):
    """``revisor/vehicle/{id}/cmd/revised``: the revised command, the core's response and telemetry."""

    accel_mps2: Finite
    steer_rad: Finite
    status: Literal["passthrough", "revised", "fallback"]
    reason: str | None = None
    barriers: list[Finite] = msgspec.field(default_factory=list)
    road_barriers: list[Finite] = msgspec.field(default_factory=list)
    min_h: Finite | None = None
    active: list[str] = msgspec.field(default_factory=list)
    mode: Literal["off", "obstacles", "full"] | None = None
    solve_us: NonNegative | None = None
    perception_stamp_ns: Stamp | None = None
    scene_seq: Count | None = None
    nominal_seq: Count | None = None
    nominal_stamp_ns: Stamp | None = None
    nominal: NominalEcho | None = None
    worker: Name | None = None


class ModeCommand(_Message, kw_only=True):
    """``revisor/control/worker/mode``."""

    mode: Literal["off", "obstacles", "full"]


class SimControl(_Message, kw_only=True):
    """``revisor/control/sim``: pause / resume all motion, or a disturbance on one vehicle."""

    command: Literal["pause", "resume", "disturb"]
    vehicle: Name | None = None
    kind: Literal["brake", "cut_in", "swerve"] | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.command == "disturb" and (self.vehicle is None or self.kind is None):
            raise ValueError("a disturb command needs 'vehicle' and 'kind'")


class WorkerStatus(_Message, kw_only=True):
    """``revisor/status/worker/mode``: a worker's (shard's) mode and counters."""

    mode: Literal["off", "obstacles", "full"]
    shard: Name = "0/1"
    stale_ms: NonNegative | None = None
    vehicles: Count = 0
    command_cc: Name | None = None
    cycles: Count = 0
    commands: Count = 0
    rejected: Count = 0
    fallback: Count = 0
    last_cycle_us: Count = 0


class ArrayHeader(msgspec.Struct, kw_only=True):
    """The JSON header of an array message (``b"RVA1"`` codec of :mod:`revisor.contract`)."""

    schema: int
    dtype: Annotated[str, msgspec.Meta(max_length=16)]
    shape: Annotated[list[Annotated[int, msgspec.Meta(ge=0, le=1 << 24)]], msgspec.Meta(max_length=4)]
    stamp_ns: Stamp | None = None
    seq: Count | None = None
    camera: Name | None = None
    published_ns: Stamp | None = None
    labels: Annotated[list[Name], msgspec.Meta(max_length=1 << 16)] | None = None
    resolution_m: Positive | None = None
    origin_xy_m: Point | None = None
    camera_stamps: dict[Name, Stamp] | None = None
    dropped: dict[Name, Stamp] | None = None
    fused_ns: Stamp | None = None

    def __post_init__(self) -> None:
        if self.schema != 1:
            raise ValueError(f"unsupported schema {self.schema}, expected 1")
        if self.labels is not None and self.shape and len(self.labels) != self.shape[0]:
            raise ValueError(f"{len(self.labels)} labels for {self.shape[0]} rows")


M = TypeVar("M", bound=msgspec.Struct)

_DECODERS: dict[type, msgspec.json.Decoder] = {}
_ENCODER = msgspec.json.Encoder()


def _numpy_hook(obj: Any) -> Any:
    if hasattr(obj, "tolist"):  # numpy scalars and arrays
        return obj.tolist()
    raise TypeError(f"cannot encode {type(obj).__name__}")


_PY_ENCODER = msgspec.json.Encoder(enc_hook=_numpy_hook)


def decode(payload: bytes | bytearray | memoryview, kind: type[M]) -> M:
    """``payload`` as a ``kind`` message; :class:`InputError` naming the failing field otherwise."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise InputError(f"{kind.__name__}: payload of {len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    dec = _DECODERS.get(kind)
    if dec is None:
        dec = _DECODERS[kind] = msgspec.json.Decoder(kind)
    try:
        return dec.decode(payload)
    except msgspec.MsgspecError as exc:
        raise InputError(f"{kind.__name__}: {exc}") from None
    except RecursionError:  # msgspec's own depth guard on deeply nested junk (it raises, it never recurses)
        raise InputError(f"{kind.__name__}: nested too deeply") from None


def as_message(obj: Any, kind: type[M]) -> M:
    """``obj`` (JSON bytes, a ``kind`` message, or a dict with the documented field names) as a validated
    ``kind`` message: the same checks as :func:`decode` whatever the source; :class:`InputError` otherwise."""
    if isinstance(obj, kind):
        return obj
    if isinstance(obj, bytes | bytearray | memoryview):
        return decode(obj, kind)
    # Through JSON, so a dict meets exactly the checks a wire message meets (numpy scalars welcome).
    try:
        payload = _PY_ENCODER.encode(obj)
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputError(f"{kind.__name__}: not a message: {exc}") from None
    return decode(payload, kind)


def encode(msg: msgspec.Struct | dict[str, Any]) -> bytes:
    """JSON bytes of a message; :class:`InputError` for a non-finite float (NaN is never sent)."""
    if isinstance(msg, msgspec.Struct):
        _check_finite(msgspec.structs.asdict(msg))
    else:
        _check_finite(msg)
    return _ENCODER.encode(msg)


def _check_finite(value: Any, path: str = "$") -> None:
    if isinstance(value, float):
        if not math.isfinite(value):
            raise InputError(f"non-finite number {value} at {path}")
    elif isinstance(value, dict):
        for k, v in value.items():
            _check_finite(v, f"{path}.{k}")
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            _check_finite(v, f"{path}[{i}]")
    elif isinstance(value, msgspec.Struct):
        _check_finite(msgspec.structs.asdict(value), path)
