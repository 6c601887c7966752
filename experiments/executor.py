"""Executors for the cells, and the loop that runs a list of cells through one.

:func:`make_executor` returns a :class:`concurrent.futures.Executor`:

- ``"process"`` (default): a :class:`~concurrent.futures.ProcessPoolExecutor` on the ``spawn``
  context; every worker runs numpy/BLAS single-threaded (``OMP/OPENBLAS/MKL_NUM_THREADS=1`` are
  in the environment the worker starts with).
- ``"dask"``: a local Dask cluster, ``LocalCluster(n_workers=workers, threads_per_worker=1,
  processes=True)``, through ``Client.get_executor()``.
- ``"dask://HOST:PORT"``: an existing Dask scheduler (``Client("tcp://HOST:PORT")``).
- ``"serial"``: runs each call in the calling process at submit time (debugging, profiling).

Dask is an optional extra (``pip install '.[dask]'``). Cells are pure, and :func:`run_cells`
returns the records in the order of the specs, never in completion order, so the same cells give
the same numbers bit for bit on every executor.

Reliability (issue #11):

- workers die with their parent: every process-pool worker, and every worker and nanny of a local
  Dask cluster, runs a watcher thread that ends the process (``os._exit``) within
  :data:`PARENT_POLL_S` of the parent process disappearing (a SIGKILL of the compare included);
- a Dask run with no live worker for ``no_worker_timeout_s`` (default
  :data:`DEFAULT_NO_WORKER_TIMEOUT_S`) stops with :class:`NoLiveWorkers`; a process worker that
  dies stops the run with :class:`WorkerDied`; the finished cells stay cached either way;
- an interrupt (one Ctrl-C) harvests and caches the cells already finished, cancels the rest and
  aborts the executor (its ``abort()``): its workers are terminated, not waited for.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from experiments.cache import CellCache, normalize_record
from experiments.lifeline import ignore_sigint, watch_parent

#: Environment variables that make numpy's BLAS, OpenMP and torch single-threaded.
SINGLE_THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
}

EXECUTOR_KINDS = ("process", "dask", "dask://HOST:PORT", "serial")

DASK_MISSING = (
    "the Dask executor needs the optional extra 'dask': install it with "
    "`pip install '.[dask]'` (or `pip install 'dask[distributed]'`), "
    "or use --executor process"
)


#: A Dask run with no live worker for this long stops (``--no-worker-timeout-s``), s.
DEFAULT_NO_WORKER_TIMEOUT_S = 60.0
#: How long a connection to a Dask scheduler may take, s.
DASK_CONNECT_TIMEOUT_S = 10.0


class DaskMissingError(ImportError):
    """The Dask executor was asked for and ``distributed`` is not installed."""


def default_workers() -> int:
    """The number of CPUs this process may use (at least 1)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def _single_thread_environ():
    old = {k: os.environ.get(k) for k in SINGLE_THREAD_ENV}
    os.environ.update(SINGLE_THREAD_ENV)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _init_worker() -> None:
    """Worker initialiser: single-threaded numerics even for libraries loaded later."""
    os.environ.update(SINGLE_THREAD_ENV)
    torch = sys.modules.get("torch")
    if torch is not None:  # pragma: no cover - only if torch was imported before us
        with contextlib.suppress(Exception):
            torch.set_num_threads(1)


def _init_process_worker() -> None:
    """Pool worker initialiser: as :func:`_init_worker`, Ctrl-C is left to the parent, and the
    worker ends itself when the parent dies (:func:`watch_parent`).

    The parent harvests the finished cells and terminates the workers; workers that died on
    SIGINT would break the pool and print a traceback each.
    """
    _init_worker()
    with contextlib.suppress(ValueError, OSError):
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    watch_parent()


class SpawnProcessExecutor(cf.ProcessPoolExecutor):
    """A ProcessPoolExecutor on the spawn context whose workers start single-threaded.

    Workers are started lazily by ``submit``; the environment variables are set around it, so
    every worker inherits them from its first instruction on (before numpy is imported), while
    the parent's environment is left as it was.
    """

    def __init__(self, max_workers: int | None = None):
        super().__init__(max_workers=max_workers or default_workers(),
                         mp_context=multiprocessing.get_context("spawn"),
                         initializer=_init_process_worker)

    def submit(self, fn, /, *args, **kwargs):
        with _single_thread_environ():
            return super().submit(fn, *args, **kwargs)

    def worker_pids(self) -> list[int]:
        return [p.pid for p in list((self._processes or {}).values())]

    def abort(self) -> None:
        """Cancel what has not started and terminate the workers now (no waiting)."""
        procs = list((self._processes or {}).values())
        self.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            with contextlib.suppress(Exception):
                p.terminate()
        deadline = time.monotonic() + 3.0
        for p in procs:
            with contextlib.suppress(Exception):
                p.join(max(0.0, deadline - time.monotonic()))
                if p.is_alive():
                    p.kill()


class SerialExecutor(cf.Executor):
    """Runs every call at submit time in this process; futures come back already done."""

    def __init__(self):
        self._shutdown = False

    def submit(self, fn, /, *args, **kwargs):
        if self._shutdown:
            raise RuntimeError("cannot schedule new futures after shutdown")
        fut: cf.Future = cf.Future()
        try:
            result = fn(*args, **kwargs)
        except BaseException as exc:
            if isinstance(exc, (KeyboardInterrupt, SystemExit)):
                raise
            fut.set_exception(exc)
        else:
            fut.set_result(result)
        return fut

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._shutdown = True

    def abort(self) -> None:
        self._shutdown = True


class DaskExecutor(cf.Executor):
    """``Client.get_executor()`` of a Dask client; shutting it down closes what it opened.

    ``address=None`` starts a ``LocalCluster(n_workers=workers, threads_per_worker=1,
    processes=True)`` (dashboard off); otherwise it connects to the scheduler at ``address``.
    """

    def __init__(self, address: str | None = None, workers: int | None = None):
        try:
            from distributed import Client, LocalCluster
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise DaskMissingError(DASK_MISSING) from exc
        self.cluster = None
        self.address = address
        if address is None:
            with _single_thread_environ():
                self.cluster = LocalCluster(n_workers=workers or default_workers(),
                                            threads_per_worker=1, processes=True,
                                            dashboard_address=None)
            self.client = Client(self.cluster)
        else:
            try:
                self.client = Client(address, timeout=DASK_CONNECT_TIMEOUT_S)
            except (OSError, TimeoutError) as exc:
                raise ExecutorUnavailable(
                    f"executor: cannot reach the Dask scheduler at {address} within "
                    f"{DASK_CONNECT_TIMEOUT_S:g} s ({type(exc).__name__}: {exc}); is it "
                    "running?") from None
        with contextlib.suppress(Exception):
            self.client.run(_init_worker)
        if self.cluster is not None:
            # our own workers and nannies end when this process ends, even on SIGKILL
            from experiments.dask_watch import ParentWatch

            with contextlib.suppress(Exception):
                self.client.run(watch_parent, os.getpid(), nanny=True)
            with contextlib.suppress(Exception):
                self.client.run(ignore_sigint, nanny=True)
                self.client.run(ignore_sigint)

            with contextlib.suppress(Exception):
                self.client.register_plugin(ParentWatch(os.getpid()))
        self._executor = self.client.get_executor(pure=False)

    def submit(self, fn, /, *args, **kwargs):
        return self._executor.submit(fn, *args, **kwargs)

    def map(self, fn, *iterables, timeout=None, chunksize=1):
        return self._executor.map(fn, *iterables, timeout=timeout)

    def live_workers(self) -> int:
        """Workers the scheduler knows now (0 when it cannot be asked)."""
        try:
            return len(self.client.scheduler_info().get("workers", {}))
        except Exception:  # noqa: BLE001 - an unreachable scheduler has no live worker
            return 0

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        with contextlib.suppress(Exception):
            self._executor.shutdown(wait=wait)
        with contextlib.suppress(Exception):
            self.client.close(timeout=5)
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close(timeout=5)

    def abort(self) -> None:
        """Cancel every future of this client and close it (and our cluster) without waiting."""
        import logging

        # closing a cluster whose workers are busy is what we want here, not news
        logging.getLogger("distributed").setLevel(logging.CRITICAL)
        with contextlib.suppress(Exception):
            self.client.cancel(list(self.client.futures.values()), force=True)
        self.shutdown(wait=False, cancel_futures=True)


class ExecutorUnavailable(ValueError):
    """The executor cannot be used (a scheduler that does not answer...)."""


def dask_available() -> bool:
    try:
        import distributed  # noqa: F401
    except ImportError:
        return False
    return True


def make_executor(kind: str = "process", workers: int | None = None) -> cf.Executor:
    """An executor of ``kind`` (see the module doc) with ``workers`` workers (default: CPUs)."""
    if workers is not None and workers < 1:
        raise ValueError(f"workers: expected >= 1, got {workers}")
    kind = kind.strip()
    if kind == "process":
        return SpawnProcessExecutor(workers)
    if kind == "serial":
        return SerialExecutor()
    if kind == "dask":
        if not dask_available():
            raise DaskMissingError(DASK_MISSING)
        return DaskExecutor(None, workers)
    if kind.startswith("dask://"):
        if not dask_available():
            raise DaskMissingError(DASK_MISSING)
        host = kind[len("dask://"):]
        if not host:
            raise ValueError("executor: expected dask://HOST:PORT, got no address")
        address = host if "://" in host else f"tcp://{host}"
        return DaskExecutor(address, workers)
    raise ValueError(f"executor: expected one of {', '.join(EXECUTOR_KINDS)}, got {kind!r}")


# ------------------------------------------------------------------------------- run cells


class CellError(RuntimeError):
    """A cell raised; ``spec`` is the cell, the cause is chained."""

    def __init__(self, spec: Any, exc: BaseException, message: str | None = None):
        super().__init__(message or f"cell {spec!r} failed: {type(exc).__name__}: {exc}")
        self.spec = spec


class WorkerDied(CellError):
    """A worker process died (killed, out of memory) while the run needed it."""


class NoLiveWorkers(RuntimeError):
    """The executor had no live worker for longer than the allowed time."""


def _key_of(spec: Any) -> str:
    return spec.key()


class _Harvest:
    """The records of a run: cached ones first, then each finished cell as it arrives."""

    def __init__(self, specs, keys, cache, progress, on_record):
        self.specs, self.keys, self.cache = specs, keys, cache
        self.progress, self.on_record = progress, on_record
        self.results: list[dict | None] = [None] * len(specs)
        self.todo: dict[str, list[int]] = {}
        self.done: set[str] = set()

    def load_cached(self) -> None:
        """Fill the cached records; the others go to ``todo`` (duplicate specs run once)."""
        n_cached = 0
        for i, k in enumerate(self.keys):
            rec = self.cache.get(k) if self.cache is not None else None
            if rec is None:
                self.todo.setdefault(k, []).append(i)
                continue
            self.results[i] = rec
            n_cached += 1
            if self.on_record is not None:
                self.on_record(self.specs[i], rec, True)
        if self.progress is not None and n_cached:
            self.progress(n_cached)

    def take(self, k: str, fut: cf.Future) -> None:
        """Store the record of the finished future of key ``k`` (cache, results, callbacks)."""
        idx = self.todo[k]
        spec = self.specs[idx[0]]
        try:
            rec = fut.result()
        except BrokenProcessPool as exc:
            raise WorkerDied(spec, exc, (
                f"a worker process died (killed, or out of memory?) while cell {spec!r} ran; "
                f"the {len(self.done)} cell(s) finished by then are cached: rerun the same "
                "command to resume")) from exc
        except BaseException as exc:
            raise CellError(spec, exc) from exc
        if not isinstance(rec, dict):
            raise CellError(spec, TypeError(f"expected a dict record, got {type(rec).__name__}"))
        rec = normalize_record(rec)
        if self.cache is not None:
            self.cache.put(k, rec)
        self.done.add(k)
        for i in idx:
            self.results[i] = rec
        if self.on_record is not None:
            self.on_record(spec, rec, False)
        if self.progress is not None:
            self.progress(len(idx))

    def keep_finished(self, futures: dict[cf.Future, str]) -> None:
        """After a stop: cache every cell that finished successfully meanwhile."""
        for fut, k in futures.items():
            if k not in self.done and fut.done() and not fut.cancelled():
                with contextlib.suppress(BaseException):
                    if fut.exception(timeout=0) is None:
                        self.take(k, fut)


def _submit_all(ex: cf.Executor, fn, harvest: _Harvest) -> dict[cf.Future, str]:
    futures: dict[cf.Future, str] = {}
    for k, idx in harvest.todo.items():
        futures[ex.submit(fn, harvest.specs[idx[0]])] = k
    return futures


def _wait_all(futures: dict[cf.Future, str], harvest: _Harvest, ex: cf.Executor,
              no_worker_timeout_s: float, poll_s: float) -> None:
    """Harvest the futures as they finish; stop with :class:`NoLiveWorkers` when the executor
    reports no live worker for ``no_worker_timeout_s``."""
    pending = set(futures)
    live = getattr(ex, "live_workers", None)
    idle_since: float | None = None
    while pending:
        done, pending = cf.wait(pending, timeout=poll_s, return_when=cf.FIRST_COMPLETED)
        for fut in done:
            harvest.take(futures[fut], fut)
        if not pending or live is None:
            continue
        if live() > 0:
            idle_since = None
        elif idle_since is None:
            idle_since = time.monotonic()
        elif time.monotonic() - idle_since > no_worker_timeout_s:
            raise NoLiveWorkers(
                f"no live worker for {no_worker_timeout_s:g} s with {len(pending)} cell(s) "
                f"left; the {len(harvest.done)} cell(s) finished are cached: start workers (or "
                "use --executor process) and rerun the same command to resume")


def _stop(ex: cf.Executor, futures: dict[cf.Future, str], harvest: _Harvest) -> None:
    """After an error or an interrupt: cancel the rest, keep the finished, end the workers."""
    for fut in futures:
        fut.cancel()
    harvest.keep_finished(futures)
    abort = getattr(ex, "abort", None)
    if abort is not None:
        abort()


def run_cells(
    specs: Sequence[Any],
    fn: Callable[[Any], dict],
    executor: cf.Executor | None = None,
    cache: CellCache | None = None,
    *,
    key: Callable[[Any], str] = _key_of,
    progress: Callable[[int], None] | None = None,
    on_record: Callable[[Any, dict, bool], None] | None = None,
    no_worker_timeout_s: float = DEFAULT_NO_WORKER_TIMEOUT_S,
    poll_s: float = 0.5,
) -> list[dict]:
    """Run ``fn(spec)`` for every spec not in ``cache``; the records, in the order of ``specs``.

    ``fn`` must be picklable (a module-level function) for the process and Dask executors. Each
    finished record is written to ``cache`` as soon as it arrives, so an interrupted run resumes
    where it stopped. Every record is normalised through JSON (:func:`normalize_record`), so a
    cached record and a fresh one are identical. ``progress(n)`` is called with the number of
    newly finished cells (cached ones count at once); ``on_record(spec, record, cached)`` after
    each. A cell that raises stops the run with :class:`CellError`, a dead process worker with
    :class:`WorkerDied`, an executor without live workers for ``no_worker_timeout_s`` with
    :class:`NoLiveWorkers`; on any of these and on an interrupt the pending cells are cancelled,
    the executor's workers are ended (its ``abort()``), and the cells finished by then are cached.
    ``executor=None`` runs serially in this process.
    """
    specs = list(specs)
    harvest = _Harvest(specs, [key(s) for s in specs], cache, progress, on_record)
    harvest.load_cached()
    own = executor is None
    ex = SerialExecutor() if own else executor
    futures: dict[cf.Future, str] = {}
    try:
        futures = _submit_all(ex, fn, harvest)
        _wait_all(futures, harvest, ex, no_worker_timeout_s, poll_s)
    except BaseException:
        _stop(ex, futures, harvest)
        raise
    finally:
        if own:
            ex.shutdown()
    return harvest.results  # type: ignore[return-value]
