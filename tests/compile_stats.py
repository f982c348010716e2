"""Where the suite's time goes: a pytest plugin that counts what JAX compiles, per test and per run.

Loaded by ``tests/conftest.py``. It listens to JAX's own monitoring events (``jax.monitoring``), so it changes
nothing it measures:

- ``/jax/core/compile/jaxpr_trace_duration``: one Python trace of a jitted function (a jit cache miss);
- ``/jax/core/compile/backend_compile_duration``: one XLA program built, compiled or loaded from the persistent
  compilation cache (each is one *distinct compiled program* of the run);
- ``/jax/compilation_cache/cache_hits``: of those, the ones loaded from the persistent cache.

At the end of the run the terminal summary prints the totals and the tests that spent the most time compiling;
``RESP_COMPILE_STATS=FILE`` also writes them as JSON (per test: traces, programs, cache hits, seconds), merged
across pytest-xdist workers by the controller.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict

import pytest

_TRACE = "/jax/core/compile/jaxpr_trace_duration"
_LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
_COMPILE = "/jax/core/compile/backend_compile_duration"
_CACHE_HIT = "/jax/compilation_cache/cache_hits"

_FIELDS = ("traces", "trace_s", "lowerings", "lower_s", "programs", "compile_s", "cache_hits")


class CompileStats:
    """Per-test counters of traces, lowerings and XLA programs (with their seconds)."""

    def __init__(self) -> None:
        self.current = "<collection>"
        self.per_test: dict[str, dict[str, float]] = defaultdict(lambda: dict.fromkeys(_FIELDS, 0.0))
        self.per_program: dict[str, list[float]] = defaultdict(lambda: [0.0, 0.0])  # name: [builds, seconds]

    def _add(self, field: str, value: float = 1.0) -> None:
        self.per_test[self.current][field] += value

    def on_duration(self, event: str, seconds: float, **_kwargs) -> None:
        if event == _TRACE:
            self._add("traces")
            self._add("trace_s", seconds)
        elif event == _LOWER:
            self._add("lowerings")
            self._add("lower_s", seconds)
        elif event == _COMPILE:
            self._add("programs")
            self._add("compile_s", seconds)
            row = self.per_program[str(_kwargs.get("fun_name", "?"))]
            row[0] += 1
            row[1] += seconds

    def on_event(self, event: str, **_kwargs) -> None:
        if event == _CACHE_HIT:
            self._add("cache_hits")

    def totals(self) -> dict[str, float]:
        out = dict.fromkeys(_FIELDS, 0.0)
        for row in self.per_test.values():
            for field in _FIELDS:
                out[field] += row[field]
        return out


STATS = CompileStats()


def install() -> None:
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(STATS.on_duration)
    jax.monitoring.register_event_listener(STATS.on_event)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    STATS.current = item.nodeid
    yield
    STATS.current = "<between tests>"


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    """xdist controller: fold a finished worker's counters into this process's."""
    rows = getattr(node, "workeroutput", {}).get("resp_compile_stats")
    for test, row in (rows or {}).items():
        for field in _FIELDS:
            STATS.per_test[test][field] += row.get(field, 0.0)
    for name, (builds, seconds) in getattr(node, "workeroutput", {}).get("resp_compile_programs", {}).items():
        STATS.per_program[name][0] += builds
        STATS.per_program[name][1] += seconds


def pytest_sessionfinish(session, exitstatus):
    workeroutput = getattr(session.config, "workeroutput", None)
    if workeroutput is not None:  # an xdist worker: hand the counters to the controller
        workeroutput["resp_compile_stats"] = {test: dict(row) for test, row in STATS.per_test.items()}
        workeroutput["resp_compile_programs"] = {name: list(row) for name, row in STATS.per_program.items()}


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if getattr(config, "workeroutput", None) is not None or not STATS.per_test:
        return
    totals = STATS.totals()
    terminalreporter.section("JAX compilation (tests/compile_stats.py)")
    terminalreporter.write_line(
        f"traces {int(totals['traces'])} ({totals['trace_s']:.0f} s), lowerings {int(totals['lowerings'])} "
        f"({totals['lower_s']:.0f} s), XLA programs {int(totals['programs'])} ({totals['compile_s']:.0f} s, "
        f"{int(totals['cache_hits'])} loaded from the persistent cache)"
    )
    by_cost = sorted(STATS.per_test.items(), key=lambda kv: -(kv[1]["compile_s"] + kv[1]["trace_s"] + kv[1]["lower_s"]))
    for test, row in by_cost[:15]:
        seconds = row["compile_s"] + row["trace_s"] + row["lower_s"]
        terminalreporter.write_line(f"  {seconds:7.1f} s  {int(row['programs']):4d} programs  {test}")
    terminalreporter.write_line("programs by compile seconds (builds of the same name are variants or reloads):")
    for name, (builds, seconds) in sorted(STATS.per_program.items(), key=lambda kv: -kv[1][1])[:10]:
        terminalreporter.write_line(f"  {seconds:7.1f} s  {int(builds):4d} builds  {name}")
    path = os.environ.get("RESP_COMPILE_STATS")
    if path:
        with open(path + ".tmp", "w") as handle:
            json.dump({"totals": totals, "per_test": STATS.per_test, "per_program": STATS.per_program}, handle, indent=1,
                      sort_keys=True)
        os.replace(path + ".tmp", path)
