"""The one error path of the command line.

A user's mistake (a missing file, a malformed field, a wrong argument) is raised as
:class:`UsageError` -- or as ``FileNotFoundError`` / ``ValueError`` naming the file, line or
field, as the library's readers do -- and ``nmr6d.cli.main`` prints it as one line on stderr,
``nmr6d <command>: error: <message>``, with exit code 2. So is an OSError of the user's file
system or machine (:data:`FS_ERRNOS`: read-only, full, a path through a file, ...), named by its
file (:func:`nmr6d.fsutil.atomic_write_bytes` names the destination of a failed write).
``--debug`` (or ``NMR6D_DEBUG=1``) shows the traceback too. Parse errors take the same form
(:class:`nmr6d.cliargs.Parser`).
"""

from __future__ import annotations

import argparse
import errno

EXIT_USAGE = 2


class UsageError(Exception):
    """A mistake in a command's input: the message names the file, line, field or argument."""


# What the CLI reports as one line: the user's input is at fault (readers raise these with the
# file named); anything else is a bug and keeps its traceback.
USER_ERRORS: tuple[type[BaseException], ...] = (
    UsageError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError,
    FileExistsError, ValueError, RecursionError, UnicodeError,
)


# OSErrors of the user's file system or machine, not of the code: a read-only or full disk, a
# path through a file, a name too long, too many open files, ... (one line, exit 2).
FS_ERRNOS = frozenset(getattr(errno, n) for n in (
    "EROFS", "ENOSPC", "EDQUOT", "ENOTDIR", "EISDIR", "ENOENT", "EEXIST", "EACCES", "EPERM",
    "ENAMETOOLONG", "ELOOP", "EFBIG", "EMFILE", "ENFILE", "EXDEV", "ENOTEMPTY", "EBUSY", "EIO",
    "ESTALE") if hasattr(errno, n))

# What to do about some of them, after the system's own words.
_FS_HINTS = {errno.EROFS: "the file system is read-only: choose another --out",
             errno.ENOSPC: "the disk is full: free some space or choose another --out"}
if hasattr(errno, "EDQUOT"):
    _FS_HINTS[errno.EDQUOT] = "disk quota exceeded: free some space or choose another --out"


def is_user_error(exc: BaseException) -> bool:
    """Whether the CLI reports ``exc`` as one line: a :data:`USER_ERRORS` type or an OSError of
    the file system / machine (:data:`FS_ERRNOS`)."""
    return isinstance(exc, USER_ERRORS) or (isinstance(exc, OSError)
                                            and exc.errno in FS_ERRNOS)


def user_message(exc: BaseException) -> str:
    """One line for ``exc``: OSErrors name their file, the rest keep their own message."""
    if isinstance(exc, OSError) and exc.strerror:
        hint = _FS_HINTS.get(exc.errno)
        where = f"{exc.filename}: " if exc.filename is not None else ""
        return f"{where}{exc.strerror}" + (f" ({hint})" if hint else "")
    if isinstance(exc, RecursionError):
        return "input nested too deeply to read (RecursionError)"
    msg = str(exc).strip() or type(exc).__name__
    return " ".join(msg.split())  # one line


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` shows every default: appended as ``(default: X)`` unless the help text
    already says it (a default of None or False is explained there or means "off")."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS):
            return text
        return super()._get_help_string(action)
