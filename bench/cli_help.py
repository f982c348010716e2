"""Time every ``resp ... --help``, ``--version`` and a few refused inputs, each in a fresh interpreter; writes
``bench/results/cli_help.json`` atomically.

Each record: ``argv``, ``exit_code``, ``best_s`` (best of ``--repeats`` wall times of the whole process, start-up
included) and ``ratio_vs_python`` against the peer measured in the same run: a bare ``python -c pass`` (the
interpreter's own start-up, which no parser can beat). ``loadavg`` (``/proc/loadavg`` before and after) says how
quiet the machine was. The target (issue 29): every row <= 1 s on a quiet machine.

    python bench/cli_help.py              # 3 repeats
    python bench/cli_help.py --repeats 5
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from resp_env.atomic import atomic_write_bytes  # noqa: E402  (after the path: this tree's modules)
from training.cli import COMMANDS  # noqa: E402

RUN_CLI = "import sys; from training.cli import main; sys.exit(main(sys.argv[1:]))"
REFUSED = (
    ["data", "corridor", "--n", "x", "--out", "x.npz"],  # a bad value
    ["train", "mlp", "--latent", "no-such-choice"],  # a bad choice
    ["eval", "mlp"],  # missing required arguments
    ["data", "interaction", "--no-such-flag"],  # an unknown flag
    ["demo", "--epochs", "0"],  # a refused number
)


def _best(command: list[str], repeats: int) -> tuple[float, int]:
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    times, code = [], 0
    for _ in range(repeats):
        start = time.perf_counter()
        code = subprocess.run(command, cwd=ROOT, env=env, capture_output=True).returncode
        times.append(time.perf_counter() - start)
    return min(times), code


def _loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text().strip()
    except OSError:
        return "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "cli_help.json")
    args = parser.parse_args()
    before = _loadavg()
    peer, _ = _best([sys.executable, "-c", "pass"], args.repeats)
    argvs = [["--help"], ["--version"], ["data", "--help"], ["train", "--help"], ["eval", "--help"]]
    argvs += [([group] if group else []) + [name, "--help"] for group, name, _, _ in COMMANDS]
    argvs += [list(a) for a in REFUSED]
    records = []
    for argv in argvs:
        best, code = _best([sys.executable, "-c", RUN_CLI, *argv], args.repeats)
        records.append({"argv": argv, "exit_code": code, "best_s": round(best, 4),
                        "ratio_vs_python": round(best / peer, 2)})
        print(f"{best:6.3f} s ({best / peer:4.1f}x python) exit {code}  resp {' '.join(argv)}")
    result = {"what": "cli_help", "python_start_s": round(peer, 4), "repeats": args.repeats,
              "loadavg_before": before, "loadavg_after": _loadavg(), "max_s": max(r["best_s"] for r in records),
              "records": records}
    atomic_write_bytes(args.out, (json.dumps(result, indent=1) + "\n").encode())
    print(f"slowest {result['max_s']:.3f} s; python start-up {peer:.3f} s; load {before} -> {result['loadavg_after']}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
