"""The project's exception tree.

Each class also inherits the builtin it refines, so callers that only know the builtin still catch it::

    WmrError
    ├── ConfigError(ValueError)             bad scenario / config file, unknown key, wrong type
    ├── GeometryError(ValueError)           the image points cannot give a homography
    │   ├── TooFewPointsError               fewer than 3 usable correspondences
    │   ├── NonFiniteInputError             NaN or infinity in the points
    │   ├── CollinearPointsError            the desired points lie on one image line
    │   ├── PointAtCameraHeightError        m_iz* ~ 0: eq. (15) gives no depth ratio
    │   ├── PointBehindCameraError          x_i <= 0 or the two views disagree on the side
    │   └── DegenerateHomographyError       decomposition impossible or ambiguous
    ├── CalibrationError(ValueError)        camera calibration views too few or a bad fit
    ├── CommandError(ValueError)            a velocity command not finite or beyond the protocol
    ├── MessageError(ValueError)            a wire payload failed validation
    ├── DeviceError(OSError)                a camera / CAN device is missing, busy or failed
    │   └── EndOfStreamError                a video file or recording played to its end
    └── LifecycleError(RuntimeError)        a command given in the wrong lifecycle state
"""


class WmrError(Exception):
    """Root of every error raised by wmr-hil."""


class ConfigError(WmrError, ValueError):
    """A configuration or scenario value is missing, unknown, mistyped or out of range."""


class GeometryError(WmrError, ValueError):
    """The image measurements do not determine the planar homography."""


class TooFewPointsError(GeometryError):
    """Fewer than the 3 correspondences that eqs. (16)-(17) need."""


class NonFiniteInputError(GeometryError):
    """A coordinate is NaN or infinite."""


class CollinearPointsError(GeometryError):
    """The desired image points are (nearly) collinear: eqs. (16)-(17) are rank deficient."""


class PointAtCameraHeightError(GeometryError):
    """A point lies (nearly) at camera height, m_iz* ~ 0, so eq. (15) cannot give x_i*/x_i."""


class PointBehindCameraError(GeometryError):
    """A point is behind the camera (x_i <= 0), or the views disagree on which side it is."""


class DegenerateHomographyError(GeometryError):
    """The homography admits no physically valid decomposition, or several that cannot be told apart."""


class CalibrationError(WmrError, ValueError):
    """The views do not determine the intrinsics well enough (too few, or a bad fit)."""


class CommandError(WmrError, ValueError):
    """A velocity command is not finite or is beyond what the protocol can carry; it was dropped."""


class MessageError(WmrError, ValueError):
    """A wire payload has the wrong version or size, or carries a non-finite or out-of-range value."""


class DeviceError(WmrError, OSError):
    """A hardware device is missing, busy or failed."""


class EndOfStreamError(DeviceError):
    """The source has no more frames, for good: a video file or a recording played to its end."""


class LifecycleError(WmrError, RuntimeError):
    """An operation was requested in a lifecycle state that does not allow it."""
