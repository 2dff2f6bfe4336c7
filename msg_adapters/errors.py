"""Errors raised by the message adapters (all are ValueError/LookupError subclasses, so callers can catch broadly)."""

from __future__ import annotations


class UnsupportedEncodingError(ValueError):
    """An image (or compressed image) encoding this package cannot convert."""

    def __init__(self, encoding: str, supported: tuple[str, ...] | list[str], what: str = "image") -> None:
        self.encoding = encoding
        self.supported = tuple(supported)
        super().__init__(f"{what} encoding {encoding!r} is not supported; supported: {', '.join(self.supported)}")


class UnknownMessageTypeError(LookupError):
    """A ROS message type whose .msg definition is neither installed nor built in."""

    def __init__(self, type_name: str, searched: list[str]) -> None:
        self.type_name = type_name
        self.searched = list(searched)
        where = ", ".join(self.searched) if self.searched else "(no share directories found)"
        super().__init__(f"no message definition for {type_name!r}: not built in and no .msg file under {where}")


class CameraModelError(ValueError):
    """A CameraInfo (or CameraModel) that does not describe a usable camera."""


class UnsupportedDistortionModelError(CameraModelError):
    """A distortion model with non-zero coefficients that this package cannot undistort."""

    def __init__(self, model: str, supported: tuple[str, ...] | list[str]) -> None:
        self.model = model
        self.supported = tuple(supported)
        super().__init__(
            f"CameraInfo distortion_model {model!r} is not supported; supported: {', '.join(self.supported)} "
            "(any model name is accepted when d is empty or all zero)"
        )


class InvalidCalibrationError(CameraModelError):
    """A calibration field (k, d, r, p, width, height) with values no camera can have: NaN/inf, focal lengths
    <= 0, a rotation that is not one, or a coefficient count the distortion model does not have."""

    def __init__(self, field: str, problem: str) -> None:
        self.field = field
        self.problem = problem
        super().__init__(f"CameraInfo {field}: {problem}")
