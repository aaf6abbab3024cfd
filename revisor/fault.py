"""Who is at fault in an ego collision: the one RSS-like rule of every report (the SUMO experiment, the
scenario suite, the encounter testbed).

The paper counts "at-fault accidents where the ego vehicle should be responsible for the crash" after
Wu et al. (2021), whose exact definition is not available; this is the rule used here, applied to the
*first contact* (rectangles start to overlap) between the ego and one other vehicle. ``dyaw`` is the
difference of the two headings, ``d_lon``/``d_lat`` the other's centre in the ego's frame, lateral speeds
are along the left normal of the ego's lane:

1. **Right of way** (``|dyaw| > CROSSING_ANGLE_RAD`` = 40 deg and both vehicles on a junction approach
   link whose SUMO ``hasPrio`` flag is known and differs): the ego is at fault iff its link had no
   priority.
2. **Head-on** (``|dyaw| > HEAD_ON_ANGLE_RAD`` = 140 deg, opposite directions), decided by the first of:

   a. exactly one of the two is known to be **outside its own direction's lanes** (its body reaches more
      than ``OUTSIDE_LANES_TOLERANCE_M`` = 0.2 m beyond the lanes its direction of travel owns,
      ``Party.outside_own_lanes``; the other is inside or unknown): that one is at fault;
   b. one **moved laterally into the other**: the ego is at fault iff its lateral speed toward the other
      exceeds ``LATERAL_SPEED_MPS`` = 0.3 m/s and is at least the other's; the other is at fault iff its
      lateral speed toward the ego exceeds 0.3 m/s and the ego's;
   c. otherwise (neither left its lanes nor moved sideways, or both did alike): the faster vehicle drove
      into the other; the ego is at fault iff its speed exceeds the other's (a car standing in the ego's
      lane against the traffic is hit by the ego's fault, as any stopped obstacle ahead).
3. **Crossing** (40 deg < ``|dyaw|`` <= 140 deg, equal or unknown rights): the one whose front drove into
   the other; the ego is at fault iff the other lies ahead of the ego (``d_lon > 0``) and the ego lies no
   further ahead of the other.
4. **Same direction, rear-end** (``|d_lon| >= (L_ego + L_other)/2 - REAR_END_OVERLAP_M``):
   - ego behind (``d_lon > 0``): the ego is at fault (it must keep a safe gap) **unless** the other vehicle
     cut in, i.e. changed lane within the last ``CUT_IN_WINDOW_S`` = 2 s or is still mid lane change;
   - ego in front: the ego is at fault only if it itself cut in within the last 2 s (or is mid lane
     change). Braking hard in its own lane never makes a leader at fault.
   A cut-in is a lane change into the other's lane: where both parties' lanes are known
   (``Party.lane``, ``Party.lane_before``), a move out of the other's lane (it left the lane the other is
   in, or it has been in the other's lane since before the window and is now leaving it) is none: the one
   behind in that lane had it ahead all along.
5. **Same direction, side contact** (otherwise): the vehicle moving laterally toward the other is at fault.
   The ego is at fault iff its lateral speed toward the other exceeds ``LATERAL_SPEED_MPS`` = 0.3 m/s and
   is at least the other's lateral speed toward the ego.

The lane information a world gives the rule (:class:`Party`): ``since_lane_change_s`` (time since the lane
index last changed), ``changing_lane`` and ``lateral_speed_mps``. A world with a Frenet road (the scenario
suite, the encounters) derives them from a vehicle's lateral offset history on the road with
:func:`lane_facts`: the lanes are the intervals between the road's edges and its lane lines, and a vehicle
changes lanes while its body straddles one of them (:func:`straddles_line`) and it moves sideways faster
than ``LATERAL_SPEED_MPS``. A SUMO world reads the lane ids and the times of their changes from SUMO, and
asks the same of the ego's body (straddling a lane line of its lane, moving toward the other, into whose
lane its planner steers).

Pure functions on plain data: no role, no middleware.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

__all__ = ["CROSSING_ANGLE_RAD", "CUT_IN_WINDOW_S", "HEAD_ON_ANGLE_RAD", "LATERAL_SPEED_MPS",
           "LATERAL_WINDOW_S", "OUTSIDE_LANES_TOLERANCE_M", "REAR_END_OVERLAP_M", "LaneFacts", "Party",
           "Verdict", "classify", "lane_facts", "outside_lanes", "straddles_line"]

CROSSING_ANGLE_RAD = math.radians(40.0)
HEAD_ON_ANGLE_RAD = math.radians(140.0)
CUT_IN_WINDOW_S = 2.0
REAR_END_OVERLAP_M = 1.0
LATERAL_SPEED_MPS = 0.3
OUTSIDE_LANES_TOLERANCE_M = 0.2
#: :func:`lane_facts` takes the lateral speed as the offset's change over this much of the history.
LATERAL_WINDOW_S = 0.2


@dataclass(frozen=True)
class Party:
    """One vehicle at the moment of first contact."""

    x_m: float
    y_m: float
    yaw_rad: float
    length_m: float
    width_m: float
    lateral_speed_mps: float  # velocity component along the left normal of the ego's lane
    since_lane_change_s: float  # time since its last lane change (inf if none seen)
    changing_lane: bool  # a lane change is in progress
    link_has_prio: bool | None = None  # SUMO hasPrio of its junction approach link; None away from a junction
    outside_own_lanes: bool | None = None  # body beyond its own direction's lanes (rule 2a); None: unknown
    speed_mps: float = 0.0  # along its heading (rule 2c)
    # Rule 4's cut-in is a lane change *into the other's lane*. The lane its centre is in now, and the one it
    # was in before its last lane change (ids comparable between the two parties; None: unknown, and then
    # any lane change within the window counts, as before these were known).
    lane: str | None = None
    lane_before: str | None = None


@dataclass(frozen=True)
class Verdict:
    kind: str  # "crossing" | "head_on" | "rear_end_ego_behind" | "rear_end_ego_ahead" | "side"
    ego_at_fault: bool
    reason: str


def _cut_in(p: Party, other: Party) -> bool:
    """``p`` cut in in front of (or behind) ``other``: a lane change in progress or within the window, unless
    the lanes show it was a move *out of* the other's lane: it left the lane the other is in, or it has
    been in the other's lane since before the window and is now leaving it. (Encounters hard_brake #117,
    #1102, #1378: the ego swerved from its lane toward the next, stopped with its centre a few centimetres
    over the lane line, and the follower in the ego's own lane ran into it. It was called the ego's
    cut-in, though the follower had been behind it in that lane all along.) The move out counts only for a
    lane change within the window: one that is mid lane change now, long after it left the other's lane, is
    on a new manoeuvre, and one coming back toward the other's lane is a cut-in (SUMO seed 15: a car that had
    left the ego's lane long before swerved back into it right in front of the ego and braked; its old lane
    change was read as "moving out", and the ego was blamed for hitting its leader)."""
    recent = p.since_lane_change_s <= CUT_IN_WINDOW_S
    if not (p.changing_lane or recent):
        return False
    if p.lane is None or other.lane is None:
        return True
    if recent and p.lane_before is not None and p.lane_before == other.lane and p.lane != other.lane:
        return False  # its lane change within the window left the other's lane
    return not (p.lane == other.lane and p.since_lane_change_s > CUT_IN_WINDOW_S)


def _toward(ego: Party, other: Party, d_lat: float) -> tuple[float, float]:
    """Lateral speeds toward each other (ego's, other's), in the frame of the ego's lane."""
    toward = 1.0 if d_lat > 0.0 else -1.0  # direction from the ego to the other, lane-left positive
    return ego.lateral_speed_mps * toward, -other.lateral_speed_mps * toward


def _head_on(ego: Party, other: Party, d_lat: float) -> Verdict:
    e_out, o_out = ego.outside_own_lanes, other.outside_own_lanes
    if e_out is not None and o_out is not None and e_out != o_out:
        return Verdict("head_on", e_out, "ego outside its direction's lanes" if e_out
                       else "the other outside its direction's lanes")
    if e_out is True and o_out is None:
        return Verdict("head_on", True, "ego outside its direction's lanes")
    if o_out is True and e_out is None:
        return Verdict("head_on", False, "the other outside its direction's lanes")
    ego_toward, other_toward = _toward(ego, other, d_lat)
    speeds = f"ego {ego_toward:.2f} m/s, other {other_toward:.2f} m/s"
    if ego_toward > LATERAL_SPEED_MPS and ego_toward >= other_toward:
        return Verdict("head_on", True, f"ego moved sideways into the other ({speeds})")
    if other_toward > LATERAL_SPEED_MPS and other_toward > ego_toward:
        return Verdict("head_on", False, f"the other moved sideways into the ego ({speeds})")
    fault = ego.speed_mps > other.speed_mps
    return Verdict("head_on", fault, f"neither left its lanes nor moved sideways: the faster drove into the "
                   f"other (ego {ego.speed_mps:.1f} m/s, other {other.speed_mps:.1f} m/s)")


def classify(ego: Party, other: Party) -> Verdict:
    """The rule of the module docstring."""
    dx, dy = other.x_m - ego.x_m, other.y_m - ego.y_m
    c, s = math.cos(ego.yaw_rad), math.sin(ego.yaw_rad)
    d_lon, d_lat = dx * c + dy * s, -dx * s + dy * c
    dyaw = math.remainder(other.yaw_rad - ego.yaw_rad, math.tau)
    if abs(dyaw) > CROSSING_ANGLE_RAD:
        if ego.link_has_prio is not None and other.link_has_prio is not None and \
                ego.link_has_prio != other.link_has_prio:
            fault = not ego.link_has_prio
            why = "ego had no right of way" if fault else "other had no right of way"
            return Verdict("head_on" if abs(dyaw) > HEAD_ON_ANGLE_RAD else "crossing", fault, why)
        if abs(dyaw) > HEAD_ON_ANGLE_RAD:
            return _head_on(ego, other, d_lat)
        # Equal rights (or unknown): the one whose front drove into the other. The other is ahead of the
        # ego and the ego is not ahead of the other.
        oc, os_ = math.cos(other.yaw_rad), math.sin(other.yaw_rad)
        other_lon_of_ego = -dx * oc - dy * os_
        fault = d_lon > 0.0 and d_lon >= other_lon_of_ego
        return Verdict("crossing", fault, "equal rights, ego drove into the other" if fault
                       else "equal rights, the other drove into the ego")
    if abs(d_lon) >= 0.5 * (ego.length_m + other.length_m) - REAR_END_OVERLAP_M:
        if d_lon > 0.0:
            if _cut_in(other, ego):
                return Verdict("rear_end_ego_behind", False, "the leader cut in within the last 2 s")
            return Verdict("rear_end_ego_behind", True, "ego hit its leader")
        if _cut_in(ego, other):
            return Verdict("rear_end_ego_ahead", True, "ego cut in front of the follower within 2 s")
        return Verdict("rear_end_ego_ahead", False, "the follower hit the ego")
    ego_toward, other_toward = _toward(ego, other, d_lat)
    fault = ego_toward > LATERAL_SPEED_MPS and ego_toward >= other_toward
    return Verdict("side", fault, f"lateral speed toward the other: ego {ego_toward:.2f} m/s, "
                   f"other {other_toward:.2f} m/s")


# ----------------------------------------------------------------------------------------------------------
# Lane information from a lateral offset history (worlds with a Frenet road)
# ----------------------------------------------------------------------------------------------------------


class LaneFacts(NamedTuple):
    since_lane_change_s: float  # inf: its lane never changed in the history
    changing_lane: bool
    lateral_speed_mps: float  # d's rate, left positive
    lane: str | None = None  # the lane its centre is in now (the interval's index), None: unknown
    lane_before: str | None = None  # ... before its last lane change (None: no change in the history)


def lane_facts(t_s: Sequence[float], d_m: Sequence[float], boundaries_m: Sequence[float],
               half_width_m: float) -> LaneFacts:
    """A vehicle's :class:`Party` lane information from its lateral offsets ``d_m`` (left positive) on its
    road at the ascending times ``t_s`` (the last sample is the moment judged).

    ``boundaries_m``: the road's edges and lane lines (any order); the lanes are the intervals between
    them (and the two outsides), a lane change is the centre entering another interval. ``lateral_speed``:
    the change of ``d`` over the last :data:`LATERAL_WINDOW_S` of the history (0 with a single sample);
    ``changing_lane``: the body (``d +- half_width_m``) straddles a boundary while moving sideways faster
    than :data:`LATERAL_SPEED_MPS`.
    """
    t = np.asarray(t_s, dtype=np.float64)
    d = np.asarray(d_m, dtype=np.float64)
    if t.shape != d.shape or t.ndim != 1 or not len(t):
        raise ValueError(f"t_s and d_m must be two equally long non-empty sequences, got {t.shape}, "
                         f"{d.shape}")
    bounds = np.sort(np.asarray(boundaries_m, dtype=np.float64))
    lane = np.searchsorted(bounds, d)
    changed = np.flatnonzero(np.diff(lane) != 0)
    since = math.inf if not len(changed) else float(t[-1] - t[int(changed[-1]) + 1])
    k = int(np.searchsorted(t, t[-1] - LATERAL_WINDOW_S - 1e-9))
    k = min(k, len(t) - 2) if len(t) > 1 else 0
    lat_v = 0.0 if len(t) == 1 or t[-1] <= t[k] else float((d[-1] - d[k]) / (t[-1] - t[k]))
    straddles = straddles_line(float(d[-1]), half_width_m, bounds)
    before = None if not len(changed) else str(int(lane[int(changed[-1])]))
    return LaneFacts(since, straddles and abs(lat_v) > LATERAL_SPEED_MPS, lat_v, str(int(lane[-1])), before)


def straddles_line(d_m: float, half_width_m: float, boundaries_m: Sequence[float]) -> bool:
    """Whether a body centred at lateral offset ``d_m`` with ``half_width_m`` reaches across one of the
    lane lines or edges ``boundaries_m``: the body half of :attr:`Party.changing_lane` (the other half is
    moving sideways faster than :data:`LATERAL_SPEED_MPS`). The heading's swing of the corners is not
    counted: a car turned a little inside its lane is not yet changing lanes."""
    b = np.asarray(boundaries_m, dtype=np.float64)
    return bool(np.any(np.abs(b - d_m) < half_width_m))


def outside_lanes(d_extent_m: tuple[float, float], lanes_m: tuple[float, float] | None) -> bool | None:
    """Whether a body spanning ``d_extent_m`` = (lowest, highest) lateral offset reaches more than
    :data:`OUTSIDE_LANES_TOLERANCE_M` beyond the lanes ``lanes_m`` = (right edge, left edge) its direction
    owns (``None``: unknown)."""
    if lanes_m is None:
        return None
    lo, hi = d_extent_m
    return lo < lanes_m[0] - OUTSIDE_LANES_TOLERANCE_M or hi > lanes_m[1] + OUTSIDE_LANES_TOLERANCE_M
