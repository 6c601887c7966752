"""Optimisers behind one interface: ``optimizers.get(name).minimize(fun, bounds, budget, seed)``.

``fun`` takes a float64 batch ``(k, d)`` and returns ``(k,)``; the result is an
:class:`~optimizers.base.OptimizeResult` (``x``, ``fun``, ``nfev``, best-so-far ``history``, ...).
See ``docs/optimizers.md``.

Names: ``issa`` (Li et al. 2023, Eq. 23-24), ``ssa`` (Xue & Shen 2020), ``random``, ``de`` (scipy),
``cmaes`` (pycma), ``pso`` (constricted PSO), ``lsq`` (scipy least_squares, residual problems only),
``bo`` (BoTorch batch Bayesian optimisation, qLogNEI; small budgets).
"""

from __future__ import annotations

from collections.abc import Callable

from optimizers.base import (
    DEFAULT_BUDGET,
    STATUS_MESSAGES,
    SUCCESS_STATUSES,
    AskTell,
    AskTellOptimizer,
    BudgetedObjective,
    BudgetExhausted,
    Optimizer,
    OptimizeResult,
    Status,
    Stop,
    run_ask_tell,
)
from optimizers.bo import BayesianOptimization
from optimizers.cmaes import CMAES
from optimizers.de import DifferentialEvolution
from optimizers.issa import ISSA
from optimizers.lsq import LeastSquares
from optimizers.pso import PSO
from optimizers.random_search import RandomSearch
from optimizers.ssa import SSA

_REGISTRY: dict[str, Callable[[], object]] = {
    "issa": ISSA,
    "ssa": SSA,
    "random": RandomSearch,
    "de": DifferentialEvolution,
    "cmaes": CMAES,
    "pso": PSO,
    "lsq": LeastSquares,
    "bo": BayesianOptimization,
}


def register(name: str, factory: Callable[[], object]) -> None:
    """Add a method: ``factory()`` returns an object with ``.name`` and ``.minimize``."""
    if name in _REGISTRY:
        raise ValueError(f"name: {name!r} is already registered")
    _REGISTRY[name] = factory


def available() -> list[str]:
    """Sorted names accepted by :func:`get`."""
    return sorted(_REGISTRY)


def get(name: str):
    """A fresh optimiser object for ``name``; KeyError listing the available names otherwise."""
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown optimizer {name!r}; available: {', '.join(available())}") from None
    return factory()


__all__ = [
    "CMAES",
    "DEFAULT_BUDGET",
    "ISSA",
    "PSO",
    "SSA",
    "STATUS_MESSAGES",
    "SUCCESS_STATUSES",
    "AskTell",
    "AskTellOptimizer",
    "BayesianOptimization",
    "BudgetExhausted",
    "BudgetedObjective",
    "DifferentialEvolution",
    "LeastSquares",
    "OptimizeResult",
    "Optimizer",
    "RandomSearch",
    "Status",
    "Stop",
    "available",
    "get",
    "register",
    "run_ask_tell",
]
