"""A run's output directory as one unit: a lock, a staged set of files, one swap, a manifest.

- :class:`OutputLock`: an exclusive ``fcntl.flock`` on ``<parent>/.<name>.lock`` (a sibling, so
  the swap below cannot move it), taken non-blocking for the whole run; a second run into the same
  ``--out`` stops at once with :class:`OutputLocked` naming the holder's pid.
- :func:`staged_output`: the files are written into a fresh sibling directory
  ``<parent>/.<name>.new-<pid>``, with ``manifest.json`` (every file's size and sha256) written
  last; then the staging directory and ``<out>`` are exchanged in one ``renameat2(...,
  RENAME_EXCHANGE)`` (Linux >= 3.15; elsewhere two renames), so a reader, or a run killed at any
  instant, sees the old complete set or the new complete set, never a mix. Entries of the old
  directory that are not outputs of the old run (the cell cache ``.cache/``, a user's own files)
  are moved into the new directory; the old outputs are deleted.
- :func:`verify_outputs`: checks a directory against its manifest (``report.md`` states that the
  manifest covers it).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import fcntl
import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Self

MANIFEST = "manifest.json"
#: Outputs of a run written before manifests existed (recognised as outputs when swapping).
LEGACY_OUTPUTS = ("results.csv", "summary.json", "records.json", "report.md")


class OutputLocked(RuntimeError):
    """Another run holds the lock of this output directory."""


class OutputDirError(ValueError):
    """``--out`` cannot be an output directory (an existing file, an unwritable parent...)."""


def check_out_dir(out_dir: str | os.PathLike) -> Path:
    """``out_dir`` as an absolute path, or :class:`OutputDirError` if it cannot become one."""
    p = Path(out_dir).absolute()
    if p.exists() and not p.is_dir():
        raise OutputDirError(f"--out {str(out_dir)!r} is an existing file, not a directory")
    parent = p.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise OutputDirError(f"--out {str(out_dir)!r}: {parent} is a file, not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputDirError(f"--out {str(out_dir)!r}: no permission to write in {parent}")
    return p


class OutputLock:
    """Exclusive lock of an output directory (module docstring); a context manager."""

    def __init__(self, out_dir: str | os.PathLike):
        self.out_dir = check_out_dir(out_dir)
        self.path = self.out_dir.parent / f".{self.out_dir.name}.lock"
        self._fh = None

    def acquire(self) -> Self:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(self.path, "a+")  # noqa: SIM115 - held open while locked
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            fh.close()
            if exc.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise OutputLocked(
                    f"another run is writing to {self.out_dir} (lock {self.path} held by "
                    f"{holder}); wait for it to finish or choose another --out") from None
            raise
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}\n")
        fh.flush()
        self._fh = fh
        return self

    def release(self) -> None:
        if self._fh is not None:
            with contextlib.suppress(OSError):
                self._fh.truncate(0)
            self._fh.close()  # closing releases the flock
            self._fh = None

    def __enter__(self) -> Self:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_manifest(directory: Path) -> dict:
    """``manifest.json`` of every regular file directly in ``directory`` (written last)."""
    files = {}
    for p in sorted(directory.iterdir()):
        if p.is_file() and p.name != MANIFEST:
            files[p.name] = {"bytes": p.stat().st_size, "sha256": _sha256(p)}
    manifest = {"files": files}
    with open(directory / MANIFEST, "w", encoding="utf-8") as fh:
        json.dump(manifest, fh, indent=1, sort_keys=True)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    return manifest


def verify_outputs(out_dir: str | os.PathLike) -> list[str]:
    """Problems of ``out_dir`` against its manifest (empty list: the set is whole)."""
    d = Path(out_dir)
    try:
        manifest = json.loads((d / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        return [f"{d / MANIFEST}: unreadable ({exc})"]
    problems = []
    for name, meta in manifest.get("files", {}).items():
        p = d / name
        if not p.is_file():
            problems.append(f"{name}: missing")
        elif p.stat().st_size != meta["bytes"] or _sha256(p) != meta["sha256"]:
            problems.append(f"{name}: differs from the manifest (another run's file?)")
    return problems


def _owned_outputs(directory: Path) -> set[str]:
    """The names in ``directory`` that are outputs of the run that wrote it."""
    try:
        files = json.loads((directory / MANIFEST).read_text(encoding="utf-8"))["files"]
        return set(files) | {MANIFEST}
    except (OSError, ValueError, KeyError, TypeError):
        return {p.name for p in directory.iterdir() if p.is_file() and (
            p.name in LEGACY_OUTPUTS or p.suffix == ".png")}


_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (``renameat2`` with ``RENAME_EXCHANGE``); False where the
    system cannot (then nothing happened)."""
    libc_name = ctypes.util.find_library("c")
    if libc_name is None:
        return False
    libc = ctypes.CDLL(libc_name, use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, f"cannot exchange {a} and {b}: {os.strerror(err)}")


def publish(staging: Path, out_dir: Path) -> None:
    """Make the complete ``staging`` directory ``out_dir`` (module docstring)."""
    write_manifest(staging)
    if not out_dir.exists():
        os.rename(staging, out_dir)
        return
    if not exchange(staging, out_dir):  # pragma: no cover - non-Linux fallback
        old = out_dir.parent / f".{out_dir.name}.old-{os.getpid()}"
        os.rename(out_dir, old)
        os.rename(staging, out_dir)
        staging = old
    retire(staging, out_dir)


def retire(old: Path, out_dir: Path) -> None:
    """Remove ``old`` (a previous set, or a staging directory a killed run left), moving what
    is not its output (the cell cache, a user's files) into ``out_dir`` first."""
    if out_dir.is_dir():
        owned = _owned_outputs(old)
        for p in list(old.iterdir()):
            if p.name not in owned and not (out_dir / p.name).exists():
                os.rename(p, out_dir / p.name)
    shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def staged_output(out_dir: str | os.PathLike) -> Iterator[Path]:
    """Yield a fresh staging directory; on success it becomes ``out_dir`` in one swap
    (:func:`publish`), on failure it is removed and ``out_dir`` is left as it was."""
    out = check_out_dir(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    for stale in out.parent.glob(f".{out.name}.new-*"):  # left by a killed run
        retire(stale, out)
    staging = out.parent / f".{out.name}.new-{os.getpid()}"
    staging.mkdir()
    try:
        yield staging
        publish(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


__all__ = [
    "MANIFEST",
    "OutputDirError",
    "OutputLock",
    "OutputLocked",
    "check_out_dir",
    "exchange",
    "publish",
    "retire",
    "staged_output",
    "verify_outputs",
    "write_manifest",
]
