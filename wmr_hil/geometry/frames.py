"""The one place where OpenCV's camera frame meets the paper's frame.

OpenCV: x right, y down, z forward (optical axis); normalized image point (x/z, y/z).
Paper (Fang et al. 2002, Sec. 2, Fig. 1): X forward on the optical axis, Y left along the wheel axis,
Z up; normalized point m = [1, y/x, z/x] (eq. 2).

So X_paper = z_cv, Y_paper = -x_cv, Z_paper = -y_cv, i.e. P_paper = C @ p_cv with

    C = [[0, 0, 1],
         [-1, 0, 0],
         [0, -1, 0]]

Every other module works in one frame only and calls these functions to cross.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: Rotation taking OpenCV camera coordinates to the paper's camera coordinates.
C_PAPER_FROM_OPENCV: NDArray[np.float64] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
C_PAPER_FROM_OPENCV.setflags(write=False)


def paper_from_opencv(p_cv: ArrayLike) -> NDArray[np.float64]:
    """3D point(s) (..., 3) from OpenCV's camera frame to the paper's: [X, Y, Z] = [z, -x, -y]."""
    p = np.asarray(p_cv, dtype=float)
    return np.stack([p[..., 2], -p[..., 0], -p[..., 1]], axis=-1)


def opencv_from_paper(p_paper: ArrayLike) -> NDArray[np.float64]:
    """3D point(s) (..., 3) from the paper's camera frame to OpenCV's: [x, y, z] = [-Y, -Z, X]."""
    p = np.asarray(p_paper, dtype=float)
    return np.stack([-p[..., 1], -p[..., 2], p[..., 0]], axis=-1)


def m_from_opencv_normalized(xy: ArrayLike) -> NDArray[np.float64]:
    """Paper normalized points m = [1, y/x, z/x] (eq. 2), shape (N, 3), from OpenCV (x/z, y/z), (N, 2).

    m_y = Y/X = -x_cv/z_cv and m_z = Z/X = -y_cv/z_cv.
    """
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    m = np.empty((xy.shape[0], 3))
    m[:, 0] = 1.0
    m[:, 1] = -xy[:, 0]
    m[:, 2] = -xy[:, 1]
    return m


def m_rows_from_opencv_normalized(xy: Iterable[tuple[float, float]]) -> list[tuple[float, float, float]]:
    """``m_from_opencv_normalized`` in plain floats, one (1, m_y, m_z) row per (x/z, y/z) pair: for the
    3-16 points of a frame numpy's per-call overhead costs more than the arithmetic."""
    return [(1.0, -x, -y) for x, y in xy]


def opencv_normalized_from_m(m: ArrayLike) -> NDArray[np.float64]:
    """OpenCV normalized points (x/z, y/z), (N, 2), from paper normalized points m, (N, 3)."""
    m = np.asarray(m, dtype=float).reshape(-1, 3)
    return np.stack([-m[:, 1] / m[:, 0], -m[:, 2] / m[:, 0]], axis=-1)


def rotation_opencv_from_paper(R_paper: ArrayLike) -> NDArray[np.float64]:
    """A rotation expressed in the paper's frame, re-expressed in OpenCV's frame: C^T R C."""
    return C_PAPER_FROM_OPENCV.T @ np.asarray(R_paper, dtype=float) @ C_PAPER_FROM_OPENCV


def rotation_paper_from_opencv(R_cv: ArrayLike) -> NDArray[np.float64]:
    """A rotation expressed in OpenCV's frame, re-expressed in the paper's frame: C R C^T."""
    return C_PAPER_FROM_OPENCV @ np.asarray(R_cv, dtype=float) @ C_PAPER_FROM_OPENCV.T
