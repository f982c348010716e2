"""A clear error instead of a deadlock for subprocess vector envs started by ``fork``.

XLA's runtime keeps threads (and locks) that ``fork`` does not copy: a child forked from a process that has
started JAX hangs in its first JAX call (SuperSuit's ``concat_vec_envs_v1(..., num_cpus=2)`` and
``gymnasium.vector.AsyncVectorEnv`` fork by default on Linux). Importing ``wrappers`` installs an at-fork hook
that notes, in the child, whether the parent had a JAX backend; every env of this package then calls
``check_fork_safe`` before its first JAX call and raises ``ForkedJaxError`` there, naming the fix:

- ``gymnasium.vector.AsyncVectorEnv(fns, context="spawn")`` (or ``"forkserver"``): children start fresh and
  compile their own step (or load it from JAX's persistent compilation cache);
- or no subprocesses at all: ``gymnasium.make_vec(id, num_envs=n, vectorization_mode="vector_entry_point")`` and
  ``wrappers.vector.RespVectorEnv`` step every environment in one compiled call;
- or fork before the parent touches JAX (create the subprocess vector env first).
"""

from __future__ import annotations

import os
import sys


class ForkedJaxError(RuntimeError):
    """This process was forked from one that had started JAX; JAX calls here would deadlock."""


_forked_from_jax = False


def jax_started() -> bool:
    """Whether this process has initialised a JAX backend (its runtime threads exist)."""
    bridge = sys.modules.get("jax._src.xla_bridge")
    return bool(bridge is not None and getattr(bridge, "_backends", None))


def _after_fork_in_child() -> None:
    global _forked_from_jax
    if jax_started():  # the child's copy of the parent's module state
        _forked_from_jax = True


def install_fork_hook() -> None:
    if hasattr(os, "register_at_fork") and not getattr(install_fork_hook, "installed", False):
        os.register_at_fork(after_in_child=_after_fork_in_child)
        install_fork_hook.installed = True


def check_fork_safe(what: str = "this environment") -> None:
    """Raise ``ForkedJaxError`` when this process was forked from a process that had started JAX."""
    if _forked_from_jax:
        raise ForkedJaxError(
            f"{what} cannot run in a process forked from one that had started JAX (pid {os.getpid()}): JAX's "
            "threads do not survive fork() and the first JAX call would deadlock. Start subprocess vector envs "
            "with the 'spawn' or 'forkserver' context (gymnasium.vector.AsyncVectorEnv(..., context='spawn')), "
            "create them before the parent uses JAX, or use one process: gymnasium.make_vec(id, num_envs=n, "
            "vectorization_mode='vector_entry_point') / wrappers.vector.RespVectorEnv step all envs in one call."
        )
