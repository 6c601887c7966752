"""The wrench-feasible workspace of the compared scenarios, for the report (issue #16).

For each scenario of the records: the poses of a grid over the exits' region (and the region
below them where a mass can hang) that are wrench-feasible with the scenario's tension limits
(:mod:`cdpm_env.model.workspace`; a platform at phi = 0), plotted with the exits, the workspace
box and the line P2P3, and the feasible share of the workspace box. ``python -m
experiments.workspace_plot [NAME ...] --out DIR`` writes the same figure for shipped scenarios.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from cdpm_env.model.workspace import mechanism_feasible
from cdpm_env.sim.scenario import load_scenario
from cdpm_env.task.targets import line_p2p3

GRID_MM = 10.0


def workspace_grid(mechanism, grid_mm: float = GRID_MM):
    """(xs, ys, feasible (ny, nx)) over the exits' and the box's extent, 300 mm around, down to
    the exits' lowest y minus the exits' span (the hanging region)."""
    a = mechanism.anchors_mm
    lo, hi = mechanism.box_mm
    span = float(np.ptp(a[:, 0]))
    x0, x1 = min(a[:, 0].min(), lo[0]) - 300.0, max(a[:, 0].max(), hi[0]) + 300.0
    y0 = min(a[:, 1].min() - span, lo[1] - 300.0)
    y1 = max(a[:, 1].max(), hi[1]) + 300.0
    xs, ys = np.arange(x0, x1 + grid_mm / 2, grid_mm), np.arange(y0, y1 + grid_mm / 2, grid_mm)
    X, Y = np.meshgrid(xs, ys)
    P = np.column_stack([X.ravel(), Y.ravel()])
    if mechanism.is_platform:
        P = np.column_stack([P, np.zeros(len(P))])
    return xs, ys, mechanism_feasible(mechanism, P).reshape(X.shape)


def box_share(mechanism, grid_mm: float = GRID_MM) -> float:
    """The feasible share of the workspace box (a grid of ``grid_mm``)."""
    lo, hi = mechanism.box_mm
    X, Y = np.meshgrid(np.arange(lo[0], hi[0] + 1e-9, grid_mm), np.arange(lo[1], hi[1] + 1e-9, grid_mm))
    P = np.column_stack([X.ravel(), Y.ravel()])
    if mechanism.is_platform:
        P = np.column_stack([P, np.zeros(len(P))])
    return float(np.mean(mechanism_feasible(mechanism, P)))


def plot_workspaces(scenarios: Sequence, path) -> Path:
    """One panel per scenario (names, paths or Scenario objects); returns ``path``."""
    from experiments import plotting

    scns = [load_scenario(s) for s in scenarios]
    fig = plotting.figure(figsize=(4.2 * len(scns), 4.6))
    axes = np.atleast_1d(fig.subplots(1, len(scns)))
    for ax, s in zip(axes, scns):
        mech = s.mechanism
        xs, ys, ok = workspace_grid(mech)
        ax.contourf(xs, ys, ok.astype(float), levels=[0.5, 1.5], colors=["#9ecae1"])
        a = mech.anchors_mm
        ax.plot(a[:, 0], a[:, 1], "ks", ms=5, label="exits")
        lo, hi = mech.box_mm
        ax.plot([lo[0], hi[0], hi[0], lo[0], lo[0]], [lo[1], lo[1], hi[1], hi[1], lo[1]], "k--",
                lw=0.8, label="workspace box")
        line = line_p2p3()
        ax.plot(line[:, 0], line[:, 1], "r-", lw=1.2, label="P2P3")
        ax.set_aspect("equal")
        ax.set_title(f"{s.name}: T in [{mech.tension_min_N:g}, {mech.tension_max_N:g}] N, "
                     f"{mech.mass_kg:g} kg", fontsize=8)
        ax.set_xlabel("x mm")
        ax.set_ylabel("y mm")
    axes[0].legend(fontsize=7, loc="lower left")
    plotting.save_figure(fig, path)
    return Path(path)


def workspace_section(records: Sequence[Mapping], out_dir, *, plots: bool = True) -> str:
    """Markdown for the report: the feasible share of each scenario's workspace box and the plot."""
    names = list(dict.fromkeys(r.get("scenario") for r in records if r.get("scenario")))
    if not names:
        return ""
    lines = ["## Wrench-feasible workspace", "",
             ("Poses where tensions within the scenario's limits hold the end-effector against "
              "gravity (cdpm_env.model.workspace; docs/planar.md); shaded in the plot."), "",
             "| scenario | cables | tension limits N | feasible share of the workspace box |",
             "|---|---|---|---|"]
    for n in names:
        mech = load_scenario(n).mechanism
        lines.append(f"| `{n}` | {mech.m} | [{mech.tension_min_N:g}, {mech.tension_max_N:g}] | "
                     f"{box_share(mech):.3f} |")
    if plots:
        p = plot_workspaces(names, Path(out_dir) / "workspace.png")
        lines += ["", f"![workspace]({p.name})"]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="*", default=["li2023", "suspended2", "suspended3"])
    ap.add_argument("--out", default="results")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    p = plot_workspaces(args.scenarios, out / "workspace.png")
    for n in args.scenarios:
        print(f"{n}: feasible share of the workspace box {box_share(load_scenario(n).mechanism):.3f}")
    print(p)


if __name__ == "__main__":
    main()
