"""Random search: points uniform in the box, evaluated in batches until the budget is spent."""

from __future__ import annotations

from optimizers.base import AskTell, AskTellOptimizer, Stop


class RandomSearchState(AskTell):
    def __init__(self, bounds, rng, budget, *, batch_size=1000):
        if batch_size < 1:
            raise ValueError(f"batch_size: must be >= 1, got {batch_size}")
        self.low, self.high = bounds[:, 0], bounds[:, 1]
        self.rng = rng
        self.batch = int(batch_size)
        self.budget = self.remaining = budget

    def ask(self):
        k = min(self.batch, self.remaining)
        return self.low + (self.high - self.low) * self.rng.random((k, self.low.size))

    def tell(self, X, f):
        self.remaining -= X.shape[0]
        self.nit += 1

    def stop(self):
        if self.remaining <= 0:
            self.stop_reason = Stop.budget(self.budget)
        return self.remaining <= 0


class RandomSearch(AskTellOptimizer):
    """Uniform random sampling of the box (option ``batch_size=1000`` rows per call)."""

    name = "random"

    def make_state(self, bounds, budget, rng, **options):
        return RandomSearchState(bounds, rng, budget, **options)
