"""A dot board and cameras shared by the camera-side tests (vision, sim camera, teach)."""

from __future__ import annotations

import numpy as np

from wmr_hil.geometry.camera import Intrinsics

#: The scenario default's four points (a wall 2 m ahead), F* paper frame.
POINTS = np.array([(2.0, 0.3, 0.2), (2.0, -0.3, 0.25), (2.0, 0.05, -0.3), (2.0, -0.2, -0.2)])
#: Nine points on a tilted plane (not a wall; normal ~ (1, 0.2, 0.1)), irregularly placed: a regular
#: grid seen with a column out of view is ambiguous (a shift by one column explains it as well).
_YZ_9 = [
    (-0.35, -0.25),
    (-0.31, 0.04),
    (-0.37, 0.21),
    (0.02, -0.27),
    (-0.04, 0.0),
    (0.05, 0.24),
    (0.3, -0.2),
    (0.22, 0.02),
    (0.34, 0.22),
]
POINTS_9 = np.array([(2.0 - 0.2 * y - 0.1 * z, y, z) for y, z in _YZ_9])
VGA = Intrinsics(600.0, 600.0, 320.0, 240.0, 640, 480)
SMALL = Intrinsics(250.0, 250.0, 130.0, 130.0, 260, 260)
RADIUS = 0.03
