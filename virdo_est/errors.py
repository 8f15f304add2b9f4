"""Domain errors of the virdo_est package.

Every error a user can cause (a bad file, a bad option, a bad array) is raised as a subclass of
:class:`VirdoError` with a one-line message that names the file, field or value; the CLI prints that
line and exits with status 1, never a traceback.
"""

from __future__ import annotations


class VirdoError(Exception):
    """Base class of the errors this package raises for bad input."""


class ModelFileError(VirdoError):
    """A model file is missing, corrupt, truncated, of another format version, or not a safetensors file."""


class DatasetError(VirdoError):
    """A dataset directory, manifest, array file, mesh or spec file is missing or invalid."""


class ConfigError(VirdoError):
    """A configuration value is out of range or of the wrong type."""
