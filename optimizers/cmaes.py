"""CMA-ES through pycma's ask/tell interface.

The search runs in normalised coordinates ``z in [0, 1]^d`` (``x = low + z (high - low)``), so one
``sigma0`` (default 0.3, a fraction of every range) fits boxes of unequal sides; pycma's bound
handling keeps ``z`` in ``[0, 1]``. ``x0`` is uniform in the box from the run's Generator (not the
centre: a centred start would flatter CMA-ES on centred problems). pycma's seed is drawn from the
Generator in ``[1, 2**31 - 1)`` (pycma treats seed 0 as "random"). pycma stops on its own
criteria (tolfun, tolx, ...) or on ``maxfevals = budget``; a final population that would cross the
budget is truncated and not told.
"""

from __future__ import annotations

import numpy as np

from optimizers.base import AskTell, AskTellOptimizer, Status, Stop


class CMAState(AskTell):
    def __init__(self, bounds, rng, budget, *, sigma0=0.3, popsize=None, x0=None):
        import cma

        self.low, self.high = bounds[:, 0], bounds[:, 1]
        d = bounds.shape[0]
        if x0 is None:
            z0 = rng.random(d)
        else:
            z0 = (np.asarray(x0, dtype=np.float64) - self.low) / (self.high - self.low)
        opts = {
            "seed": int(rng.integers(1, 2**31 - 1)),
            "bounds": [0.0, 1.0],
            "maxfevals": int(budget),
            "verbose": -9,
            "verb_disp": 0,
            "verb_log": 0,
        }
        if popsize is not None:
            opts["popsize"] = int(popsize)
        self.es = cma.CMAEvolutionStrategy(z0.tolist(), float(sigma0), opts)
        self._Z = None

    def ask(self):
        self._Z = self.es.ask()
        Z = np.clip(np.asarray(self._Z, dtype=np.float64), 0.0, 1.0)
        return self.low + Z * (self.high - self.low)

    def tell(self, X, f):
        self.es.tell(self._Z, f.tolist())
        self.nit += 1

    def stop(self):
        s = self.es.stop()
        if s:
            # pycma's own dict; its maxfevals is our budget, every other entry a convergence test
            status = Status.BUDGET_EXHAUSTED if set(s) == {"maxfevals"} else Status.CONVERGED
            self.stop_reason = Stop(status, dict(s))
        return bool(s)


class CMAES(AskTellOptimizer):
    """CMA-ES (pycma). Options: ``sigma0=0.3`` (fraction of each range), ``popsize=None``
    (pycma's 4 + 3 ln d), ``x0=None`` (uniform random in the box)."""

    name = "cmaes"

    def make_state(self, bounds, budget, rng, **options):
        return CMAState(bounds, rng, budget, **options)
