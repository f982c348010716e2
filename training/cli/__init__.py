"""The ``resp`` console script.

Commands live in small modules under ``training/cli/``. ``COMMANDS`` is the table of every command: its group
(``"data"``, ``"train"``, ``"eval"``, or ``None`` for a top-level command such as ``demo``), name, module and
one-line help. A module exposes ``register(cli: CommandLine)`` and fills in its commands' arguments with
``cli.command(group, name)``. Only the module of the command being run is imported (with JAX), so
``resp --help`` and ``resp data --help`` answer at once.

Every user error (bad input file, refused output path, invalid option) ends with ONE line ``resp: error: ...``
naming the file and exit code 2, never a traceback; Ctrl-C ends with one line saying what was saved (exit 130).
"""

from __future__ import annotations

import argparse
import sys
from typing import Callable, Sequence

ALL = "all"  # build_parser(ALL): every command's arguments (for tests and documentation)

# (group, name, module, help), in --help order.
COMMANDS: list[tuple[str | None, str, str, str]] = [
    ("data", "corridor", "training.cli.synthetic", "generate the synthetic corridor dataset with ground-truth gamma"),
    ("data", "interaction", "training.cli.data", "turn INTERACTION track files into a cache of fixed-shape training scenes"),
    ("data", "stats", "training.cli.data", "print and plot the distributions of a scene cache, and its agent ids"),
    ("data", "scene", "training.cli.agents", "save one scene of a cache (CACHE:INDEX) as a scene file for `resp counterfactual`"),
    ("data", "conflicts", "training.cli.oracle",
     "print labelled conflicts of a cache (who yielded, speeds, distances, arrivals) as tables for a look by eye"),
    ("data", "synthetic", "training.cli.data",
     "simulate the intersection with a known gamma law and write it as INTERACTION track files, map and true gammas"),
    ("data", "highway", "training.cli.highway",
     "record highway-env intersection-v0 traffic (10 Hz, every vehicle) as INTERACTION track files"),
    ("train", "mlp", "training.cli.synthetic", "train the MLP responsibility CVAE on a corridor dataset"),
    ("train", "transformer", "training.cli.transformer", "train the transformer responsibility CVAE on a scene cache"),
    ("train", "desired", "training.cli.desired",
     "train the ego-only desired policy (free motion, no neighbours) on a cache (use it as --desired learned:RUN)"),
    ("eval", "mlp", "training.cli.synthetic", "evaluate an MLP CVAE against the corridor ground truth (metrics.json, Fig. 3)"),
    ("eval", "transformer", "training.cli.transformer",
     "roll out transformer runs and the baselines on the test split (Table I)"),
    ("eval", "oracle", "training.cli.oracle",
     "fit gamma per scene to the recorded controls (the bound of any encoder): explained error, binding, yield AUC"),
    ("eval", "counterfactual", "training.cli.agents",
     "swap / change the gammas of the two agents of every test-split conflict: do passing orders flip? (counterfactual.json)"),
    (None, "demo", "training.cli.synthetic", "end-to-end synthetic experiment: data, training, evaluation, report"),
    (None, "simulate", "training.cli.agents", "run a policy in closed loop on a scenario: safety, efficiency, gamma"),
    (None, "counterfactual", "training.cli.agents", "replay a recorded scene with some agents' responsibility altered"),
]


class CommandLine:
    """Builds the argparse tree from ``COMMANDS``. ``selected`` is the ``(group, name)`` being run: only its
    parser is handed to its module's ``register``; the other commands keep their one-line help."""

    def __init__(self, selected: tuple[str | None, str] | str | None = None) -> None:
        self.parser = argparse.ArgumentParser(
            prog="resp", description="Learn and simulate probabilistic responsibility allocations."
        )
        self.parser.add_argument("--version", action=_VersionAction)
        self._top = self.parser.add_subparsers(dest="command", metavar="COMMAND")
        self._groups: dict[str, argparse._SubParsersAction] = {}
        self._parsers: dict[tuple[str | None, str], argparse.ArgumentParser] = {}
        self.selected = selected
        for group, name, _, help in COMMANDS:
            if group is None:
                parser = self._top.add_parser(name, help=help, description=help)
            else:
                if group not in self._groups:
                    group_parser = self._top.add_parser(group, help=f"{group} commands")
                    self._groups[group] = group_parser.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
                parser = self._groups[group].add_parser(name, help=help, description=help)
            self._parsers[(group, name)] = parser

    def command(self, group: str | None, name: str) -> argparse.ArgumentParser:
        """The parser of ``resp [group] name`` (a detached one for commands not being run); set its handler with
        ``parser.set_defaults(func=...)``."""
        if self.selected == ALL or (group, name) == self.selected:
            return self._parsers[(group, name)]
        return argparse.ArgumentParser(add_help=False)


class _VersionAction(argparse.Action):
    """``--version``: looks the installed version up only when asked (importlib.metadata reads every installed
    distribution's metadata, too slow for every call)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="show program's version number and exit"):
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"resp {_version()}")
        parser.exit()


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("resp")
    except PackageNotFoundError:
        return "unknown"


def _selected(argv: Sequence[str]) -> tuple[str | None, str] | None:
    words = [a for a in argv if not a.startswith("-")]
    for group, name, _, _ in COMMANDS:
        if (group is None and words[:1] == [name]) or (group is not None and words[:2] == [group, name]):
            return group, name
    return None


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """The parser with the arguments of the command ``argv`` selects (of every command if ``argv`` is ``ALL``)."""
    import importlib

    selected = ALL if argv == ALL else _selected(argv)
    cli = CommandLine(selected)
    modules = [m for g, n, m, _ in COMMANDS if selected == ALL or (g, n) == selected]
    for module in dict.fromkeys(modules):
        importlib.import_module(module).register(cli)
    return cli.parser


def _user_errors() -> tuple[type[BaseException], ...]:
    import zipfile

    return (ValueError, OSError, EOFError, zipfile.BadZipFile)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int | None] | None = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        return int(func(args) or 0)
    except KeyboardInterrupt as err:
        what = str(err) or "nothing more was saved (files already written are complete: every write is atomic)"
        print(f"resp: interrupted: {what}", file=sys.stderr)
        return 130
    except _user_errors() as err:  # user errors: one line, not a traceback
        text = " ".join(str(err).split()) or type(err).__name__
        if isinstance(err, OSError) and err.filename is not None and str(err.filename) not in text:
            text = f"{err.filename}: {text}"
        print(f"resp: error: {text}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
