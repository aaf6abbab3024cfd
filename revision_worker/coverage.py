"""Which vehicles a scene with dropped cameras leaves blind. Pure geometry, no middleware.

A camera bridge that dies does not make the scene stale: the fusion goes on with the other cameras and
names the missing ones in the scene's ``dropped``. The obstacles only that camera saw are then simply
absent, and a revision without them is a revision on a world with holes (seen: 10 overlapping pairs in the
half of the track one killed bridge covered, 0 fallbacks). So the worker treats the hole as stale
perception for the vehicles that need it.

A vehicle *needs* the disk around it of radius ``reach + speed x LOOKAHEAD_S`` (reach: its half
diagonal): where it can be within a second, and where anything that can reach it is looked for. It is
blind when some point of that disk lies in a dropped camera's field of view and in no live camera's: the
cameras overlap (by 2 m in the sandbox), so a vehicle another camera still covers keeps its revision. The
disk is tested at ``_RINGS x _SPOKES + 1`` sample points (a hole smaller than the sample spacing, ~a
quarter of the radius, can slip between them; the fields are metres wide).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

__all__ = ["LOOKAHEAD_S", "CameraFields"]

LOOKAHEAD_S = 1.0
_RINGS = 3
_SPOKES = 12


def _unit_disk() -> np.ndarray:
    pts = [(0.0, 0.0)]
    for r in range(1, _RINGS + 1):
        for k in range(_SPOKES):
            a = 2 * math.pi * (k + 0.5 * (r % 2)) / _SPOKES
            pts.append((r / _RINGS * math.cos(a), r / _RINGS * math.sin(a)))
    return np.array(pts)


_DISK = _unit_disk()


class CameraFields:
    """The map's camera fields of view (world rectangles), by camera id."""

    def __init__(self, cameras: Iterable[Mapping[str, Any]]) -> None:
        self.fields: dict[str, tuple[float, float, float, float]] = {}
        for c in cameras:
            self.fields[str(c["id"])] = (float(c["x_min_m"]), float(c["y_min_m"]), float(c["x_max_m"]),
                                         float(c["y_max_m"]))

    def _inside(self, cams: Iterable[str], pts: np.ndarray) -> np.ndarray:
        hit = np.zeros(len(pts), dtype=bool)
        for cam in cams:
            f = self.fields.get(cam)
            if f is not None:
                hit |= (pts[:, 0] >= f[0]) & (pts[:, 0] <= f[2]) & (pts[:, 1] >= f[1]) & (pts[:, 1] <= f[3])
        return hit

    def blind(self, x_m: float, y_m: float, reach_m: float, speed_mps: float, dropped: Iterable[str],
              live: Iterable[str]) -> list[str]:
        """The dropped cameras whose fields the vehicle at (x, y) needs and no live camera covers
        (sorted; empty: it is covered)."""
        dropped = [c for c in dropped if c in self.fields]
        if not dropped:
            return []
        radius = max(0.0, reach_m) + max(0.0, speed_mps) * LOOKAHEAD_S
        pts = np.array([x_m, y_m]) + radius * _DISK
        uncovered = ~self._inside(live, pts)
        return sorted(c for c in dropped if (self._inside([c], pts) & uncovered).any())
