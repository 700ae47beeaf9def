"""What every ``nmr6d`` command's options share: the parser class, the value types, the common
switches.

* :class:`Parser`: ``--help`` as plain text (the docstrings' reST markup removed) and a parse
  error as one line, ``nmr6d <command>: error: argument --x: ...``, exit code 2.
* Value types (``type=`` of ``add_argument``): a number outside its range is refused at parse
  time, naming the option and the range (``positive_int``, ``probability``, ``int_in(1, 5)``,
  ...).
* ``add_common``: ``-v`` / ``--debug`` on a sub-command too (``nmr6d run -v ...``);
  ``add_progress``: ``--progress / --no-progress``.

Imports argparse only: ``nmr6d <command> --help`` loads neither torch nor Warp.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
from collections.abc import Callable
from typing import NoReturn

# reST roles (:mod:`x`, :func:`~a.b`), inline literals (``x``) and literal-block markers (::)
_ROLE = re.compile(r":[a-z]+:`(~?)([^`]+)`")
_LITERAL = re.compile(r"``([^`]+)``")


def plain_text(text: str) -> str:
    """``text`` without reST markup: ``:func:`~a.b``` -> ``b``, ````x```` -> ``x``,
    ``Usage::`` -> ``Usage:``."""
    text = _ROLE.sub(lambda m: m.group(2).rsplit(".", 1)[-1] if m.group(1) else m.group(2),
                     text)
    text = _LITERAL.sub(r"\1", text)
    return re.sub(r"(\S)::(\s)", r"\1:\2", text)


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose help is plain text and whose errors are one line (exit 2)."""

    def format_help(self) -> str:
        return plain_text(super().format_help())

    def error(self, message: str) -> NoReturn:
        line = " ".join(message.split())
        self.exit(2, f"{self.prog}: error: {line} (see {self.prog} --help)\n")


def add_common(p: argparse.ArgumentParser, top: bool = False) -> None:
    """``-v`` / ``--verbose`` and ``--debug``. On a sub-command their default is SUPPRESS, so
    ``nmr6d -v run`` and ``nmr6d run -v`` are the same (the sub-parser does not reset it)."""
    kw = {} if top else {"default": argparse.SUPPRESS}
    p.add_argument("-v", "--verbose", action="store_true",
                   help="say more (e.g. which Warp device runs)", **kw)
    p.add_argument("--debug", action="store_true",
                   help="show the traceback of an error (also NMR6D_DEBUG=1)", **kw)


def add_progress(p: argparse.ArgumentParser) -> None:
    """``--progress / --no-progress`` (dest ``progress``, on by default)."""
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                   help="progress bars on stderr (plain lines when it is not a terminal)")


# --------------------------------------------------------------------------------------------
# Value types: each raises ArgumentTypeError, which argparse prints as
# "argument --x: <message>".
# --------------------------------------------------------------------------------------------


def _number(text: str, kind: type) -> float | int:
    try:
        v = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected {'an integer' if kind is int else 'a number'}, got {text!r}") from None
    if kind is float and not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def int_in(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An integer in ``lo .. hi`` (either bound None: open)."""

    def parse(text: str) -> int:
        v = int(_number(text, int))
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            want = (f"{lo}..{hi}" if lo is not None and hi is not None
                    else f">= {lo}" if lo is not None else f"<= {hi}")
            raise argparse.ArgumentTypeError(f"must be an integer {want}, got {text}")
        return v

    parse.__name__ = "integer"
    return parse


def float_in(lo: float | None = None, hi: float | None = None, lo_open: bool = False,
             hi_open: bool = False) -> Callable[[str], float]:
    """A finite number in the interval from ``lo`` to ``hi`` (``*_open``: the bound excluded;
    a bound None: unbounded)."""
    left = "" if lo is None else ("(" if lo_open else "[") + f"{lo:g}"
    right = "" if hi is None else f"{hi:g}" + (")" if hi_open else "]")
    want = (f"in {left}, {right}" if lo is not None and hi is not None
            else f"{'>' if lo_open else '>='} {lo:g}" if lo is not None
            else f"{'<' if hi_open else '<='} {hi:g}")

    def parse(text: str) -> float:
        v = float(_number(text, float))
        bad = ((lo is not None and (v < lo or (lo_open and v == lo)))
               or (hi is not None and (v > hi or (hi_open and v == hi))))
        if bad:
            raise argparse.ArgumentTypeError(f"must be a number {want}, got {text}")
        return v

    parse.__name__ = "number"
    return parse


positive_int = int_in(1)
nonneg_int = int_in(0)
positive_float = float_in(0.0, lo_open=True)
nonneg_float = float_in(0.0)
probability = float_in(0.0, 1.0)  # [0, 1]: a score threshold, a fraction
open_fraction = float_in(0.0, 1.0, hi_open=True)  # [0, 1): a held-out or cropped fraction


def finite_float(text: str) -> float:
    """Any finite number."""
    return float(_number(text, float))


def stderr_is_terminal() -> bool:
    """Whether stderr is a terminal (progress bars redraw in place only then)."""
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


__all__ = ["Parser", "add_common", "add_parallel_arguments", "add_progress", "finite_float",
           "float_in", "int_in", "nonneg_float", "nonneg_int", "open_fraction", "plain_text",
           "positive_float", "positive_int", "probability", "stderr_is_terminal"]


def add_parallel_arguments(p: argparse.ArgumentParser) -> None:
    """``--workers N`` and ``--ray [ADDRESS]`` on an argparse parser (the data-set stages)."""
    p.add_argument("--workers", type=positive_int, default=1,
                   help="images in this many processes (default 1; results are identical)")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run the per-image work as Ray tasks on the cluster at ADDRESS "
                        "('auto': the running one; no address: start a local instance); "
                        "needs pip install -e '.[ray]'")
