"""Particle swarm optimisation: global-best PSO with Clerc-Kennedy constriction.

Written here rather than imported: pyswarms, the usual choice, has had no release since 2021, and
the PSO packages on PyPI that are maintained are small single-author projects (or, like nevergrad,
a large toolbox for one method). Standard constricted PSO (Clerc & Kennedy, IEEE TEC 6 (2002)
58-73) is a few lines::

    v <- chi (v + c1 r1 (p_i - x) + c2 r2 (g - x)),   chi = 0.72984, c1 = c2 = 2.05
    x <- clip(x + v, low, high)    (velocity zeroed on the coordinates that hit a bound)

r1, r2 ~ U(0,1) per coordinate, p_i the personal best, g the swarm's best; velocities start as
``(u - x) / 2`` with u uniform in the box (SPSO 2011) and are clamped to ``vmax`` times the range.
"""

from __future__ import annotations

import numpy as np

from optimizers.base import AskTell, AskTellOptimizer


class PSOState(AskTell):
    def __init__(self, bounds, rng, budget, *, swarm_size=40, chi=0.72984, c1=2.05, c2=2.05,
                 vmax=1.0):
        if swarm_size < 2:
            raise ValueError(f"swarm_size: need at least 2 particles, got {swarm_size}")
        self.low, self.high = bounds[:, 0], bounds[:, 1]
        self.width = self.high - self.low
        self.rng = rng
        self.n = int(swarm_size)
        self.chi, self.c1, self.c2 = float(chi), float(c1), float(c2)
        self.vmax = float(vmax) * self.width
        d = bounds.shape[0]
        self.X = self.low + self.width * rng.random((self.n, d))
        self.V = (self.low + self.width * rng.random((self.n, d)) - self.X) / 2.0
        self.P = self.pf = None

    def ask(self):
        if self.P is None:
            return self.X
        r1 = self.rng.random(self.X.shape)
        r2 = self.rng.random(self.X.shape)
        g = self.P[int(np.argmin(self.pf))]
        V = self.chi * (self.V + self.c1 * r1 * (self.P - self.X) + self.c2 * r2 * (g - self.X))
        V = np.clip(V, -self.vmax, self.vmax)
        X = self.X + V
        hit = (X < self.low) | (X > self.high)
        V[hit] = 0.0
        self.V = V
        self.X = np.clip(X, self.low, self.high)
        return self.X

    def tell(self, X, f):
        if self.P is None:
            self.P, self.pf = X.copy(), f.copy()
            return
        better = f < self.pf
        self.P[better] = X[better]
        self.pf[better] = f[better]
        self.nit += 1


class PSO(AskTellOptimizer):
    """Constricted global-best PSO. Options: ``swarm_size=40``, ``chi=0.72984``, ``c1=c2=2.05``,
    ``vmax=1.0`` (fraction of each range)."""

    name = "pso"

    def make_state(self, bounds, budget, rng, **options):
        return PSOState(bounds, rng, budget, **options)
