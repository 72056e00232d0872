"""The errors a user can fix: bad requests, bad configs, bad or missing data.

Stages raise these for anything the user asked for or handed in that cannot be done; the CLI
prints their message and exits 2. Any other exception is a bug in bcsac: the CLI lets it show its
traceback and exits 1.

Each class also derives from the built-in exception a Python caller would expect (``ValueError``,
``FileNotFoundError``, ``FileExistsError``), so library code that catches those keeps working::

    from bcsac.errors import UserError
    try:
        ingest(logs, out, cfg)
    except UserError as exc:  # the message says what to change
        print(exc)
"""

from __future__ import annotations


class UserError(Exception):
    """A request or an input that bcsac cannot serve, with a message that says why."""


class ConfigError(UserError, ValueError):
    """A config field that does not exist or holds a value outside its range."""


class DataError(UserError, ValueError):
    """A dataset, run or input file whose content cannot be used (wrong schema, stage missing)."""


class RequestError(UserError, ValueError):
    """Arguments that do not fit together or name something that does not exist (a slice, a
    segment id, a policy)."""


class NotFoundError(UserError, FileNotFoundError):
    """A path the request needs does not exist."""


class AlreadyExistsError(UserError, FileExistsError):
    """The output path holds something made differently; pass the command's overwrite option."""
