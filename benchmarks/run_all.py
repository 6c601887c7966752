"""Every benchmark of the project, one after the other: ``python -m benchmarks.run_all``.

Performance is measured here, never in timed unit tests (the machines are shared and noisy);
the numbers are written into the docs: docs/foundation.md (kinematics), docs/physics.md
(quasi-static equilibria), docs/dynamics.md (pymunk; both also for the heavy cables of bench_sag), docs/optimizers.md (SSA vs mealpy),
docs/beyond_paper.md (a 200,000-row calibration), and
the README (the full ``experiments.compare`` run, timed separately with ``time make compare``).
"""

from __future__ import annotations

import importlib

BENCHMARKS = ("bench_kinematics", "bench_statics", "bench_dynamics", "bench_sag",
              "bench_optimizers", "bench_calibrate", "bench_envs")


def main() -> None:
    for name in BENCHMARKS:
        print(f"== benchmarks.{name}")
        importlib.import_module(f"benchmarks.{name}").main([])


if __name__ == "__main__":
    main()
