"""Bounded nonlinear least squares (``scipy.optimize.least_squares``, trust-region reflective).

Only for problems whose objective is a sum of squares, ``fun(X) == sum(residuals(X)**2, axis=1)``.
The residuals come from the ``residuals=`` option or from an attribute ``fun.residuals``; like
``fun`` they are batched: ``(k, d) -> (k, m)``. lsq never calls ``fun`` itself: every residual row
it evaluates counts as one evaluation against the budget, and the recorded objective value is
``sum(r**2)``.

The Jacobian is a forward-difference one computed here in one batched call of ``d`` rows (step
``sqrt(eps) * max(1, |x_j|)``, taken backwards at an upper bound); those ``d`` rows count as ``d``
evaluations. When the budget runs out in the middle of a step, the run stops and returns the best
point evaluated. The start is uniform in the box from the run's Generator (or ``x0=``); with
``restarts=r`` it starts again from up to ``r`` further random points while budget remains.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from optimizers.base import BudgetExhausted, Optimizer, Status, Stop


class LeastSquares(Optimizer):
    """scipy ``least_squares`` (trf) on the problem's residuals. Options: ``residuals=None``
    (else ``fun.residuals``), ``x0=None``, ``restarts=0``, ``ftol=xtol=gtol=1e-12``."""

    name = "lsq"

    def minimize(self, fun, bounds, budget=None, seed=0, *, residuals=None, **options):
        if residuals is None:
            residuals = getattr(fun, "residuals", None)
        if residuals is None or not callable(residuals):
            raise ValueError(
                "residuals: lsq needs the residuals of a sum-of-squares objective; pass "
                "residuals=callable((k, d) -> (k, m)) or set fun.residuals"
            )
        cache = {}

        def sum_of_squares(X):
            R = np.asarray(residuals(X), dtype=np.float64)
            if R.ndim != 2 or R.shape[0] != X.shape[0]:
                raise ValueError(f"residuals: must return shape (k, m) for a batch of {X.shape},"
                                 f" got {R.shape}")
            cache["R"] = R
            return np.sum(R * R, axis=1)

        # validation, seeding, budget and result as for every method; _run gets the cache
        return super().minimize(sum_of_squares, bounds, budget, seed, cache=cache, **options)

    def _run(self, objective, bounds, rng, *, cache, x0=None, restarts=0, ftol=1e-12,
             xtol=1e-12, gtol=1e-12):
        low, high = bounds[:, 0], bounds[:, 1]
        d = bounds.shape[0]
        h_rel = np.sqrt(np.finfo(np.float64).eps)
        recent: dict[bytes, np.ndarray] = {}  # residuals at the last few points (no re-evaluation)

        def r(x):
            objective(x[None, :])
            out = cache["R"][0].copy()
            if len(recent) > 8:
                recent.pop(next(iter(recent)))
            recent[x.tobytes()] = out
            return out

        def jac(x):
            r0 = recent.get(x.tobytes())
            if r0 is None:
                r0 = r(x)
            h = h_rel * np.maximum(1.0, np.abs(x))
            h = np.where(x + h > high, -h, h)
            f = objective(x[None, :] + np.diag(h))
            if f.shape[0] < d:
                raise BudgetExhausted
            return ((cache["R"] - r0[None, :]) / h[:, None]).T

        nit, stop = 0, None
        for k in range(int(restarts) + 1):
            if objective.remaining <= 0:
                stop = Stop.budget(objective.budget)
                break
            start = (low + (high - low) * rng.random(d)) if (k > 0 or x0 is None) else \
                np.clip(np.asarray(x0, dtype=np.float64), low, high)
            try:
                res = least_squares(
                    r, start, jac=jac, bounds=(low, high),
                    method="trf", ftol=ftol, xtol=xtol, gtol=gtol, max_nfev=objective.remaining,
                )
                nit += int(res.nfev)
                stop = _least_squares_stop(res.status, objective.budget, ftol, xtol, gtol)
            except BudgetExhausted:
                stop = Stop.budget(objective.budget, truncated=True)
                break
        return nit, stop


def _least_squares_stop(status: int, budget: int, ftol: float, xtol: float, gtol: float) -> Stop:
    """scipy ``least_squares``'s status as a :class:`Stop` (1: gtol, 2: ftol, 3: xtol, 4: ftol and
    xtol; 0: ``max_nfev``, which is the remaining budget)."""
    fired = {1: {"gtol": gtol}, 2: {"ftol": ftol}, 3: {"xtol": xtol},
             4: {"ftol": ftol, "xtol": xtol}}
    if status in fired:
        return Stop(Status.CONVERGED, fired[status])
    if status == 0:
        return Stop.budget(budget)
    raise RuntimeError(f"lsq: scipy least_squares returned status {status}")
