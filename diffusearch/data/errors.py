"""Errors raised by the CommonRoad loader."""

from __future__ import annotations


class ScenarioFormatError(ValueError):
    """A scenario file that cannot be used: truncated, not CommonRoad 2020a, or bad states.

    Attributes:
        path: the offending file.
        reason: why it was rejected (one line).
    """

    def __init__(self, path, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")
