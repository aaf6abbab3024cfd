"""The hub fusion's policy: which camera frames make one scene, when to fuse, and the scene's header.

Pure: no middleware, no clock (every call takes ``now_ns``, wall-clock nanoseconds, the clock the cameras
stamp their frames with). :mod:`hub.fusion_service` is the thin Zenoh node around it (subscribe, store the
newest payloads, hand them to :meth:`FusionPolicy.offer_payloads`, :func:`hub.fusion.fuse` what
:meth:`FusionPolicy.poll` decides, publish); :mod:`hub.fusion` is the fusion math.

The rules:

* **A camera frame** is its boxes message (N, 8) (meta ``labels``, ``stamp_ns``, ``seq``, optionally
  ``pos_sigma_m``, the detector's noise: the tracker's measurement noise) and its
  supplementary message (K, 5) (same ``seq``, and ``resolution_m``). It is complete when both halves carry
  the same ``seq``; until then it is *waiting*. A ``seq`` already taken from that camera is a *duplicate*.
  Anything malformed (undecodable, non-integer ``stamp_ns``/``seq``, bad labels, bad shapes, NaN, a
  non-finite ``resolution_m``) or from an unknown camera is *rejected* with a reason; nothing in the
  policy raises on bad input.
* **Active cameras** are those with an accepted frame within ``max_age_ms`` (200 ms): cameras are whoever
  publishes, unless the policy was given a fixed ``cameras`` list.
* **When to fuse** (event-driven, no timer): as soon as every active camera has a new frame since the last
  fusion, or ``timeout_s`` (half a period, ``0.5 / rate_hz``) after the first new frame if some active
  camera is late (a dead camera does not hold the others up). One fusion per round of new frames.
* **What to fuse**: every camera's latest frame whose stamp is within ``max_age_ms`` of ``now_ns``; the
  others are *dropped* and named with their stamps. With no fresh frame there is no scene (nothing is
  published, so the scene goes stale downstream instead of looking empty).
* **The scene header**: ``stamp_ns`` = the oldest frame used (a consumer judging staleness by it is never
  optimistic), ``camera_stamps`` {camera: stamp_ns} of the frames used, ``dropped``, ``resolution_m`` =
  the coarsest grid of the cameras' latest frames (None before any; one lying frame is replaced by the
  camera's next); the fusion's absorption margin is widened to two cells of that grid. ``seq``,
  ``labels`` and ``fused_ns`` are the publisher's (see :meth:`SceneHeader.meta`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from hub.fusion import CameraObservation, FusionParams
from hub.tracking import TrackerParams
from revisor import contract

__all__ = ["ACCEPTED", "DUPLICATE", "REJECTED", "WAITING", "FuseNow", "FusionPolicy", "Message",
           "SceneHeader", "Verdict", "valid_camera_id"]

Message = tuple[np.ndarray, Mapping[str, Any]]  # a decoded array message, as contract.decode_array gives
Status = Literal["accepted", "waiting", "duplicate", "rejected"]
ACCEPTED: Status = "accepted"  # a new complete frame: the camera's latest now
WAITING: Status = "waiting"  # the two halves carry different seqs: the other half is on its way
DUPLICATE: Status = "duplicate"  # this camera's seq was taken already
REJECTED: Status = "rejected"  # malformed or unknown camera: see the reason

_KEY_SPECIALS = frozenset("/*$?#")


@dataclass(frozen=True)
class Verdict:
    """What the policy made of one offered camera frame."""

    camera: str
    status: Status
    reason: str = ""  # why it was rejected (or is waiting)

    @property
    def accepted(self) -> bool:
        return self.status == ACCEPTED

    @property
    def rejected(self) -> bool:
        return self.status == REJECTED


@dataclass(frozen=True)
class SceneHeader:
    """The policy's part of the scene message's meta."""

    stamp_ns: int  # the oldest camera frame used
    camera_stamps: dict[str, int]  # cameras used -> their frame stamps
    dropped: dict[str, int]  # stale cameras -> their frame stamps
    resolution_m: float | None  # the coarsest camera grid seen (m), None before any

    def meta(self, seq: int, labels: list[str], fused_ns: int) -> dict[str, Any]:
        """The scene's ``contract.encode_array`` meta (``seq``, ``labels``, ``fused_ns``: the publisher's)."""
        return {"stamp_ns": self.stamp_ns, "seq": seq, "labels": labels, "camera_stamps": self.camera_stamps,
                "dropped": self.dropped, "fused_ns": fused_ns, "resolution_m": self.resolution_m}


@dataclass(frozen=True)
class FuseNow:
    """The decision to fuse: ``hub.fusion.fuse(observations, now_ns, params)``, published with ``header``."""

    observations: tuple[CameraObservation, ...]  # the fresh frames, one per camera (first-seen order)
    now_ns: int
    params: FusionParams
    header: SceneHeader


def valid_camera_id(camera: object) -> bool:
    """A camera id that can be one chunk of a key expression."""
    return isinstance(camera, str) and bool(camera) and not (_KEY_SPECIALS & set(camera))


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


class FusionPolicy:
    """The fusion's state: every camera's latest frame, who is active, what is new since the last fusion."""

    def __init__(self, params: FusionParams | None = None, rate_hz: float = 20.0,
                 cameras: Iterable[str] | None = None) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.params = params or FusionParams()
        self.period_s = 1.0 / rate_hz
        self.timeout_ns = int(0.5 * self.period_s * 1e9)  # a late camera holds the others this long at most
        self.max_age_ns = int(self.params.max_age_ms * 1e6)
        self.cameras = None if cameras is None else frozenset(cameras)  # None: whoever publishes
        self.frames: dict[str, CameraObservation] = {}  # the latest accepted frame per camera
        # Per camera, its latest accepted frame's grid cell and detector noise: the scene takes the coarsest
        # and noisiest of the cameras' *current* values, so one lying frame (resolution_m = 1e4) is
        # replaced by the camera's next one instead of widening the fusion's margins for good.
        self._resolution_m: dict[str, float] = {}
        self._pos_sigma_m: dict[str, float] = {}
        self._seq: dict[str, int] = {}  # the latest accepted seq per camera
        self._last_seen_ns: dict[str, int] = {}  # when each camera's latest frame was accepted
        self._pending: set[str] = set()  # cameras with a new frame since the last fusion
        self._first_new_ns = 0  # when the first of them came in

    # ------------------------------------------------------------------ input
    def offer_payloads(self, camera: str, boxes: bytes, supplementary: bytes, now_ns: int) -> Verdict:
        """:meth:`offer` for the raw payloads (``contract.encode_array`` bytes)."""
        try:
            b, s = contract.decode_array(boxes), contract.decode_array(supplementary)
        except Exception as exc:  # InputError; numpy's ValueError for an object dtype
            return Verdict(camera, REJECTED, str(exc) or type(exc).__name__)
        return self.offer(camera, b, s, now_ns)

    def offer(self, camera: str, boxes: Message, supplementary: Message, now_ns: int) -> Verdict:
        """Take a camera's frame (its boxes and supplementary messages) seen at ``now_ns``. Never raises."""
        try:
            return self._offer(camera, boxes, supplementary, now_ns)
        except Exception as exc:  # whatever a malformed message makes numpy raise: rejected, not fatal
            return Verdict(str(camera), REJECTED, str(exc) or type(exc).__name__)

    def _offer(self, camera: str, boxes: Message, supplementary: Message, now_ns: int) -> Verdict:
        if not valid_camera_id(camera):
            return Verdict(str(camera), REJECTED, f"bad camera id {camera!r}")
        if self.cameras is not None and camera not in self.cameras:
            return Verdict(camera, REJECTED, f"unknown camera {camera!r}")
        b, hb = boxes
        s, hs = supplementary
        if not (isinstance(hb, Mapping) and isinstance(hs, Mapping)):
            return Verdict(camera, REJECTED, "message headers must be objects")
        seq, stamp = hb.get("seq"), hb.get("stamp_ns")
        if seq != hs.get("seq"):
            return Verdict(camera, WAITING, "the other half of this frame is on its way")
        if not isinstance(seq, int) or not _is_int(stamp):
            return Verdict(camera, REJECTED, "stamp_ns and seq must be integers")
        if seq == self._seq.get(camera):
            return Verdict(camera, DUPLICATE, f"seq {seq} already taken")
        labels = hb.get("labels", [""] * len(b))
        if not isinstance(labels, list) or not all(isinstance(x, str) for x in labels):
            return Verdict(camera, REJECTED, "labels must be a list of strings")
        res = hs.get("resolution_m")
        if isinstance(res, int | float) and not isinstance(res, bool) and not math.isfinite(res):
            return Verdict(camera, REJECTED, f"resolution_m must be finite, got {res}")
        sigma = hb.get("pos_sigma_m")
        if not (sigma is None or (isinstance(sigma, int | float) and not isinstance(sigma, bool)
                                  and math.isfinite(sigma) and sigma >= 0)):
            return Verdict(camera, REJECTED, f"pos_sigma_m must be a finite number >= 0, got {sigma!r}")
        sup = np.asarray(s, dtype=np.float64).reshape(-1, 5) if s.size else np.empty((0, 5))
        obs = CameraObservation(camera, stamp, np.asarray(b, dtype=np.float64), labels, sup)
        if isinstance(res, int | float) and not isinstance(res, bool):
            self._resolution_m[camera] = float(res)
        if sigma is not None:
            self._pos_sigma_m[camera] = float(sigma)
        self._seq[camera] = seq
        self.frames[camera] = obs
        self._last_seen_ns[camera] = now_ns
        if not self._pending:
            self._first_new_ns = now_ns
        self._pending.add(camera)
        return Verdict(camera, ACCEPTED)

    @property
    def resolution_m(self) -> float:
        """The coarsest grid cell (m) among the cameras' latest frames; 0 before any."""
        return max(self._resolution_m.values(), default=0.0)

    @property
    def pos_sigma_m(self) -> float | None:
        """The noisiest detector (m, the ``pos_sigma_m`` meta) among the cameras' latest frames."""
        return max(self._pos_sigma_m.values(), default=None)

    # ------------------------------------------------------------------ timing
    def active(self, now_ns: int) -> set[str]:
        """Cameras with a frame accepted within ``max_age_ms`` of ``now_ns``."""
        return {c for c, t in self._last_seen_ns.items() if now_ns - t <= self.max_age_ns}

    @property
    def pending(self) -> frozenset[str]:
        """Cameras with a new frame since the last fusion."""
        return frozenset(self._pending)

    def due(self, now_ns: int) -> bool:
        """Whether a fusion is due: new frames, and every active camera delivered or the timeout passed."""
        if not self._pending:
            return False
        if not self.active(now_ns) - self._pending:
            return True
        waited = now_ns - self._first_new_ns
        return not 0 <= waited < self.timeout_ns  # (a clock stepped back counts as timed out)

    def wait_ns(self, now_ns: int) -> int:
        """How long (ns, exact) the node may sleep before :meth:`poll` can be due without a new frame."""
        if not self._pending:
            return round(self.period_s * 1e9)
        if now_ns < self._first_new_ns:  # the clock stepped back: due now (see due())
            return 0
        return max(0, self._first_new_ns + self.timeout_ns - now_ns)

    def wait_s(self, now_ns: int) -> float:
        """:meth:`wait_ns` in seconds (for a sleep; integer clock arithmetic stays in :meth:`wait_ns`)."""
        return self.wait_ns(now_ns) / 1e9

    def clear_pending(self) -> None:
        """Forget the new frames (the node's fusion cycle failed): the next round starts afresh."""
        self._pending.clear()

    # ------------------------------------------------------------------ output
    def poll(self, now_ns: int) -> FuseNow | None:
        """The fusion to run now, if one is due (see :meth:`decide`); the new frames count as fused."""
        if not self.due(now_ns):
            return None
        self._pending.clear()
        return self.decide(now_ns)

    def decide(self, now_ns: int) -> FuseNow | None:
        """Fuse the cameras' latest fresh frames now; None when no frame is fresh (no scene)."""
        fresh = tuple(o for o in self.frames.values() if now_ns - o.stamp_ns <= self.max_age_ns)
        if not fresh:
            return None
        dropped = {o.camera: int(o.stamp_ns) for o in self.frames.values()
                   if now_ns - o.stamp_ns > self.max_age_ns}
        header = SceneHeader(stamp_ns=min(int(o.stamp_ns) for o in fresh),
                             camera_stamps={o.camera: int(o.stamp_ns) for o in fresh}, dropped=dropped,
                             resolution_m=self.resolution_m or None)
        return FuseNow(fresh, now_ns, self.fusion_params(), header)

    def tracker_params(self) -> TrackerParams:
        """The tracker's parameters: the noisiest camera's ``pos_sigma_m`` and the coarsest grid; the map
        scale from that grid (the cameras' default cell is 0.2 m x scale), full size before any grid."""
        res = self.resolution_m or None
        return TrackerParams.for_scale(res / 0.2 if res else 1.0, pos_sigma_m=self.pos_sigma_m,
                                       resolution_m=res)

    def fusion_params(self) -> FusionParams:
        """The parameters for :func:`hub.fusion.fuse`: the absorption margin covers two cells of the
        coarsest grid seen, whatever the scale (0.02 m sandbox cells, 0.2 m full-size cells)."""
        return self.params.for_grid(self.resolution_m)
