"""Benchmark of the optimisers on the BBOB suite (COCO conventions), through ``ioh``.

The problems are the 24 noiseless BBOB functions (Hansen, Finck, Ros & Auger, "Real-parameter
black-box optimization benchmarking 2009: noiseless functions definitions", INRIA RR-6829) as
IOHexperimenter implements them (``ioh.get_problem(fid, instance, dimension)``, domain
[-5, 5]^d, optimum ``f_opt`` at ``x_opt``), in the conventions of COCO (Hansen et al., "COCO: a
platform for comparing continuous optimizers in a black-box setting", Optim. Methods Softw. 36,
2021):

- precision targets: the 51 values Delta f = 10^2, 10^1.8, ..., 10^-8 (:data:`TARGETS`); a run
  hits a target at the first evaluation whose best-so-far f - f_opt is <= it;
- runtime ECDF: the fraction of (run, target) pairs hit within a budget, against evaluations / d;
- ERT (expected running time) of a set of runs for a target: evaluations of all runs until they
  hit it (the whole run where they do not), divided by the number of runs that hit it; here pooled
  over the functions of each BBOB group (:data:`GROUPS`: separable f1-f5, moderate f6-f9,
  ill-conditioned f10-f14, multimodal f15-f19, weakly structured f20-f24);
- instances 1, 2, 3 are the repetitions (each a different shift and rotation), d = 2, 5, 10, 20.

Raw logs. With ``log_dir`` every BBOB run is logged by :class:`ioh.logger.Analyzer` in
IOHprofiler's format (``<log_dir>/<optimizer>/IOHprofiler_f*.info`` and ``data_f*/*.dat``): load
the folder into IOHanalyzer (https://iohanalyzer.liacs.nl) to browse the runs.

Centre bias. A BBOB instance has its optimum away from the origin. Its *re-centred twin* is the
same function moved so that the optimum sits at the origin, ``g(x) = f(x + x_opt)`` with the same
f_opt, on the same box. SSA's producer step ``x exp(-i/(alpha T))`` and its starving scroungers
pull towards the origin (``../shared/notes/ssa.md``); Kudela (Nature Machine Intelligence 4, 2022;
arXiv 2301.01984) flags that by the ratio

    ratio = max(median error on the instances, 1e-12) / max(median error on the twins, 1e-12)

(error = final f - f_opt; a ratio over 10 flags centre bias), reported per optimiser.

Any other :class:`Problem` (the env's per-point compensation problems, as they are and in shifted
coordinates) can join through ``extra`` problems; ``lsq`` runs only where ``residuals`` exist, BO
(``bo``) only at the small dimensions and budgets of the configuration (its cost is cubic in the
evaluations).

``python -m experiments.optimizer_benchmark [--quick] [--out FILE.json] [--log-dir DIR]`` runs
:data:`DEFAULT_CONFIG` or :data:`QUICK_CONFIG` and prints the tables.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from optimizers import get

#: Floor of the medians in the centre-bias ratio.
RATIO_FLOOR = 1e-12
#: COCO's 51 precision targets Delta f = 10^2 ... 10^-8.
TARGETS = 10.0 ** np.linspace(2.0, -8.0, 51)
#: The BBOB function groups (COCO's names).
GROUPS = {
    "separable": (1, 2, 3, 4, 5),
    "moderate": (6, 7, 8, 9),
    "ill-conditioned": (10, 11, 12, 13, 14),
    "multimodal": (15, 16, 17, 18, 19),
    "weakly structured": (20, 21, 22, 23, 24),
}
#: The target of the ERT tables.
ERT_TARGET = 1e-1
BOX = (-5.0, 5.0)


def bbob_group(fid: int) -> str:
    for name, fids in GROUPS.items():
        if fid in fids:
            return name
    raise ValueError(f"fid: BBOB functions are 1..24, got {fid}")


@dataclass(frozen=True)
class Problem:
    """One benchmark problem: a batched objective ``fun((k, d)) -> (k,)`` on ``bounds`` (d, 2).

    ``f_opt`` is the optimum value (error = f - f_opt); ``shifted`` marks the instance whose
    optimum is away from the origin (a BBOB instance; False for its re-centred twin); ``group``
    pairs the two (default: the name); ``suite`` is the BBOB group name or ``"cdpm"``;
    ``residuals`` ``((k, d) -> (k, m))`` lets ``lsq`` run on it; ``logger`` (an ioh logger) is
    attached for the run when given.
    """

    name: str
    fun: Callable[[np.ndarray], np.ndarray]
    bounds: np.ndarray
    f_opt: float = 0.0
    shifted: bool = False
    group: str | None = None
    residuals: Callable[[np.ndarray], np.ndarray] | None = None
    x_opt: np.ndarray | None = field(default=None, repr=False)
    suite: str = ""
    fid: int = 0
    instance: int = 0

    @property
    def key(self) -> str:
        return self.group or self.name

    @property
    def dim(self) -> int:
        return int(np.asarray(self.bounds).shape[0])


# ---------------------------------------------------------------------------------- BBOB


def _ioh_problem(fid: int, instance: int, d: int):
    import ioh

    return ioh.get_problem(int(fid), instance=int(instance), dimension=int(d),
                           problem_class=ioh.ProblemClass.BBOB)


def bbob_problem(fid: int, instance: int, d: int, recentred: bool = False) -> Problem:
    """BBOB ``fid`` (instance, dimension) from ioh, or its re-centred twin ``f(x + x_opt)``.

    The ioh problem object is created here; each call gives a fresh one (ioh counts its
    evaluations and tracks its best, so one object per run)."""
    p = _ioh_problem(fid, instance, d)
    x_opt = np.array(p.optimum.x, dtype=np.float64)
    f_opt = float(p.optimum.y)
    bounds = np.column_stack([np.asarray(p.bounds.lb, dtype=np.float64),
                              np.asarray(p.bounds.ub, dtype=np.float64)])
    name = f"f{fid}-i{instance}-{d}d"
    if recentred:
        def fun(X, _p=p, _o=x_opt):
            return np.asarray(_p(np.asarray(X) + _o), dtype=np.float64)
        return Problem(f"{name}-recentred", fun, bounds, f_opt, False, name, None,
                       np.zeros(d), bbob_group(fid), fid, instance)

    def fun(X, _p=p):
        return np.asarray(_p(np.asarray(X)), dtype=np.float64)
    prob = Problem(name, fun, bounds, f_opt, True, name, None, x_opt, bbob_group(fid), fid,
                   instance)
    object.__setattr__(prob, "_ioh", p)
    return prob


def bbob_problems(fids: Sequence[int], instances: Sequence[int], dims: Sequence[int],
                  recentred_dims: Sequence[int] = ()) -> list[Problem]:
    """The BBOB instances, plus their re-centred twins for the dimensions ``recentred_dims``."""
    out = []
    for d in dims:
        for fid in fids:
            for i in instances:
                out.append(bbob_problem(fid, i, d))
                if d in recentred_dims:
                    out.append(bbob_problem(fid, i, d, recentred=True))
    return out


# --------------------------------------------------------------------------- COCO measures


def hit_evaluations(history, f_opt: float, targets=TARGETS) -> np.ndarray:
    """Evaluations (1-based) at which a run first reaches ``f - f_opt <= target``, per target.

    ``history`` is the best-so-far value after every evaluation (monotone non-increasing);
    targets never reached give ``inf``."""
    err = np.asarray(history, dtype=np.float64) - float(f_opt)
    t = np.asarray(targets, dtype=np.float64)
    first = np.sum(err[:, None] > t[None, :], axis=0)  # evaluations before the first hit
    return np.where(first < err.size, first + 1.0, np.inf)


def ecdf(hits: np.ndarray, budgets) -> np.ndarray:
    """Fraction of (run, target) pairs hit within each budget: ``hits (runs, targets)``."""
    h = np.asarray(hits, dtype=np.float64).reshape(-1)
    b = np.asarray(budgets, dtype=np.float64)
    return np.mean(h[None, :] <= b[:, None], axis=1)


def ert(hits, nfev) -> float:
    """Expected running time for one target: ``hits (runs,)`` evaluations at the hit (inf where
    missed), ``nfev (runs,)`` the runs' lengths. inf when no run hits."""
    h = np.asarray(hits, dtype=np.float64)
    n = np.asarray(nfev, dtype=np.float64)
    ok = np.isfinite(h)
    if not ok.any():
        return float("inf")
    return float((h[ok].sum() + n[~ok].sum()) / ok.sum())


# -------------------------------------------------------------------------------- running


def _run_seed(seed: int, problem: Problem) -> int:
    key = [int(seed), problem.fid, problem.instance, problem.dim, int(problem.shifted)]
    return int(np.random.SeedSequence(key).generate_state(1, np.uint64)[0] >> 1)


def run_one(optimizer_name: str, problem: Problem, budget: int, seed: int,
            logger=None) -> dict | None:
    """One run; ``None`` if the method cannot run on the problem (lsq without residuals)."""
    opt = get(optimizer_name)
    options = {}
    if optimizer_name == "lsq":
        if problem.residuals is None:
            return None
        options["residuals"] = problem.residuals
    ioh_problem = getattr(problem, "_ioh", None)
    if ioh_problem is not None:
        ioh_problem.reset()  # a fresh run: ioh's evaluation count and best-so-far start anew
        if logger is not None:
            ioh_problem.attach_logger(logger)
    t0 = time.perf_counter()
    res = opt.minimize(problem.fun, problem.bounds, budget, _run_seed(seed, problem), **options)
    wall = time.perf_counter() - t0
    if ioh_problem is not None:
        ioh_problem.reset()  # closes the run in the logger's files
        if logger is not None:
            ioh_problem.detach_logger()
    hits = hit_evaluations(res.history, problem.f_opt)
    return {
        "optimizer": optimizer_name, "problem": problem.name, "group": problem.key,
        "suite": problem.suite, "fid": problem.fid, "instance": problem.instance,
        "shifted": bool(problem.shifted), "dim": problem.dim, "seed": int(seed),
        "fun": float(res.fun), "error": float(res.fun - problem.f_opt), "nfev": int(res.nfev),
        "budget": int(budget), "wall_s": wall,
        "hits": [None if not np.isfinite(h) else int(h) for h in hits],
    }


def _hits(rec) -> np.ndarray:
    return np.array([np.inf if h is None else h for h in rec["hits"]], dtype=np.float64)


def run_benchmark(optimizer_names: Sequence[str], problems: Sequence[Problem], budget,
                  seeds: Sequence[int], progress: Callable[[dict], None] | None = None,
                  log_dir=None) -> list[dict]:
    """Every optimiser x problem x seed; a list of records (dicts, JSON-ready).

    ``budget`` is an int or a function ``(optimizer, problem) -> int | None`` (None: skip)."""
    records = []
    for name in optimizer_names:
        logger = None
        if log_dir is not None:
            import ioh

            logger = ioh.logger.Analyzer(root=str(log_dir), folder_name=name,
                                         algorithm_name=name,
                                         algorithm_info="cdpm-env optimizers." + name)
        try:
            for problem in problems:
                b = budget(name, problem) if callable(budget) else budget
                if b is None:
                    continue
                for seed in seeds:
                    rec = run_one(name, problem, b, seed, logger)
                    if rec is not None:
                        records.append(rec)
                        if progress is not None:
                            progress(rec)
        finally:
            if logger is not None:
                logger.close()
    return records


# ------------------------------------------------------------------------------- summary


def _stats(values) -> dict:
    v = np.asarray(values, dtype=np.float64)
    q25, med, q75 = np.percentile(v, [25, 50, 75])
    return {"median": float(med), "q25": float(q25), "q75": float(q75), "iqr": float(q75 - q25),
            "n": int(v.size)}


def _ratio(shifted, centred) -> float:
    if len(shifted) == 0 or len(centred) == 0:
        return float("nan")
    return float(max(np.median(shifted), RATIO_FLOOR) / max(np.median(centred), RATIO_FLOOR))


#: Budgets (evaluations / d) at which the ECDFs are tabulated.
ECDF_BUDGETS = 10.0 ** np.linspace(0.0, 3.0, 31)


def summarize(records: Sequence[dict]) -> dict:
    """Summary of the records.

    - ``ecdf``: ``{opt: {d: [fraction of (run, target) pairs hit within b d for b in
      ecdf_budgets]}}`` over the BBOB instances (not the twins);
    - ``hit_fraction``: ``{opt: {d: fraction hit at the final budget}}`` (the issue's table);
    - ``ert``: ``{opt: {d: {group: ERT / d at Delta f = ERT_TARGET}}}``;
    - ``centre_bias``: ``{opt: {"ratio", "pairs": {"bbob-<d>d" | "cdpm-<d>d": ratio}}}``: the
      BBOB instances against their re-centred twins (``ratio``: all dimensions pooled), and the
      compensation problems shifted against as they are;
    - ``cells``: ``{opt: {suite or problem: stats of the final error}}`` (median, quartiles).
    """
    t_idx = int(np.argmin(np.abs(np.log10(TARGETS) - np.log10(ERT_TARGET))))
    out: dict = {"ecdf": {}, "hit_fraction": {}, "ert": {}, "centre_bias": {}, "cells": {},
                 "ecdf_budgets": ECDF_BUDGETS.tolist(), "targets": TARGETS.tolist(),
                 "ert_target": float(TARGETS[t_idx]), "ratio_floor": RATIO_FLOOR}
    for opt in dict.fromkeys(r["optimizer"] for r in records):
        recs = [r for r in records if r["optimizer"] == opt]
        bbob = [r for r in recs if r.get("fid", 0) and r["shifted"]]
        ec, hf, er = {}, {}, {}
        for d in sorted({r["dim"] for r in bbob}):
            rd = [r for r in bbob if r["dim"] == d]
            H = np.array([_hits(r) for r in rd])
            ec[str(d)] = ecdf(H, ECDF_BUDGETS * d).tolist()
            hf[str(d)] = float(np.mean(np.isfinite(H)))
            er[str(d)] = {}
            for g, fids in GROUPS.items():
                rg = [r for r in rd if r["fid"] in fids]
                if rg:
                    er[str(d)][g] = ert([_hits(r)[t_idx] for r in rg],
                                        [r["nfev"] for r in rg]) / d
        out["ecdf"][opt], out["hit_fraction"][opt], out["ert"][opt] = ec, hf, er
        pairs = {}
        for suite in ("bbob", "cdpm"):
            rs = [r for r in recs if (r["suite"] == "cdpm") == (suite == "cdpm")]
            for d in sorted({r["dim"] for r in rs}):
                rd = [r for r in rs if r["dim"] == d]
                twins = {r["group"] for r in rd if not r["shifted"]}
                s = [r["error"] for r in rd if r["shifted"] and r["group"] in twins]
                c = [r["error"] for r in rd if not r["shifted"]]
                if s and c:
                    pairs[f"{suite}-{d}d"] = _ratio(s, c)
        bb = [r for r in recs if r["suite"] != "cdpm"]
        twinned = {r["group"] for r in bb if not r["shifted"]}
        out["centre_bias"][opt] = {
            "ratio": _ratio([r["error"] for r in bb if r["shifted"] and r["group"] in twinned],
                            [r["error"] for r in bb if not r["shifted"]]),
            "pairs": pairs,
        }
        cells = {}
        for r in recs:
            key = f"{r['suite'] or r['group']}-{r['dim']}d" + ("" if r["shifted"] else "-centred")
            cells.setdefault(key, []).append(r["error"])
        out["cells"][opt] = {k: _stats(v) for k, v in cells.items()}
    return out


# ------------------------------------------------------------------ compensation problems


def compensation_problems(n_targets: int = 5, rig_seed: int = 0, scenario: str = "li2023",
                          shift_fraction: float = 0.5) -> list[Problem]:
    """The env's per-point cable-length problems (Eq. 21-25), as they are and shifted.

    A rig of ``scenario`` (truth seed ``rig_seed``) is identified from its 50 static points
    (:class:`cdpm_env.compensation.layers.GeometricCompensation`), then ``n_targets`` targets
    spread along the line P2P3 give one problem each
    (:class:`cdpm_env.compensation.layers.CorrectionProblem`, optimum Phi = 0 at dl'' = J e0, a
    few mm from the origin: the "centred" member). The shifted twin optimises y = dl'' - o with o
    uniform in +-``shift_fraction`` x the bound (``default_rng([rig_seed, k])``). Imports
    ``cdpm_env`` lazily.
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
                           prob.solution, "cdpm"))
        o = np.random.default_rng([rig_seed, int(k)]).uniform(-1, 1, prob.bounds.shape[0])
        o *= shift_fraction * prob.bounds[:, 1]
        sh = prob.shifted(o)
        out.append(Problem(f"{group}-shifted", sh, sh.bounds, 0.0, True, group, sh.residuals,
                           sh.solution, "cdpm"))
    return out


# ---------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class BenchmarkConfig:
    """What a benchmark run covers.

    BBOB ``functions`` x ``instances`` x ``dims`` with ``budget_per_dim`` x d evaluations,
    re-centred twins at ``recentred_dims``; BO only at ``bo_dims`` on ``bo_instances`` (and
    ``bo_functions``) with ``bo_budget_per_dim`` x d; ``compensation_targets`` > 0 adds the env's per-point problems
    (with ``compensation_budget`` evaluations); ``seeds`` repeat every run.
    """

    optimizers: tuple[str, ...]
    functions: tuple[int, ...]
    dims: tuple[int, ...]
    instances: tuple[int, ...]
    budget_per_dim: int
    seeds: tuple[int, ...] = (1,)
    recentred_dims: tuple[int, ...] = ()
    bo_dims: tuple[int, ...] = (2,)
    bo_instances: tuple[int, ...] = (1,)
    bo_budget_per_dim: int = 20
    bo_functions: tuple[int, ...] | None = None  # None: every function of the run
    compensation_targets: int = 0
    compensation_budget: int = 1000
    log_dir: str | None = None

    def problems(self) -> list[Problem]:
        problems = bbob_problems(self.functions, self.instances, self.dims, self.recentred_dims)
        if self.compensation_targets > 0:
            problems += compensation_problems(self.compensation_targets)
        return problems

    def budget(self, optimizer: str, problem: Problem) -> int | None:
        """Evaluations of ``optimizer`` on ``problem`` (None: not run)."""
        if problem.suite == "cdpm":
            return None if optimizer == "bo" else self.compensation_budget
        if optimizer == "bo":
            if (problem.dim not in self.bo_dims or problem.instance not in self.bo_instances
                    or (self.bo_functions is not None and problem.fid not in self.bo_functions)):
                return None
            return self.bo_budget_per_dim * problem.dim
        return self.budget_per_dim * problem.dim


ALL = ("issa", "ssa", "de", "cmaes", "pso", "random", "lsq", "bo")
ALL_FUNCTIONS = tuple(range(1, 25))
#: The full benchmark: f1-f24, instances 1-3, d = 2, 5, 10, 20, 1000 d evaluations; twins at
#: d = 10; BO at d = 2 (instance 1, 20 d evaluations); 5 compensation targets.
DEFAULT_CONFIG = BenchmarkConfig(ALL, ALL_FUNCTIONS, (2, 5, 10, 20), (1, 2, 3), 1000,
                                 recentred_dims=(10,), compensation_targets=5)
#: A small fixed configuration for CI (seconds): one function per group, d = 2 and 5, 100 d
#: evaluations, twins at d = 5, BO on two functions at d = 2 with 8 d evaluations.
QUICK_CONFIG = BenchmarkConfig(ALL, (1, 6, 10, 15, 20), (2, 5), (1,), 100, recentred_dims=(5,),
                               bo_budget_per_dim=8, bo_functions=(1, 15), compensation_targets=2,
                               compensation_budget=300)


def run_config(config: BenchmarkConfig, extra_problems: Sequence[Problem] = ()) -> dict:
    problems = config.problems() + list(extra_problems)
    records = run_benchmark(config.optimizers, problems, config.budget, config.seeds,
                            log_dir=config.log_dir)
    return {"config": {k: list(v) if isinstance(v, tuple) else v
                       for k, v in config.__dict__.items()},
            "records": records, "summary": summarize(records)}


def tables_text(summary: dict) -> str:
    """Plain-text tables: fraction of (run, target) pairs hit, ERT / d per group, centre bias."""
    lines = ["fraction of (run, target) pairs hit at the final budget"]
    dims = sorted({int(d) for v in summary["hit_fraction"].values() for d in v})
    lines.append("method    " + "".join(f"{'d=' + str(d):>8s}" for d in dims))
    for opt, v in summary["hit_fraction"].items():
        lines.append(f"{opt:10s}" + "".join(f"{v[str(d)]:8.2f}" if str(d) in v else f"{'-':>8s}"
                                             for d in dims))
    lines.append(f"\nERT / d to Delta f = {summary['ert_target']:.0e}, per group")
    for opt, v in summary["ert"].items():
        for d, groups in v.items():
            lines.append(f"{opt:10s} d={d:3s} " + "  ".join(f"{g}: {x:.3g}" for g, x in
                                                            groups.items()))
    lines.append("\ncentre-bias ratio (BBOB instance / re-centred twin)")
    for opt, b in summary["centre_bias"].items():
        lines.append(f"{opt:10s} {b['ratio']:.3g}  " + "  ".join(f"{k}: {x:.3g}" for k, x in
                                                              b["pairs"].items()))
    return "\n".join(lines)


def main(argv=None) -> None:
    import dataclasses

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small fixed configuration (CI)")
    ap.add_argument("--out", help="write config, records and summary as JSON here")
    ap.add_argument("--log-dir", help="write IOHprofiler logs (ioh.logger.Analyzer) here")
    ap.add_argument("--optimizers", help="comma-separated subset of " + ",".join(ALL))
    args = ap.parse_args(argv)
    cfg = QUICK_CONFIG if args.quick else DEFAULT_CONFIG
    if args.optimizers:
        names = tuple(o.strip() for o in args.optimizers.split(",") if o.strip())
        bad = [o for o in names if o not in ALL]
        if bad:
            ap.error(f"--optimizers: unknown {bad}; valid: {', '.join(ALL)}")
        cfg = dataclasses.replace(cfg, optimizers=names)
    if args.log_dir:
        cfg = dataclasses.replace(cfg, log_dir=args.log_dir)
    out = run_config(cfg)
    if args.out:
        from cdpm_env.fileio import atomic_write
        from experiments.report import dumps

        atomic_write(args.out, dumps(out))
    print(tables_text(out["summary"]))


if __name__ == "__main__":
    main()
