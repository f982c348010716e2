"""The ``resp`` console script.

Commands live in small modules under ``training/cli/``; each exposes ``register(cli: CommandLine)`` and adds its
subcommands with ``cli.command(group, name, help)`` (``group`` is e.g. ``"data"``, ``"train"``, ``"eval"``, or
``None`` for a top-level command such as ``demo``). Only commands that really work are registered.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Callable, Sequence

# Modules that register commands, in --help order.
COMMAND_MODULES: list[str] = [
    "training.cli.data",
    "training.cli.synthetic",
    "training.cli.transformer",
    "training.cli.desired",
    "training.cli.highway",
    "training.cli.agents",
]


class CommandLine:
    """Builds the argparse tree; groups (``resp data ...``) are created on first use."""

    def __init__(self) -> None:
        from importlib.metadata import PackageNotFoundError, version

        try:
            ver = version("resp")
        except PackageNotFoundError:
            ver = "unknown"
        self.parser = argparse.ArgumentParser(
            prog="resp", description="Learn and simulate probabilistic responsibility allocations."
        )
        self.parser.add_argument("--version", action="version", version=f"resp {ver}")
        self._top = self.parser.add_subparsers(dest="command", metavar="COMMAND")
        self._groups: dict[str, argparse._SubParsersAction] = {}

    def command(self, group: str | None, name: str, help: str) -> argparse.ArgumentParser:
        """A parser for ``resp [group] name``; set its handler with ``parser.set_defaults(func=...)``."""
        if group is None:
            return self._top.add_parser(name, help=help, description=help)
        if group not in self._groups:
            group_parser = self._top.add_parser(group, help=f"{group} commands")
            self._groups[group] = group_parser.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
        return self._groups[group].add_parser(name, help=help, description=help)


def build_parser() -> argparse.ArgumentParser:
    cli = CommandLine()
    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).register(cli)
    return cli.parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int | None] | None = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        return int(func(args) or 0)
    except (ValueError, FileNotFoundError) as err:  # user errors: a message, not a traceback
        print(f"resp: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
