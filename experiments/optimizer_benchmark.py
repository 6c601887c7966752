"""Benchmark of the optimisers on test functions, centred and shifted+rotated (COCO style).

Why shifted: SSA's producer step ``x exp(-i/(alpha T))`` and its starving scroungers pull towards
the origin, and the compensation optimum of this project is near zero too, so a benchmark on
centred functions flatters SSA/ISSA (Kudela, Nature Machine Intelligence 4, 2022, arXiv
2301.01984). Each function comes as a centred instance ``f(x)`` and a shifted+rotated instance
``f(R (x - o))``: R a random rotation, o uniform inside the central 80 % of the box, both drawn from
the instance seed; the optimum value is 0 in both. The centre-bias ratio of an optimiser is

    ratio = max(median shifted error, 1e-12) / max(median centred error, 1e-12)

(the floor 1e-12 keeps it finite when an optimiser hits the optimum exactly; a ratio far above 1,
Kudela uses 10, flags centre bias). It is reported per optimiser over all its cells and per
function/dimension pair.

The unit of work is a :class:`Problem`; any extra problem (the env's cable-length compensation
problems, in centred and shifted coordinates ``y = x - o``) can be passed to :func:`run_benchmark`.
``lsq`` runs only on problems that carry ``residuals``.

``python -m experiments.optimizer_benchmark [--quick] [--out FILE.json]`` runs :data:`DEFAULT_CONFIG`
(15 seeds) or :data:`QUICK_CONFIG` and prints the summary.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from optimizers import get

#: Floor of the medians in the centre-bias ratio.
RATIO_FLOOR = 1e-12


@dataclass(frozen=True)
class Problem:
    """One benchmark problem: a batched objective ``fun((k, d)) -> (k,)`` on ``bounds`` (d, 2).

    ``f_opt`` is the optimum value (error = f - f_opt); ``shifted`` marks the instance whose
    optimum is away from the origin; ``group`` pairs a centred problem with its shifted twin
    (default: the name); ``residuals`` ``((k, d) -> (k, m))`` lets ``lsq`` run on it.
    """

    name: str
    fun: Callable[[np.ndarray], np.ndarray]
    bounds: np.ndarray
    f_opt: float = 0.0
    shifted: bool = False
    group: str | None = None
    residuals: Callable[[np.ndarray], np.ndarray] | None = None
    x_opt: np.ndarray | None = field(default=None, repr=False)

    @property
    def key(self) -> str:
        return self.group or self.name

    @property
    def dim(self) -> int:
        return int(np.asarray(self.bounds).shape[0])


# ------------------------------------------------------------------------- test functions


def sphere(Z):
    return np.sum(Z * Z, axis=1)


def rastrigin(Z):
    return 10.0 * Z.shape[1] + np.sum(Z * Z - 10.0 * np.cos(2.0 * np.pi * Z), axis=1)


def rosenbrock(Z):
    """Rosenbrock with its optimum moved to 0: ``z = x + 1``."""
    Y = Z + 1.0
    return np.sum(100.0 * (Y[:, 1:] - Y[:, :-1] ** 2) ** 2 + (1.0 - Y[:, :-1]) ** 2, axis=1)


def _rosenbrock_residuals(Z):
    Y = Z + 1.0
    return np.concatenate([10.0 * (Y[:, 1:] - Y[:, :-1] ** 2), 1.0 - Y[:, :-1]], axis=1)


def ackley(Z):
    d = Z.shape[1]
    a = -20.0 * np.exp(-0.2 * np.sqrt(np.sum(Z * Z, axis=1) / d))
    b = -np.exp(np.sum(np.cos(2.0 * np.pi * Z), axis=1) / d)
    return np.maximum(a + b + 20.0 + np.e, 0.0)


FUNCTIONS = {"sphere": sphere, "rastrigin": rastrigin, "rosenbrock": rosenbrock, "ackley": ackley}
RESIDUALS = {"sphere": lambda Z: Z, "rosenbrock": _rosenbrock_residuals}
BOX = (-5.0, 5.0)


def random_rotation(d: int, rng: np.random.Generator) -> np.ndarray:
    """Haar-random orthogonal matrix (QR of a Gaussian matrix, signs fixed)."""
    Qm, Rm = np.linalg.qr(rng.standard_normal((d, d)))
    return Qm * np.sign(np.diag(Rm))


def _transformed(base, R, o):
    def fun(X):
        return base((np.asarray(X) - o) @ R.T)
    return fun


def make_problems(functions: Sequence[str] = tuple(FUNCTIONS), dims: Sequence[int] = (4, 12),
                  instance: int = 0) -> list[Problem]:
    """Centred and shifted+rotated instances of ``functions`` in each of ``dims`` on [-5, 5]^d.

    The rotation and offset of a shifted instance come from ``default_rng([instance, d, j])``
    (j the function's index), so they do not depend on the optimiser's seed.
    """
    out = []
    names = list(FUNCTIONS)
    for d in dims:
        bounds = np.tile(np.array(BOX, dtype=np.float64), (d, 1))
        for fname in functions:
            base = FUNCTIONS[fname]
            res = RESIDUALS.get(fname)
            group = f"{fname}-{d}d"
            out.append(Problem(group, base, bounds, 0.0, False, group, res, np.zeros(d)))
            rng = np.random.default_rng([instance, d, names.index(fname)])
            R = random_rotation(d, rng)
            span = 0.8 * (BOX[1] - BOX[0]) / 2.0
            o = rng.uniform(-span, span, d)
            out.append(Problem(
                f"{group}-shifted", _transformed(base, R, o), bounds, 0.0, True, group,
                _transformed(res, R, o) if res is not None else None, o,
            ))
    return out


# -------------------------------------------------------------------------------- running


def run_one(optimizer_name: str, problem: Problem, budget: int, seed: int) -> dict | None:
    """One cell; ``None`` if the method cannot run on the problem (lsq without residuals)."""
    opt = get(optimizer_name)
    options = {}
    if optimizer_name == "lsq":
        if problem.residuals is None:
            return None
        options["residuals"] = problem.residuals
    t0 = time.perf_counter()
    res = opt.minimize(problem.fun, problem.bounds, budget, seed, **options)
    wall = time.perf_counter() - t0
    return {
        "optimizer": optimizer_name, "problem": problem.name, "group": problem.key,
        "shifted": bool(problem.shifted), "dim": problem.dim, "seed": int(seed),
        "fun": float(res.fun), "error": float(res.fun - problem.f_opt), "nfev": int(res.nfev),
        "budget": int(budget), "wall_s": wall,
    }


def run_benchmark(optimizer_names: Sequence[str], problems: Sequence[Problem], budget: int,
                  seeds: Sequence[int], progress: Callable[[dict], None] | None = None
                  ) -> list[dict]:
    """Every optimiser x problem x seed; a list of records (dicts, JSON-ready)."""
    records = []
    for name in optimizer_names:
        for problem in problems:
            for seed in seeds:
                rec = run_one(name, problem, budget, seed)
                if rec is not None:
                    records.append(rec)
                    if progress is not None:
                        progress(rec)
    return records


def _stats(values) -> dict:
    v = np.asarray(values, dtype=np.float64)
    q25, med, q75 = np.percentile(v, [25, 50, 75])
    return {"median": float(med), "q25": float(q25), "q75": float(q75), "iqr": float(q75 - q25),
            "n": int(v.size)}


def _ratio(shifted, centred) -> float:
    if len(shifted) == 0 or len(centred) == 0:
        return float("nan")
    return float(max(np.median(shifted), RATIO_FLOOR) / max(np.median(centred), RATIO_FLOOR))


def summarize(records: Sequence[dict]) -> dict:
    """``{"cells": {opt: {problem: stats}}, "centre_bias": {opt: {"ratio", "pairs"}},
    "ratio_floor": 1e-12}``; stats hold the median, q25, q75 and IQR of the error over seeds."""
    cells: dict = {}
    bias: dict = {}
    for opt in dict.fromkeys(r["optimizer"] for r in records):
        recs = [r for r in records if r["optimizer"] == opt]
        cells[opt] = {p: _stats([r["error"] for r in recs if r["problem"] == p])
                      for p in dict.fromkeys(r["problem"] for r in recs)}
        pairs = {}
        for g in dict.fromkeys(r["group"] for r in recs):
            s = [r["error"] for r in recs if r["group"] == g and r["shifted"]]
            c = [r["error"] for r in recs if r["group"] == g and not r["shifted"]]
            if s and c:
                pairs[g] = _ratio(s, c)
        bias[opt] = {
            "ratio": _ratio([r["error"] for r in recs if r["shifted"]],
                            [r["error"] for r in recs if not r["shifted"]]),
            "pairs": pairs,
        }
    return {"cells": cells, "centre_bias": bias, "ratio_floor": RATIO_FLOOR}


def compensation_problems(n_targets: int = 5, rig_seed: int = 0, scenario: str = "li2023",
                          shift_fraction: float = 0.5) -> list[Problem]:
    """The env's per-point cable-length problems (Eq. 21-25), as they are and shifted.

    A rig of ``scenario`` (truth seed ``rig_seed``) is identified from its 50 static points
    (:class:`cdpm_env.compensation.layers.GeometricCompensation`), then ``n_targets`` targets spread along
    the line P2P3 give one problem each (:class:`cdpm_env.compensation.layers.CorrectionProblem`, optimum
    Phi = 0 at dl'' = J e0, a few mm from the origin). The shifted twin optimises y = dl'' - o with
    o uniform in +-``shift_fraction`` x the bound (``default_rng([rig_seed, k])``), so its optimum
    sits well away from the origin. Imports ``cdpm_env`` lazily.
    """
    from cdpm_env.compensation.layers import GeometricCompensation
    from cdpm_env.envs.compensation import CompensationEnv

    env = GeometricCompensation(CompensationEnv(scenario=scenario, trajectory="line",
                                                rig_seed=rig_seed))
    env.reset(seed=rig_seed)
    targets = env.unwrapped.targets_mm
    picks = np.linspace(0, len(targets) - 1, n_targets).round().astype(int)
    out = []
    for k, prob in zip(picks, env.per_point_problems(targets[picks])):
        group = f"cdpm-line{k}-4d"
        out.append(Problem(group, prob, prob.bounds, 0.0, False, group, prob.residuals,
                           prob.solution))
        o = np.random.default_rng([rig_seed, int(k)]).uniform(-1, 1, prob.bounds.shape[0])
        o *= shift_fraction * prob.bounds[:, 1]
        sh = prob.shifted(o)
        out.append(Problem(f"{group}-shifted", sh, sh.bounds, 0.0, True, group, sh.residuals,
                           sh.solution))
    return out


@dataclass(frozen=True)
class BenchmarkConfig:
    optimizers: tuple[str, ...]
    functions: tuple[str, ...]
    dims: tuple[int, ...]
    budget: int
    seeds: tuple[int, ...]
    compensation_targets: int = 0  # > 0: add the env's per-point problems (centred and shifted)

    def problems(self) -> list[Problem]:
        problems = make_problems(self.functions, self.dims)
        if self.compensation_targets > 0:
            problems += compensation_problems(self.compensation_targets)
        return problems


ALL = ("issa", "ssa", "random", "de", "cmaes", "pso", "lsq")
#: The full benchmark: 4 functions x d in {4, 12} x {centred, shifted}, 15 seeds.
DEFAULT_CONFIG = BenchmarkConfig(ALL, tuple(FUNCTIONS), (4, 12), 10_000, tuple(range(1, 16)), 5)
#: A small fixed configuration for CI (a few seconds).
QUICK_CONFIG = BenchmarkConfig(ALL, ("sphere", "rastrigin"), (4,), 1_000, (1, 2, 3), 2)


def run_config(config: BenchmarkConfig, extra_problems: Sequence[Problem] = ()) -> dict:
    problems = config.problems() + list(extra_problems)
    records = run_benchmark(config.optimizers, problems, config.budget, config.seeds)
    return {"config": {k: list(v) if isinstance(v, tuple) else v
                       for k, v in config.__dict__.items()},
            "records": records, "summary": summarize(records)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small fixed configuration (CI)")
    ap.add_argument("--out", help="write config, records and summary as JSON here")
    args = ap.parse_args(argv)
    out = run_config(QUICK_CONFIG if args.quick else DEFAULT_CONFIG)
    if args.out:
        from cdpm_env.fileio import atomic_write

        atomic_write(args.out, json.dumps(out, indent=1))
    s = out["summary"]
    for opt, cells in s["cells"].items():
        print(f"{opt:8s} centre-bias ratio {s['centre_bias'][opt]['ratio']:.3g}")
        for p, st in cells.items():
            print(f"    {p:26s} median {st['median']:.3g}  IQR {st['iqr']:.3g}")


if __name__ == "__main__":
    main()
