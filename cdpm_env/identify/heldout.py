"""Model selection and the held-out self-check of the elastostatic identification.

:func:`select_model` fits the candidate parameter sets (default: the rig's modelled physics,
then with series compliances (frame, routing), ``COMPLIANT_FIT``, then also with the drive
scale errors, ``WIDE_FIT``) and keeps the one of least
Bayesian information criterion, BIC = chi^2 + k ln(2N) over the whitened data rows (Schwarz,
Ann. Stat. 1978): a parameter whose effect is absent lowers chi^2 by ~1 and pays ln(2N) ~ 4.4
(N = 40), so it costs nothing; one whose effect is there pays for itself many times.

:func:`heldout_check` is the self-check on measurements the model was not fitted to: K-fold
cross-validation over the measuring sequence (fold j: rows j, j + K, ...), each fold's rows
left out of the fit as dropouts (their commands still executed, so the friction sequence is the
real one), then predicted by the model of the other rows. With r the held-out residual and
v = sigma^2 + (the fold model's prediction variance per axis) the statistic sum r^2 / v follows
chi^2(2N) if the model class contains the rig and the camera noise is what the sensor says
(e.g. Hastie, Tibshirani & Friedman 2009, Sec. 7.10 for cross-validation; the chi-square
goodness-of-fit test, Bard 1974, ch. 7). It fails if p < ``alpha``; a failed model is reported
(``passed = False`` and a message naming the statistic), never used silently.

(The reliability issue's in-sample self-check, ``cdpm_env.identify.selfcheck`` on its branch,
tests convergence, in-sample chi-square, plausibility and conditioning; this module's check is
the out-of-sample one the compensation needs, and does not depend on it.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2 as chi2_law

from cdpm_env.identify.elastostatic import (
    COMPLIANT_FIT,
    DEFAULT_FIT,
    WIDE_FIT,
    ElastostaticIdentification,
    identify_elastostatic,
)

DEFAULT_FOLDS = 5
DEFAULT_ALPHA = 0.01
#: the folds' solver tolerance: each starts at the full-data solution, a few steps away; the
#: statistic changes by far less than its own spread (sqrt(4N)) at this tolerance
FOLD_TOL = 1e-8
#: nested candidates, narrow to wide
CANDIDATES = (DEFAULT_FIT, COMPLIANT_FIT, WIDE_FIT)


class ModelCheckWarning(UserWarning):
    """A compensator's model failed its held-out self-check: it is used, but not silently."""


@dataclass(frozen=True)
class HeldoutCheck:
    """The held-out chi-square: statistic, degrees of freedom, p-value, verdict, message."""

    chi2: float
    dof: int
    p_value: float
    passed: bool
    folds: int
    rms_mm: float

    @property
    def message(self) -> str:
        verdict = "ok" if self.passed else "FAILED"
        return (f"held-out check {verdict}: chi2 {self.chi2:.1f} on {self.dof} dof "
                f"(p = {self.p_value:.3g}), held-out rms {self.rms_mm:.3f} mm over {self.folds} "
                "folds" + ("" if self.passed else
                           ": the model does not predict measurements it was not fitted to "
                           "within the camera noise (an effect the model lacks?)"))

    def to_mapping(self) -> dict:
        return {"chi2": self.chi2, "dof": self.dof, "p_value": self.p_value,
                "passed": self.passed, "folds": self.folds, "rms_mm": self.rms_mm,
                "message": self.message}


@dataclass(frozen=True, eq=False)
class SelectedModel:
    """:func:`select_model`'s result: the chosen identification, every candidate's
    ``(fit, k, chi2, bic)`` and the held-out check of the chosen one."""

    identification: ElastostaticIdentification
    candidates: tuple
    check: HeldoutCheck

    def to_mapping(self) -> dict:
        return {"fit": list(self.identification.fit),
                "candidates": [{"fit": list(f), "parameters": k, "chi2": c, "bic": b}
                               for f, k, c, b in self.candidates],
                "check": self.check.to_mapping(),
                "dropped": self.identification.n_dropped}


def heldout_check(mechanism, commands, measured, identification: ElastostaticIdentification,
                  *, folds: int = DEFAULT_FOLDS, alpha: float = DEFAULT_ALPHA,
                  **identify_kwargs) -> HeldoutCheck:
    """K-fold held-out chi-square of ``identification``'s model class (module docstring).
    ``identify_kwargs`` are those of the identification (noise, pulley radius, start state...);
    each fold starts from the full-data model (one start)."""
    c = np.asarray(commands, dtype=np.float64)
    y = np.asarray(measured, dtype=np.float64)
    valid = np.all(np.isfinite(y), axis=1)
    if int(folds) < 2:
        raise ValueError(f"folds must be >= 2, got {folds}")
    sigma = identification.noise_sigma_mm
    state = identify_kwargs.get("start_state")
    stat, n, sq = 0.0, 0, 0.0
    for j in range(int(folds)):
        held = np.zeros(len(c), dtype=bool)
        held[j :: int(folds)] = True
        held &= valid
        if not held.any():
            continue
        y_fit = y.copy()
        y_fit[held] = np.nan
        fold = identify_elastostatic(mechanism, c, y_fit, fit=identification.fit,
                                     initial=identification.model, multistart=False,
                                     tol=FOLD_TOL, **identify_kwargs)
        r = y[held] - fold.model.predict(c, state)[held]
        v = sigma**2 + fold.prediction_std(c, state)[held] ** 2 / 2.0
        stat += float(np.sum(r**2 / v[:, None]))
        sq += float(np.sum(r**2))
        n += int(held.sum())
    dof = 2 * n
    p = float(chi2_law.sf(stat, dof)) if dof else 1.0
    rms = float(np.sqrt(sq / n)) if n else float("nan")
    return HeldoutCheck(stat, dof, p, bool(p >= alpha), int(folds), rms)


def select_model(mechanism, commands, measured, *, candidates=CANDIDATES,
                 folds: int = DEFAULT_FOLDS, alpha: float = DEFAULT_ALPHA,
                 **identify_kwargs) -> SelectedModel:
    """Fit each candidate fit (the later ones start from the first's model, with one start),
    keep the least
    BIC, run the held-out check on it (module docstring)."""
    if not candidates:
        raise ValueError("candidates must name at least one fit")
    fits, first = [], None
    for fit in candidates:
        kw = dict(identify_kwargs)
        if first is not None:  # nested: start from the narrower model, one start
            kw.setdefault("initial", first.model)
            kw.setdefault("multistart", False)
        ident = identify_elastostatic(mechanism, commands, measured, fit=tuple(fit), **kw)
        first = first or ident
        fits.append(ident)
    chosen = min(fits, key=lambda f: f.bic)
    check = heldout_check(mechanism, commands, measured, chosen, folds=folds, alpha=alpha,
                          **identify_kwargs)
    table = tuple((f.fit, f.n_parameters, f.chi2, f.bic) for f in fits)
    return SelectedModel(chosen, table, check)


__all__ = ["CANDIDATES", "HeldoutCheck", "SelectedModel", "heldout_check", "select_model"]
