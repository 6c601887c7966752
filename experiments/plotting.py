"""Figure and table helpers shared by the report (:mod:`experiments.report`) and the paper section
(:mod:`experiments.paper`): an off-screen matplotlib figure, its atomic PNG write, number
formats for the Markdown tables, and the convergence plot (the paper's Fig. 4)."""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from experiments.cache import atomic_write

#: Floor of a log-scaled convergence curve (a best-so-far value of exactly 0 cannot be drawn).
LOG_FLOOR = 1e-16


def figure(figsize=(7.0, 4.5), *, constrained: bool = True):
    """A matplotlib Figure on the Agg canvas (no display, no global pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained" if constrained else None)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig, path, dpi: int = 110) -> Path:
    """Render ``fig`` to PNG in memory, then write it atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return atomic_write(path, buf.getvalue())


def fmt_number(v: Any, digits: int = 3) -> str:
    """A number for a table: integers whole, others to ``digits`` significant digits; "n/a" for
    None and non-finite values; anything that is not a number as ``str``."""
    if v is None or isinstance(v, bool):
        return "n/a" if v is None else str(v)
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    if not math.isfinite(f):
        return "n/a"
    if f == int(f) and abs(f) < 1e12:
        return str(int(f))
    return f"{f:.{digits}g}"


def fmt_fixed(x: float) -> str:
    """A millimetre figure to three decimals (as the paper prints them); tiny values in
    scientific notation; "n/a" for non-finite values."""
    if not np.isfinite(x):
        return "n/a"
    if x != 0 and abs(x) < 1e-3:
        return f"{x:.2e}"
    return f"{x:.3f}"


def fmt_pvalue(p: Any) -> str:
    if p is None:
        return "n/a"
    return f"{p:.2e}" if p < 1e-3 else f"{p:.3f}"


def plot_convergence(curves: Sequence[tuple[str | None, Any, str | None]], path, *, title: str,
                     xlabel: str = "objective evaluations",
                     ylabel: str = "mean best-so-far objective",
                     figsize=(7.0, 4.5)) -> Path | None:
    """Best-so-far curves ``(label, history, colour)`` on a log scale (the paper's Fig. 4).

    A curve's x is the evaluation count 1..len(history); empty histories are skipped, and with
    none left nothing is written (None).
    """
    drawn = [(label, np.asarray(h, dtype=float).ravel(), colour) for label, h, colour in curves]
    drawn = [c for c in drawn if c[1].size]
    if not drawn:
        return None
    fig = figure(figsize)
    ax = fig.add_subplot()
    for label, h, colour in drawn:
        ax.plot(np.arange(1, h.size + 1), np.maximum(h, LOG_FLOOR), lw=1.0, color=colour,
                alpha=0.8, label=label)
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    if any(label for label, _, _ in drawn):
        ax.legend(fontsize=7)
    return save_figure(fig, path)
