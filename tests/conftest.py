"""Precision for the test suite.

JAX's default (float32) is what users run, so tests run in it. Modules that need float64 precision set
``X64 = True`` at module level: every test of such a module (and its module-scoped fixtures) runs inside
``jax.enable_x64(True)``. Module-level constants of those modules stay NumPy arrays, which keep their dtype.
"""

import os

os.environ.setdefault("RESP_COMPILATION_CACHE", "0")  # hermetic: no test reads what an earlier run cached

import jax  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _module_precision(request):
    if getattr(request.module, "X64", False):
        with jax.enable_x64(True):
            yield
    else:
        yield
    # One process compiles hundreds of XLA executables over the suite; keeping them all aborted LLVM inside a
    # late compile (memory maps). Each module's executables are dropped when the module ends.
    jax.clear_caches()


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory):
    """A tiny ``resp demo`` run folder (1 epoch on 128 scenes), shared by the CLI tests of a session."""
    from training.cli import main

    demo = tmp_path_factory.mktemp("demo") / "run"
    assert main(["demo", "--out", str(demo), "--n-train", "128", "--n-test", "64", "--epochs", "1"]) == 0
    return demo


def assert_pngs(folder, names) -> None:
    """Every PNG a command promises exists in ``folder`` and is a non-empty PNG image."""
    from pathlib import Path

    for name in names:
        path = Path(folder) / name
        assert path.is_file(), f"{path} was not written"
        head = path.read_bytes()[:8]
        assert head == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 1000, f"{path} is not a non-empty PNG"
