"""The one calling convention every optimiser of this package follows.

``minimize(fun, bounds, budget, seed, **options) -> OptimizeResult``, in the style of
``scipy.optimize`` for the call and of pycma's ask/tell for population methods:

- ``fun`` takes a float64 batch ``(k, d)`` and returns ``(k,)`` values (one call per population);
- ``bounds`` is ``(d, 2)`` array-like of ``[low, high]`` (finite, ``low < high``);
- ``budget`` is the maximum number of objective evaluations (rows ``fun`` sees). It is never
  exceeded: :class:`BudgetedObjective` truncates the batch that would cross it;
- ``seed`` is an int, a ``numpy.random.SeedSequence`` or a ``numpy.random.Generator``; every random
  draw of a method comes from ``numpy.random.default_rng(seed)``. Same seed, bit-identical result.

Population methods only write their update rules as an :class:`AskTell` state (``ask() -> (k, d)``,
``tell(X, f)``, ``stop()``); :func:`run_ask_tell` runs any of them under the budget and
:class:`BudgetedObjective` records the best-so-far history after every single evaluation.
"""

from __future__ import annotations

import abc
import enum
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

#: Default evaluation budget of every method: the seed paper's ISSA setting (Section 3.2.2),
#: population 30, 500 iterations, 6 scouts: 30 initial + 500 * (30 + 6) evaluations.
DEFAULT_BUDGET = 30 + 500 * (30 + 6)

Objective = Callable[[np.ndarray], np.ndarray]


class BudgetExhausted(Exception):
    """Raised by :class:`BudgetedObjective` when asked to evaluate past the budget."""


class Status(enum.IntEnum):
    """Why a run stopped (``OptimizeResult.status``); the messages are :data:`STATUS_MESSAGES`."""

    CONVERGED = 0  #: the method's own convergence criterion was met (a tolerance)
    SCHEDULE_DONE = 1  #: the method finished its own iteration schedule
    BUDGET_EXHAUSTED = 2  #: the evaluation budget ran out
    BATCH_TRUNCATED = 3  #: the budget ran out inside a batch, which was not told to the method


#: One message per status, as ``scipy.optimize`` keeps them in one table.
STATUS_MESSAGES: Mapping[Status, str] = MappingProxyType({
    Status.CONVERGED: "converged: the method's own stopping criterion was met",
    Status.SCHEDULE_DONE: "the method's iteration schedule is complete",
    Status.BUDGET_EXHAUSTED: "the evaluation budget is exhausted",
    Status.BATCH_TRUNCATED: "the evaluation budget is exhausted (the last batch was truncated)",
})

#: The statuses in which the method stopped on its own terms (``OptimizeResult.success``); running
#: out of budget is not one, as scipy's ``maxiter``/``maxfev`` are not.
SUCCESS_STATUSES = frozenset({Status.CONVERGED, Status.SCHEDULE_DONE})


@dataclass(frozen=True)
class Stop:
    """A structured stop reason: the :class:`Status` and the criteria that fired with their
    values, as pycma's ``es.stop()`` dict (e.g. ``{"tolfun": 1e-11}``, ``{"iterations": 500}``,
    ``{"budget": 1000}``)."""

    status: Status
    criteria: Mapping[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "status", Status(self.status))
        object.__setattr__(self, "criteria", dict(self.criteria))

    @classmethod
    def budget(cls, budget: int, truncated: bool = False) -> Stop:
        return cls(Status.BATCH_TRUNCATED if truncated else Status.BUDGET_EXHAUSTED,
                   {"budget": int(budget)})


@dataclass(frozen=True)
class OptimizeResult:
    """Outcome of one ``minimize`` call.

    Attributes
    ----------
    x : (d,) best point evaluated.
    fun : its objective value.
    nfev : number of objective evaluations (rows ``fun`` saw), ``<= budget``.
    history : (nfev,) best-so-far value after every evaluation (monotone non-increasing).
    nit : iterations (generations) of the method.
    status : why it stopped, a :class:`Status`.
    success : whether it stopped on its own terms (:data:`SUCCESS_STATUSES`).
    message : ``STATUS_MESSAGES[status]``.
    stop : the criteria that fired, with their values (pycma style, see :class:`Stop`).
    name : registry name of the method.
    """

    x: np.ndarray
    fun: float
    nfev: int
    history: np.ndarray = field(repr=False)
    nit: int = 0
    status: Status = Status.BUDGET_EXHAUSTED
    stop: Mapping[str, object] = field(default_factory=dict)
    name: str = ""

    @property
    def success(self) -> bool:
        return self.status in SUCCESS_STATUSES

    @property
    def message(self) -> str:
        return STATUS_MESSAGES[self.status]


# ----------------------------------------------------------------------------- validation


def validate_bounds(bounds) -> np.ndarray:
    """Return ``bounds`` as a float64 ``(d, 2)`` array, or raise a ValueError naming the fault."""
    try:
        b = np.array(bounds, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"bounds: cannot convert to a float array ({exc})") from exc
    if b.ndim != 2 or b.shape[1] != 2 or b.shape[0] < 1:
        raise ValueError(f"bounds: expected shape (d, 2) of [low, high] rows, got {b.shape}")
    if not np.all(np.isfinite(b)):
        rows = np.flatnonzero(~np.all(np.isfinite(b), axis=1)).tolist()
        raise ValueError(f"bounds: must be finite; non-finite rows {rows}")
    bad = np.flatnonzero(b[:, 0] >= b[:, 1])
    if bad.size:
        raise ValueError(f"bounds: need low < high; violated in rows {bad.tolist()}")
    return b


def validate_budget(budget) -> int:
    """Return ``budget`` as an int >= 1, or raise a ValueError."""
    if isinstance(budget, (bool, np.bool_)) or not isinstance(budget, (int, np.integer)):
        if isinstance(budget, float) and budget.is_integer():
            budget = int(budget)
        else:
            raise ValueError(f"budget: expected an integer number of evaluations, got {budget!r}")
    if budget < 1:
        raise ValueError(f"budget: must be >= 1 evaluation, got {budget}")
    return int(budget)


def as_generator(seed) -> np.random.Generator:
    """``numpy.random.default_rng(seed)``; a Generator is used as is (its state advances)."""
    if seed is None:
        raise ValueError("seed: pass an int or a numpy Generator (no time-based seeding)")
    return np.random.default_rng(seed)


# ------------------------------------------------------------------------ budgeted objective


class BudgetedObjective:
    """Wrap ``fun`` so that it is evaluated at most ``budget`` times and every value is recorded.

    Calling it with a batch ``X`` of ``k`` rows evaluates ``min(k, remaining)`` rows and returns
    their values, so a caller sees a truncated batch as a shorter result; calling it with nothing
    left raises :class:`BudgetExhausted`.
    """

    def __init__(self, fun: Objective, bounds: np.ndarray, budget: int):
        if not callable(fun):
            raise TypeError(f"fun: must be callable, got {type(fun).__name__}")
        self.fun = fun
        self.bounds = bounds
        self.d = bounds.shape[0]
        self.budget = budget
        self.nfev = 0
        self.best_f = np.inf
        self.best_x: np.ndarray | None = None
        self._history: list[np.ndarray] = []

    @property
    def remaining(self) -> int:
        return self.budget - self.nfev

    def __call__(self, X) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != self.d:
            raise ValueError(f"batch: expected shape (k, {self.d}), got {X.shape}")
        k = min(X.shape[0], self.budget - self.nfev)
        if k <= 0:
            raise BudgetExhausted(f"budget of {self.budget} evaluations exhausted")
        Xk = X[:k].copy()  # a private copy: fun may not alter the method's state
        f = self.fun(Xk)
        if not (isinstance(f, np.ndarray) and f.dtype == np.float64):
            f = np.asarray(f, dtype=np.float64)
        if f.shape != (k,):
            raise ValueError(
                f"fun: must return shape (k,) = ({k},) for a batch of shape {Xk.shape}, "
                f"got shape {f.shape}"
            )
        # argmin returns the first NaN if there is one, so one look at the minimum catches
        # NaN and -inf
        j = int(f.argmin())
        fj = f[j]
        if not fj > -np.inf:
            bad = np.flatnonzero(~(f > -np.inf))
            r = int(bad[0])
            raise ValueError(
                f"fun: returned {'NaN' if np.isnan(f[r]) else '-inf'} at row {r} of the batch "
                f"(x = {Xk[r].tolist()}); rows with NaN/-inf: {bad.tolist()}"
            )
        self.nfev += k
        if fj < self.best_f or self.best_x is None:
            self.best_f = float(fj)
            self.best_x = Xk[j].copy()
        self._history.append(f.copy())  # values; the best-so-far curve is formed in `history`
        return f

    @property
    def history(self) -> np.ndarray:
        if not self._history:
            return np.empty(0)
        return np.minimum.accumulate(np.concatenate(self._history))

    def result(self, name: str, nit: int, stop: Stop) -> OptimizeResult:
        if self.best_x is None:
            raise RuntimeError(f"{name}: no evaluation was made")
        hist = self.history
        hist.setflags(write=False)
        x = self.best_x.copy()
        x.setflags(write=False)
        return OptimizeResult(
            x=x, fun=self.best_f, nfev=self.nfev, history=hist, nit=nit, status=stop.status,
            stop=stop.criteria, name=name,
        )


# ---------------------------------------------------------------------------- ask / tell


class AskTell(abc.ABC):
    """State of a population method: ``ask`` a batch, ``tell`` its values, until ``stop``.

    When ``stop()`` turns true, ``stop_reason`` says why (default: the schedule is complete).
    """

    nit: int = 0
    stop_reason: Stop | None = None

    @abc.abstractmethod
    def ask(self) -> np.ndarray:
        """Next batch of candidate points, shape ``(k, d)``."""

    @abc.abstractmethod
    def tell(self, X: np.ndarray, f: np.ndarray) -> None:
        """Values ``f`` (k,) of the batch ``X`` returned by the last ``ask``."""

    def stop(self) -> bool:
        """True when the method has finished its own schedule (budget aside)."""
        return False


def run_ask_tell(state: AskTell, objective: BudgetedObjective) -> tuple[int, Stop]:
    """Drive ``state`` under ``objective``'s budget; return ``(nit, stop reason)``.

    A batch that would cross the budget is truncated by the objective and not told (a partial
    population would break most update rules); its evaluations still count and are recorded.
    """
    while not state.stop():
        if objective.remaining <= 0:
            return state.nit, Stop.budget(objective.budget)
        X = state.ask()
        f = objective(X)
        if f.shape[0] < X.shape[0]:
            return state.nit, Stop.budget(objective.budget, truncated=True)
        state.tell(X, f)
    return state.nit, state.stop_reason or Stop(Status.SCHEDULE_DONE, {"iterations": state.nit})


# ------------------------------------------------------------------------------ optimiser


class Optimizer(abc.ABC):
    """Base of every method: validation, seeding and result assembly live here.

    Subclasses implement :meth:`_run` (or, for ask/tell methods, :meth:`make_state`).
    """

    name: str = ""

    def default_budget(self, d: int, options: dict) -> int:
        return DEFAULT_BUDGET

    def minimize(self, fun: Objective, bounds, budget: int | None = None, seed=0,
                 **options) -> OptimizeResult:
        """Minimise ``fun`` over the box ``bounds`` with at most ``budget`` evaluations.

        ``budget=None`` means the method's default (:data:`DEFAULT_BUDGET` unless stated).
        """
        b = validate_bounds(bounds)
        budget = validate_budget(self.default_budget(b.shape[0], options) if budget is None
                                 else budget)
        rng = as_generator(seed)
        objective = BudgetedObjective(fun, b, budget)
        nit, stop = self._run(objective, b, rng, **options)
        return objective.result(self.name, nit, stop)

    @abc.abstractmethod
    def _run(self, objective: BudgetedObjective, bounds: np.ndarray, rng: np.random.Generator,
             **options) -> tuple[int, Stop]:
        """Spend (part of) ``objective``'s budget; return ``(nit, stop reason)``."""

    def __repr__(self) -> str:
        return f"<optimizer {self.name!r}>"


class AskTellOptimizer(Optimizer):
    """An optimiser defined by its :class:`AskTell` state, run by :func:`run_ask_tell`."""

    @abc.abstractmethod
    def make_state(self, bounds: np.ndarray, budget: int, rng: np.random.Generator,
                   **options) -> AskTell:
        """A fresh state for one run."""

    def _run(self, objective, bounds, rng, **options):
        state = self.make_state(bounds, objective.budget, rng, **options)
        return run_ask_tell(state, objective)
