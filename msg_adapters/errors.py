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
