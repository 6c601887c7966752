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
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any

from experiments.cache import CellCache, normalize_record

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
    """Pool worker initialiser: as :func:`_init_worker`, and Ctrl-C is left to the parent.

    The parent cancels the pending cells and waits for the running ones; workers that died on
    SIGINT would break the pool and print a traceback each.
    """
    _init_worker()
    with contextlib.suppress(ValueError, OSError):
        signal.signal(signal.SIGINT, signal.SIG_IGN)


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
        if address is None:
            with _single_thread_environ():
                self.cluster = LocalCluster(n_workers=workers or default_workers(),
                                            threads_per_worker=1, processes=True,
                                            dashboard_address=None)
            self.client = Client(self.cluster)
        else:
            self.client = Client(address)
        with contextlib.suppress(Exception):
            self.client.run(_init_worker)
        self._executor = self.client.get_executor(pure=False)

    def submit(self, fn, /, *args, **kwargs):
        return self._executor.submit(fn, *args, **kwargs)

    def map(self, fn, *iterables, timeout=None, chunksize=1):
        return self._executor.map(fn, *iterables, timeout=timeout)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        with contextlib.suppress(Exception):
            self._executor.shutdown(wait=wait)
        with contextlib.suppress(Exception):
            self.client.close()
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close()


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

    def __init__(self, spec: Any, exc: BaseException):
        super().__init__(f"cell {spec!r} failed: {type(exc).__name__}: {exc}")
        self.spec = spec


def _key_of(spec: Any) -> str:
    return spec.key()


def run_cells(
    specs: Sequence[Any],
    fn: Callable[[Any], dict],
    executor: cf.Executor | None = None,
    cache: CellCache | None = None,
    *,
    key: Callable[[Any], str] = _key_of,
    progress: Callable[[int], None] | None = None,
    on_record: Callable[[Any, dict, bool], None] | None = None,
) -> list[dict]:
    """Run ``fn(spec)`` for every spec not in ``cache``; the records, in the order of ``specs``.

    ``fn`` must be picklable (a module-level function) for the process and Dask executors. Each
    finished record is written to ``cache`` as soon as it arrives, so an interrupted run resumes
    where it stopped. Every record is normalised through JSON (:func:`normalize_record`), so a
    cached record and a fresh one are identical. ``progress(n)`` is called with the number of
    newly finished cells (cached ones count at once); ``on_record(spec, record, cached)`` after
    each. A cell that raises stops the run with :class:`CellError` (pending cells are cancelled;
    the finished ones stay cached). ``executor=None`` runs serially in this process.
    """
    specs = list(specs)
    keys = [key(s) for s in specs]
    results: list[dict | None] = [None] * len(specs)
    todo: dict[str, list[int]] = {}
    n_cached = 0
    for i, k in enumerate(keys):
        rec = cache.get(k) if cache is not None else None
        if rec is not None:
            results[i] = rec
            n_cached += 1
            if on_record is not None:
                on_record(specs[i], rec, True)
        else:
            todo.setdefault(k, []).append(i)  # duplicate specs run once
    if progress is not None and n_cached:
        progress(n_cached)

    own = executor is None
    ex = SerialExecutor() if own else executor
    futures: dict[cf.Future, str] = {}
    harvested: set[str] = set()

    def harvest(fut: cf.Future) -> None:
        k = futures[fut]
        idx = todo[k]
        try:
            rec = fut.result()
        except BaseException as exc:
            raise CellError(specs[idx[0]], exc) from exc
        if not isinstance(rec, dict):
            raise CellError(specs[idx[0]],
                            TypeError(f"expected a dict record, got {type(rec).__name__}"))
        rec = normalize_record(rec)
        if cache is not None:
            cache.put(k, rec)
        harvested.add(k)
        for i in idx:
            results[i] = rec
        if on_record is not None:
            on_record(specs[idx[0]], rec, False)
        if progress is not None:
            progress(len(idx))

    try:
        for k, idx in todo.items():
            futures[ex.submit(fn, specs[idx[0]])] = k
        for fut in cf.as_completed(futures):
            harvest(fut)
    except BaseException:
        for fut in futures:
            fut.cancel()
        # keep what already finished (cached), so a rerun resumes from there
        for fut, k in futures.items():
            if k not in harvested and fut.done() and not fut.cancelled() \
                    and fut.exception() is None:
                with contextlib.suppress(Exception):
                    harvest(fut)
        raise
    finally:
        if own:
            ex.shutdown()
    return results  # type: ignore[return-value]
