"""perception_bridge: the camera side of Revisor.

Consumes what the (simulated) BEV cameras see: detected vehicle boxes ``[x_m, y_m, length_m,
width_m, yaw_rad]`` and an occupancy grid (``grid[row, col]`` non-zero = occupied, cell side
``resolution_m``, world corner of cell (0, 0) at ``origin_xy_m``).

Produces the supplementary boxes of the paper's "Perception Data Conversion" (covered cells removed
-> single-linkage clusters -> convex hull -> minimum-area rectangle), once per frame; the obstacle
input of the CBF is the detected boxes plus these. See :mod:`perception_bridge.conversion` for the
algorithm and the conventions.

Parameters of :func:`supplement`: ``resolution_m`` (cell side, m), ``origin_xy_m`` (m), and
``link_distance_m`` (m; cells whose centres are at most this far apart join one cluster; default
``1.01 * sqrt(2) * resolution_m``, the 8-neighbourhood).

This package's pure core imports no middleware: ``import perception_bridge`` works without zenoh.
"""

from perception_bridge.conversion import supplement

__all__ = ["supplement"]
