"""Domain errors of the calibration package (one-line messages naming the key, frame or value)."""

from __future__ import annotations


class CalibrationError(Exception):
    """Base class of the errors this package raises for bad input."""
