"""The interface every control law implements: what a law is given (``ServoMeasurement``) and how it
is called (``ControlLaw``).

A law maps one ``ServoMeasurement`` (only what the homography gives: no depth, no external pose) to a
raw twist (v_c, w_c); the servo saturates it. Laws may keep state between calls and are reset when a
task starts. The laws themselves, and the registry that builds one by name, are elsewhere
(``wmr_hil.control.laws``): this module imports none of them, so a law's module can import it.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from wmr_hil.kinematics.odometry import OdometryIncrement


class ServoMeasurement(NamedTuple):
    """Everything measurable at one image: the decomposition, eq. (28) and the image points (a
    NamedTuple: the servo builds one per image, at a third of a frozen dataclass's cost).

    theta: rad; q_over_d_star: [q_x, q_y, 0]/d*, n_star: unit normal in F*, both three floats (no law
    here reads them, so the servo builds no array for them); depth_ratio: x_i/x_i* (eq. 28) for the
    law's point i; e_tx, e_ty: e_t/x_i* (eq. 27's brackets); m, m_star: matched normalized points
    (N, 3) in use; point: row of m that is O_i; t: seconds since the task started.

    odometry: the robot's measured motion (wheel odometry) since the previous measurement the law was
    given, with its standard deviations; None when no odometry reached the servo for that whole interval
    (no encoders, stale or missing samples, the first measurement of a task): the law then predicts with
    the twist it sent, and should report that it runs without odometry.
    """

    theta: float
    q_over_d_star: tuple[float, float, float]
    n_star: tuple[float, float, float]
    depth_ratio: float
    e_tx: float
    e_ty: float
    m: NDArray[np.float64]
    m_star: NDArray[np.float64]
    point: int
    t: float
    odometry: OdometryIncrement | None = None


class ControlLaw(Protocol):
    """A kinematic regulator computed from measurable signals only.

    converged: the law's own stop, True once its (filtered) estimate says the goal is held; the servo
    then stands and accepts it only when the views' mean is inside the tolerance by its standard error
    (``visual_servo``: else "not converged: sensor limit"); a law without one keeps it False.

    Optional, read by the servo's safety envelope (``control.envelope``) where a law has them: ``mode``
    (a str naming the law's current mode; one mode lasting too long stops the task) and
    ``estimate_std`` (float, the standard deviation of the law's own goal estimate in units of d* /
    rad, or None; past the envelope's bound the task stops).
    """

    name: str
    converged: bool

    def reset(self) -> None: ...

    def __call__(self, meas: ServoMeasurement) -> tuple[float, float]: ...
