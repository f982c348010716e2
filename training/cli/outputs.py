"""Output paths of the ``resp`` commands, checked before any work starts (so nothing is lost, nothing is wasted).

- ``--out DIR`` that exists and is not empty is refused unless the command is told ``--resume`` (continue that
  run) or ``--overwrite`` (replace the files it writes there); a ``--out FILE`` that exists is refused unless
  ``--overwrite``.
- A path that cannot be written (a file where a folder is needed or the reverse, a read-only folder, a parent
  that is a file) is refused with one line naming it, before inputs are read or anything is computed.

Nothing is created here: the command's atomic writers (``resp_env.atomic``) create folders when they write.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path


class OutputPathError(ValueError):
    """An output path the command must not or cannot write; the message is one line naming it."""


def add_overwrite_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the outputs of an existing --out (default: refuse to touch it)")


def _writable_ancestor(path: Path, flag: str) -> None:
    """The nearest existing ancestor of ``path`` must be a folder in which a file can be created."""
    ancestor = path.parent
    while not ancestor.exists():
        if ancestor.parent == ancestor:
            break
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise OutputPathError(f"{flag} {path}: {ancestor} is a file, not a folder")
    try:
        handle, probe = tempfile.mkstemp(prefix=".resp-probe-", dir=ancestor)
    except OSError as err:
        raise OutputPathError(f"{flag} {path}: cannot write in {ancestor} ({err.strerror or err})") from None
    os.close(handle)
    os.unlink(probe)


def output_dir(path: str | os.PathLike, *, overwrite: bool = False, resume: bool | None = None, flag: str = "--out",
               outputs: tuple[str, ...] | None = None) -> Path:
    """Check a folder the command will write. ``resume``: ``None`` for commands that cannot resume, else the
    flag's value. ``outputs``: when given, only these names inside it count as existing work (a command writing
    into another run's folder); else any entry does."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputPathError(f"{flag} {path}: exists and is a file, not a folder")
    if resume:
        if not path.is_dir():
            raise OutputPathError(f"--resume: {path} does not exist (nothing to continue; drop --resume)")
    elif path.is_dir() and not overwrite:
        existing = sorted(p.name for p in path.iterdir() if outputs is None or p.name in outputs)
        if existing:
            shown = ", ".join(existing[:4]) + (", ..." if len(existing) > 4 else "")
            again = "--overwrite" if resume is None else "--resume to continue it or --overwrite"
            raise OutputPathError(f"{flag} {path} already holds {shown}: pass {again} to replace its files")
    _writable_ancestor(path / "x", flag)
    return path


def output_file(path: str | os.PathLike, *, overwrite: bool = False, flag: str = "--out", suffix: str | None = None) -> Path:
    """Check a file the command will write (``suffix``: the extension it must have, e.g. ``".npz"``)."""
    path = Path(path)
    if suffix is not None and path.suffix != suffix:
        raise OutputPathError(f"{flag} {path}: expected a {suffix} file name")
    if path.is_dir():
        raise OutputPathError(f"{flag} {path}: is a folder; expected a file name")
    if path.exists() and not overwrite:
        raise OutputPathError(f"{flag} {path} already exists: pass --overwrite to replace it")
    _writable_ancestor(path, flag)
    return path
