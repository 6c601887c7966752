"""On-disk cache of finished cells, and atomic file writes.

A cell's record is stored as ``<dir>/<key[:2]>/<key>.json`` holding ``{"key": key, "record": ...}``.
The key is :meth:`experiments.cells.CellSpec.key` (sha256 of the spec's canonical JSON and of
:func:`source_hash`), so a changed configuration or a changed source file never reuses a stale
cell. Writes are atomic (a temporary file in the same directory, then :func:`os.replace`), so an
interrupted run leaves either the whole record or nothing, and resumes without recomputing the
cells it finished. A file that cannot be read back (truncated, edited, another key inside) is
ignored with a warning and the cell is recomputed.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import warnings
from pathlib import Path
from typing import Any

from cdpm_env.fileio import atomic_open as _atomic_open
from cdpm_env.fileio import atomic_write as _atomic_write

#: The packages whose source files enter :func:`source_hash`.
SOURCE_PACKAGES = ("cdpm_env", "optimizers", "experiments")
#: File suffixes that count as source (code and the scenario data).
SOURCE_SUFFIXES = (".py", ".toml")

_ROOT = Path(__file__).resolve().parent.parent


@functools.cache
def source_hash(root: str | None = None, packages: tuple[str, ...] = SOURCE_PACKAGES) -> str:
    """sha256 over the relative paths and bytes of every ``.py``/``.toml`` file of ``packages``.

    Computed once per process; ``root`` defaults to the directory that holds this package.
    """
    base = Path(root) if root is not None else _ROOT
    h = hashlib.sha256()
    for pkg in packages:
        d = base / pkg
        if not d.is_dir():
            continue
        files = sorted(p for p in d.rglob("*") if p.is_file() and p.suffix in SOURCE_SUFFIXES
                       and "__pycache__" not in p.parts)
        for p in files:
            rel = p.relative_to(base).as_posix()
            h.update(rel.encode() + b"\0")
            h.update(p.read_bytes())
            h.update(b"\0")
    return h.hexdigest()


def canonical_json(obj: Any) -> str:
    """The JSON text used for keys: sorted keys, no whitespace, exact float repr."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True)


def hash_key(obj: Any, *, with_source: bool = True) -> str:
    """sha256 of ``canonical_json(obj)`` (and of :func:`source_hash` if ``with_source``)."""
    h = hashlib.sha256(canonical_json(obj).encode())
    if with_source:
        h.update(b"\0" + source_hash().encode())
    return h.hexdigest()


# ---------------------------------------------------------------------------------- atomic


def atomic_open(path: str | os.PathLike, mode: str = "w", **kwargs):
    """:func:`cdpm_env.fileio.atomic_open`, creating missing parent directories."""
    return _atomic_open(path, mode, make_dirs=True, **kwargs)


def atomic_write(path: str | os.PathLike, data: str | bytes) -> Path:
    """:func:`cdpm_env.fileio.atomic_write`, creating missing parent directories."""
    return _atomic_write(path, data, make_dirs=True)


def normalize_record(record: dict) -> dict:
    """The record as it reads back from JSON (tuples -> lists, numpy scalars -> Python).

    Fresh and cached records go through this, so a resumed run equals one run bit for bit.
    """
    return json.loads(json.dumps(record, default=_json_default, allow_nan=True))


def _json_default(o):
    # numpy scalars and arrays without importing numpy here
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "item"):
        return o.item()
    raise TypeError(f"record: {type(o).__name__} is not JSON-serialisable")


# ----------------------------------------------------------------------------------- cache


class CacheWarning(UserWarning):
    """A cache entry was unreadable and is ignored (the cell is recomputed)."""


class CellCache:
    """Records of finished cells under ``directory``, one JSON file per key."""

    def __init__(self, directory: str | os.PathLike):
        self.dir = Path(directory)

    def path(self, key: str) -> Path:
        if not key or any(c in key for c in "/\\."):
            raise ValueError(f"key: not a valid cache key: {key!r}")
        return self.dir / key[:2] / f"{key}.json"

    def get(self, key: str) -> dict | None:
        """The stored record, or ``None`` if absent or unreadable (then with a warning)."""
        p = self.path(key)
        try:
            text = p.read_text(encoding="utf-8")
        except FileNotFoundError:
            return None
        except OSError as exc:
            warnings.warn(f"cache: cannot read {p} ({exc}); recomputing", CacheWarning,
                          stacklevel=2)
            return None
        try:
            obj = json.loads(text)
            if not isinstance(obj, dict) or obj.get("key") != key or \
                    not isinstance(obj.get("record"), dict):
                raise ValueError("not a cache entry for this key")
        except ValueError as exc:
            warnings.warn(f"cache: ignoring corrupt entry {p} ({exc}); recomputing",
                          CacheWarning, stacklevel=2)
            return None
        return obj["record"]

    def put(self, key: str, record: dict) -> Path:
        """Store ``record`` under ``key`` atomically; returns the file."""
        text = json.dumps({"key": key, "record": record}, default=_json_default, allow_nan=True)
        return atomic_write(self.path(key), text)

    def __contains__(self, key: str) -> bool:
        return self.path(key).is_file()

    def clear(self) -> None:
        """Remove every entry (the directory itself stays)."""
        if self.dir.is_dir():
            for p in self.dir.glob("*/*.json"):
                p.unlink()
