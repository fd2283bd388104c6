"""The exceptions netem raises, each a subclass of the built-in its callers already catch.

``WireError`` is the only exception the codec raises for bad input; its ``reason`` is a short
stable code (see ``fdir.netem.wire.REASONS``) that receivers count by.
"""

from __future__ import annotations


class WireError(ValueError):
    """A payload that is not a valid message. ``reason`` is a stable code, ``detail`` free text."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail

    def __reduce__(self) -> tuple[type[WireError], tuple[str, str]]:
        return (WireError, (self.reason, self.detail))


class NetSpecError(ValueError):
    """A ``--net`` spec or network setting that cannot be understood; names the bad part."""


class ZenohConfigError(ValueError):
    """Zenoh settings that cannot be turned into a session configuration."""


class TransportError(RuntimeError):
    """A transport operation failed (the underlying zenoh error is chained)."""


class TransportClosedError(TransportError):
    """The transport was used after ``close()``; a closed transport cannot be reopened."""


class QueryTimeoutError(TimeoutError):
    """A query got no reply in time."""


class QueryFailedError(TransportError):
    """A query got an error reply, or a reply that is not a message."""
