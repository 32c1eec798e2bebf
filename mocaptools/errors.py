"""One exception root for every user-facing mistake.

The CLI turns any :class:`MocapError` into a single line on stderr and exit
code 1 (bad data or a failed run; 2 is for usage errors, as click reports
them); library callers can catch the specific subclass.
"""

from __future__ import annotations


class MocapError(Exception):
    """Base class of all errors mocaptools raises for bad input or settings."""


class ReadError(MocapError):
    """A file could not be read: the message names the file and the problem."""


class WriteError(MocapError):
    """A file could not be written (bad shapes, bad values, target exists...)."""


class ShapeNameError(MocapError):
    """Shape names of curves and rig (or a mapping file) do not match."""


class LayoutError(MocapError):
    """A marker layout cannot be built or does not fit a rig."""


class SolveError(MocapError):
    """A solver or model cannot be trained or applied to the given data."""


class ConfigError(MocapError):
    """A study or plugin configuration is invalid."""
