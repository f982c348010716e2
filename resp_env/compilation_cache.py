"""A persistent XLA compilation cache, on by default, so a second process does not compile the env again.

Folder: ``$RESP_COMPILATION_CACHE`` when it names a folder, else ``$XDG_CACHE_HOME/resp/jax`` (default
``~/.cache/resp/jax``). Off: ``RESP_COMPILATION_CACHE=0`` (or ``off`` / ``false``). A folder the user gave jax
itself (``JAX_COMPILATION_CACHE_DIR`` or ``jax.config.update("jax_compilation_cache_dir", ...)``) wins and is
left alone. The test suite points it at one folder per checkout in the temporary folder (``tests/conftest.py``),
shared by the default and the slow run, so modules and processes that compile the same program load it instead.
jax keys each entry by the program, the jax/XLA versions and the backend, so a stale entry is never loaded; delete
the folder to reclaim the space.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ENV_VAR = "RESP_COMPILATION_CACHE"
_OFF = {"0", "off", "false", "no", ""}


def cache_dir() -> Path | None:
    """The folder the cache uses, or ``None`` when it is turned off."""
    value = os.environ.get(ENV_VAR)
    if value is not None and value.strip().lower() in _OFF:
        return None
    if value:
        return Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "resp" / "jax"


def configure() -> Path | None:
    """Point jax's persistent cache at ``cache_dir()`` unless the user configured one or turned it off.

    Before jax is imported this only sets ``JAX_COMPILATION_CACHE_DIR`` (``import resp_env`` stays light);
    after, it updates jax's config (effective while nothing has been compiled yet)."""
    folder = cache_dir()
    if folder is None or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    if "jax" not in sys.modules:
        os.environ["JAX_COMPILATION_CACHE_DIR"] = str(folder)
        return folder
    import jax

    if jax.config.jax_compilation_cache_dir:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    return folder
