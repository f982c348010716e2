"""The parsers import neither JAX nor numpy: every ``resp ... --help`` and every refused input (unknown flag, bad
choice, missing required argument) answers before either is imported, and ``--version`` reads the installed
version only when it is asked for.

One fresh interpreter walks every command (a subprocess, so what this test session imported does not count);
the times are measured in bench/cli_help.py, not asserted here.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

WALK = r"""
import argparse, contextlib, io, json, sys

from training.cli import ALL, COMMANDS, build_parser, main

HEAVY = ("jax", "numpy", "importlib.metadata")


def run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exit_:
            code = exit_.code
    return {"argv": argv, "code": code, "out": out.getvalue(), "err": err.getvalue(),
            "heavy": [m for m in HEAVY if m in sys.modules]}


def refusals(words, parser):
    # An unknown flag, a bad value for every flag with choices, and the command without its required arguments.
    cases = [words + ["--no-such-flag"]]
    for action in parser._actions:
        if action.choices and action.option_strings and not isinstance(action, argparse._SubParsersAction):
            cases.append(words + [action.option_strings[0], "no-such-choice"])
    if any(action.required for action in parser._actions):
        cases.append(words)
    return cases


results = [run(["--help"]), run(["data", "--help"]), run(["train", "--help"]), run(["eval", "--help"])]
commands = [([group] if group else []) + [name] for group, name, _, _ in COMMANDS]
parser = build_parser(ALL)
results.append({"argv": "build_parser(ALL)", "code": 0, "out": "", "err": "",
                "heavy": [m for m in HEAVY if m in sys.modules]})
subparsers = {}
def collect(p, words):
    for action in p._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                subparsers[tuple(words + [name])] = sub
                collect(sub, words + [name])
collect(parser, [])
for words in commands:
    results.append(run(words + ["--help"]))
    for argv in refusals(words, subparsers[tuple(words)]):
        results.append(run(argv))
version = run(["--version"])
print(json.dumps({"results": results, "version": version}))
"""


def test_parsers_import_neither_jax_nor_numpy():
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    done = subprocess.run([sys.executable, "-c", WALK], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    results = report["results"]
    from training.cli import COMMANDS

    helps = [r for r in results if r["argv"][-1:] == ["--help"]]
    assert len(helps) == 4 + len(COMMANDS)
    for r in results:
        assert r["heavy"] == [], (r["argv"], r["heavy"])
    for r in helps:
        assert r["code"] == 0 and r["out"].startswith("usage: resp"), r["argv"]
    refused = [r for r in results if r not in helps and r["argv"] != "build_parser(ALL)"]
    assert len(refused) > 2 * len(COMMANDS)  # every command: an unknown flag and (most) a missing argument/choice
    for r in refused:
        assert r["code"] == 2 and "resp" in r["err"] and "error:" in r["err"], r["argv"]
        assert "Traceback" not in r["err"], r["argv"]
    version = report["version"]
    assert version["code"] == 0 and version["out"].startswith("resp ") and len(version["out"].split()) == 2
    assert "jax" not in version["heavy"] and "numpy" not in version["heavy"]
