"""Who is at fault in an ego collision: the RSS-like rule of the SUMO experiment.

The paper counts "at-fault accidents where the ego vehicle should be responsible for the crash" after
Wu et al. (2021), whose exact definition is not available; this is the rule used here, applied to the
*first contact* (rectangles start to overlap) between the ego and one other vehicle:

1. **Crossing conflict** (headings differ by more than ``CROSSING_ANGLE_RAD`` = 40 deg, e.g. cross traffic
   at the junction): right of way decides. Each vehicle's approach link (the SUMO connection it used or is
   about to use at the junction) carries SUMO's ``hasPrio`` flag. The ego is at fault iff its link had no
   priority while the other's had; if neither or both had priority, the ego is at fault iff it is the one
   that drove into the other (the contact point lies ahead of the ego, behind the other's front).
2. **Same direction, rear-end** (the centres are offset mainly along the ego's heading:
   ``|d_lon| >= (L_ego + L_other)/2 - REAR_END_OVERLAP_M``):
   - ego behind (``d_lon > 0``): the ego is at fault (it must keep a safe gap) **unless** the other vehicle
     cut in, i.e. changed lane within the last ``CUT_IN_WINDOW_S`` = 2 s or is still mid lane change;
   - ego in front: the ego is at fault only if it itself cut in within the last 2 s (or is mid lane
     change). Braking hard in its own lane never makes a leader at fault.
3. **Same direction, side contact** (otherwise): the vehicle moving laterally toward the other is at fault.
   The ego is at fault iff its lateral speed toward the other (in the frame of the ego's lane)
   exceeds ``LATERAL_SPEED_MPS`` = 0.3 m/s and is at least the other's lateral speed toward the ego.

Pure function on plain data, testable without SUMO.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

CROSSING_ANGLE_RAD = math.radians(40.0)
CUT_IN_WINDOW_S = 2.0
REAR_END_OVERLAP_M = 1.0
LATERAL_SPEED_MPS = 0.3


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
    link_has_prio: bool | None  # SUMO hasPrio of its junction approach link; None away from a junction


@dataclass(frozen=True)
class Verdict:
    kind: str  # "crossing" | "rear_end_ego_behind" | "rear_end_ego_ahead" | "side"
    ego_at_fault: bool
    reason: str


def _cut_in(p: Party) -> bool:
    return p.changing_lane or p.since_lane_change_s <= CUT_IN_WINDOW_S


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
            return Verdict("crossing", fault, why)
        # Equal rights (or unknown): the one whose front drove into the other. The other is ahead of the
        # ego and the ego is not ahead of the other.
        oc, os_ = math.cos(other.yaw_rad), math.sin(other.yaw_rad)
        other_lon_of_ego = -dx * oc - dy * os_
        fault = d_lon > 0.0 and d_lon >= other_lon_of_ego
        return Verdict("crossing", fault, "equal rights, ego drove into the other" if fault
                       else "equal rights, the other drove into the ego")
    if abs(d_lon) >= 0.5 * (ego.length_m + other.length_m) - REAR_END_OVERLAP_M:
        if d_lon > 0.0:
            if _cut_in(other):
                return Verdict("rear_end_ego_behind", False, "the leader cut in within the last 2 s")
            return Verdict("rear_end_ego_behind", True, "ego hit its leader")
        if _cut_in(ego):
            return Verdict("rear_end_ego_ahead", True, "ego cut in front of the follower within 2 s")
        return Verdict("rear_end_ego_ahead", False, "the follower hit the ego")
    toward = 1.0 if d_lat > 0.0 else -1.0  # direction from the ego to the other, lane-left positive
    ego_toward = ego.lateral_speed_mps * toward
    other_toward = -other.lateral_speed_mps * toward
    fault = ego_toward > LATERAL_SPEED_MPS and ego_toward >= other_toward
    return Verdict("side", fault, f"lateral speed toward the other: ego {ego_toward:.2f} m/s, "
                   f"other {other_toward:.2f} m/s")
