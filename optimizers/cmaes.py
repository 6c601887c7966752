"""CMA-ES through pycma's ask/tell interface.

The search runs in normalised coordinates ``z in [0, 1]^d`` (``x = low + z (high - low)``), so one
``sigma0`` (default 0.3, a fraction of every range) fits boxes of unequal sides; pycma's bound
handling keeps ``z`` in ``[0, 1]``. ``x0`` is uniform in the box from the run's Generator (not the
centre: a centred start would flatter CMA-ES on centred problems). pycma's seed is drawn from the
Generator in ``[1, 2**31 - 1)`` (pycma treats seed 0 as "random"). pycma stops on its own
criteria (tolfun, tolx, ...) or on ``maxfevals = budget``; a final population that would cross the
budget is truncated and not told.

``noise_handling=True`` adds pycma's uncertainty handling (UH-CMA-ES, Hansen, Niederberger,
Guzzella & Koumoutsakos, IEEE TEC 13 (2009) 180-197) through :class:`cma.NoiseHandler`: after each
generation a few of its points (pycma's rule: the first ones and the best of the rest, about
``2 + popsize / 20``) are evaluated again, as one more batch, and the rank changes between the two
evaluations set a factor on sigma (pycma's ``fmin`` does the same with ``noise_handling``). The
re-evaluated points are the same points (``epsilon = 0``): on a noisy machine a second
measurement of the same command is the noise sample. The fractional count is rounded with the
run's Generator, not numpy's global one.
"""

from __future__ import annotations

import numpy as np

from optimizers.base import AskTell, AskTellOptimizer, Status, Stop


def _noise_handler(d: int, rng: np.random.Generator):
    """A :class:`cma.NoiseHandler` whose choice of points to re-evaluate draws from ``rng``."""
    import cma

    class _Handler(cma.NoiseHandler):
        def indices(self, fit):
            lam = self.lam_reeval if self.lam_reeval else 2 + len(fit) / 20
            lam = int(lam) + ((lam % 1) > rng.random())
            n_first = lam - lam // 2
            order = np.argsort(np.asarray(fit)[n_first:]) + n_first
            return np.asarray(list(range(n_first)) + list(order[: lam - n_first]), dtype=int)

    return _Handler(d, maxevals=[1, 1, 1], epsilon=0.0, parallel=True)


class CMAState(AskTell):
    def __init__(self, bounds, rng, budget, *, sigma0=0.3, popsize=None, x0=None,
                 noise_handling=False):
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
        self.noise = _noise_handler(d, rng) if noise_handling else None
        self._reeval = None  # (Z, f, idx) of the generation whose points are re-evaluated

    def _x(self, Z):
        Z = np.clip(np.asarray(Z, dtype=np.float64), 0.0, 1.0)
        return self.low + Z * (self.high - self.low)

    def ask(self):
        if self._reeval is not None:
            Z, _, idx = self._reeval
            return self._x([Z[i] for i in idx])
        self._Z = self.es.ask()
        return self._x(self._Z)

    def tell(self, X, f):
        if self._reeval is not None:
            Z, f0, idx = self._reeval
            self._reeval = None
            again = iter(f.tolist())
            self.noise.indices = lambda fit: idx  # the points just re-evaluated
            factor = self.noise(Z, f0, lambda points: [next(again) for _ in points])
            del self.noise.indices
            self.es.sigma *= factor
            self.es.countevals += len(idx)
            return
        self.es.tell(self._Z, f.tolist())
        self.nit += 1
        if self.noise is not None:
            idx = self.noise.indices(f.tolist())
            if len(idx):
                self._reeval = (list(self._Z), f.tolist(), idx)

    def stop(self):
        s = self.es.stop()
        if s:
            # pycma's own dict; its maxfevals is our budget, every other entry a convergence test
            status = Status.BUDGET_EXHAUSTED if set(s) == {"maxfevals"} else Status.CONVERGED
            self.stop_reason = Stop(status, dict(s))
        return bool(s)


class CMAES(AskTellOptimizer):
    """CMA-ES (pycma). Options: ``sigma0=0.3`` (fraction of each range), ``popsize=None``
    (pycma's 4 + 3 ln d), ``x0=None`` (uniform random in the box), ``noise_handling=False``
    (UH-CMA-ES re-evaluations, see the module docstring)."""

    name = "cmaes"

    def make_state(self, bounds, budget, rng, **options):
        return CMAState(bounds, rng, budget, **options)
