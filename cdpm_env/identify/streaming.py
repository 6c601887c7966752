"""The elastostatic identification of long measurement logs, in time and memory linear in the rows.

:func:`cdpm_env.identify.elastostatic.identify_elastostatic` hands the whole whitened Jacobian
(2N x k) to MINPACK's Levenberg-Marquardt, from four stiffness starts, to machine precision:
fine for the tens to thousands of poses of a planned calibration, 11 minutes and 726 MB for a
200,000-row log (issue #11). :func:`identify` keeps that path up to :data:`DIRECT_MAX_ROWS` rows
and otherwise runs two stages:

1. **basin**: ``identify_elastostatic`` on the first :data:`PREFIX_ROWS` rows (an exact
   sub-problem: the same commands from the same home state, so the friction play is the log's),
   which chooses among the stiffness starts and gives the starting point;
2. **refinement on every row**: Levenberg-Marquardt (Marquardt 1963, with the diagonal scaling of
   Moré 1978) on the normal equations ``(J^T J + mu diag(J^T J)) dxi = -J^T r``, in the same
   internal coordinates (log-compliance for EA, ``b = |xi|``) and with the same prior rows. The
   free lengths come from the play operator over the whole log (a prefix scan, O(N)); the
   equilibria and their sensitivities (``ElastostaticModel.sensitivity_at``) are computed in
   chunks of :data:`CHUNK_ROWS` rows whose contributions to ``J^T J``, ``J^T r`` and ``r^T r``
   are summed, so no (2N x k) matrix is ever held. It stops when a step lowers the cost
   (half the chi-square) by less than :data:`GAIN_TOL`, or after ``max_iter`` steps.

The result is an :class:`~cdpm_env.identify.elastostatic.ElastostaticIdentification` like the
direct path's: covariance ``(J^T J)^-1`` of the whitened problem, and the singular values of the
whitened data Jacobian in prior-scaled coordinates, here the square roots of the eigenvalues of
its Gram matrix ``S^T J^T J S`` (the same numbers up to rounding).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cdpm_env.identify.elastostatic import (
    DEFAULT_FIT,
    WEAK_THRESHOLD,
    ElastostaticIdentification,
    ParameterMap,
    _resolve_prior,
    describe_combination,
    home_state,
    identify_elastostatic,
)
from cdpm_env.model.mechanism import Mechanism

#: Up to this many rows, :func:`identify` is ``identify_elastostatic`` itself (above it the
#: two stages are cheaper: 20,000 rows take 20 s of CPU directly, 200,000 take 16 s in two).
DIRECT_MAX_ROWS = 5_000
#: Rows of the basin stage (the log's first rows).
PREFIX_ROWS = 5_000
#: Rows per chunk of the refinement's sums.
CHUNK_ROWS = 20_000
#: The refinement stops when a step lowers the cost (half the chi-square, prior included) by
#: less than this: near the optimum the remaining distance is then about 0.05 standard errors.
GAIN_TOL = 1e-3


def identify(
    mechanism: Mechanism,
    commands,
    measured,
    *,
    prior="default",
    fit=DEFAULT_FIT,
    noise_sigma_mm: float = 0.16,
    pulley_radius_mm: float = 0.0,
    max_iter: int = 50,
    weak_threshold: float = WEAK_THRESHOLD,
    progress: Callable[[str, int], None] | bool = False,
) -> ElastostaticIdentification:
    """Identify the elastostatic model of a log of any length (module docstring).

    ``progress``: ``True`` shows a tqdm bar of the refinement's passes over the rows on stderr;
    a callable ``progress(stage, n)`` is called instead."""
    c = np.asarray(commands, dtype=np.float64)
    y = np.asarray(measured, dtype=np.float64)
    if c.ndim != 2 or c.shape[0] <= DIRECT_MAX_ROWS:
        return identify_elastostatic(mechanism, c, y, prior=prior, fit=fit,
                                     noise_sigma_mm=noise_sigma_mm,
                                     pulley_radius_mm=pulley_radius_mm,
                                     weak_threshold=weak_threshold)
    bar = _progress(progress, c.shape[0])
    try:
        bar("basin", 0)
        first = identify_elastostatic(mechanism, c[:PREFIX_ROWS], y[:PREFIX_ROWS], prior=prior,
                                      fit=fit, noise_sigma_mm=noise_sigma_mm,
                                      pulley_radius_mm=pulley_radius_mm,
                                      weak_threshold=weak_threshold)
        bar("basin", 1)
        return _refine(mechanism, c, y, first, prior, fit, float(noise_sigma_mm),
                       pulley_radius_mm, max_iter, weak_threshold, bar)
    finally:
        bar("close", 0)


def _progress(progress, n_rows: int) -> Callable[[str, int], None]:
    if callable(progress):
        return progress
    if not progress:
        return lambda stage, n: None
    from tqdm import tqdm

    state: dict = {}

    def update(stage: str, n: int) -> None:
        if stage == "close":
            if "bar" in state:
                state["bar"].close()
            return
        if "bar" not in state:
            state["bar"] = tqdm(desc=f"identification ({n_rows} rows)", unit="pass",
                                dynamic_ncols=True)
        state["bar"].set_postfix_str(stage)
        state["bar"].update(n)

    return update


def _refine(mechanism, c, y, first, prior, fit, sigma, pulley_radius_mm, max_iter,
            weak_threshold, bar) -> ElastostaticIdentification:
    pri, use_prior = _resolve_prior(prior)
    pmap = ParameterMap.build(mechanism.m, fit)
    G, k, N, m = pmap.G, pmap.G.shape[1], c.shape[0], mechanism.m
    mean_model = pri.mean_model(mechanism, pulley_radius_mm)
    x_prior = pmap.x_of(mean_model.theta)
    x_sigma = pmap.x_of(pri.sigma_theta(mechanism))
    base = pmap.base(mean_model.theta)
    state = home_state(mechanism)
    ea = np.array([g.startswith("EA") for g in pmap.groups])
    fr = np.array([g.startswith("friction") for g in pmap.groups])
    ea_nom = float(mechanism.cable_EA_N)

    def nat(xi):
        return np.where(ea, ea_nom * np.exp(-np.where(ea, xi, 0.0)), np.where(fr, np.abs(xi), xi))

    def dnat(xi):
        return np.where(ea, -ea_nom * np.exp(-np.where(ea, xi, 0.0)),
                        np.where(fr, np.where(xi < 0, -1.0, 1.0), 1.0))

    def sums(x):
        """Data ``r^T r``, ``J^T J`` and ``J^T r`` at natural coordinates x (chunked)."""
        model = mean_model.with_theta(base + G @ x)
        l0, D, _ = model.free_lengths(c, state)
        S, A, g = 0.0, np.zeros((k, k)), np.zeros(k)
        for lo in range(0, N, CHUNK_ROWS):
            hi = min(N, lo + CHUNK_ROWS)
            P, J = model.sensitivity_at(l0[lo:hi], D[lo:hi])
            r = ((y[lo:hi] - P) / sigma).reshape(-1)
            Jd = -(J @ G).reshape(-1, k) / sigma
            S += float(r @ r)
            A += Jd.T @ Jd
            g += Jd.T @ r
        bar("refine", 1)
        return S, A, g

    def total(xi, data):
        """Cost, Gram matrix, gradient in internal coordinates (prior rows included), and the
        data sums themselves."""
        S, A, g = data
        x, d = nat(xi), dnat(xi)
        Ai = A * d[:, None] * d[None, :]
        gi = g * d
        if use_prior:
            rp = (x - x_prior) / x_sigma
            S = S + float(rp @ rp)
            Ai = Ai + np.diag((d / x_sigma) ** 2)
            gi = gi + d / x_sigma * rp
        return 0.5 * S, Ai, gi, data

    x = np.asarray(first.x, dtype=np.float64)
    xi0 = np.where(ea, np.log(ea_nom / np.where(ea, np.maximum(x, 1e-9), 1.0)), x)
    xi, data, converged, n_pass = levenberg_marquardt(
        lambda xi: total(xi, sums(nat(xi))), xi0, max_iter)
    x = nat(xi)
    model = mean_model.with_theta(base + G @ x)
    S_data, A_data, _ = data
    JtJ = A_data + (np.diag(1.0 / x_sigma**2) if use_prior else 0.0)
    cov = np.linalg.pinv(JtJ, rcond=1e-14, hermitian=True)
    x_std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    sv, Vt = _singular_values(A_data * x_sigma[:, None] * x_sigma[None, :])
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    weak = tuple(f"s = {sv[j]:.3g}: " + describe_combination(Vt[j], pmap, mechanism)
                 for j in range(k) if sv[j] < weak_threshold)
    theta_std = np.abs(G) @ x_std
    std = {
        "anchors_mm": theta_std[: 2 * m].reshape(m, 2),
        "zero_length_mm": theta_std[2 * m : 3 * m],
        "EA_N": theta_std[3 * m : 4 * m],
        "friction_half_width_mm": theta_std[4 * m :],
    }
    rms = float(np.sqrt(S_data * sigma**2 / N))
    return ElastostaticIdentification(
        model=model, names=pmap.names, x=x, x_std=x_std, covariance=cov, std=std,
        singular_values=sv, condition_number=cond, weak=weak, rms_residual_mm=rms,
        n_measurements=N, nfev=int(first.nfev) + n_pass, success=converged, fit=pmap.fit,
        noise_sigma_mm=sigma, parameter_map=pmap,
    )


def levenberg_marquardt(evaluate, xi, max_iter: int):
    """Minimise a cost from ``evaluate(xi) -> (cost, J^T J, J^T r, extra)``: steps
    ``(A + mu diag(A)) d = -g`` (Marquardt 1963; Moré 1978's diagonal scaling), mu / 3 after an
    accepted step, x 4 after a rejected one; converged when a step changes the cost by less than
    :data:`GAIN_TOL` (either way: the play operator makes the cost only piecewise smooth).
    Returns ``(xi, extra at xi, converged, evaluations)``."""
    cost, A, g, extra = evaluate(xi)
    mu, n = 1e-6, 1
    for _ in range(max_iter):
        try:
            step = np.linalg.solve(A + mu * np.diag(np.maximum(np.diag(A), 1e-300)), -g)
        except np.linalg.LinAlgError:
            mu *= 10.0
            continue
        tcost, tA, tg, textra = evaluate(xi + step)
        n += 1
        if not np.isfinite(tcost):
            mu *= 4.0
            continue
        if abs(cost - tcost) <= GAIN_TOL:
            if tcost <= cost:
                xi, extra = xi + step, textra
            return xi, extra, True, n
        if tcost < cost:
            xi, cost, A, g, extra = xi + step, tcost, tA, tg, textra
            mu = max(mu / 3.0, 1e-9)
        else:
            mu *= 4.0
            if mu > 1e12:
                break
    return xi, extra, False, n


def _singular_values(gram: np.ndarray):
    """Singular values (descending) and right singular vectors (rows) of a matrix from its Gram
    matrix ``M^T M``."""
    w, V = np.linalg.eigh(gram)
    order = np.argsort(w)[::-1]
    return np.sqrt(np.maximum(w[order], 0.0)), V[:, order].T


__all__ = ["CHUNK_ROWS", "DIRECT_MAX_ROWS", "GAIN_TOL", "PREFIX_ROWS", "identify",
           "levenberg_marquardt"]
