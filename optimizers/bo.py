"""Batch Bayesian optimisation with BoTorch: a GP surrogate and qLogNEI (CPU, float64).

The method (Balandat et al., "BoTorch", NeurIPS 2020; Ament et al., "Unexpected improvements to
expected improvement", NeurIPS 2023, for the log-EI family):

- the search runs in the unit cube ``z in [0, 1]^d`` (``x = low + z (high - low)``);
- an initial Latin hypercube design of ``n_init`` points (default ``max(4, 2 d)``, at most half
  the budget) from :class:`scipy.stats.qmc.LatinHypercube` seeded by the run's Generator;
- then batches of ``batch_size`` points (default 4): a :class:`botorch.models.SingleTaskGP`
  (Matern-5/2 ARD, inferred homoscedastic noise, outcome standardised) fitted by
  :func:`botorch.fit.fit_gpytorch_mll` on ``-f`` (BoTorch maximises), and the batch that maximises
  :class:`botorch.acquisition.logei.qLogNoisyExpectedImprovement` (noisy observations, so the
  incumbent is the GP's, not the best noisy value) through :func:`botorch.optim.optimize_acqf`.

Every random draw is seeded from the run's Generator: the initial design, the QMC sampler of the
acquisition, the restarts of ``optimize_acqf`` (its ``seed`` option) and whatever else draws from
torch's global generator (the GP fit's retries, baseline pruning): every BoTorch call runs inside
:func:`torch.random.fork_rng` with a seed from the run's Generator, so a run leaves the global
state as it found it and the same seed gives the same points. Torch runs single-threaded inside the
state's calls (``torch.set_num_threads(1)``, restored afterwards): for these small GPs its
intra-op threads only compete, and on a shared machine they made a run ten times slower.

``recommend()`` of the state is the evaluated point with the best posterior mean: with noisy
observations the best *measured* value is biased low (the winner's curse), the GP mean is not.
The cost is cubic in the number of evaluations: meant for budgets of tens to a few hundred.
"""

from __future__ import annotations

import contextlib
import dataclasses
import warnings

import numpy as np
from scipy.stats import qmc

from optimizers.base import AskTell, AskTellOptimizer, run_ask_tell


def _quiet():
    """Silence botorch's and linear_operator's notices of jitter added and restarts retried
    (they are the handling, not a failure)."""
    from botorch.exceptions.warnings import BotorchWarning

    warnings.simplefilter("ignore", RuntimeWarning)
    warnings.simplefilter("ignore", BotorchWarning)


@contextlib.contextmanager
def _scoped_torch(torch, seed: int):
    """Torch single-threaded and its global generator seeded by ``seed``, both restored after."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.random.fork_rng(), warnings.catch_warnings():
            _quiet()
            torch.manual_seed(seed)
            yield
    finally:
        torch.set_num_threads(n)


class BOState(AskTell):
    def __init__(self, bounds, rng, budget, *, batch_size=4, n_init=None, num_restarts=8,
                 raw_samples=256, mc_samples=128):
        import torch

        if batch_size < 1:
            raise ValueError(f"batch_size: must be >= 1, got {batch_size}")
        self.torch = torch
        self.low, self.high = bounds[:, 0], bounds[:, 1]
        self.d = bounds.shape[0]
        self.rng = rng
        self.q = int(batch_size)
        self.remaining = int(budget)
        n0 = max(4, 2 * self.d) if n_init is None else int(n_init)
        if n0 < 1:
            raise ValueError(f"n_init: must be >= 1, got {n_init}")
        self.n_init = max(1, min(n0, self.remaining // 2 or 1))
        self.num_restarts, self.raw_samples = int(num_restarts), int(raw_samples)
        self.mc_samples = int(mc_samples)
        self.Z = np.empty((0, self.d))
        self.y = np.empty(0)  # -f, BoTorch maximises
        self.model = None

    def _seed(self) -> int:
        return int(self.rng.integers(1, 2**31 - 1))

    def _to_x(self, Z):
        return self.low + Z * (self.high - self.low)

    def _fit(self):
        torch = self.torch
        from botorch.fit import fit_gpytorch_mll
        from botorch.models import SingleTaskGP
        from botorch.models.transforms import Standardize
        from gpytorch.mlls import ExactMarginalLogLikelihood

        Zt = torch.as_tensor(self.Z, dtype=torch.float64)
        yt = torch.as_tensor(self.y[:, None], dtype=torch.float64)
        model = SingleTaskGP(Zt, yt, outcome_transform=Standardize(m=1))
        fit_gpytorch_mll(ExactMarginalLogLikelihood(model.likelihood, model))
        self.model = model
        return model, Zt

    def ask(self):
        if self.Z.shape[0] == 0:
            k = min(self.n_init, self.remaining)
            Z = qmc.LatinHypercube(self.d, seed=self._seed()).random(k)
            return self._to_x(Z)
        with _scoped_torch(self.torch, self._seed()):
            return self._to_x(self._propose())

    def _propose(self):
        torch = self.torch
        from botorch.acquisition.logei import qLogNoisyExpectedImprovement
        from botorch.optim import optimize_acqf
        from botorch.sampling import SobolQMCNormalSampler

        model, Zt = self._fit()
        k = min(self.q, self.remaining)
        sampler = SobolQMCNormalSampler(sample_shape=torch.Size([self.mc_samples]),
                                        seed=self._seed())
        acq = qLogNoisyExpectedImprovement(model, Zt, sampler=sampler, cache_root=False)
        box = torch.stack([torch.zeros(self.d), torch.ones(self.d)]).to(torch.float64)
        cand, _ = optimize_acqf(acq, box, q=k, num_restarts=self.num_restarts,
                                raw_samples=self.raw_samples,
                                options={"seed": self._seed(), "maxiter": 100})
        return np.clip(cand.detach().numpy().astype(np.float64), 0.0, 1.0)

    def tell(self, X, f):
        Z = (np.asarray(X, dtype=np.float64) - self.low) / (self.high - self.low)
        self.Z = np.vstack([self.Z, Z])
        self.y = np.concatenate([self.y, -np.asarray(f, dtype=np.float64)])
        self.remaining -= X.shape[0]
        self.nit += 1

    def stop(self):
        return self.remaining <= 0

    def recommend(self) -> tuple[np.ndarray, float]:
        """The evaluated point with the best GP posterior mean (refit on all the data told) and
        its observed value."""
        if self.Z.shape[0] == 0:
            raise RuntimeError("bo: nothing evaluated yet")
        if self.Z.shape[0] < 3:
            j = int(np.argmax(self.y))
        else:
            with _scoped_torch(self.torch, self._seed()):
                model, Zt = self._fit()
                with self.torch.no_grad():
                    j = int(np.argmax(model.posterior(Zt).mean.numpy()[:, 0]))
        return self._to_x(self.Z[j]), float(-self.y[j])


class BayesianOptimization(AskTellOptimizer):
    """Batch BO (BoTorch, qLogNEI). Options: ``batch_size=4``, ``n_init=None`` (``max(4, 2 d)``),
    ``num_restarts=8``, ``raw_samples=256``, ``mc_samples=128``, ``recommend="posterior"``.

    With ``recommend="posterior"`` the result's ``x`` and ``fun`` are the evaluated point with the
    best posterior mean and its observed value (:meth:`BOState.recommend`), not the best observed
    value; ``"best"`` gives the best observed, as the other optimisers do. ``history`` is the
    best-so-far of the observed values either way."""

    name = "bo"

    def minimize(self, fun, bounds, budget=None, seed=0, **options):
        self._recommended = None
        res = super().minimize(fun, bounds, budget, seed, **options)
        if self._recommended is None:
            return res
        x, f = self._recommended
        x.setflags(write=False)
        return dataclasses.replace(res, x=x, fun=f)

    def _run(self, objective, bounds, rng, *, recommend="posterior", **options):
        if recommend not in ("posterior", "best"):
            raise ValueError(f"recommend: 'posterior' or 'best', got {recommend!r}")
        state = self.make_state(bounds, objective.budget, rng, **options)
        nit, message = run_ask_tell(state, objective)
        if recommend == "posterior" and state.Z.shape[0] > 0:
            self._recommended = state.recommend()
        return nit, message

    def default_budget(self, d, options):
        return 20 * d

    def make_state(self, bounds, budget, rng, **options):
        return BOState(bounds, rng, budget, **options)
