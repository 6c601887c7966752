"""What the compensator layers of a chain report, gathered for a benchmark record (JSON-ready).

Each layer with a ``report`` dict (``+gp``: active measurements, predicted AT_p bound, self-check;
``+ilc``: runs; ``best``: the identification's self-check) contributes it under
``reports[<layer>]``; a residual layer also contributes its posterior map (``gp_map``)."""

from __future__ import annotations

import numpy as np


def _plain(v):
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, (np.bool_, bool)):
        return bool(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating, float)):
        return float(v)
    return v


def layer_reports(layered) -> dict:
    """``{"reports": {name: report, ...}, "gp_map": {...}}`` of the chain (outermost first);
    empty if no layer reports."""
    reports, out = {}, {}
    e = layered
    while hasattr(e, "env"):
        rep = getattr(e, "report", None)
        if isinstance(rep, dict) and rep:
            name = rep.get("layer", type(e).__name__)
            reports.setdefault(name, _plain(rep))
        if "gp_map" not in out and hasattr(e, "residual_map") and getattr(e, "gp", None) is not None \
                and e.gp.fitted:
            out["gp_map"] = _plain(e.residual_map())
        e = e.env
    if reports:
        out["reports"] = reports
    return out


__all__ = ["layer_reports"]
