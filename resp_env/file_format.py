"""Reading resp's own files: one ``.npz`` loader and one format-header check.

Every failure is a ``FileFormatError`` (a ``ValueError``) whose message is ONE line naming the file and what is
wrong with it (missing, a directory, empty, truncated, not an archive, pickled, wrong format or version), so a
command line can print it as it is. Nothing here writes (``resp_env.atomic`` is the one writer).
"""

from __future__ import annotations

import json
import os
import zipfile
import zlib
from pathlib import Path
from typing import Any, Iterable

import numpy as np


class FileFormatError(ValueError):
    """A malformed input file; the message is one line that names the file."""


def _reason(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    text = text[0] if text else type(err).__name__
    if "pickled data" in text or "allow_pickle" in text:
        return "not a NumPy .npz archive (unrecognised or pickled content)"
    if "not a zip file" in text.lower() or "zip" in type(err).__name__.lower():
        return f"truncated or not a NumPy .npz archive ({text})"
    return text[:200]


def check_readable(path: str | os.PathLike, what: str) -> Path:
    """``path`` as a ``Path`` if it is a non-empty regular file; ``FileNotFoundError``/``FileFormatError`` else."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such {what}")
    if path.is_dir():
        raise FileFormatError(f"{path}: is a directory, not a {what}")
    if path.stat().st_size == 0:
        raise FileFormatError(f"{path}: empty file, not a {what}")
    return path


def read_npz(path: str | os.PathLike, what: str, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """The arrays of the ``.npz`` archive ``path`` (only ``keys`` if given; absent keys are left out), read eagerly
    without pickles. ``what`` names the kind of file in error messages (e.g. ``"scene cache"``)."""
    path = check_readable(path, what)
    try:
        with np.load(path, allow_pickle=False) as data:
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise FileFormatError(f"{path}: a single .npy array, not a {what} (.npz archive)")
            names = data.files if keys is None else [k for k in keys if k in data.files]
            return {name: data[name] for name in names}
    except FileFormatError:
        raise
    except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile, zlib.error, UnicodeDecodeError) as err:
        raise FileFormatError(f"{path}: not a readable {what}: {_reason(err)}") from None


def json_entry(path: str | os.PathLike, value: Any, what: str) -> Any:
    """Decode a JSON header stored in an archive as a 0-d string or a ``uint8`` byte array."""
    try:
        text = value.tobytes().decode() if getattr(value, "dtype", None) == np.uint8 else str(value)
        return json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise FileFormatError(f"{path}: corrupt {what} header ({_reason(err)})") from None


def check_header(
    path: str | os.PathLike, header: Any, format_name: str, version: int, what: str, remedy: str = ""
) -> dict:
    """``header`` if it is a dict with ``format == format_name`` and ``format_version == version``."""
    found = header.get("format") if isinstance(header, dict) else None
    if found != format_name:
        raise FileFormatError(f"{path}: not a {what} (format {found!r}, expected {format_name!r})")
    if header.get("format_version") != version:
        hint = f"; {remedy}" if remedy else ""
        raise FileFormatError(
            f"{path}: {what} format version {header.get('format_version')!r}, this resp reads {version}{hint}"
        )
    return header


def require_keys(path: str | os.PathLike, arrays: dict, keys: Iterable[str], what: str) -> None:
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise FileFormatError(f"{path}: not a {what} (it lacks {', '.join(missing)})")
