"""Multi-object tracking of the fused camera boxes: track ids, velocity, acceleration and their uncertainty.

Consumes, once per perception frame, the fused boxes of :func:`hub.fusion.fuse` (``(M, >= 8)`` in
``revisor.geometry.BOX_COLUMNS`` order; the velocity columns are ignored: a BEV camera measures poses and
sizes, not velocities) and the frame time. Produces ``(K, 12)`` rows in ``revisor.geometry.SCENE_COLUMNS``
order (``x, y, length, width, yaw, vx, vy, kind, ax, ay, v_sigma, a_sigma``) with one track id per row
(``"t17"``): the scene the revision sees.

**Motion model: constant acceleration in x and y** (white jerk), a linear Kalman filter on the position
measurements. Why not CTRA: CTRA needs the heading in the state and an EKF, and is undefined for the
grid's objects (a blob has no heading, its min-area rectangle's yaw flips by 90 degrees); the revision's
dangerous cases (a leader braking, a car swerving in while braking) are accelerations, which CA
represents directly in world coordinates, for cars and grid blobs alike. A turning car's centripetal
acceleration is an acceleration too; the jerk noise lets it rotate. And CA with an isotropic position
noise and isotropic jerk noise has **one 3x3 covariance for both axes**: the filter is a few numpy
operations over all tracks at once, well under a millisecond per frame for tens of objects.

* **State** per track ``(p, v, a)`` per axis; reported ``v_sigma_mps``, ``a_sigma_mps2`` are the 1-sigma
  of one axis (isotropic). A new track starts at its measured position with velocity and acceleration 0
  and the large priors ``speed_sigma0_mps`` / ``accel_sigma0_mps2``: its velocity is **unknown**, and said
  so. The second frame gives the velocity (nearly the finite difference of the two positions: the prior
  is wide), the third the acceleration. A one-frame grid blob is thus static with a large uncertainty.
* **Measurements**: detections with ``pos_sigma_m`` (the detector's noise), grid boxes with
  ``grid_sigma_m`` (a cell) plus half the change of the box's size since the last update: a blob that
  grows (entering the field of view, a part being uncovered) moves its centre without moving, and must
  not look like a velocity.
* **Association** (tracks x measurements, vectorised gating, then greedy by cost): a pair gates when the
  measurement lies within ``gate_sigmas`` of the predicted position (Mahalanobis, with the innovation
  variance) or within ``near_frac`` of the smaller width of the two boxes (nothing else can be that close:
  two bodies do not overlap), and never farther than ``max_jump_frac`` of the larger length per frame
  since the track's last update, and when the areas are within ``size_ratio`` of each other. The cost is
  the Mahalanobis distance, plus a penalty when the kinds differ (detection vs grid), so that a car missed
  by every detector but seen by the grid keeps its track (and velocity) through the miss. A track and a
  measurement left over after that, each the other's nearest within the jump gate, are paired too (a
  manoeuvre ending faster than the motion model foresaw, e.g. a sandbox lane change in a dozen frames).
  All gates are fractions of the objects' own sizes or of the noise: the same numbers hold in the 1:10
  sandbox and full size.
* **Life cycle**: a measurement no track takes starts a track. A detection track not updated in a frame
  *coasts*: it is reported at its predicted position, with its growing uncertainty, for up to
  ``coast_frames`` frames once confirmed (two updates), and kept ``keep_frames`` frames (unreported) to
  take its object back after a longer miss; a miss does not drop a car from the scene. A grid track is
  reported only when its blob is there (a blob that disappears was absorbed into a detection or left),
  and kept ``grid_keep_frames`` frames for its id.
* **No "standing" shortcut**: a parked car's velocity sigma stays at the filter's steady state (about
  0.3 m/s full size, 0.08 m/s in the sandbox at the default noise). However long it has stood, it may
  pull out now: with accelerations up to ``accel_sigma0_mps2``, a car that has not yet left its noise
  band can already move at ``sqrt(2 a band)``, more than the filter's sigma, so no bound from standing
  still is tighter than the filter.
* **Reported box**: a detection's size and yaw with the filtered position (and the box's offset from the
  measured centre, see :meth:`Tracker.update`); a grid box as measured (the cells' rectangle is the
  conservative cover; only its motion comes from the filter).

Tuning scales with the map (:meth:`TrackerParams.for_scale`): lengths and noise with the scale, speeds
with its square root (Froude similarity, as :meth:`revisor.vehicle.VehicleParams.scaled`), accelerations
and jerks not at all (the scaled vehicles keep their accelerations and actuator lag). Pure numpy; no
middleware, no clock (the frame time is an argument).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from revisor.geometry import KIND_DETECTED, KIND_SUPPLEMENTARY, SCENE_COLUMNS

__all__ = ["Tracker", "TrackerParams", "scale_of"]

_NC = len(SCENE_COLUMNS)
_H = np.array([1.0, 0.0, 0.0])


@dataclass(frozen=True)
class TrackerParams:
    """Tuning of :class:`Tracker`. Defaults are full size (4.5 m cars); :meth:`for_scale` for others."""

    pos_sigma_m: float = 0.05  # detector position noise, 1 sigma per axis
    grid_sigma_m: float = 0.2  # grid box centre noise (a 0.2 m cell: each side snaps to the cells)
    speed_sigma0_mps: float = 20.0  # velocity prior of a new track (unknown: any speed up to ~40 m/s)
    accel_sigma0_mps2: float = 4.0  # acceleration prior of a new track
    jerk_psd: float = 10.0  # white-jerk spectral density (m^2/s^5): acceleration drifts sqrt(q t)
    gate_sigmas: float = 4.0  # Mahalanobis gate of the position innovation
    near_frac: float = 0.75  # a measurement within this fraction of the smaller width always gates
    max_jump_frac: float = 1.0  # ... and none farther than this fraction of the larger length per frame
    size_ratio: float = 3.0  # area ratio beyond which a box is another object
    kind_penalty: float = 16.0  # added cost (squared sigmas) when a grid box updates a detection track
    coast_frames: int = 3  # a confirmed detection track is reported this many frames after its last update
    keep_frames: int = 8  # ... and kept (not reported) this many, to take its object back after a long miss
    grid_keep_frames: int = 2  # a grid track is kept (not reported) this many frames for its id
    max_back_s: float = 1.0  # a frame this much older than the last restarts the tracks
    min_sigma_m: float = 1e-3  # floor of the measurement noise (a noise-free simulation still filters)

    def __post_init__(self) -> None:
        pos = (self.pos_sigma_m, self.grid_sigma_m, self.min_sigma_m)
        if not (all(v >= 0 for v in pos) and self.min_sigma_m > 0 and self.speed_sigma0_mps > 0
                and self.accel_sigma0_mps2 > 0 and self.jerk_psd > 0 and self.gate_sigmas > 0
                and self.near_frac >= 0 and self.max_jump_frac > 0 and self.size_ratio >= 1
                and self.kind_penalty >= 0 and 0 <= self.coast_frames <= self.keep_frames
                and self.grid_keep_frames >= 0 and self.max_back_s >= 0):
            raise ValueError(f"bad tracker parameters {self}")

    @staticmethod
    def for_scale(scale: float, *, pos_sigma_m: float | None = None,
                  resolution_m: float | None = None) -> TrackerParams:
        """Parameters for a map at ``scale`` (vehicle length / 4.5 m; 0.1 in the sandbox): the detector's
        ``pos_sigma_m`` (default 0.05 m x scale, the perception bridge's) and the grid's ``resolution_m``
        (default 0.2 m x scale); speeds scale with sqrt(scale); accelerations and jerks not at all (a
        scaled vehicle keeps its accelerations and actuator lag,
        :meth:`revisor.vehicle.VehicleParams.scaled`)."""
        if not (scale > 0 and math.isfinite(scale)):
            raise ValueError(f"scale must be > 0, got {scale}")
        d = TrackerParams()
        pos = 0.05 * scale if pos_sigma_m is None else float(pos_sigma_m)
        res = 0.2 * scale if not resolution_m else float(resolution_m)
        root = math.sqrt(scale)
        return replace(d, pos_sigma_m=pos, grid_sigma_m=res, speed_sigma0_mps=d.speed_sigma0_mps * root,
                       min_sigma_m=d.min_sigma_m * scale)


def scale_of(boxes: NDArray[np.float64], default: float = 1.0) -> float:
    """A map's scale from the detected boxes ``(M, >= 8)``: the median detection length / 4.5 m (a car);
    ``default`` without detections."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, np.shape(boxes)[-1] if np.size(boxes) else 8)
    lengths = b[b[:, 7] == KIND_DETECTED, 2]
    return float(np.clip(np.median(lengths) / 4.5, 0.02, 5.0)) if len(lengths) else default


def _transition(dt: float) -> NDArray[np.float64]:
    return np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])


def _process_noise(dt: float, q: float) -> NDArray[np.float64]:
    d2, d3 = dt * dt, dt * dt * dt
    return q * np.array([[d3 * d2 / 20.0, d2 * d2 / 8.0, d3 / 6.0],
                         [d2 * d2 / 8.0, d3 / 3.0, d2 / 2.0],
                         [d3 / 6.0, d2 / 2.0, dt]])


class Tracker:
    """Tracks across frames; :meth:`update` once per frame with the fused boxes."""

    def __init__(self, params: TrackerParams | None = None) -> None:
        self.params = params or TrackerParams()
        self.t_s: float | None = None
        self.next_id = 1
        self.x = np.empty((0, 3, 2))  # (T, [p, v, a], [x, y])
        self.P = np.empty((0, 3, 3))  # per-axis covariance (shared by x and y)
        self.box = np.empty((0, 5))  # last measured x, y, length, width, yaw
        self.offset = np.empty((0, 2))  # last box centre minus the measured centre
        self.kind = np.empty(0)  # the kind of the track's first measurement
        self.hits = np.empty(0, dtype=np.int64)
        self.misses = np.empty(0, dtype=np.int64)  # consecutive frames without an update
        self.ids = np.empty(0, dtype=object)
        self._fq: tuple[tuple[float, float], NDArray[np.float64], NDArray[np.float64]] | None = None

    def __len__(self) -> int:
        return len(self.ids)

    def reset(self) -> None:
        """Forget every track; ids keep counting (a consumer never sees an old id on a new object)."""
        next_id = self.next_id
        self.__init__(self.params)  # type: ignore[misc]
        self.next_id = next_id

    # ------------------------------------------------------------------ the frame
    def update(self, boxes: NDArray[np.float64], t_s: float, centres: NDArray[np.float64] | None = None
               ) -> tuple[NDArray[np.float64], list[str]]:
        """Take one frame's fused boxes ``(M, >= 8)`` at ``t_s``; return the scene rows ``(K, 12)``
        (``SCENE_COLUMNS``) and their track ids. A frame stamped before the previous one (a late camera's)
        updates without a prediction; more than ``max_back_s`` before (a clock that stepped back, a
        replay) restarts the tracks.

        ``centres`` (M, 2): where each object was measured, when its box is not centred there (the fusion
        grows a detection over the grid cells of its body another camera saw: the box moves, the object
        does not). The filter takes the centres; a box keeps its offset from the filtered position."""
        p = self.params
        z = np.asarray(boxes, dtype=np.float64)
        if z.size == 0:
            z = np.empty((0, 8))
        if z.ndim != 2 or z.shape[1] < 8:
            raise ValueError(f"tracker: boxes must be (M, >= 8), got {z.shape}")
        if self.t_s is not None and t_s < self.t_s - p.max_back_s:
            self.reset()
        dt = 0.0 if self.t_s is None else max(t_s - self.t_s, 0.0)
        self.t_s = t_s if self.t_s is None else max(t_s, self.t_s)
        if dt > 0 and len(self):
            if self._fq is None or self._fq[0] != (dt, p.jerk_psd):
                self._fq = ((dt, p.jerk_psd), _transition(dt), _process_noise(dt, p.jerk_psd))
            _, F, Q = self._fq
            self.x = F @ self.x
            self.P = F @ self.P @ F.T + Q
        zc = z[:, :2] if centres is None else np.asarray(centres, dtype=np.float64).reshape(len(z), 2)
        grid_meas = z[:, 7] != KIND_DETECTED
        r2 = np.where(grid_meas, max(p.grid_sigma_m, p.min_sigma_m) ** 2,
                      max(p.pos_sigma_m, p.min_sigma_m) ** 2)
        ti, mj, r_eff = self._associate(z, zc, r2, grid_meas)
        # Kalman update of the matched tracks (position measurement, both axes with one gain).
        updated = np.zeros(len(self), dtype=bool)
        if len(ti):
            P = self.P[ti]
            S = P[:, 0, 0] + r_eff
            K = P[:, :, 0] / S[:, None]  # (k, 3)
            innov = zc[mj] - self.x[ti, 0, :]
            self.x[ti] += K[:, :, None] * innov[:, None, :]
            self.P[ti] = P - K[:, :, None] * K[:, None, :] * S[:, None, None]
            self.box[ti] = z[mj, :5]
            self.offset[ti] = z[mj, :2] - zc[mj]
            self.hits[ti] += 1
            self.kind[ti[z[mj, 7] == KIND_DETECTED]] = KIND_DETECTED  # a grid track a detector now sees
            updated[ti] = True
        self.misses[~updated] += 1
        self.misses[updated] = 0
        meas_kind = np.full(len(self), np.nan)
        meas_kind[ti] = z[mj, 7]
        # New tracks from the measurements no track took.
        new = np.ones(len(z), dtype=bool)
        new[mj] = False
        nj = np.flatnonzero(new)
        if len(nj):
            n = len(nj)
            x0 = np.zeros((n, 3, 2))
            x0[:, 0, :] = zc[nj]
            P0 = np.zeros((n, 3, 3))
            P0[:, 0, 0] = r2[nj]
            P0[:, 1, 1] = p.speed_sigma0_mps ** 2
            P0[:, 2, 2] = p.accel_sigma0_mps2 ** 2
            self.x = np.concatenate([self.x, x0])
            self.P = np.concatenate([self.P, P0])
            self.box = np.concatenate([self.box, z[nj, :5]])
            self.offset = np.concatenate([self.offset, z[nj, :2] - zc[nj]])
            kinds = np.where(grid_meas[nj], KIND_SUPPLEMENTARY, KIND_DETECTED)
            self.kind = np.concatenate([self.kind, kinds])
            self.hits = np.concatenate([self.hits, np.ones(n, dtype=np.int64)])
            self.misses = np.concatenate([self.misses, np.zeros(n, dtype=np.int64)])
            ids = np.empty(n, dtype=object)
            ids[:] = [f"t{self.next_id + k}" for k in range(n)]
            self.next_id += n
            self.ids = np.concatenate([self.ids, ids])
            meas_kind = np.concatenate([meas_kind, z[nj, 7]])
        # Forget what coasted too long; report what was updated and the confirmed detection tracks coasting.
        det = self.kind == KIND_DETECTED
        alive = np.where(det, self.misses <= p.keep_frames, self.misses <= p.grid_keep_frames)
        if not alive.all():
            for name in ("x", "P", "box", "offset", "kind", "hits", "misses", "ids"):
                setattr(self, name, getattr(self, name)[alive])
            meas_kind, det = meas_kind[alive], det[alive]
        out = (self.misses == 0) | (det & (self.hits >= 2) & (self.misses <= p.coast_frames))
        return self._rows(out, meas_kind), self.ids[out].tolist()

    def _associate(self, z: NDArray[np.float64], zc: NDArray[np.float64], r2: NDArray[np.float64],
                   grid_meas: NDArray[np.bool_]
                   ) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]]:
        """Matched (track, measurement) index pairs and each pair's measurement variance."""
        p = self.params
        T, M = len(self), len(z)
        none = np.empty(0, dtype=np.intp)
        if T == 0 or M == 0:
            return none, none, np.empty(0)
        bl, bw = self.box[:, 2], self.box[:, 3]
        zl, zw = z[:, 2], z[:, 3]
        # A grid box that changed size moved its centre without moving: inflate its variance.
        grow2 = 0.25 * ((zl[None, :] - bl[:, None]) ** 2 + (zw[None, :] - bw[:, None]) ** 2)
        r_pair = r2[None, :] + np.where(grid_meas[None, :], grow2, 0.0)
        S = self.P[:, 0, 0][:, None] + r_pair
        d2 = ((zc[None, :, 0] - self.x[:, None, 0, 0]) ** 2 + (zc[None, :, 1] - self.x[:, None, 0, 1]) ** 2)
        m2 = d2 / S
        near = p.near_frac * np.minimum(bw[:, None], zw[None, :])
        jump = p.max_jump_frac * np.maximum(bl[:, None], zl[None, :]) * (1.0 + self.misses[:, None])
        area_t = np.maximum(bl * bw, 1e-12)[:, None]
        area_z = np.maximum(zl * zw, 1e-12)[None, :]
        ratio = np.maximum(area_t / area_z, area_z / area_t)
        ok = (((m2 <= p.gate_sigmas ** 2) | (d2 <= near * near)) & (d2 <= jump * jump)
              & (ratio <= p.size_ratio))
        cost = m2 + np.where((self.kind[:, None] == KIND_DETECTED) & grid_meas[None, :], p.kind_penalty, 0.0)
        ii, jj = np.nonzero(ok)
        if len(ii):
            order = np.argsort(cost[ii, jj], kind="stable")
            ii, jj = ii[order], jj[order]
            if len(ii) > 1 and (np.bincount(ii).max() > 1 or np.bincount(jj).max() > 1):
                t_used = np.zeros(T, dtype=bool)
                m_used = np.zeros(M, dtype=bool)
                keep = np.zeros(len(ii), dtype=bool)
                for k, (i, j) in enumerate(zip(ii.tolist(), jj.tolist(), strict=True)):
                    if not (t_used[i] or m_used[j]):
                        t_used[i] = m_used[j] = True
                        keep[k] = True
                ii, jj = ii[keep], jj[keep]
        # Second chance: a track and a measurement both left over, each the other's nearest, within the
        # jump gate and of a size: the same object after a manoeuvre the motion model did not foresee (a
        # lane change ending in fewer frames than the filter needs), not a new one.
        t_free = np.ones(T, dtype=bool)
        m_free = np.ones(M, dtype=bool)
        t_free[ii] = False
        m_free[jj] = False
        if t_free.any() and m_free.any():
            loose = (d2 <= jump * jump) & (ratio <= p.size_ratio) & t_free[:, None] & m_free[None, :]
            if loose.any():
                d = np.where(loose, d2, np.inf)
                ti = np.flatnonzero(np.isfinite(d).any(axis=1))
                mj = np.argmin(d[ti], axis=1)
                mutual = np.argmin(d[:, mj], axis=0) == ti
                ii = np.concatenate([ii, ti[mutual]])
                jj = np.concatenate([jj, mj[mutual]])
        return ii, jj, r_pair[ii, jj]

    def _rows(self, out: NDArray[np.bool_], meas_kind: NDArray[np.float64]) -> NDArray[np.float64]:
        idx = np.flatnonzero(out)
        rows = np.empty((len(idx), _NC))
        x, box, mk = self.x[idx], self.box[idx], meas_kind[idx]
        grid_now = mk == KIND_SUPPLEMENTARY  # updated by a grid box now: report the box as measured
        rows[:, 0:2] = np.where(grid_now[:, None], box[:, 0:2], x[:, 0, :] + self.offset[idx])
        rows[:, 2:5] = box[:, 2:5]
        rows[:, 5:7] = x[:, 1, :]
        rows[:, 7] = np.where(np.isnan(mk), self.kind[idx], mk)
        rows[:, 8:10] = x[:, 2, :]
        P = self.P[idx]
        rows[:, 10] = np.sqrt(np.maximum(P[:, 1, 1], 0.0))
        rows[:, 11] = np.sqrt(np.maximum(P[:, 2, 2], 0.0))
        return rows
