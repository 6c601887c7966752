"""Seconds per objective evaluation: our batched SSA vs mealpy's ``OriginalSSA``.

Same objective (shifted sphere, d = 10, box [-5, 5]^d), same population (30) and the same number of
evaluations (mealpy's count, measured by counting its calls; ours run with that budget). mealpy is
a reference only, never a dependency of the project: install it aside, e.g.

    .venv/bin/pip install --target /tmp/mealpy_pkgs mealpy

and run ``python -m benchmarks.bench_optimizers [--mealpy-path /tmp/mealpy_pkgs]``; the path is
appended to ``sys.path`` (last, so the project's numpy wins). Without mealpy only our timings print.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

import optimizers

D, POP, EPOCHS = 10, 30, 300
OFFSET = np.linspace(-3.0, 3.0, D)


def sphere_batch(X):
    return np.sum((X - OFFSET) ** 2, axis=1)


def bench_ours(name: str, budget: int, repeats: int = 5) -> tuple[float, int, float]:
    """Best-of-``repeats`` wall time, evaluations, final value."""
    best = np.inf
    for r in range(repeats):
        t0 = time.perf_counter()
        res = optimizers.get(name).minimize(sphere_batch, np.tile([-5.0, 5.0], (D, 1)), budget,
                                            seed=r + 1, pop_size=POP)
        best = min(best, time.perf_counter() - t0)
    return best, res.nfev, res.fun


def bench_mealpy(repeats: int = 3) -> tuple[float, int, float] | None:
    try:
        from mealpy import FloatVar
        from mealpy.swarm_based.SSA import OriginalSSA
    except ImportError:
        return None
    count = [0]

    def f(x):
        count[0] += 1
        return float(np.sum((x - OFFSET) ** 2))

    best, nfev, val = np.inf, 0, np.nan
    for r in range(repeats):
        count[0] = 0
        problem = {"obj_func": f, "bounds": FloatVar(lb=[-5.0] * D, ub=[5.0] * D),
                   "minmax": "min", "log_to": None}
        model = OriginalSSA(epoch=EPOCHS, pop_size=POP)
        t0 = time.perf_counter()
        g = model.solve(problem, seed=r + 1)
        best = min(best, time.perf_counter() - t0)
        nfev, val = count[0], float(g.target.fitness)
    return best, nfev, val


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mealpy-path", default="/tmp/mealpy_pkgs")
    args = ap.parse_args(argv)
    if args.mealpy_path:
        sys.path.append(args.mealpy_path)
    out = {}
    m = bench_mealpy()
    budget = m[1] if m else POP + EPOCHS * (POP + 6)
    for name in ("ssa", "issa"):
        t, n, v = bench_ours(name, budget)
        out[name] = {"s": t, "nfev": n, "s_per_eval": t / n, "fun": v}
    if m:
        out["mealpy_OriginalSSA"] = {"s": m[0], "nfev": m[1], "s_per_eval": m[0] / m[1],
                                     "fun": m[2]}
        out["speedup_ssa"] = out["mealpy_OriginalSSA"]["s_per_eval"] / out["ssa"]["s_per_eval"]
    else:
        print("mealpy not importable: only our timings")
    for k, v in out.items():
        if isinstance(v, dict):
            print(f"{k:20s} {v['s']:.4f} s  {v['nfev']} evals  {v['s_per_eval'] * 1e6:.2f} us/eval"
                  f"  f = {v['fun']:.3g}")
    if "speedup_ssa" in out:
        print(f"speed-up per evaluation (mealpy / ours, SSA): {out['speedup_ssa']:.1f}x")
    return out


if __name__ == "__main__":
    main()
