"""Improved sparrow search algorithm (ISSA) of Li et al., Machines 2023, 11, 520 (Eq. 23-24).

SSA (Xue & Shen 2020, :mod:`optimizers.ssa`) with the producer step replaced by a move towards the
best position with a dynamic weight (Eq. 23)::

    omega = omega_max - (omega_max - omega_min) t / T + (0.5 - q) (1 - t/T)^2,   q ~ U(0, 1)

and (Eq. 24)::

    x_i <- x_i + omega (x_best - x_i)   if R2 < ST
    x_i <- x_i + Q L                    otherwise (Q ~ N(0, 1), L a row of ones)

``t`` is the 1-based iteration, ``T`` the number of iterations, q drawn once per iteration (omega is
the weight of iteration t), x_best the best personal best so far. Scroungers and scouts are SSA's.

Paper settings (Section 3.2.2), the defaults here: population 30, 500 iterations, 20 % producers
(rNum = 0.2 Sizepop), 20 % scouts, omega_max 0.9, omega_min 0.4, ST 0.8. One iteration costs
n + SD = 36 evaluations, so the default budget (``budget=None``) is 30 + 500 * 36 = 18 030
evaluations: the initial population plus exactly 500 iterations. With an explicit budget,
T = (budget - 30) // 36 unless ``iterations`` is given.
"""

from __future__ import annotations

import numpy as np

from optimizers.ssa import SSA, SSAState


def dynamic_weight(t, T, q, omega_max=0.9, omega_min=0.4):
    """Eq. 23: ``omega_max - (omega_max - omega_min) t/T + (0.5 - q) (1 - t/T)^2``."""
    s = np.asarray(t, dtype=np.float64) / T
    return omega_max - (omega_max - omega_min) * s + (0.5 - np.asarray(q)) * (1.0 - s) ** 2


def issa_producer_update(X, x_best, omega, R2, Q, ST) -> np.ndarray:
    """Eq. 24: ``X + omega (x_best - X)`` if R2 < ST, else ``X + Q L``.

    X (k, d) producers' personal bests; x_best (d,); omega scalar (Eq. 23); R2 scalar;
    Q (k,) standard normal; ST safety threshold.
    """
    X = np.asarray(X, dtype=np.float64)
    if R2 < ST:
        return X + omega * (np.asarray(x_best, dtype=np.float64) - X)
    return X + np.asarray(Q, dtype=np.float64)[:, None]


class ISSAState(SSAState):
    """SSA state whose producers follow Eq. 23-24."""

    def __init__(self, bounds, rng, budget, *, omega_max=0.9, omega_min=0.4, **options):
        super().__init__(bounds, rng, budget, **options)
        self.omega_max = float(omega_max)
        self.omega_min = float(omega_min)

    def _producer_step(self, Xp, ranks):
        k = Xp.shape[0]
        R2, q = self.rng.random(2)
        Q = self.rng.standard_normal(k)
        omega = float(dynamic_weight(self.t, self.T, q, self.omega_max, self.omega_min))
        return issa_producer_update(Xp, self.best_x, omega, R2, Q, self.ST)


class ISSA(SSA):
    """ISSA (Li et al. 2023, Eq. 23-24). Options: SSA's plus ``omega_max=0.9``,
    ``omega_min=0.4``."""

    name = "issa"
    state_class = ISSAState
