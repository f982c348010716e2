"""A persistent JAX compilation cache for the CLI: a second process does not recompile what a first compiled.

``enable_compilation_cache()`` points JAX's persistent cache (``jax_compilation_cache_dir``) at
``$RESP_COMPILATION_CACHE`` (default ``~/.cache/resp/jax``; ``off`` disables it) unless a cache directory is
already configured (``JAX_COMPILATION_CACHE_DIR`` or an earlier call), and stores every executable that took at
least ``MIN_COMPILE_S`` to compile. It must run before the process's first compilation to take effect (JAX
reads the setting once); the commands that use it call it first thing. Entries are keyed by JAX/XLA version, the
program and the device, so a stale entry is never used.
"""

from __future__ import annotations

import os
from pathlib import Path

MIN_COMPILE_S = 0.5
DEFAULT_DIR = Path("~/.cache/resp/jax")


def enable_compilation_cache() -> str | None:
    """Turn the persistent cache on (module docstring); the directory in use, or None when off."""
    import jax

    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    setting = os.environ.get("RESP_COMPILATION_CACHE", str(DEFAULT_DIR))
    if setting.strip().lower() in ("", "0", "off", "none", "false"):
        return None
    path = Path(setting).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # a cache is an optimisation: an unwritable home folder must not stop the command
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return str(path)
