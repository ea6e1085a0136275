"""One exception family and one warning class for the whole package.

Every error raised for a user mistake derives from :class:`MTAError`, which
also subclasses :class:`ValueError` so that existing ``except ValueError``
blocks keep working. Messages follow the pattern
``"Expected `x` to be ..., got ..."`` and name the module path, file or config
key at fault.
"""

from __future__ import annotations


class MTAError(ValueError):
    """Base class of every error mta_plugin raises for bad input or configuration."""


class MTAConfigError(MTAError):
    """An MTA config value is missing, of the wrong type or out of range."""


class TapError(MTAError):
    """A feature tap cannot be resolved, did not fire, or produced an unexpected output."""


class ShapeError(MTAError):
    """A tensor reaching a head does not have the shape the head was built for."""


class DataFormatError(MTAError):
    """An input file (captions JSON, nuScenes table, cache, checkpoint) is malformed."""


class NonFiniteLossError(MTAError):
    """An alignment loss is NaN or infinite and the policy is to raise."""


class MTAWarning(UserWarning):
    """Warnings about likely user mistakes that do not stop a run."""
