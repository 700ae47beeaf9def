"""Lazy exports for a package's ``__init__``: names that load their module on first use, so
that a command's ``--help`` imports no stage (neither torch nor Warp). One mechanism for every
package that does this (``nmr6d.refine``, ``.synth``, ``.train``)."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Mapping
from typing import Any


def lazy_exports(package: str, where: Mapping[str, str], submodules: Iterable[str] = ()
                 ) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: ``where`` maps an exported name to the
    module that defines it (``".sub"`` relative to the package, or an absolute module name);
    ``submodules`` are importable as attributes. A loaded name is cached in the package."""
    subs = tuple(submodules)

    def getattr_(name: str) -> Any:
        pkg = importlib.import_module(package)
        if name in where:
            value = getattr(importlib.import_module(where[name], package), name)
        elif name in subs:
            value = importlib.import_module(f".{name}", package)
        else:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        setattr(pkg, name, value)
        return value

    def dir_() -> list[str]:
        return sorted({*vars(importlib.import_module(package)), *where, *subs})

    return getattr_, dir_


__all__ = ["lazy_exports"]
