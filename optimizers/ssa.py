"""Sparrow search algorithm (SSA), faithful to Xue & Shen 2020.

J. Xue, B. Shen, "A novel swarm intelligence optimization approach: sparrow search algorithm",
Systems Science & Control Engineering 8 (2020) 22-34 (ref. [19] of Li et al., Machines 2023).

Notation: population ``n``, dimension ``d``, iteration ``t`` of ``T``, sparrows ranked best first
by their *personal best* fitness, rank ``i`` counted from 1 (a 0-based rank would give
``exp(0) = 1`` and freeze the best producer). As in the authors' reference code every update starts
from the sparrow's personal best ``pX``, positions are clipped to the bounds, and one iteration costs
``n + SD`` evaluations (every sparrow once, the SD scouts a second time).

One iteration, in two batched evaluations (producers; then scroungers and scouts together, the
scouts' rule depending only on the iteration-start personal bests):

1. producers, the best ``PD`` (20 %) sparrows, :func:`producer_update`; R2 ~ U(0,1) drawn once:
   ``x_i * exp(-i / (alpha_i T))``, alpha_i ~ U(0,1], if R2 < ST, else ``x_i + Q_i L``,
   Q_i ~ N(0,1) (a scalar per sparrow), L a row of ones;
2. scroungers, the other ``n - PD``, :func:`scrounger_update`: the starving ones (i > n/2) fly to
   ``Q_i exp((x_worst - x_i) / i^2)``, the others to ``x_P + |x_i - x_P| A+ L`` with ``x_P`` the best
   producer position after step 1, A a random +-1 row and ``A+ = A^T (A A^T)^-1``;
3. scouts, ``SD`` (20 %) sparrows drawn at random each iteration, :func:`scout_update`:
   ``x_best + beta |x_i - x_best|`` (beta ~ N(0,1) per coordinate) if f_i > f_best, else
   ``x_i + K |x_i - x_worst| / ((f_i - f_worst) + eps)``, K ~ U(-1,1).

Then every sparrow keeps its new position as personal best if it improved. ``x_worst`` and
``f_worst`` are the current position and personal-best value of the sparrow with the worst personal
best at the start of the iteration (as in the reference code); ``x_best, f_best`` the best personal
best so far.
"""

from __future__ import annotations

import numpy as np

from optimizers.base import AskTell, AskTellOptimizer, Status, Stop

_EXP_CAP = 700.0

# ---------------------------------------------------------------------------- update rules
# Pure functions: every random number is an argument, so tests can check them by hand.


def producer_update(X, ranks, alpha, R2, Q, ST, T) -> np.ndarray:
    """SSA producer step (Xue & Shen 2020, Eq. 3).

    X (k, d) personal bests of the producers; ranks (k,) their 1-based ranks i; alpha (k,) in
    (0, 1]; R2 scalar alarm value; Q (k,) standard normal; ST safety threshold; T iterations.
    Returns ``X * exp(-i / (alpha T))`` if R2 < ST, else ``X + Q L``.
    """
    X = np.asarray(X, dtype=np.float64)
    if R2 < ST:
        factor = np.exp(-np.asarray(ranks, dtype=np.float64) / (np.asarray(alpha) * T))
        return X * factor[:, None]
    return X + np.asarray(Q, dtype=np.float64)[:, None]


def scrounger_update(X, ranks, n, x_producer, x_worst, A, Q) -> np.ndarray:
    """SSA scrounger step (Xue & Shen 2020, Eq. 4).

    X (k, d) personal bests; ranks (k,) 1-based; n population size; x_producer (d,) best producer
    position after the producer step; x_worst (d,); A (k, d) entries +-1; Q (k,) standard normal.
    Rank i > n/2 (starving): ``Q exp((x_worst - x_i) / i^2)``; otherwise
    ``x_P + |x_i - x_P| A+ L`` with ``A+ = A^T (A A^T)^-1``, i.e. every coordinate moves by the
    same scalar ``sum_k A_k |x_ik - x_Pk| / d``.
    """
    X = np.asarray(X, dtype=np.float64)
    ranks = np.asarray(ranks, dtype=np.float64)[:, None]
    A = np.asarray(A, dtype=np.float64)
    xp = np.asarray(x_producer, dtype=np.float64)
    # exp overflows past ~709; capping the exponent there changes nothing once clipped to bounds
    exponent = np.minimum((np.asarray(x_worst) - X) / (ranks * ranks), _EXP_CAP)
    starving = np.asarray(Q, dtype=np.float64)[:, None] * np.exp(exponent)
    # |x_i - x_P| A+ L with A+ = A^T (A A^T)^-1: the scalar (|x_i - x_P| . A) / (A . A), and
    # A . A = d for entries +-1
    step = (np.abs(X - xp) * A).sum(axis=1) / A.shape[1]
    return np.where(ranks > n / 2, starving, xp + step[:, None])


def scout_update(X, f, x_best, f_best, x_worst, f_worst, beta, K, eps=1e-50) -> np.ndarray:
    """SSA danger-aware scout step (Xue & Shen 2020, Eq. 5).

    X (k, d) personal bests of the chosen scouts and f (k,) their personal-best values; x_best,
    f_best the best so far; x_worst, f_worst as in the module doc; beta (k, d) standard normal;
    K (k,) in (-1, 1). f_i > f_best: ``x_best + beta |x_i - x_best|``; f_i == f_best (the sparrow
    is the best): ``x_i + K |x_i - x_worst| / ((f_i - f_worst) + eps)``.
    """
    X = np.asarray(X, dtype=np.float64)
    f = np.asarray(f, dtype=np.float64)
    out = x_best + np.asarray(beta, dtype=np.float64) * np.abs(X - x_best)
    at_best = ~(f > f_best)  # the K branch: rare, so computed only where it applies
    if at_best.any():
        K = np.asarray(K, dtype=np.float64)[at_best, None]
        with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
            out[at_best] = X[at_best] + K * np.abs(X[at_best] - x_worst) / (
                (f[at_best, None] - f_worst) + eps)
    return out


# ----------------------------------------------------------------------------------- state


def _counts(n: int, producers: float, scouts: float) -> tuple[int, int]:
    if n < 2:
        raise ValueError(f"pop_size: need at least 2 sparrows, got {n}")
    if not 0 < producers < 1:
        raise ValueError(f"producers: fraction in (0, 1), got {producers}")
    if not 0 <= scouts <= 1:
        raise ValueError(f"scouts: fraction in [0, 1], got {scouts}")
    return max(1, min(n - 1, round(producers * n))), round(scouts * n)


def ssa_iterations(budget: int, pop_size: int, n_scouts: int) -> int:
    """Iterations T that fit a budget: ``(budget - n) // (n + SD)`` (the initial population costs
    n evaluations, each iteration n + SD), at least 1."""
    return max(1, (budget - pop_size) // (pop_size + n_scouts))


class SSAState(AskTell):
    """Ask/tell state of SSA; :class:`optimizers.issa.ISSAState` overrides only the producer step.

    Phases cycle ``init -> producers -> followers -> producers ...``; each ``ask`` returns the
    batch of the current phase (see :meth:`ask`).
    """

    def __init__(self, bounds, rng, budget, *, pop_size=30, producers=0.2, scouts=0.2, ST=0.8,
                 iterations=None, eps=1e-50):
        self.low, self.high = bounds[:, 0], bounds[:, 1]
        self.d = bounds.shape[0]
        self.rng = rng
        self.n = int(pop_size)
        self.n_prod, self.n_scout = _counts(self.n, producers, scouts)
        if not 0 <= ST <= 1:
            raise ValueError(f"ST: safety threshold in [0, 1] (paper: [0.5, 1]), got {ST}")
        self.ST = float(ST)
        self.eps = float(eps)
        self.T = int(iterations) if iterations is not None else ssa_iterations(
            budget, self.n, self.n_scout)
        if self.T < 1:
            raise ValueError(f"iterations: must be >= 1, got {self.T}")
        self.t = 0  # current iteration, 1-based once started
        self.nit = 0
        self.phase = "init"
        self.X = self.pX = None
        self.fit = self.pfit = None
        self.ranks = np.arange(1, self.n + 1, dtype=np.float64)
        self.last_scouts = np.empty(0, dtype=int)
        self.last_scout_k_branch = np.empty(0, dtype=bool)

    # -- helpers
    def _clip(self, X, may_be_nan: bool = True):
        # overflowing exponentials (starving step, scouts' eps denominator) end on the bounds;
        # only the scouts' K branch can make a NaN (inf * 0), so only then is it looked for
        if may_be_nan:
            nan = np.isnan(X)
            if nan.any():
                X[nan] = 0.0
        np.maximum(X, self.low, out=X)
        return np.minimum(X, self.high, out=X)

    def _start_iteration(self):
        self.t += 1
        self.order = np.argsort(self.pfit, kind="stable")
        w = int(np.argmax(self.pfit))
        self.x_worst = self.X[w].copy()
        self.f_worst = float(self.pfit[w])

    def _producer_step(self, Xp, ranks):
        """New producer positions (before clipping) from personal bests Xp in rank order."""
        k = Xp.shape[0]
        u = self.rng.random(k + 1)  # R2, then alpha = 1 - u in (0, 1]
        Q = self.rng.standard_normal(k)
        return producer_update(Xp, ranks, 1.0 - u[1:], u[0], Q, self.ST, self.T)

    def _follower_draws(self, k: int):
        """All random numbers of one followers batch, in two generator calls (speed): the
        scroungers' A (+-1, p = 1/2) and Q ~ N(0, 1), the scouts' beta ~ N(0, 1) and K ~ U(-1, 1)."""
        s, d = self.n_scout, self.d
        u = self.rng.random(k * d + s)
        z = self.rng.standard_normal(k + s * d)
        A = np.where(u[: k * d] < 0.5, 1.0, -1.0).reshape(k, d)
        return A, z[:k], z[k:].reshape(s, d), 2.0 * u[k * d:] - 1.0

    def _scrounger_step(self, idx, A, Q):
        return scrounger_update(self.pX[idx], self.ranks[self.n_prod:], self.n,
                                self.x_producer, self.x_worst, A, Q)

    def _scout_step(self, beta, K):
        idx = self.rng.permutation(self.n)[: self.n_scout]
        self.last_scouts = idx
        self.last_scout_k_branch = ~(self.pfit[idx] > self.best_f)
        return idx, scout_update(self.pX[idx], self.pfit[idx], self.best_x, self.best_f,
                                 self.x_worst, self.f_worst, beta, K, self.eps)

    # -- protocol
    def stop(self):
        return self.phase == "producers" and self.t >= self.T

    def ask(self):
        """``init``: n uniform points; ``producers``: PD rows; ``followers``: the n - PD
        scroungers then the SD scouts (the scouts' rule needs only the iteration-start personal
        bests, so both go in one batch; a scout's value overrides its scrounger value, as the
        reference code's sequential order does)."""
        if self.phase == "init":
            return self.low + (self.high - self.low) * self.rng.random((self.n, self.d))
        if self.phase == "producers":
            self._start_iteration()
            idx = self.order[: self.n_prod]
            self._idx = idx
            return self._clip(self._producer_step(self.pX[idx], self.ranks[: self.n_prod]),
                              may_be_nan=False)
        if self.phase == "followers":
            scr = self.order[self.n_prod:]
            A, Q, beta, K = self._follower_draws(scr.size)
            new = self._scrounger_step(scr, A, Q)
            if self.n_scout:
                sc, new_sc = self._scout_step(beta, K)
                self._idx = (scr, sc)
                new = np.concatenate([new, new_sc])
            else:
                self._idx = (scr, scr[:0])
            return self._clip(new, may_be_nan=bool(self.last_scout_k_branch.any()))
        raise RuntimeError(f"unknown phase {self.phase!r}")

    def tell(self, X, f):
        if self.phase == "init":
            self.X, self.fit = X.copy(), f.copy()
            self.pX, self.pfit = X.copy(), f.copy()
            self._update_best()
            self.phase = "producers"
        elif self.phase == "producers":
            idx = self._idx
            self.X[idx] = X
            self.fit[idx] = f
            self.x_producer = X[int(np.argmin(f))].copy()
            self.phase = "followers"
        elif self.phase == "followers":
            scr, sc = self._idx
            k = scr.size
            self.X[scr] = X[:k]
            self.fit[scr] = f[:k]
            self.X[sc] = X[k:]
            self.fit[sc] = f[k:]
            self._end_iteration()

    def _end_iteration(self):
        better = self.fit < self.pfit
        self.pX[better] = self.X[better]
        self.pfit[better] = self.fit[better]
        self._update_best()
        self.nit = self.t
        self.phase = "producers"
        if self.t >= self.T:
            self.stop_reason = Stop(Status.SCHEDULE_DONE, {"iterations": self.T})

    def _update_best(self):
        j = int(np.argmin(self.pfit))
        self.best_x = self.pX[j].copy()
        self.best_f = float(self.pfit[j])


class SSA(AskTellOptimizer):
    """Sparrow search algorithm of Xue & Shen 2020 (see the module doc).

    Options: ``pop_size=30``, ``producers=0.2`` (PD), ``scouts=0.2`` (SD), ``ST=0.8``,
    ``iterations=None`` (T; default: as many as the budget allows, see :func:`ssa_iterations`),
    ``eps=1e-50``. With ``budget=None`` the budget is ``n + iterations * (n + SD)`` with 500
    iterations unless given (18 030 for the defaults).
    """

    name = "ssa"
    state_class = SSAState
    default_iterations = 500

    def default_budget(self, d, options):
        n = int(options.get("pop_size", 30))
        _, sd = _counts(n, options.get("producers", 0.2), options.get("scouts", 0.2))
        T = options.get("iterations") or self.default_iterations
        return n + int(T) * (n + sd)

    def make_state(self, bounds, budget, rng, **options):
        return self.state_class(bounds, rng, budget, **options)
