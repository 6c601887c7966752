"""Training curves of the learning agents of a comparison (issue #14): one figure per trajectory.

A cell of an agent method (``ppo``, ``geometric+ppo``, ...) records the mean measured error of
every training episode (``training_episode_mean_error_mm``, on the random family of
:mod:`cdpm_env.task.families`) and the env steps taken when it ended
(``training_episode_end_step``). The figure draws, per method and seed, the mean error of the
episodes that ended at the same step (the sub-envs of a vector env end theirs together), then
its moving mean over ``window`` such points, against the training steps (log error axis).
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from experiments.cache import atomic_write

CURVE_KEY = "training_episode_mean_error_mm"
STEP_KEY = "training_episode_end_step"


def moving_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last ``window`` values at every index (fewer at the start)."""
    v = np.asarray(values, dtype=np.float64)
    c = np.concatenate([[0.0], np.cumsum(v)])
    idx = np.arange(1, v.size + 1)
    lo = np.maximum(0, idx - window)
    return (c[idx] - c[lo]) / (idx - lo)


def per_step_mean(steps, values) -> tuple[np.ndarray, np.ndarray]:
    """The distinct ``steps`` (sorted) and the mean of ``values`` at each."""
    x, inv = np.unique(np.asarray(steps), return_inverse=True)
    w = np.asarray(values, dtype=np.float64)
    return x, np.bincount(inv, weights=w) / np.bincount(inv)


def plot_training_curves(records: Sequence[Mapping], path, *, scenario: str, trajectory: str,
                         window: int = 10) -> Path | None:
    """Write the training curves of the agent cells of (scenario, trajectory) to ``path`` (PNG);
    None (and no file) when there is none."""
    cells = [r for r in records if r.get("scenario") == scenario
             and r.get("trajectory") == trajectory and r.get(CURVE_KEY)]
    if not cells:
        return None
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 4.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    methods = sorted({r["method"] for r in cells})
    colours = {m: f"C{i % 10}" for i, m in enumerate(methods)}
    for m in methods:
        for j, r in enumerate(sorted((r for r in cells if r["method"] == m),
                                     key=lambda r: r.get("seed", 0))):
            x, y = per_step_mean(r[STEP_KEY], r[CURVE_KEY])
            ax.plot(x, moving_mean(y, window), color=colours[m], lw=1.0, alpha=0.8,
                    label=m if j == 0 else None)
    ax.set_yscale("log")
    ax.set_xlabel("training env steps (rig measurements)")
    ax.set_ylabel(f"mean measured error per episode, mm (moving mean of {window})")
    ax.set_title(f"training on random paths; scored on {trajectory} ({scenario})")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return atomic_write(path, buf.getvalue())
