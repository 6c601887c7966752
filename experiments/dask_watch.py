"""A Dask worker plugin that makes every worker of our local cluster watch our process.

Lives apart from :mod:`experiments.executor` because it imports ``distributed`` (an optional
extra) at import time; :class:`experiments.executor.DaskExecutor` registers it, so a worker that
its nanny restarts watches the parent too (:func:`experiments.lifeline.watch_parent`).
"""

from __future__ import annotations

from distributed.diagnostics.plugin import WorkerPlugin


class ParentWatch(WorkerPlugin):
    """On setup, :func:`experiments.executor.watch_parent` of ``pid``."""

    name = "watch-parent"

    def __init__(self, pid: int):
        self.pid = int(pid)

    def setup(self, worker) -> None:
        from experiments.lifeline import ignore_sigint, watch_parent

        watch_parent(self.pid)
        ignore_sigint()
