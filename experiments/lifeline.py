"""Worker processes that end with their parent (issue #11: no orphan workers).

:func:`watch_parent` starts a daemon thread that ends the process (``os._exit``) within
:data:`PARENT_POLL_S` of its parent (or a given process) disappearing, a SIGKILL of the parent
included; :func:`ignore_sigint` leaves Ctrl-C to the parent. Used by the process pool's
initialiser and, for a local Dask cluster, on every worker and nanny
(:mod:`experiments.executor`, :mod:`experiments.dask_watch`).
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time

#: How often a worker checks that its parent is alive, s.
PARENT_POLL_S = 0.5


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # pragma: no cover - a pid reused by another user's process
        return False
    return True


def watch_parent(pid: int | None = None, poll_s: float = PARENT_POLL_S) -> None:
    """Start a daemon thread that ends this process when process ``pid`` (default: the parent)
    is gone: the parent pid changes (re-parenting) or ``pid`` no longer exists."""
    ppid = os.getppid()
    target = ppid if pid is None else int(pid)

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != ppid or not _pid_alive(target):
                os._exit(70)

    threading.Thread(target=watch, name="watch-parent", daemon=True).start()


def ignore_sigint() -> None:
    """Leave Ctrl-C to the parent (a terminal sends it to the whole process group)."""
    with contextlib.suppress(ValueError, OSError):
        signal.signal(signal.SIGINT, signal.SIG_IGN)


__all__ = ["PARENT_POLL_S", "ignore_sigint", "watch_parent"]
