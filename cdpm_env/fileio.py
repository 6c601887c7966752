"""Atomic file writes: a failed write leaves the previous file or none, never half of one.

Everything the project writes for a user (scenario and identification TOML, command CSV, PNG
frames, benchmark results) goes through :func:`atomic_write`: the data goes to a temporary file in
the target's directory, is flushed to disk, and replaces the target in one ``os.replace``.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any


@contextlib.contextmanager
def atomic_open(
    path: str | os.PathLike, mode: str = "w", *, make_dirs: bool = False, **kwargs
) -> Iterator[Any]:
    """Open a temporary file next to ``path``; on success it replaces ``path`` atomically.

    On any exception inside the block the temporary file is removed and ``path`` is left as it
    was. ``make_dirs`` creates missing parent directories (otherwise a missing directory fails
    the write, before anything is written).
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode: expected 'w' or 'wb', got {mode!r}")
    path = Path(path)
    if make_dirs:
        path.parent.mkdir(parents=True, exist_ok=True)
    elif not path.parent.is_dir():
        what = "is not a directory" if path.parent.exists() else "does not exist"
        raise FileNotFoundError(f"cannot write {path}: the directory {path.parent} {what}")
    if path.is_dir():
        raise IsADirectoryError(f"cannot write {path}: it is a directory")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        if mode == "w":
            kwargs.setdefault("encoding", "utf-8")
            kwargs.setdefault("newline", "")
        with os.fdopen(fd, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; the result is an ordinary file
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write(path: str | os.PathLike, data: str | bytes, *, make_dirs: bool = False) -> Path:
    """Write ``data`` (text or bytes) to ``path`` atomically; returns the path."""
    with atomic_open(path, "wb" if isinstance(data, bytes) else "w", make_dirs=make_dirs) as fh:
        fh.write(data)
    return Path(path)
