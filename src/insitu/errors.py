"""The project's exception tree.

Every error a user can cause derives from :class:`InsituError`, so the CLI and the server can
turn it into a readable message (or an HTTP status) in one place instead of a traceback.
"""


class InsituError(Exception):
    """Base class of every error that insitu raises on purpose."""


def describe(exc: BaseException) -> str:
    """One line for a report: an :class:`InsituError`'s own message (it names the file and
    the problem), any other exception's type and message."""
    return str(exc) if isinstance(exc, InsituError) else f"{type(exc).__name__}: {exc}"


class CaptureError(InsituError):
    """A capture folder or one of its files is missing, unreadable or inconsistent.

    The message names the file (or folder) and the problem.
    """


class ShapeError(InsituError, ValueError):
    """An array argument has the wrong shape or dtype; the message gives expected vs actual."""


class ConfigError(InsituError, ValueError):
    """An option has an invalid value."""


class NotFound(InsituError, LookupError):
    """A named thing (space, version, object, file) does not exist."""


class Conflict(InsituError):
    """The request clashes with the current state: a space that already exists, a label that
    is already undone, an update to a job that has already finished."""
