"""Precision for the test suite.

JAX's default (float32) is what users run, so tests run in it. Modules that need float64 precision set
``X64 = True`` at module level: every test of such a module (and its module-scoped fixtures) runs inside
``jax.enable_x64(True)``. Module-level constants of those modules stay NumPy arrays, which keep their dtype.
"""

import jax
import pytest


@pytest.fixture(autouse=True, scope="module")
def _module_precision(request):
    if getattr(request.module, "X64", False):
        with jax.enable_x64(True):
            yield
    else:
        yield
