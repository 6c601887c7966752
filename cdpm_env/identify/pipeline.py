"""The calibration pipeline of ``best`` and of ``python -m cdpm_env.calibrate``, in one function.

:func:`calibrate_elastostatic` identifies the elastostatic model from commands executed in
order and their measured positions, as :class:`cdpm_env.compensation.elastostatic_layer.
ElastostaticCompensation` (``best``) does on its planned poses and the real-rig ``calibrate``
does on a measured log:

* with model selection (default): :func:`cdpm_env.identify.heldout.select_model` over the
  nested candidates :func:`candidate_fits` (the given fit, then the wider ones that contain it:
  + series compliances, + drive scales), the least BIC kept, then its K-fold held-out
  chi-square check;
* without: :func:`cdpm_env.identify.elastostatic.identify_elastostatic` of the given fit.

Up to ``selection_rows`` rows (default :data:`SELECTION_ROWS`; ``best`` measures 40) that is
all, on every row. A longer log (a real rig's recording: 10^5 rows and more) is identified in
two stages:

1. the selection and its held-out check (or, without selection, the basin: the multistart
   fit) on the log's first rows: an exact sub-problem (the same commands from the same home
   state, so the friction history is the log's). ``select_model``'s cost is about rows x its
   ~200 solver evaluations per candidate (its tolerance, the play operator's kinks), so
   500 rows keep it to seconds; they are 12 x what ``best`` decides on, with BIC's penalty
   ln(2N) = 6.9 per parameter;
2. the selected model class refined on every row by :func:`cdpm_env.identify.streaming.refine`
   (chunked Gauss-Newton / Levenberg-Marquardt on normal equations, time and memory linear in
   the rows), started from the prefix's identification.

The held-out check is then the prefix's (``Calibration.selection_rows`` says on how many rows);
the in-sample self-check of :mod:`cdpm_env.identify.selfcheck` runs on every row (the CLI).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpm_env.identify.elastostatic import (
    DEFAULT_FIT,
    ElastostaticIdentification,
    identify_elastostatic,
)
from cdpm_env.identify.heldout import CANDIDATES, HeldoutCheck, SelectedModel, select_model
from cdpm_env.identify.streaming import DIRECT_MAX_ROWS, PREFIX_ROWS, progress_reporter, refine
from cdpm_env.model.mechanism import Mechanism

#: Logs up to this many rows are selected, checked and identified on every row; longer ones
#: are selected and checked on this many first rows, then refined on every row.
SELECTION_ROWS = 500
#: the keyword arguments :func:`cdpm_env.identify.streaming.refine` takes over
_REFINE_KEYS = ("prior", "noise_sigma_mm", "pulley_radius_mm", "start_state", "weak_threshold")


def candidate_fits(fit=DEFAULT_FIT) -> tuple:
    """The nested candidates of the model selection: ``fit``, then each wider candidate of
    :data:`cdpm_env.identify.heldout.CANDIDATES` that contains it."""
    fit = tuple(fit)
    return (fit,) + tuple(c for c in CANDIDATES[1:] if set(c) > set(fit))


@dataclass(frozen=True, eq=False)
class Calibration:
    """:func:`calibrate_elastostatic`'s result.

    identification : the identified model (on every row of the log).
    selection : the model selection and its held-out check (None without selection).
    selection_rows : the rows the selection and check ran on (the log's first rows; all of
        them for a log of at most ``SELECTION_ROWS`` rows); 0 without selection.
    n_rows : the log's rows.
    selection_error : why the selection failed, if it did (a wider candidate's fit left the
        model's domain, e.g. |drive scale| >= 0.5 on degenerate data): ``identification`` is
        then the narrowest candidate's fit, unchecked, and :attr:`passed` is False.
    """

    identification: ElastostaticIdentification
    selection: SelectedModel | None
    selection_rows: int
    n_rows: int
    selection_error: str | None = None

    @property
    def check(self) -> HeldoutCheck | None:
        """The held-out check (None without selection)."""
        return None if self.selection is None else self.selection.check

    @property
    def passed(self) -> bool:
        """False when the held-out check failed or the selection itself failed."""
        return self.selection_error is None and (self.check is None or self.check.passed)

    @property
    def message(self) -> str:
        """The held-out check's verdict in one line ("" without selection)."""
        if self.selection_error is not None:
            return (f"model selection FAILED ({self.selection_error}): the narrowest model was "
                    "fitted and could not be checked")
        return "" if self.check is None else self.check.message

    def report(self) -> dict:
        """What ``best`` reports (``SelectedModel.to_mapping``, or the fit and its dropouts),
        plus ``selection_rows`` when the selection ran on a prefix of the log."""
        if self.selection is None:
            out = {"fit": list(self.identification.fit),
                   "dropped": self.identification.n_dropped}
            if self.selection_error is not None:
                out["error"] = self.selection_error
            return out
        out = self.selection.to_mapping()
        if self.selection_rows < self.n_rows:
            out["selection_rows"] = self.selection_rows
            out["dropped"] = self.identification.n_dropped
        return out


def calibrate_elastostatic(mechanism: Mechanism, commands, measured, *, fit=DEFAULT_FIT,
                           model_selection: bool = True, selection_rows: int = SELECTION_ROWS,
                           reject_outliers: bool = True, progress=False,
                           **identify_kwargs) -> Calibration:
    """Identify (and select, and check) the elastostatic model (module docstring).

    ``identify_kwargs`` are those of :func:`identify_elastostatic` (prior, noise_sigma_mm,
    pulley_radius_mm, start_state, loss, ...), passed as they are to the selection (or the
    fit); ``progress``: a tqdm bar (True) or a callable ``progress(stage, n)`` for the long-log
    stages; ``reject_outliers``: the selection's rejection of gross sensor errors
    (:func:`cdpm_env.identify.heldout.select_model`)."""
    c = np.asarray(commands, dtype=np.float64)
    y = np.asarray(measured, dtype=np.float64)
    n = int(c.shape[0]) if c.ndim == 2 else 0
    fit = tuple(fit)
    head = int(selection_rows) if model_selection else DIRECT_MAX_ROWS
    if head < 1:
        raise ValueError(f"selection_rows must be >= 1, got {selection_rows}")
    if n <= head:
        if model_selection:
            sel, error = _select(mechanism, c, y, fit, reject_outliers, identify_kwargs)
            if sel is not None:
                return Calibration(sel.identification, sel, n, n)
        ident = identify_elastostatic(mechanism, c, y, fit=fit, **identify_kwargs)
        return Calibration(ident, None, n if model_selection else 0, n,
                           error if model_selection else None)
    bar = progress_reporter(progress, n)
    try:
        bar("selection" if model_selection else "basin", 0)
        sel = error = None
        if model_selection:
            sel, error = _select(mechanism, c[:head], y[:head], fit, reject_outliers,
                                     identify_kwargs)
        if sel is not None:
            start = sel.identification
        else:
            start = identify_elastostatic(mechanism, c[:head if model_selection else PREFIX_ROWS],
                                          y[:head if model_selection else PREFIX_ROWS], fit=fit,
                                          **identify_kwargs)
        bar("selection" if model_selection else "basin", 1)
        ident = _refine_all(mechanism, c, y, start, bar, identify_kwargs)
    finally:
        bar("close", 0)
    return Calibration(ident, sel, head if model_selection else 0, n, error)


def _select(mechanism, c, y, fit, reject_outliers, kwargs):
    """``select_model`` over :func:`candidate_fits`; ``(selection, None)``, or ``(None, reason)``
    when a candidate's fit raised (degenerate data)."""
    try:
        return select_model(mechanism, c, y, candidates=candidate_fits(fit),
                            reject_outliers=reject_outliers, **kwargs), None
    except (ValueError, np.linalg.LinAlgError) as exc:
        return None, str(exc)


def _refine_all(mechanism, c, y, start, bar, kwargs) -> ElastostaticIdentification:
    """``start``'s model class on every row: the streaming refinement for the least-squares
    loss; a robust loss (or an option it does not take) goes through the direct fit, started
    from ``start``."""
    if kwargs.get("loss", "linear") == "linear" and set(kwargs) <= {*_REFINE_KEYS, "loss"}:
        kw = {key: kwargs[key] for key in _REFINE_KEYS if key in kwargs}
        return refine(mechanism, c, y, start, progress=lambda stage, k: bar(stage, k)
                      if stage != "close" else None, **kw)
    kw = dict(kwargs)
    kw.setdefault("initial", start.model)
    kw.setdefault("multistart", False)
    return identify_elastostatic(mechanism, c, y, fit=start.fit, **kw)


__all__ = ["SELECTION_ROWS", "Calibration", "calibrate_elastostatic", "candidate_fits"]
