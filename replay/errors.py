"""Domain errors of the replay package (one-line messages naming the file, topic or field)."""

from __future__ import annotations


class ReplayError(Exception):
    """Base class of the errors this package raises for bad input."""


class LogReadError(ReplayError):
    """A log file cannot be opened or decoded (truncated, corrupt, unknown format)."""


class TopicError(ReplayError):
    """A required topic is missing or ambiguous."""
