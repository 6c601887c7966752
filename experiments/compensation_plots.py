"""The report's figures of the compensation-under-mismatch layers (issue #13).

- ``gp_maps``: the residual GP's posterior mean (arrows, magnitude as colour) and std over the
  520 mm square, with its data and the trajectory (the first record with a ``gp_map``);
- ``active``: the active-measurement history of ``+gp`` cells, the predicted 95 % bound of AT_p
  against the measurements spent, with the cell's final measured and true AT_p;
- ``atp_vs_measurements``: median AT_p over seeds against median measurements per method (ILC
  beside ``best``), q10-q90 as bars.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from experiments.stats import ordered_unique


def _cells(records, scenario, trajectory):
    return [r for r in records if r.get("scenario") == scenario and r.get("trajectory") == trajectory]


def plot_gp_maps(records: Sequence[Mapping], path, *, scenario, trajectory, figure, save):
    rec = next((r for r in _cells(records, scenario, trajectory) if r.get("gp_map")), None)
    if rec is None:
        return None
    g = rec["gp_map"]
    x, y = np.asarray(g["x_mm"]), np.asarray(g["y_mm"])
    mean, std = np.asarray(g["mean_mm"]), np.asarray(g["std_mm"])
    data = np.asarray(g["data_mm"]).reshape(-1, 2)
    tg = np.asarray(rec.get("targets_mm", [])).reshape(-1, 2)
    fig = figure((11.0, 4.8))
    for j, (title, field) in enumerate((("posterior mean |mu| (mm), arrows: direction",
                                         np.hypot(mean[..., 0], mean[..., 1])),
                                        ("posterior std per axis (mm)", std))):
        ax = fig.add_subplot(1, 2, j + 1)
        im = ax.pcolormesh(x, y, field, shading="auto", cmap="viridis")
        fig.colorbar(im, ax=ax)
        if j == 0:
            step = max(1, len(x) // 14)
            ax.quiver(x[::step], y[::step], mean[::step, ::step, 0], mean[::step, ::step, 1],
                      color="white", width=0.004)
        if data.size:
            ax.plot(data[:, 0], data[:, 1], "r.", ms=4, label="GP data")
        if tg.size:
            ax.plot(tg[:, 0], tg[:, 1], "w-", lw=1, label="trajectory")
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_title(f"{rec['method']}, seed {rec['seed']}: {title}", fontsize=9)
    fig.axes[0].legend(fontsize=7, loc="lower left")
    return save(fig, path)


def plot_active(records: Sequence[Mapping], path, *, scenario, trajectory, figure, save):
    cells = [r for r in _cells(records, scenario, trajectory)
             if r.get("reports", {}).get("gp", {}).get("history")]
    if not cells:
        return None
    fig = figure((7.5, 4.8))
    ax = fig.add_subplot(1, 1, 1)
    for i, r in enumerate(cells):
        h = r["reports"]["gp"]["history"]
        start = int(r["measurements"]) - int(r["reports"]["gp"]["active_measurements"])
        m = [start + int(e["measurements"]) for e in h]
        b = [e["predicted_atp_bound_mm"] for e in h]
        ax.plot(m, b, "-", color="C0", alpha=0.4, label="predicted 95 % bound" if i == 0 else None)
        ax.plot(m[-1], r["atp_mm"], "o", color="C1", ms=4, label="measured AT_p" if i == 0 else None)
        ax.plot(m[-1], r["atp_true_mm"], "x", color="C2", ms=5, label="true AT_p" if i == 0 else None)
    ax.set_xlabel("measurements")
    ax.set_ylabel("AT_p (mm)")
    ax.set_yscale("log")
    ax.set_title(f"active measurement ({scenario}, {trajectory}; {len(cells)} cells)", fontsize=9)
    ax.legend(fontsize=8)
    return save(fig, path)


def plot_atp_vs_measurements(records: Sequence[Mapping], path, *, scenario, trajectory, figure,
                             save):
    cells = _cells(records, scenario, trajectory)
    methods = [m for m in ordered_unique(r["method"] for r in cells)
               if m.startswith("best") or "ilc" in m or "idw" in m or "gp" in m]
    if not any("ilc" in m or "gp" in m for m in methods):
        return None
    fig = figure((7.5, 4.8))
    ax = fig.add_subplot(1, 1, 1)
    for j, m in enumerate(methods):
        a = np.array([r["atp_mm"] for r in cells if r["method"] == m], dtype=float)
        n = np.array([r["measurements"] for r in cells if r["method"] == m], dtype=float)
        q = np.nanquantile(a, [0.1, 0.5, 0.9])
        ax.errorbar(np.median(n), q[1], yerr=[[q[1] - q[0]], [q[2] - q[1]]], fmt="o",
                    color=f"C{j % 10}", capsize=3, label=m)
    ax.set_xlabel("measurements (median over seeds)")
    ax.set_ylabel("AT_p (mm): median, q10-q90")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_title(f"AT_p against measurements ({scenario}, {trajectory})", fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    return save(fig, path)


def make_plots(records, out_dir, *, scenario, trajectory, tag, figure, save) -> list[Path]:
    """The three figures for one scenario's main trajectory (those with data)."""
    out = []
    for name, fn in (("gp_maps", plot_gp_maps), ("active", plot_active),
                     ("atp_vs_measurements", plot_atp_vs_measurements)):
        p = fn(records, Path(out_dir) / f"{name}{tag}.png", scenario=scenario,
               trajectory=trajectory, figure=figure, save=save)
        out += [p] if p else []
    return out
