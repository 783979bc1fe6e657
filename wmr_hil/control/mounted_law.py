"""A law for a mounted camera: the law is given what a level camera at the rotation centre would measure.

Every law here (fang2002's eq. 27, polar_fov) is written for the paper's camera, which is the unicycle.
A camera ``forward`` of the axle is not: a turn moves it sideways by w forward (docs/mount.md, eq. M5).
``AxleCameraLaw`` hands its law the measurement of the virtual level camera at the axle
(``kinematics.camera_offset.axle_view``, eqs. M6-M9) instead: the same theta and n*, its own points,
depth ratios, q/d* and e_t. Its wheels are under it, so eq. (24) and Theorem 1 hold for it as the paper
states them, and it is at its taught pose exactly when the real camera is (the mount is rigid: eq. M6
gives e_r = 0 with theta = 0 iff e_t = 0). The scale it needs, o/d*, comes from d* in metres: the
teach's baseline measures it with the odometry's scale (``geometry.baseline_normal``).

``mounted_servo`` builds the servo for a mount: the taught image as the level camera sees it
(``geometry.mount.level_view``), and the law wrapped when the mount has a horizontal offset and d* is
known. The servo's own checks (convergence, envelope) stay on the real camera's errors, which agree
with the axle's at the goal.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

from numpy.typing import ArrayLike

from wmr_hil.control.fang2002 import scaled_translation_error
from wmr_hil.control.law import ControlLaw, ServoMeasurement
from wmr_hil.control.laws import make_law
from wmr_hil.control.visual_servo import ServoConfig, VisualServo
from wmr_hil.errors import ConfigError, GeometryError
from wmr_hil.geometry.baseline_normal import TaughtNormal
from wmr_hil.geometry.mount import Mount
from wmr_hil.kinematics.camera_offset import axle_view

log = logging.getLogger("wmr_hil.mount")


class AxleCameraLaw:
    """``law`` run on the virtual level camera at the axle, the camera ``offset_over_d_star`` ahead/left of it.

    offset_over_d_star: [forward, left] / d* (d*: the level camera's distance to the target's plane at
    the goal, m). A view the virtual camera cannot form (eq. M8 behind it) gives a zero twist.
    """

    def __init__(self, law: ControlLaw, offset_over_d_star: tuple[float, float]) -> None:
        self.inner = law
        self.offset_over_d_star = offset_over_d_star
        self.name = law.name

    @property
    def converged(self) -> bool:
        return self.inner.converged

    @property
    def mode(self) -> str:
        return str(getattr(self.inner, "mode", ""))

    @property
    def estimate_std(self) -> float | None:
        return getattr(self.inner, "estimate_std", None)

    def reset(self) -> None:
        self.inner.reset()

    def __call__(self, meas: ServoMeasurement) -> tuple[float, float]:
        try:
            view = axle_view(meas.m, meas.m_star, meas.theta, meas.n_star, meas.q_over_d_star, self.offset_over_d_star)
        except GeometryError:
            return 0.0, 0.0
        i = meas.point
        ratio = float(view.depth_ratio[i])
        e_tx, e_ty = scaled_translation_error(meas.theta, ratio, float(view.m[i, 1]), float(view.m_star[i, 1]))
        return self.inner(
            meas._replace(
                q_over_d_star=view.q_over_d_star, depth_ratio=ratio, e_tx=e_tx, e_ty=e_ty, m=view.m, m_star=view.m_star
            )
        )


def offset_law(config: ServoConfig, mount: Mount, d_star: float | None) -> ControlLaw | None:
    """The law for ``mount``: None (the servo builds its own) for a camera on the axle; else the
    configured law on the virtual axle camera, when d* (m) is known. Without d* the camera is taken as the
    unicycle (logged: a forward offset then perturbs eq. 24 by w f, docs/mount.md)."""
    if mount.forward == 0.0 and mount.left == 0.0:
        return None
    if d_star is None or not d_star > 0.0:
        log.warning(
            "[mount] the camera is %.3f m ahead and %.3f m left of the axle, but d* is not known (teach with a"
            " baseline): the laws take the camera as the unicycle",
            mount.forward, mount.left,
        )  # fmt: skip
        return None
    law = make_law(config.law, config.law_params)
    return AxleCameraLaw(law, (mount.forward / d_star, mount.left / d_star))


def mounted_servo(
    ids_star: Sequence[int],
    m_star: ArrayLike,
    config: ServoConfig,
    mount: Mount,
    taught_normal: TaughtNormal | None = None,
) -> VisualServo:
    """The servo for a camera on ``mount``, given the taught points as the level camera sees them
    (``geometry.mount.level_view``, the conversion every caller makes), with the law of ``offset_law``.
    The default mount builds exactly ``VisualServo(ids_star, m_star, config, taught_normal=taught_normal)``."""
    if config.point not in ids_star:
        raise ConfigError(f"[controller] point {config.point} is not among the taught points {list(ids_star)}")
    d_star = taught_normal.d_star if taught_normal is not None else None
    law = None if mount.is_paper else offset_law(config, mount, d_star)
    return VisualServo(ids_star, m_star, config, law=law, taught_normal=taught_normal)
