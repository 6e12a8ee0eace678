"""The one exception hierarchy of handctl.

Every expected failure (bad config, unreadable session, unplugged device, failed calibration)
raises a subclass of :class:`HandctlError`. The CLI turns it into a one-line message and a
non-zero exit code; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class HandctlError(Exception):
    """Base class of every error a user can cause or meet in normal use."""

    exit_code: int = 1


class ConfigError(HandctlError):
    """A configuration file or override is invalid (unknown key, wrong type, out of range)."""

    exit_code = 2


class SessionFormatError(HandctlError):
    """A session file is missing, not MCAP, truncated beyond recovery or has unexpected content."""

    exit_code = 3


class DeviceError(HandctlError):
    """A device could not be opened, stopped answering or sent malformed data."""

    exit_code = 4


class CalibrationError(HandctlError):
    """A calibration step lacks the data it needs or did not converge."""

    exit_code = 5


class ShapeError(ValueError):
    """An array argument has the wrong shape, dtype or non-finite values.

    A programming error, not a :class:`HandctlError`: the caller passed arrays the function's
    docstring rules out, so the CLI keeps the traceback. Code that reads a user's file or
    device and checks what it read through a ``check_*`` validator turns the ShapeError into
    the user error it is (for example ``SessionFormatError``). Other bad arguments are plain
    ``ValueError`` (a value out of range) or ``TypeError`` (an object of the wrong kind); the
    strict config loader reports either as a ``ConfigError`` naming the key.
    """


class DatasetError(HandctlError):
    """A hand-pose dataset folder is missing, empty or not in the format its kind names."""

    exit_code = 7


class SessionWarning(UserWarning):
    """Part of a session was left out (a chunk over the size cap); the rest was read."""
