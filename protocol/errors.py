"""The one error tree of skyflock.

Our own bad input (a scenario file, a CLI flag) raises a `ConfigError` that names the field's
path and the value. A peer's bad message is a `PeerMessageError`: the receiver drops it, counts it
and logs it at a limited rate; it never reaches the control loop. Library exceptions are mapped
to these at the one boundary module that uses the library.
"""

from __future__ import annotations

__all__ = ["ConfigError", "PeerMessageError", "SkyflockError"]


class SkyflockError(Exception):
    """Root of every error skyflock raises on purpose."""


class ConfigError(SkyflockError, ValueError):
    """A user-supplied value is wrong: names the path of the field, what was expected, what came.

    >>> str(ConfigError("scenario.agents.count", "int in [1, 100000]", "ten"))
    "scenario.agents.count: expected int in [1, 100000], got 'ten'"
    """

    def __init__(self, path: str, expected: str, got: object) -> None:
        self.path = path
        self.expected = expected
        self.got = got
        super().__init__(f"{path}: expected {expected}, got {got!r}")


class PeerMessageError(SkyflockError):
    """A message from a peer could not be used; `reason` is a short counter key."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)
