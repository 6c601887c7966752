"""Throughput of the batched kinematics: ``python -m benchmarks.bench_kinematics``.

Times inverse kinematics + velocity Jacobian for 10^6 points and least-squares forward kinematics
for 10^5 points of the li2023 rig (uniform in the 520 mm test square; FK once from consistent
lengths, once from lengths with 3 mm of disagreement between the redundant cables), best of
``--repeats`` runs with ``time.perf_counter``, and prints points per second.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from cdpm_env.model.kinematics import inverse_kinematics, jacobian, solve_forward_kinematics
from cdpm_env.model.mechanism import li2023


def best_of(fn, repeats: int) -> float:
    """Smallest wall time of ``repeats`` calls of ``fn``, seconds."""
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run(n_ik: int = 10**6, n_fk: int = 10**5, repeats: int = 3, seed: int = 0) -> dict:
    """Measure and return ``{name: (points, seconds)}``."""
    anchors = li2023().anchors_mm
    rng = np.random.default_rng(seed)
    P_ik = rng.uniform(-260.0, 260.0, (n_ik, 2))
    P_fk = rng.uniform(-260.0, 260.0, (n_fk, 2))
    L_fk = inverse_kinematics(anchors, P_fk)
    L_noisy = L_fk + rng.normal(0.0, 3.0, L_fk.shape)

    def ik_and_jacobian():
        inverse_kinematics(anchors, P_ik)
        jacobian(anchors, P_ik)

    def fk(lengths):
        res = solve_forward_kinematics(anchors, lengths)
        assert res.converged.all()

    return {
        "IK + Jacobian": (n_ik, best_of(ik_and_jacobian, repeats)),
        "FK (consistent lengths)": (n_fk, best_of(lambda: fk(L_fk), repeats)),
        "FK (inconsistent lengths)": (n_fk, best_of(lambda: fk(L_noisy), repeats)),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-ik", type=int, default=10**6)
    ap.add_argument("--n-fk", type=int, default=10**5)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    results = run(args.n_ik, args.n_fk, args.repeats)
    for name, (n, sec) in results.items():
        print(f"{name:28s} {n:>9d} points  {sec:8.4f} s  {n / sec:12.3e} points/s")


if __name__ == "__main__":
    main()
