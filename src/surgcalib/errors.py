"""Error types raised at the public boundary (bad shapes, bad files, bad configs)."""

from __future__ import annotations


class SurgcalibError(ValueError):
    """Base class of every error surgcalib raises for bad user input."""


class ShapeError(SurgcalibError):
    """A tensor or array argument has the wrong shape."""


class ConfigError(SurgcalibError):
    """A configuration file (dVRK JSON, calibration config) is malformed."""


class DataError(SurgcalibError):
    """A recording on disk is missing a file or holds values that cannot be used."""
