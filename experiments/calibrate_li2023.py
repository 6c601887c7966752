"""Calibrate the ``li2023`` scenario so that the paper's method reproduces the paper's figures.

``python -m experiments.calibrate_li2023 [--seeds 10] [--maxfev 120] [--out docs/calibration.json]``

The paper's method on our simulated rig is: geometric identification from 50 static points in
the workspace (Eq. 18-20) with the analytic per-point correction (the exact solution of the
per-point problem that ISSA searches, Eq. 21-25), then grid-IDW on 40, 20 and 10 mm grids
(Eq. 26-29), every figure scored by the protocol of :func:`experiments.cells.run_cell`. The
figures are the medians over the seeds of:

- Section 4.3, 50 static points in the workspace: mean and max error before (4.228, 10.064 mm)
  and after (2.568, 4.275 mm) compensation;
- Section 4.3-4.4, the ISO 9283 line P2P3: AT_p before (5.949 mm), after ISSA (2.625 mm), after
  grid-IDW (1.791 / 1.569 / 1.548 mm).

Free parameters (``--free``; default): the exit-point and zero-length error sigmas (they set the uncompensated error),
the nominal cable stiffness EA (it sets the elastic error the rigid model cannot absorb) and the
pulley friction (it sets the direction-dependent error no direction-blind method can remove). The
sensor noise is the paper's (sigma 0.16 mm per axis: mean radial error 0.2 mm, Section 4.1) and is
not fitted. The objective is the sum of squared log ratios ours / paper, minimised by Nelder-Mead
on log parameters with common random numbers (the same seeds throughout, so it is smooth).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from cdpm_env.sim.scenario import load_scenario
from experiments.cache import atomic_write
from experiments.cells import CellSpec, run_cell

PAPER = {
    "static_mean_none": 4.228,
    "static_max_none": 10.064,
    "static_mean_issa": 2.568,
    "static_max_issa": 4.275,
    "atp_none": 5.949,
    "atp_issa": 2.625,
    "atp_idw40": 1.791,
    "atp_idw20": 1.569,
    "atp_idw10": 1.548,
}
# (figure, method, trajectory, record field)
FIGURES = (
    ("static_mean_none", "none", "workspace", "mean_error_mm"),
    ("static_max_none", "none", "workspace", "max_error_mm"),
    ("static_mean_issa", "geometric", "workspace", "mean_error_mm"),
    ("static_max_issa", "geometric", "workspace", "max_error_mm"),
    ("atp_none", "none", "line", "atp_mm"),
    ("atp_issa", "geometric", "line", "atp_mm"),
    ("atp_idw40", "geometric+idw40", "line", "atp_mm"),
    ("atp_idw20", "geometric+idw20", "line", "atp_mm"),
    ("atp_idw10", "geometric+idw10", "line", "atp_mm"),
)
#: Figures the shipped li2023 reproduces within +-25 % (median over 10 seeds), and the two it
#: cannot, with the side they fall on (why: docs/calibration.md). tests/test_compare.py holds
#: the shipped scenario to this.
MATCHED = ("static_mean_none", "static_max_none", "static_max_issa", "atp_none", "atp_issa",
           "atp_idw20", "atp_idw10")
UNMATCHED = {"static_mean_issa": "below", "atp_idw40": "above"}

ALL_PARAMETERS = {
    "anchor_sigma_mm": "truth",
    "zero_length_sigma_mm": "truth",
    "cable_EA_N": "mechanism",
    "friction_N": "truth",
    "EA_rel_sigma": "truth",
    "pulley_radius_mm": "truth",
}
DEFAULT_FREE = ("anchor_sigma_mm", "zero_length_sigma_mm", "friction_N", "EA_rel_sigma")
X0 = {"anchor_sigma_mm": 4.0, "zero_length_sigma_mm": 4.0, "cable_EA_N": 4000.0, "friction_N": 4.0,
      "EA_rel_sigma": 0.1, "pulley_radius_mm": 15.0}


def scenario_with(values: dict, name: str = "li2023"):
    """``li2023`` with the calibrated parameters replaced by ``values`` (keyed by parameter name)."""
    tables: dict = {"truth": {}, "mechanism": {}}
    for key, value in values.items():
        tables[ALL_PARAMETERS[key]][key] = float(value)
    return load_scenario("li2023").with_changes(name=name, **tables)


def figures(values: dict, seeds, n_runs: int, workdir: Path) -> dict:
    """The paper's figures on the scenario ``values`` describes: medians over ``seeds``."""
    path = workdir / "candidate.toml"
    path.write_text(scenario_with(values, "li2023-candidate").to_toml())
    cells: dict = {}
    out = {}
    for fig, method, trajectory, field in FIGURES:
        vals = []
        for s in seeds:
            key = (method, trajectory, s)
            if key not in cells:
                spec = CellSpec(method=method, scenario=str(path), seed=s, trajectory=trajectory,
                                n_runs=n_runs)
                cells[key] = run_cell(spec)
            vals.append(cells[key][field])
        out[fig] = float(np.median(vals))
    return out


def loss(figs: dict) -> float:
    return float(sum(np.log(figs[k] / PAPER[k]) ** 2 for k in PAPER))


def calibrate(seeds, n_runs: int, maxfev: int, x0: dict, free=DEFAULT_FREE) -> dict:
    names = list(free)
    history = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)

        def objective(logx):
            values = dict(zip(names, np.exp(logx)))
            f = figures(values, seeds, n_runs, work)
            value = loss(f)
            history.append({"values": values, "figures": f, "loss": value})
            print(f"[{len(history):3d}] loss {value:.4f} "
                  + " ".join(f"{k}={v:.4g}" for k, v in values.items()), flush=True)
            return value

        start = np.log([x0[k] for k in names])
        res = minimize(objective, start, method="Nelder-Mead",
                       options={"maxfev": maxfev, "xatol": 1e-3, "fatol": 1e-4,
                                "initial_simplex": start + np.vstack([np.zeros(len(names)),
                                                                      0.3 * np.eye(len(names))])})
        best = dict(zip(names, np.exp(res.x)))
        best_figs = figures(best, seeds, n_runs, work)
        # what each parameter does: elasticities d log(figure) / d log(parameter) at the optimum
        elasticity = {}
        for k in names:
            up = dict(best)
            up[k] = best[k] * 1.2
            f_up = figures(up, seeds, n_runs, work)
            elasticity[k] = {f: float(np.log(f_up[f] / best_figs[f]) / np.log(1.2)) for f in PAPER}
    return {
        "parameters": best,
        "figures": best_figs,
        "paper": PAPER,
        "ratio": {k: best_figs[k] / PAPER[k] for k in PAPER},
        "loss": loss(best_figs),
        "elasticity": elasticity,
        "seeds": list(seeds),
        "n_runs": n_runs,
        "evaluations": len(history),
        "history": history,
    }


def shipped_figures(seeds, n_runs: int) -> dict:
    """The figures of li2023 as shipped (the fit rounded towards the middle of the band)."""
    shipped = load_scenario("li2023")
    values = {k: getattr(shipped.mechanism if t == "mechanism" else shipped.truth, k)
              for k, t in ALL_PARAMETERS.items()}
    with tempfile.TemporaryDirectory() as tmp:
        f = figures({}, seeds, n_runs, Path(tmp))
    return {"parameters": values, "figures": f, "ratio": {k: f[k] / PAPER[k] for k in PAPER},
            "loss": loss(f)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--n-runs", type=int, default=10)
    ap.add_argument("--maxfev", type=int, default=120)
    ap.add_argument("--out", default="docs/calibration.json")
    ap.add_argument("--start", choices=("default", "shipped"), default="shipped",
                    help="start from fixed first guesses or from the shipped li2023 values")
    ap.add_argument("--shipped-only", action="store_true",
                    help="only re-evaluate the shipped li2023 into the existing --out file")
    ap.add_argument("--free", default=",".join(DEFAULT_FREE),
                    help=f"parameters to fit, from {sorted(ALL_PARAMETERS)}")
    args = ap.parse_args(argv)
    ap_start = args.start
    free = tuple(p.strip() for p in args.free.split(",") if p.strip())
    unknown = sorted(set(free) - set(ALL_PARAMETERS))
    if unknown:
        ap.error(f"unknown parameter(s) {unknown}")
    x0 = dict(X0)
    if ap_start == "shipped":
        shipped = load_scenario("li2023")
        for key, table in ALL_PARAMETERS.items():
            x0[key] = getattr(shipped.mechanism if table == "mechanism" else shipped.truth, key)
        x0 = {k: v if v > 0 else X0[k] for k, v in x0.items()}
    if args.shipped_only:
        result = json.loads(Path(args.out).read_text())
    else:
        result = calibrate(range(args.seeds), args.n_runs, args.maxfev, x0, free)
    result["shipped"] = shipped_figures(range(args.seeds), args.n_runs)
    atomic_write(args.out, json.dumps(result, indent=1))
    print(json.dumps({k: result[k] for k in ("parameters", "figures", "ratio", "loss")}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
