"""The one progress bar of every command: a tqdm bar named by its stage (and model) when stderr
is a terminal, else plain lines (``predict_0 (model a.pt): 12/40 img (30%), 0.51 s/img``) at
every tenth of the work and at the end, so a log file gets no carriage returns."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator, Mapping
from typing import Any, TextIO, TypeVar

from nmr6d.cliargs import stderr_is_terminal


class LineProgress:
    """tqdm's interface as far as the commands use it (update, set_postfix, close, ``with``),
    writing one line per tenth of ``total``."""

    def __init__(self, total: int, desc: str, unit: str = "img", initial: int = 0,
                 file: TextIO | None = None):
        self.total, self.desc, self.unit, self.n = int(total), desc, unit, int(initial)
        self.file = file
        self.postfix = ""
        self._t0, self._start = time.perf_counter(), self.n
        self._shown = self._tenth()
        self._closed = False
        if self.total:
            self._line()

    def _tenth(self) -> int:
        return 10 * self.n // self.total if self.total else 10

    def _line(self) -> None:
        done = self.n - self._start
        rate = f", {(time.perf_counter() - self._t0) / done:.2f} s/{self.unit}" if done else ""
        pct = 100 * self.n // self.total if self.total else 100
        post = f", {self.postfix}" if self.postfix else ""
        print(f"{self.desc}: {self.n}/{self.total} {self.unit} ({pct}%){rate}{post}",
              file=self.file or sys.stderr, flush=True)

    def update(self, n: int = 1) -> None:
        self.n += n
        if self._tenth() > self._shown:
            self._shown = self._tenth()
            self._line()

    def set_postfix(self, values: Mapping[str, Any] | None = None, refresh: bool = True,
                    **kw: Any) -> None:
        items = {**(values or {}), **kw}
        self.postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def close(self) -> None:
        if not self._closed and self.total and self._shown < 10:
            self._line()  # the final count, when the last tenth was not reached
        self._closed = True

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def progress_bar(total: int, desc: str, *, unit: str = "img", initial: int = 0,
                 enabled: bool = True) -> Any:
    """A bar over ``total`` items named ``desc``: tqdm on a terminal, :class:`LineProgress`
    otherwise, a silent tqdm when ``enabled`` is False."""
    from tqdm import tqdm

    if enabled and not stderr_is_terminal():
        return LineProgress(total, desc, unit, initial)
    return tqdm(total=total, initial=initial, desc=desc, unit=unit, disable=not enabled)


T = TypeVar("T")


def progress_iter(items: Iterable[T], total: int, desc: str, *, unit: str = "img",
                  enabled: bool = True) -> Iterator[T]:
    """``items`` with a :func:`progress_bar` over them (``total`` of them)."""
    with progress_bar(total, desc, unit=unit, enabled=enabled) as bar:
        for x in items:
            yield x
            bar.update(1)


__all__ = ["LineProgress", "progress_bar", "progress_iter"]
