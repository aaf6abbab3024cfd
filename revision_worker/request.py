"""Validation of a revision request (the JSON-shaped dict of the wire contract) into numpy inputs.

Every problem raises ``revisor.errors.InputError`` (a ``ValueError``) naming the field
(``"ego.speed_mps must be a finite number, got nan"``):
a safety layer must not guess what a malformed request meant. The fast path builds arrays directly and only
falls back to field-by-field checks to name the culprit when something is wrong.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, NamedTuple

import numpy as np

from revisor.contract import MODES
from revisor.errors import InputError, finite_number
from revisor.geometry import (
    DEFAULT_MARGIN_RATIO,
    MOTION_COLUMNS,
    OBSTACLE_COLUMNS,
    TRACKED_OBSTACLE_COLUMNS,
    bounded_accel,
)
from revisor.reference_path import ReferencePath
from revisor.vehicle import Limits

EGO_FIELDS = ("x_m", "y_m", "yaw_rad", "speed_mps", "length_m", "width_m", "wheelbase_m")
NOMINAL_FIELDS = ("accel_mps2", "steer_rad")
OBSTACLE_FIELDS = OBSTACLE_COLUMNS  # the box column order (revisor.geometry), first seven columns
_N_OBS = len(TRACKED_OBSTACLE_COLUMNS)  # what the core keeps: with the tracker's motion columns


@dataclass(frozen=True)
class RevisionParams:
    """Tuning of the CBF-QP. Gains are rates [1/s]; ``q_*`` weigh the cost of eq. (cost)."""

    # Class-K gains of eq. (d cbf). 0 (the default) = speed-adaptive: alpha1 = alpha2 = min(alpha_max,
    # alpha_gain * |accel_min| / v). Why: with alpha1 = alpha2 = alpha the set {h_F >= 0} of eq. (fs cbf)
    # stays invariant under full braking only while v <= 2 |accel_min| / alpha (a straight approach
    # worked through in core.py); fixed gains tuned for one speed make the QP infeasible at higher speeds
    # and needlessly timid at lower ones. Set both > 0 for fixed gains.
    alpha1: float = 0.0
    alpha2: float = 0.0
    alpha_gain: float = 1.8  # < 2 keeps a margin on the invariance bound above
    alpha_max: float = 2.0  # [1/s] at low speed the gains saturate here
    beta: float = 1.0  # eq. (ob fs cons)
    gamma: float = 1.5  # eq. (road cons)
    margin_ratio: float = DEFAULT_MARGIN_RATIO  # ellipse margin as a fraction of the ego length (scale-free)
    q_accel: float = 1.0  # Q = diag(q_accel, q_steer) on u = [a, tan(delta)]
    q_steer: float = 40.0  # steering is dearer than braking: small lateral escapes, as in the paper
    risk_h_max: float = 3.0  # an obstacle enters the QP when h <= risk_h_max ...
    risk_time_s: float = 4.0  # ... or when it closes in, reaching h = 0 within risk_time_s at h_dot
    feasibility: bool = True  # include eq. (ob fs cons)
    # Class-K gains per obstacle from its closing speed and the ego's authority toward it
    # (``barrier.situation_gains``); False: the speed-only schedule above (for comparison).
    situation_gains: bool = True
    # Certify every command by the braking backup (``revision_worker.gatekeeper``); False: the plain
    # CBF-QP of the paper (for comparison; the fallbacks are still never more aggressive than the nominal).
    gatekeeper: bool = True
    # Brake before steering: when the QP's answer steers away from the nominal but braking alone, with
    # the nominal's wheel, satisfies every row (and the gatekeeper), that is sent instead (``core.decide``
    # step 5; with the gatekeeper only: ``gatekeeper = False`` stays the paper's plain CBF-QP). False: the
    # QP's minimal change, sideways moves included (for comparison).
    brake_before_steer: bool = True
    road_slack_weight: float = 10.0  # linear penalty per unit of road-row slack when rows are softened
    tolerance: float = 1e-7  # row slack accepted as satisfied (passthrough and solution checks)


class Road(NamedTuple):
    path: ReferencePath
    left_m: float
    right_m: float
    # Offsets of the lane lines between the edges, increasing (optional: () = lanes unknown). They let the
    # braking fallback steer a straddling ego back into one lane (core.lane_return_steer_rad) and the
    # gatekeeper tell the follower in the ego's own lane (gatekeeper.same_lane_mask).
    lane_lines_m: tuple[float, ...] = ()


class RevisionInput(NamedTuple):
    ego: np.ndarray  # EGO_FIELDS, then the actual wheel angle ``steer_rad`` and acceleration (NaN: unknown)
    nominal: np.ndarray  # [accel_mps2, tan(steer)]
    nominal_steer_rad: float
    obstacles: np.ndarray  # (N, 11) TRACKED_OBSTACLE_COLUMNS (motion columns 0 when unknown)
    road: Road | None
    limits: Limits
    mode: str
    params: RevisionParams = RevisionParams()


_number = finite_number  # the one number check (revisor.errors): InputError naming the field


def _section(request: dict, key: str) -> dict:
    if key not in request:
        raise InputError(f"missing field {key!r}")
    section = request[key]
    if not isinstance(section, dict):
        raise InputError(f"{key} must be an object, got {type(section).__name__}")
    return section


def _record(section: dict, names: tuple[str, ...], where: str) -> list[float]:
    out = []
    for name in names:
        if name not in section:
            raise InputError(f"missing field {where}.{name}")
        out.append(_number(section[name], f"{where}.{name}"))
    return out


def _obstacles(raw: Any) -> np.ndarray:
    """(N, 11) in ``TRACKED_OBSTACLE_COLUMNS`` order. (N, 7) arrays and dicts without the motion fields
    mean "motion unknown beyond the velocity": zero acceleration, zero sigma."""
    if raw is None:
        return np.zeros((0, _N_OBS))
    if isinstance(raw, np.ndarray):
        arr = raw
        if arr.ndim != 2 or arr.shape[1] not in (7, _N_OBS):
            raise InputError(f"obstacles array must have shape (N, 7) {OBSTACLE_FIELDS} or (N, {_N_OBS}) "
                             f"{TRACKED_OBSTACLE_COLUMNS}, got {arr.shape}")
        if arr.dtype.kind not in "fi":
            raise InputError(f"obstacles array must be numeric, got dtype {arr.dtype}")
        arr = arr.astype(np.float64, copy=False)
        if not np.isfinite(arr).all():
            i, j = np.argwhere(~np.isfinite(arr))[0]
            raise InputError(f"obstacles[{i}].{TRACKED_OBSTACLE_COLUMNS[j]} must be a finite number, "
                             f"got {arr[i, j]}")
    else:
        if not isinstance(raw, list | tuple):
            raise InputError(f"obstacles must be a list, got {type(raw).__name__}")
        if not raw:
            return np.zeros((0, _N_OBS))
        try:
            arr = np.array([[o[k] for k in OBSTACLE_FIELDS] + [o.get(k, 0.0) for k in MOTION_COLUMNS]
                            for o in raw])
            ok = arr.dtype.kind in "fi" and arr.ndim == 2 and bool(np.all(np.isfinite(arr)))
        except (KeyError, TypeError, ValueError, AttributeError):
            ok = False
        if not ok:  # slow path: name the culprit
            for i, o in enumerate(raw):
                if not isinstance(o, dict):
                    raise InputError(f"obstacles[{i}] must be an object, got {type(o).__name__}")
                _record(o, OBSTACLE_FIELDS, f"obstacles[{i}]")
                for k in MOTION_COLUMNS:
                    if k in o:
                        _number(o[k], f"obstacles[{i}].{k}")
            raise InputError("obstacles could not be read")  # pragma: no cover
        arr = arr.astype(np.float64, copy=False)
    if arr.shape[0] and not (arr[:, 2:4] > 0.0).all():
        i = int(np.argmax((arr[:, 2] <= 0.0) | (arr[:, 3] <= 0.0)))
        raise InputError(f"obstacles[{i}] length_m and width_m must be positive")
    if arr.shape[1] == 7:
        arr = np.concatenate([arr, np.zeros((arr.shape[0], _N_OBS - 7))], axis=1)
    elif arr.shape[0] and (arr[:, 9:11] < 0.0).any():
        i = int(np.argmax((arr[:, 9] < 0.0) | (arr[:, 10] < 0.0)))
        raise InputError(f"obstacles[{i}] v_sigma_mps and a_sigma_mps2 must not be negative")
    return bounded_accel(arr)  # (a copy if it shortens any: a caller's array is left as it was)


# Roads are usually the same few centerlines over and over: build each ReferencePath once. The cache holds the
# list object itself, so its id cannot be reused by another list while cached.
_ROAD_CACHE: dict[int, tuple[Any, int, ReferencePath]] = {}
_ROAD_CACHE_MAX = 256


def _path(centerline: Any) -> ReferencePath:
    if isinstance(centerline, ReferencePath):
        return centerline
    if not isinstance(centerline, list | tuple | np.ndarray):
        raise InputError(f"road.centerline must be a list of [x_m, y_m], got {type(centerline).__name__}")
    hit = _ROAD_CACHE.get(id(centerline))
    if hit is not None and hit[0] is centerline and hit[1] == len(centerline):
        return hit[2]
    try:
        path = ReferencePath(np.asarray(centerline, dtype=np.float64))
    except (TypeError, ValueError) as exc:
        raise InputError(f"road.centerline: {exc}") from None
    if len(_ROAD_CACHE) >= _ROAD_CACHE_MAX:
        _ROAD_CACHE.clear()
    _ROAD_CACHE[id(centerline)] = (centerline, len(centerline), path)
    return path


def _road(raw: Any) -> Road | None:
    if raw is None:
        return None
    if not isinstance(raw, dict):
        raise InputError(f"road must be an object or null, got {type(raw).__name__}")
    if "centerline" not in raw:
        raise InputError("missing field road.centerline")
    left = _number(raw.get("left_m", None), "road.left_m") if "left_m" in raw else None
    right = _number(raw.get("right_m", None), "road.right_m") if "right_m" in raw else None
    if left is None or right is None:
        raise InputError(f"missing field road.{'left_m' if left is None else 'right_m'}")
    if not right < left:
        raise InputError(f"road.right_m ({right}) must be less than road.left_m ({left})")
    return Road(path=_path(raw["centerline"]), left_m=left, right_m=right, lane_lines_m=_lane_lines(raw))


def _lane_lines(raw: dict) -> tuple[float, ...]:
    """``road.lane_lines_m`` (optional): finite offsets, increasing. Lines outside the drivable band are
    dropped (a zone narrowing the band leaves the lines of the map's road beyond it)."""
    lines = raw.get("lane_lines_m")
    if lines is None:
        return ()
    if not isinstance(lines, (list, tuple)):
        raise InputError(f"road.lane_lines_m must be a list, got {type(lines).__name__}")
    out = tuple(_number(d, f"road.lane_lines_m[{i}]") for i, d in enumerate(lines))
    if any(out[i + 1] <= out[i] for i in range(len(out) - 1)):
        raise InputError(f"road.lane_lines_m must increase, got {list(out)}")
    left, right = float(raw["left_m"]), float(raw["right_m"])
    return tuple(d for d in out if right < d < left)


def parse_limits(raw: Any) -> Limits:
    """A ``limits`` object as :class:`Limits` (defaults if None); each distinct set validated once."""
    if raw is None:
        return _DEFAULT_LIMITS
    if not isinstance(raw, dict):
        raise InputError(f"limits must be an object, got {type(raw).__name__}")
    # A fleet sends the same few limit sets over and over: validate each once (values are part of the key).
    # The value types are compared on a hit: True == 1.0 (and hashes alike) must not hit.
    try:
        key = tuple(raw.items())
        hit = _LIMITS_CACHE.get(key)
    except TypeError:  # an unhashable value: let the checks below name it
        key, hit = None, None
    types = tuple(map(type, raw.values()))
    if hit is not None and hit[0] == types:
        return hit[1]
    lim = _validated_limits(raw)
    if key is not None and len(_LIMITS_CACHE) < 1024:
        _LIMITS_CACHE[key] = (types, lim)
    return lim


_LIMITS_CACHE: dict[tuple, tuple[tuple[type, ...], Limits]] = {}
_LIMIT_NAMES = frozenset(f.name for f in fields(Limits))


def _validated_limits(raw: dict) -> Limits:
    unknown = set(raw) - _LIMIT_NAMES
    if unknown:
        raise InputError(f"unknown field limits.{sorted(unknown)[0]}")
    values = {k: _number(v, f"limits.{k}") for k, v in raw.items()}
    lim = Limits(**values)
    if not lim.accel_min_mps2 < 0.0 < lim.accel_max_mps2:
        raise InputError("limits must satisfy accel_min_mps2 < 0 < accel_max_mps2 (braking must be possible)")
    if not 0.0 < lim.steer_max_rad < 1.5:
        raise InputError("limits.steer_max_rad must be in (0, 1.5)")
    return lim


_DEFAULT_LIMITS = Limits()
_DEFAULT_PARAMS = RevisionParams()
_PARAM_NAMES = {f.name for f in fields(RevisionParams)}
_BOOL_PARAMS = {"feasibility", "situation_gains", "gatekeeper", "brake_before_steer"}


def parse_params(raw: Any) -> RevisionParams:
    """A ``params`` object (or a RevisionParams, or None for the defaults) as :class:`RevisionParams`."""
    if raw is None:
        return _DEFAULT_PARAMS
    if isinstance(raw, RevisionParams):
        return raw
    if not isinstance(raw, dict):
        raise InputError(f"params must be an object, got {type(raw).__name__}")
    unknown = set(raw) - _PARAM_NAMES
    if unknown:
        raise InputError(f"unknown field params.{sorted(unknown)[0]}")
    values = {}
    for k, v in raw.items():
        values[k] = bool(v) if k in _BOOL_PARAMS else _number(v, f"params.{k}")
    return RevisionParams(**values)


def parse_request(request: Any) -> RevisionInput:
    """Validate a request dict; ``ValueError`` naming the field on any problem."""
    if not isinstance(request, dict):
        raise InputError(f"request must be an object, got {type(request).__name__}")
    ego = _section(request, "ego")
    nominal = _section(request, "nominal")
    try:  # fast path: all present and plain floats
        ego_v = [float(ego[k]) for k in EGO_FIELDS]
        nom_v = [float(nominal[k]) for k in NOMINAL_FIELDS]
        fast = (all(type(ego[k]) in (float, int) for k in EGO_FIELDS)
                and all(type(nominal[k]) in (float, int) for k in NOMINAL_FIELDS)
                and math.isfinite(math.fsum(ego_v) + math.fsum(nom_v)))
    except (KeyError, TypeError, ValueError):
        fast = False
    if not fast:
        ego_v = _record(ego, EGO_FIELDS, "ego")
        nom_v = _record(nominal, NOMINAL_FIELDS, "nominal")
    if ego_v[4] <= 0.0 or ego_v[5] <= 0.0 or ego_v[6] <= 0.0:
        raise InputError("ego.length_m, ego.width_m and ego.wheelbase_m must be positive")
    # Optional: the actual front-wheel angle (the gatekeeper turns the wheel from it at the steering
    # rate); NaN when not given.
    steer_now = math.nan
    if ego.get("steer_rad") is not None:
        steer_now = _number(ego["steer_rad"], "ego.steer_rad")
        if abs(steer_now) >= 0.5 * math.pi:
            raise InputError(f"ego.steer_rad must be within (-pi/2, pi/2), got {steer_now}")
    # Optional: the actual acceleration (the gatekeeper's hold starts from it, through the actuator lag).
    accel_now = math.nan
    if ego.get("accel_mps2") is not None:
        accel_now = _number(ego["accel_mps2"], "ego.accel_mps2")
    if abs(nom_v[1]) >= 0.5 * math.pi:
        raise InputError(f"nominal.steer_rad must be within (-pi/2, pi/2), got {nom_v[1]}")
    mode = request.get("mode", "full")
    if mode not in MODES:
        raise InputError(f"mode must be one of {MODES}, got {mode!r}")
    return RevisionInput(
        ego=np.array([*ego_v, steer_now, accel_now]),
        nominal=np.array([nom_v[0], math.tan(nom_v[1])]),
        nominal_steer_rad=nom_v[1],
        obstacles=_obstacles(request.get("obstacles")),
        road=_road(request.get("road")),
        limits=parse_limits(request.get("limits")),
        mode=mode,
        params=parse_params(request.get("params")),
    )
