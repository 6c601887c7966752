"""Differential evolution through ``scipy.optimize.differential_evolution``.

Run vectorised (one call per generation; scipy passes ``x`` of shape ``(d, S)``), without the
L-BFGS-B polish (its evaluations would not respect the budget), with ``updating="deferred"``
(required by ``vectorized``) and ``tol=0`` so that it runs on the budget, not on scipy's
population-spread criterion. ``S = max(5, popsize * d)`` and ``maxiter`` is chosen so that
``S * (maxiter + 1) >= budget``; the generation that would cross the budget is truncated by the
budgeted objective, which then stops scipy. The random stream is a child of the run's Generator.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import differential_evolution

from optimizers.base import BudgetExhausted, Optimizer, Status, Stop


class DifferentialEvolution(Optimizer):
    """scipy's DE. Options: ``popsize=15``, ``strategy="best1bin"``, ``mutation=(0.5, 1)``,
    ``recombination=0.7``, ``init="latinhypercube"``, ``tol=0.0``."""

    name = "de"

    def _run(self, objective, bounds, rng, *, popsize=15, strategy="best1bin",
             mutation=(0.5, 1.0), recombination=0.7, init="latinhypercube", tol=0.0):
        d = bounds.shape[0]
        S = max(5, int(popsize) * d)
        maxiter = max(0, math.ceil(objective.budget / S) - 1)
        generations = 0
        raised: list[BaseException] = []

        def f(xt):
            nonlocal generations
            X = np.atleast_2d(np.asarray(xt).T)
            try:
                values = objective(X)
            except BaseException as exc:  # scipy replaces it by its own message: keep ours
                raised.append(exc)
                raise
            generations += 1
            if values.shape[0] < X.shape[0]:
                raise BudgetExhausted
            return values

        try:
            res = differential_evolution(
                f, bounds, strategy=strategy, maxiter=maxiter, popsize=popsize, tol=tol,
                mutation=mutation, recombination=recombination, rng=rng.spawn(1)[0],
                polish=False, init=init, updating="deferred", vectorized=True,
            )
        except BudgetExhausted:
            return max(0, generations - 1), Stop.budget(objective.budget, truncated=True)
        except Exception:
            # the objective's own error (NaN, shape...), not scipy's "map-like callable" text
            if raised and not isinstance(raised[0], BudgetExhausted):
                raise raised[0] from None
            if raised:
                return max(0, generations - 1), Stop.budget(objective.budget, truncated=True)
            raise
        if res.success:  # scipy's population-spread test (tol, atol)
            return int(res.nit), Stop(Status.CONVERGED, {"tol": tol})
        return int(res.nit), Stop(Status.SCHEDULE_DONE, {"maxiter": maxiter})
