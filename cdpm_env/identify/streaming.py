"""The elastostatic identification of long measurement logs, in time and memory linear in the rows.

:func:`cdpm_env.identify.elastostatic.identify_elastostatic` hands the whole whitened Jacobian
(2N x k) to MINPACK's Levenberg-Marquardt, from four stiffness starts, to machine precision:
fine for the tens to thousands of poses of a planned calibration, 11 minutes and 726 MB for a
200,000-row log (issue #11). :func:`identify` keeps that path up to :data:`DIRECT_MAX_ROWS` rows
and otherwise runs two stages:

1. **basin**: ``identify_elastostatic`` on the first :data:`PREFIX_ROWS` rows (an exact
   sub-problem: the same commands from the same home state, so the friction play is the log's),
   which chooses among the stiffness starts and gives the starting point (the calibration
   pipeline, :mod:`cdpm_env.identify.pipeline`, uses its model selection on the prefix instead
   and calls :func:`refine` with the selected model class);
2. **refinement on every row** (:func:`refine`): Levenberg-Marquardt (Marquardt 1963, with the
   diagonal scaling of More 1978) on the normal equations ``(J^T J + mu diag(J^T J)) dxi =
   -J^T r``, in the same internal coordinates as the direct fit (log-compliance for EA,
   ``|xi|`` for the friction play and the series compliances) and with the same prior rows
   (the drive scales' and compliances' too). Each pass runs the play operator over the whole
   log once (one clamp scan, with the exact derivatives in the play and the drive scales) and
   the equilibria and their exact sensitivities
   (:func:`cdpm_env.identify.sensitivities.position_jacobian`, closed form also for the exit
   points with pulleys) in chunks of :data:`CHUNK_ROWS` rows, each started from the previous
   pass's positions, whose contributions to ``J^T J``, ``J^T r`` and ``r^T r`` are summed, so
   no (2N x k) matrix is ever held; sensor dropouts (NaN rows) are left out. Logs of at least
   2 :data:`COARSE_ROWS` rows first converge on every (N // COARSE_ROWS)-th row (the play still
   over every row: an exact sub-problem) to :data:`COARSE_TOL`. It stops when a step changes
   the cost (half the chi-square) by less than :data:`GAIN_TOL` (0.045 standard errors near the
   optimum), when the Gauss-Newton model predicts less than a tenth of it, or after
   ``max_iter`` steps.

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
    _Coordinates,
    _resolve_prior,
    describe_combination,
    home_state,
    identify_elastostatic,
)
from cdpm_env.identify.sensitivities import free_lengths_and_derivatives, position_jacobian
from cdpm_env.model.friction import PlayState
from cdpm_env.model.mechanism import Mechanism

#: Up to this many rows, :func:`identify` is ``identify_elastostatic`` itself (above it the
#: two stages are cheaper: 20,000 rows take 20 s of CPU directly, 200,000 take 16 s in two).
DIRECT_MAX_ROWS = 5_000
#: Rows of the basin stage (the log's first rows): the multistart fit there picks the
#: stiffness basin; the refinement does the rest (5,000 rows gave the same result, 4 x slower).
PREFIX_ROWS = 1_000
#: Rows per chunk of the refinement's sums.
CHUNK_ROWS = 20_000
#: The refinement stops when a step lowers the cost (half the chi-square, prior included) by
#: less than this: near the optimum the remaining distance is then about 0.05 standard errors.
GAIN_TOL = 1e-3
#: The coarse stage (logs of at least 2 x this many rows) fits every (N // COARSE_ROWS)-th row
#: first, to within :data:`COARSE_TOL` of its cost; the full passes then start close.
COARSE_ROWS = 20_000
COARSE_TOL = 0.05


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
    bar = progress_reporter(progress, c.shape[0])
    try:
        bar("basin", 0)
        first = identify_elastostatic(mechanism, c[:PREFIX_ROWS], y[:PREFIX_ROWS], prior=prior,
                                      fit=fit, noise_sigma_mm=noise_sigma_mm,
                                      pulley_radius_mm=pulley_radius_mm,
                                      weak_threshold=weak_threshold)
        bar("basin", 1)
        return _refine(mechanism, c, y, first, prior, float(noise_sigma_mm), pulley_radius_mm,
                       None, max_iter, weak_threshold, bar)
    finally:
        bar("close", 0)


def progress_reporter(progress, n_rows: int) -> Callable[[str, int], None]:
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


def refine(mechanism, commands, measured, start: ElastostaticIdentification, *,
           prior="default", noise_sigma_mm: float = 0.16, pulley_radius_mm: float = 0.0,
           start_state: PlayState | None = None, max_iter: int = 50,
           weak_threshold: float = WEAK_THRESHOLD, progress=False) -> ElastostaticIdentification:
    """The refinement stage on every row (module docstring), from the identification ``start``
    (of a prefix of the log, or of a model selection on it), fitting ``start.fit`` (the drive
    scales and series compliances too); a row of NaN in ``measured`` is a dropout."""
    bar = progress_reporter(progress, np.asarray(commands).shape[0])
    try:
        return _refine(mechanism, np.asarray(commands, dtype=np.float64),
                       np.asarray(measured, dtype=np.float64), start, prior,
                       float(noise_sigma_mm), pulley_radius_mm, start_state, max_iter,
                       weak_threshold, bar)
    finally:
        bar("close", 0)


def _refine(mechanism, c, y, first, prior, sigma, pulley_radius_mm, start_state, max_iter,
            weak_threshold, bar) -> ElastostaticIdentification:
    pri, use_prior = _resolve_prior(prior)
    m, N = mechanism.m, c.shape[0]
    pmap = ParameterMap.build(m, first.fit)
    G, k = pmap.G, pmap.G.shape[1]
    mean_model = pri.mean_model(mechanism, pulley_radius_mm)
    x_prior = pmap.x_of(mean_model.theta)
    x_sigma = pmap.x_of(pri.sigma_theta(mechanism)) + pmap.x_of_extras(pri.sigma_extras(m))
    start_model = first.model
    base = pmap.base(start_model.theta)
    state = home_state(mechanism) if start_state is None else start_state
    coords = _Coordinates(pmap, mechanism.cable_EA_N, x_sigma)
    valid = np.all(np.isfinite(y), axis=1)
    n_valid = int(valid.sum())
    fit_scale = pmap.S is not None and "drive_scale" in pmap.fit
    warm = np.full((N, 2), np.nan)

    def model_of(x):
        th = start_model.with_theta(base + G @ x)
        return th.with_extras(pmap.extras_of(x, start_model.extras))

    def sums(x, stride):
        """Data ``r^T r``, ``J^T J`` and ``J^T r`` at natural coordinates x over the rows
        0, stride, 2 stride, ... (the play operator always runs over every row)."""
        model = model_of(x)
        l0, D, dS = free_lengths_and_derivatives(model, c, state, fit_scale)
        S, A, g = 0.0, np.zeros((k, k)), np.zeros(k)
        step = CHUNK_ROWS * stride
        for lo in range(0, N, step):
            rows = slice(lo, min(N, lo + step), stride)
            P0 = warm[rows]
            P, J = position_jacobian(model, pmap, l0[rows], D[rows],
                                     None if dS is None else dS[rows],
                                     P0=P0 if np.all(np.isfinite(P0)) else None)
            warm[rows] = P
            ok = valid[rows]
            r = ((y[rows][ok] - P[ok]) / sigma).reshape(-1)
            Jd = -J[ok].reshape(-1, k) / sigma
            S += float(r @ r)
            A += Jd.T @ Jd
            g += Jd.T @ r
        bar("refine" if stride == 1 else "coarse", 1)
        return S, A, g

    def total(xi, data):
        """Cost, Gram matrix, gradient in internal coordinates (prior rows included), and the
        data sums themselves."""
        S, A, g = data
        x, d = coords.nat(xi), coords.dnat(xi)
        Ai = A * d[:, None] * d[None, :]
        gi = g * d
        if use_prior:
            rp = (x - x_prior) / x_sigma
            S = S + float(rp @ rp)
            Ai = Ai + np.diag((d / x_sigma) ** 2)
            gi = gi + d / x_sigma * rp
        return 0.5 * S, Ai, gi, data

    xi = coords.xi_of(np.asarray(first.x, dtype=np.float64))
    n_pass = 0
    stride = N // COARSE_ROWS
    if stride >= 2:  # the coarse stage: every stride-th row, to a looser tolerance
        xi, _, _, n_c = levenberg_marquardt(lambda v: total(v, sums(coords.nat(v), stride)),
                                            xi, max_iter, tol=COARSE_TOL)
        n_pass += n_c
    xi, data, converged, n_f = levenberg_marquardt(
        lambda v: total(v, sums(coords.nat(v), 1)), xi, max_iter)
    n_pass += n_f
    x = coords.nat(xi)
    model = model_of(x)
    S_data, A_data, _ = data
    JtJ = A_data + (np.diag(1.0 / x_sigma**2) if use_prior else 0.0)
    cov = np.linalg.pinv(JtJ, rcond=1e-14, hermitian=True)
    x_std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    sv, Vt = _singular_values(A_data * x_sigma[:, None] * x_sigma[None, :])
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    weak = tuple(f"s = {sv[j]:.3g}: " + describe_combination(Vt[j], pmap, mechanism)
                 for j in range(k) if sv[j] < weak_threshold)
    theta_std = np.abs(G) @ x_std
    extras_std = np.abs(pmap.S) @ x_std if pmap.S is not None else np.zeros(2 * m)
    std = {
        "anchors_mm": theta_std[: 2 * m].reshape(m, 2),
        "zero_length_mm": theta_std[2 * m : 3 * m],
        "EA_N": theta_std[3 * m : 4 * m],
        "friction_half_width_mm": theta_std[4 * m :],
        "drive_scale": extras_std[:m],
        "series_compliance_mm_per_N": extras_std[m:],
    }
    rms = float(np.sqrt(S_data * sigma**2 / n_valid))
    return ElastostaticIdentification(
        model=model, names=pmap.names, x=x, x_std=x_std, covariance=cov, std=std,
        singular_values=sv, condition_number=cond, weak=weak, rms_residual_mm=rms,
        n_measurements=n_valid, nfev=int(first.nfev) + n_pass, success=converged,
        fit=pmap.fit, noise_sigma_mm=sigma, parameter_map=pmap, chi2=float(S_data),
        n_dropped=int(N - n_valid), loss="linear",
    )


def levenberg_marquardt(evaluate, xi, max_iter: int, tol: float = GAIN_TOL):
    """Minimise a cost from ``evaluate(xi) -> (cost, J^T J, J^T r, extra)``: steps
    ``(A + mu diag(A)) d = -g`` (Marquardt 1963; More 1978's diagonal scaling), mu / 3 after an
    accepted step, x 4 after a rejected one. Converged when a step changes the cost by less than
    ``tol`` (either way: the play operator makes the cost only piecewise smooth), or when the
    Gauss-Newton model predicts a decrease below ``tol / 10`` at the current point (then no
    further pass is spent). Returns ``(xi, extra at xi, converged, evaluations)``."""
    cost, A, g, extra = evaluate(xi)
    mu, n = 1e-6, 1
    for _ in range(max_iter):
        try:
            step = np.linalg.solve(A + mu * np.diag(np.maximum(np.diag(A), 1e-300)), -g)
        except np.linalg.LinAlgError:
            mu *= 10.0
            continue
        if -0.5 * float(g @ step) <= 0.1 * tol:
            return xi, extra, True, n
        tcost, tA, tg, textra = evaluate(xi + step)
        n += 1
        if not np.isfinite(tcost):
            mu *= 4.0
            continue
        if abs(cost - tcost) <= tol:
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


__all__ = ["CHUNK_ROWS", "COARSE_ROWS", "COARSE_TOL", "DIRECT_MAX_ROWS", "GAIN_TOL",
           "PREFIX_ROWS", "identify", "levenberg_marquardt", "progress_reporter", "refine"]
