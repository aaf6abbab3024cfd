"""The h = 0 outline of eq. (bf) around one vehicle, for each nearby obstacle (pure numpy).

In the ego frame frozen at the ego's heading, eq. (bf) is ``h = sqrt(d_lon^2/l_lon^2 + d_lat^2/l_lat^2) - 1``
with ``d`` the obstacle centre. The set ``h = 0`` is therefore the ellipse of semi-axes ``l_lon`` (along the
ego's heading) and ``l_lat`` centred on the ego: an obstacle whose centre is outside its ellipse has
``h > 0``, and ``h >= 0`` guarantees the rectangles do not overlap. The axes depend on both shapes and the
relative heading, so each obstacle has its own ellipse. They come from the revision core
(:func:`revisor.geometry.ellipse_axes`,
 with the core's default margin ``DEFAULT_MARGIN_RATIO``) so the dashboard draws
exactly the barrier the QP enforces.

Consumes: the ego pose and size, obstacle rectangles (dicts with x_m, y_m, yaw_rad, length_m, width_m).
Produces: (K, M, 2) closed polylines in world coordinates and (K,) barrier values, and line segments.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from revisor.geometry import DEFAULT_MARGIN_RATIO, ellipse_axes


def barrier_ellipses(ego_x_m: float, ego_y_m: float, ego_yaw_rad: float, ego_length_m: float,
                     ego_width_m: float, obstacles: Sequence[dict[str, float]], *, points: int = 48,
                     margin_ratio: float = DEFAULT_MARGIN_RATIO) -> tuple[np.ndarray, np.ndarray]:
    """``(outlines, h)``: (K, points + 1, 2) closed world polylines of h = 0 and eq. (bf)'s h per obstacle."""
    k = len(obstacles)
    if k == 0:
        return np.zeros((0, points + 1, 2)), np.zeros(0)
    obs = np.array([[o["x_m"], o["y_m"], o["length_m"], o["width_m"], o["yaw_rad"]] for o in obstacles],
                   dtype=np.float64)
    if not np.all(np.isfinite(obs)) or not all(np.isfinite((ego_x_m, ego_y_m, ego_yaw_rad))):
        raise ValueError("non-finite ego or obstacle pose")
    l_lon, l_lat = ellipse_axes(ego_length_m, ego_width_m, obs[:, 2], obs[:, 3], obs[:, 4] - ego_yaw_rad,
                                margin_ratio * ego_length_m)
    c, s = np.cos(ego_yaw_rad), np.sin(ego_yaw_rad)
    t = np.linspace(0.0, 2.0 * np.pi, points + 1)
    lon = l_lon[:, None] * np.cos(t)[None, :]  # ego-frame offsets of the obstacle centre where h = 0
    lat = l_lat[:, None] * np.sin(t)[None, :]
    outlines = np.stack([ego_x_m + c * lon - s * lat, ego_y_m + s * lon + c * lat], axis=-1)
    rx, ry = obs[:, 0] - ego_x_m, obs[:, 1] - ego_y_m
    d_lon, d_lat = c * rx + s * ry, c * ry - s * rx
    h = np.sqrt((d_lon / l_lon) ** 2 + (d_lat / l_lat) ** 2) - 1.0
    return outlines, h


def polylines_to_segments(polylines: np.ndarray) -> np.ndarray:
    """(K, M, 2) polylines -> (K * (M - 1), 2, 2) line segments."""
    if polylines.size == 0:
        return np.zeros((0, 2, 2))
    return np.stack([polylines[:, :-1], polylines[:, 1:]], axis=2).reshape(-1, 2, 2)
