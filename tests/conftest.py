"""Precision for the test suite.

JAX's default (float32) is what users run, so tests run in it. Modules that need float64 precision set
``X64 = True`` at module level: every test of such a module (and its module-scoped fixtures) runs inside
``jax.enable_x64(True)``. Module-level constants of those modules stay NumPy arrays, which keep their dtype.
"""

import hashlib
import os
import tempfile
from pathlib import Path


def _test_run_cache_dir() -> Path:
    """One persistent XLA compilation cache for the whole test run (the README's command runs two pytest
    processes, the default suite then the slow marker), in the temporary folder, one per checkout.

    Why: many modules compile the same programs (the filter, the env step, the rollout), the slow run repeats
    many of the default run's, xdist workers are separate processes, and a module's executables are dropped when
    the process gets crowded (below); with the cache a later module, worker or run loads them instead of
    compiling again. jax keys every entry by the program, the jax/XLA versions and the backend, so an entry can
    never stand in for a different program; tests that count compilations count the in-process jit caches,
    which this does not change. ``RESP_COMPILATION_CACHE`` set by the caller wins (``0`` turns it off)."""
    checkout = str(Path(__file__).resolve().parent.parent)
    key = hashlib.sha1(checkout.encode()).hexdigest()[:12]
    return Path(tempfile.gettempdir()) / f"resp-test-jax-cache-{os.getuid()}-{key}"


# Never the user's home folder: subprocesses inherit the variable, and the CLI's own configure() leaves a folder
# that jax already uses in place.
os.environ.setdefault("RESP_COMPILATION_CACHE", str(_test_run_cache_dir()))

import jax  # noqa: E402
import pytest  # noqa: E402

import resp_env.compilation_cache as _compilation_cache  # noqa: E402

_compilation_cache.configure()
# Cache every executable that took noticeable time (jax's default threshold of 1 s skips the many small ones that
# add up over a suite).
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)

# Count what the run compiles (traces, XLA programs, persistent-cache loads), per test: tests/compile_stats.py.
import compile_stats  # noqa: E402

compile_stats.install()


def pytest_configure(config):
    config.pluginmanager.register(compile_stats, "resp_compile_stats")


@pytest.fixture(autouse=True, scope="module")
def _module_precision(request):
    if getattr(request.module, "X64", False):
        with jax.enable_x64(True):
            yield
    else:
        yield
    _drop_executables_if_crowded()


# One process compiles thousands of XLA programs over a run (most of them small). Keeping every one is what makes a
# program that several modules share compile (trace, lower, build) once; but each executable holds memory maps, and
# a process that reaches the kernel's limit (vm.max_map_count, 65,530 by default; .ci/run raises it where it may)
# aborts inside LLVM. So a module's executables are kept while the process is well inside both limits, and all are
# dropped (jax.clear_caches) at the end of the first module that leaves it crowded.
_MAP_SHARE = 0.4  # of vm.max_map_count
_RSS_LIMIT_BYTES = 6 * 2**30  # two xdist workers on a 24 GiB machine, with room for the compiler


def _process_usage() -> tuple[int, int, int]:
    """(memory maps, maps allowed, resident bytes) of this process; zeros where /proc does not tell."""
    try:
        with open("/proc/self/maps") as handle:
            maps = sum(1 for _ in handle)
        allowed = int(Path("/proc/sys/vm/max_map_count").read_text())
        rss_pages = int(Path("/proc/self/statm").read_text().split()[1])
        return maps, allowed, rss_pages * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError):
        return 0, 0, 0


def _drop_executables_if_crowded() -> None:
    maps, allowed, rss = _process_usage()
    if not allowed or maps > _MAP_SHARE * allowed or rss > _RSS_LIMIT_BYTES:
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


# pytest-xdist (`-n 2`, the README's command): each worker is a process with its own session fixtures and its own
# in-process jit caches (the persistent compilation cache is shared). Work goes out a whole test file at a time, so
# a module's fixtures and compiled programs are built once; files that share an expensive session fixture go out
# as one unit, so it is built once per run, not once per worker.
SHARED_UNITS = {
    "tests/test_cli_bad_input.py": "demo_run",  # both use the session's ``resp demo`` folder (demo_run)
    "tests/test_cli_synthetic.py": "demo_run",
}


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    from xdist.scheduler import LoadScopeScheduling

    class FileUnits(LoadScopeScheduling):
        """``--dist loadfile`` with the files of ``SHARED_UNITS`` grouped."""

        def _split_scope(self, nodeid: str) -> str:
            path = nodeid.split("::", 1)[0]
            return SHARED_UNITS.get(path, path)

    return FileUnits(config, log)
