"""Lazy package exports: a package lists its public names and the modules that define them, and each is imported
on first use (so importing the package loads nothing heavy, and ``__all__``/``dir()`` show only the public API)."""

from __future__ import annotations

import importlib
from typing import Any, Callable


def lazy_exports(package: str, table: dict[str, str]) -> tuple[list[str], Callable[[str], Any], Callable[[], list[str]]]:
    """``(__all__, __getattr__, __dir__)`` for ``package`` from ``{name: "module"}`` or ``{name: "module:attr"}``."""
    names = sorted(table)

    def getattr_(name: str) -> Any:
        if name not in table:
            raise AttributeError(f"module {package!r} has no attribute {name!r} (internals live in their modules)")
        module, _, attribute = table[name].partition(":")
        return getattr(importlib.import_module(module), attribute or name)

    return names, getattr_, lambda: names
