"""The one error path of the command line.

A user's mistake (a missing file, a malformed field, a wrong argument) is raised as
:class:`UsageError` -- or as ``FileNotFoundError`` / ``ValueError`` naming the file, line or
field, as the library's readers do -- and ``nmr6d.cli.main`` prints it as one line on stderr,
``nmr6d <command>: error: <message>``, with exit code 2. ``--debug`` (or ``NMR6D_DEBUG=1``)
shows the traceback instead.
"""

from __future__ import annotations

import argparse

EXIT_USAGE = 2


class UsageError(Exception):
    """A mistake in a command's input: the message names the file, line, field or argument."""


# What the CLI reports as one line: the user's input is at fault (readers raise these with the
# file named); anything else is a bug and keeps its traceback.
USER_ERRORS: tuple[type[BaseException], ...] = (
    UsageError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError,
    FileExistsError, ValueError, RecursionError, UnicodeError,
)


def user_message(exc: BaseException) -> str:
    """One line for ``exc``: OSErrors name their file, the rest keep their own message."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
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
