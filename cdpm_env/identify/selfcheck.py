"""The self-check that ends every identification: is the identified model fit to be used?

Four checks, each a :class:`Check` (name, passed, message, value):

``convergence``
    the solver reported convergence.
``residual``
    the residuals against the camera noise: with ``r = residual / sigma`` (whitened) over the
    ``n_obs`` measured coordinates and ``k`` fitted parameters, ``S = sum r^2`` follows a
    chi-square law with ``n_obs - k`` degrees of freedom when the model explains the data down
    to the noise (e.g. Bard 1974, *Nonlinear Parameter Estimation*, ch. 7; Press et al.,
    *Numerical Recipes*, 15.1). The check fails when the fit is *both* significantly worse than
    the noise (upper-tail p-value ``p = P(chi2 >= S) < alpha``) *and* materially worse (reduced
    chi-square ``S / dof > max_reduced_chi2``, i.e. residual rms over ``sqrt(max)`` noise sigmas):
    with 10^5 rows any model mismatch is significant, and a 2 % one is not a reason to refuse.
``plausibility``
    every parameter within its :class:`Bound`: a scale parameter (EA) within a factor of its
    nominal, a position-like one (exit point, zero length) within an absolute distance of it.
``conditioning``
    the condition number of the (whitened, scaled) Jacobian is finite and below
    ``max_condition``: above it the normal equations lose every digit of the parameters.

:func:`check_fit` is the generic entry point (residuals, noise, bounds, condition number or
Jacobian); :func:`elastostatic_bounds` gives the bounds of an
:class:`~cdpm_env.identify.elastostatic.ElastostaticModel`, :func:`check_elastostatic` runs all
of it on an :class:`~cdpm_env.identify.elastostatic.ElastostaticIdentification`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

CHECK_NAMES = ("convergence", "residual", "plausibility", "conditioning")


@dataclass(frozen=True)
class Limits:
    """Thresholds of the self-check (defaults: see the module docstring and docs/beyond_paper.md)."""

    alpha: float = 1e-4  # significance of the chi-square test
    max_reduced_chi2: float = 4.0  # residual rms at most 2 noise sigmas
    max_condition: float = 1e10
    EA_factor: float = 3.0  # EA in [nominal / 3, nominal * 3]
    anchor_tolerance_mm: float = 50.0  # exit point within 50 mm of its nominal
    zero_length_tolerance_mm: float = 50.0
    max_friction_half_width_mm: float = 20.0
    max_drive_scale: float = 0.05  # |s| <= 5 %: a guide 18 deg out of line
    max_series_compliance_mm_per_N: float = 2.0  # 4 prior sigmas


DEFAULT_LIMITS = Limits()


@dataclass(frozen=True)
class Bound:
    """The plausible range of one named parameter array.

    ``factor``: ``nominal / factor <= value <= nominal * factor`` (positive scale parameters);
    ``tolerance``: ``|value - nominal| <= tolerance`` (per entry; for an (m, 2) array of points,
    the distance of each point); ``low``, ``high``: absolute limits of every entry; ``unit``
    names the unit in messages."""

    name: str
    value: np.ndarray
    nominal: np.ndarray | float
    factor: float | None = None
    tolerance: float | None = None
    unit: str = ""
    low: float | None = None
    high: float | None = None

    def violations(self) -> list[str]:
        v = np.asarray(self.value, dtype=np.float64)
        nom = np.broadcast_to(np.asarray(self.nominal, dtype=np.float64), v.shape)
        out = []
        if not np.all(np.isfinite(v)):
            return [f"{self.name} has non-finite entries"]
        if self.factor is not None:
            bad = ~((v >= nom / self.factor) & (v <= nom * self.factor))
            for i in np.flatnonzero(bad.ravel()):
                out.append(f"{self.name}[{i + 1}] = {float(v.ravel()[i]):.6g}{self.unit} is not "
                           f"within a factor {self.factor:g} of the nominal "
                           f"{float(nom.ravel()[i]):.6g}{self.unit}")
        if self.tolerance is not None:
            d = np.abs(v - nom) if v.ndim < 2 else np.hypot(*(v - nom).reshape(-1, 2).T)
            for i in np.flatnonzero(np.asarray(d).ravel() > self.tolerance):
                here = v.reshape(-1, 2)[i].tolist() if v.ndim >= 2 else float(v.ravel()[i])
                out.append(f"{self.name}[{i + 1}] = {_fmt(here)}{self.unit} is "
                           f"{float(np.asarray(d).ravel()[i]):.6g}{self.unit} from the nominal "
                           f"(tolerance {self.tolerance:g}{self.unit})")
        lo = -np.inf if self.low is None else self.low
        hi = np.inf if self.high is None else self.high
        for i in np.flatnonzero(((v < lo) | (v > hi)).ravel()):
            out.append(f"{self.name}[{i + 1}] = {float(v.ravel()[i]):.6g}{self.unit} is outside "
                       f"[{lo:g}, {hi:g}]{self.unit}")
        return out


def _fmt(x) -> str:
    if isinstance(x, list):
        return "(" + ", ".join(f"{float(t):.6g}" for t in x) + ")"
    return f"{float(x):.6g}"


@dataclass(frozen=True)
class Check:
    """One check: ``name`` (of :data:`CHECK_NAMES`), ``passed``, a one-line ``message`` and the
    number it is about (``value``: p-value, worst violation count, condition number...)."""

    name: str
    passed: bool
    message: str
    value: float | None = None


@dataclass(frozen=True)
class SelfCheck:
    """The outcome: the checks in :data:`CHECK_NAMES` order."""

    checks: tuple[Check, ...]
    chi2: float = float("nan")
    dof: int = 0
    p_value: float = float("nan")

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def failed(self) -> tuple[Check, ...]:
        return tuple(c for c in self.checks if not c.passed)

    @property
    def reason(self) -> str:
        """The failed checks in one line ("" when all passed)."""
        return "; ".join(f"{c.name}: {c.message}" for c in self.failed)

    def to_mapping(self) -> dict:
        """The ``[selfcheck]`` table of an identified TOML."""
        return {"passed": self.passed, "failed": [c.name for c in self.failed],
                "chi2": self.chi2, "dof": self.dof, "p_value": self.p_value,
                "messages": [f"{c.name}: {'ok' if c.passed else 'FAILED'}: {c.message}"
                             for c in self.checks]}


def check_convergence(converged: bool) -> Check:
    return Check("convergence", bool(converged),
                 "the solver converged" if converged else "the solver did not converge")


def check_residual(residuals_mm, noise_sigma_mm: float, n_fitted: int,
                   limits: Limits = DEFAULT_LIMITS, prior_residuals=None
                   ) -> tuple[Check, float, int, float]:
    """The chi-square test; returns the check, S, dof and the p-value.

    ``prior_residuals``: the whitened prior rows ``(x - x_prior) / prior_sigma`` of a
    regularised fit; they count as observations (a Gaussian prior is k pseudo-observations, so
    the degrees of freedom are ``n_obs + k - k``)."""
    r = np.asarray(residuals_mm, dtype=np.float64).ravel()
    rp = np.zeros(0) if prior_residuals is None else np.asarray(prior_residuals, float).ravel()
    if not (np.isfinite(noise_sigma_mm) and noise_sigma_mm > 0):
        raise ValueError(f"noise_sigma_mm must be finite and > 0, got {float(noise_sigma_mm)!r}")
    dof = int(r.size + rp.size - n_fitted)
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(rp))):
        return Check("residual", False, "non-finite residuals"), float("nan"), dof, float("nan")
    if dof <= 0:
        return (Check("residual", False, f"{r.size} observations for {n_fitted} parameters: no "
                      "degrees of freedom to test the fit"), float("nan"), dof, float("nan"))
    S = float(np.sum((r / noise_sigma_mm) ** 2) + np.sum(rp**2))
    p = float(stats.chi2.sf(S, dof))
    red = S / dof
    rms = float(np.sqrt(np.mean(r**2)))
    ok = not (p < limits.alpha and red > limits.max_reduced_chi2)
    msg = (f"chi2 = {S:.6g} on {dof} degrees of freedom"
           + (" (prior rows included)" if rp.size else "") + f" (reduced {red:.4g}, p = {p:.3g}); "
           f"residual rms {rms:.4g} mm per axis against a camera noise of {noise_sigma_mm:g} mm")
    if not ok:
        msg += (f": the model does not explain the data (p < {limits.alpha:g} and reduced chi2 "
                f"> {limits.max_reduced_chi2:g})")
    return Check("residual", ok, msg, p), S, dof, p


def check_plausibility(bounds: Sequence[Bound]) -> Check:
    bad = [v for b in bounds for v in b.violations()]
    if not bad:
        return Check("plausibility", True, "every parameter within its plausible range", 0.0)
    more = f" (and {len(bad) - 3} more)" if len(bad) > 3 else ""
    return Check("plausibility", False, "; ".join(bad[:3]) + more, float(len(bad)))


def condition_of(jacobian) -> float:
    """s_max / s_min of ``jacobian`` (inf when rank deficient)."""
    s = np.linalg.svd(np.asarray(jacobian, dtype=np.float64), compute_uv=False)
    return float(s[0] / s[-1]) if s.size and s[-1] > 0 else float("inf")


def check_conditioning(condition_number: float, limits: Limits = DEFAULT_LIMITS) -> Check:
    c = float(condition_number)
    ok = bool(np.isfinite(c) and c <= limits.max_condition)
    msg = f"condition number {c:.3g}"
    if not ok:
        msg += (f" > {limits.max_condition:.3g}: the data do not determine the parameters "
                "(commands or positions degenerate?)")
    return Check("conditioning", ok, msg, c)


def check_fit(
    residuals_mm,
    noise_sigma_mm: float,
    bounds: Sequence[Bound],
    *,
    n_fitted: int,
    converged: bool = True,
    condition_number: float | None = None,
    jacobian=None,
    limits: Limits = DEFAULT_LIMITS,
    prior_residuals=None,
) -> SelfCheck:
    """Run the four checks of the module docstring.

    residuals_mm : measured - predicted, any shape (N, 2) typically, mm.
    noise_sigma_mm : camera noise per axis.
    bounds : plausibility rules (:class:`Bound`), e.g. :func:`elastostatic_bounds`.
    n_fitted : number of fitted parameters (degrees of freedom lost).
    converged : what the solver said.
    condition_number or jacobian : the conditioning of the fit (one of them).
    prior_residuals : whitened prior rows of a regularised fit (:func:`check_residual`).
    """
    if (condition_number is None) == (jacobian is None):
        raise ValueError("give exactly one of condition_number and jacobian")
    cond = condition_of(jacobian) if jacobian is not None else float(condition_number)
    res, S, dof, p = check_residual(residuals_mm, noise_sigma_mm, n_fitted, limits,
                                    prior_residuals)
    return SelfCheck((check_convergence(converged), res, check_plausibility(bounds),
                      check_conditioning(cond, limits)), chi2=S, dof=dof, p_value=p)


def elastostatic_bounds(model, limits: Limits = DEFAULT_LIMITS) -> list[Bound]:
    """The plausibility bounds of an elastostatic model against its nominal mechanism: EA within
    ``EA_factor``, exit points and zero lengths within their tolerances, friction half widths in
    [0, ``max_friction_half_width_mm``], drive scales in +-``max_drive_scale`` and series
    compliances in [0, ``max_series_compliance_mm_per_N``] (both 0 unless fitted)."""
    mech = model.mechanism
    return [
        Bound("EA_N", model.EA_N, mech.cable_EA_N, factor=limits.EA_factor, unit=" N"),
        Bound("anchors_mm", model.anchors_mm, mech.anchors_mm,
              tolerance=limits.anchor_tolerance_mm, unit=" mm"),
        Bound("zero_length_mm", model.zero_length_mm, 0.0,
              tolerance=limits.zero_length_tolerance_mm, unit=" mm"),
        Bound("friction_half_width_mm", model.friction_half_width_mm, 0.0, unit=" mm", low=0.0,
              high=limits.max_friction_half_width_mm),
        Bound("drive_scale", model.drive_scale, 0.0, low=-limits.max_drive_scale,
              high=limits.max_drive_scale),
        Bound("series_compliance_mm_per_N", model.series_compliance_mm_per_N, 0.0,
              unit=" mm/N", low=0.0, high=limits.max_series_compliance_mm_per_N),
    ]


def check_elastostatic(identification, measured_mm, predicted_mm,
                       limits: Limits = DEFAULT_LIMITS, prior="default") -> SelfCheck:
    """:func:`check_fit` on an :class:`ElastostaticIdentification` (its converged flag, its
    condition number, :func:`elastostatic_bounds` of its model) fitted with ``prior`` (the
    default :class:`ElastostaticPrior`, another one, or None), whose rows enter the chi-square
    (the drive scales' and series compliances' prior rows too, when they are fitted)."""
    from cdpm_env.identify.elastostatic import ElastostaticPrior

    r = np.asarray(measured_mm, dtype=np.float64) - np.asarray(predicted_mm, dtype=np.float64)
    rp = None
    if prior is not None:
        pri = ElastostaticPrior() if isinstance(prior, str) else prior
        model, pmap = identification.model, identification.parameter_map
        mean = pri.mean_model(model.mechanism, model.pulley_radius_mm)
        x_sigma = pmap.x_of(pri.sigma_theta(model.mechanism)) + pmap.x_of_extras(
            pri.sigma_extras(model.m))
        rp = (identification.x - pmap.x_of(mean.theta) - pmap.x_of_extras(mean.extras)) / x_sigma
    return check_fit(r, identification.noise_sigma_mm,
                     elastostatic_bounds(identification.model, limits),
                     n_fitted=len(identification.x), converged=identification.success,
                     condition_number=identification.condition_number, limits=limits,
                     prior_residuals=rp)


def check_model(model, limits: Limits = DEFAULT_LIMITS) -> Check:
    """The plausibility check alone (what ``compensate`` can check of a model read from a file)."""
    return check_plausibility(elastostatic_bounds(model, limits))


__all__ = [
    "CHECK_NAMES",
    "DEFAULT_LIMITS",
    "Bound",
    "Check",
    "Limits",
    "SelfCheck",
    "check_conditioning",
    "check_convergence",
    "check_elastostatic",
    "check_fit",
    "check_model",
    "check_plausibility",
    "check_residual",
    "condition_of",
    "elastostatic_bounds",
]
