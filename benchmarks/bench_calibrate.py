"""Time and peak memory of ``python -m cdpm_env.calibrate`` on a long measurement log.

    python -m benchmarks.bench_calibrate [--rows 200000] [--seed 0] [--dir DIR]

Workload: the li2023 scenario's simulated rig (truth seed ``--seed``), ``--rows`` commands to
points uniform in the central +-300 x +-400 mm of the frame (nominal commands, executed in this
order from home, each measured with the camera noise), written as ``measured.csv`` by
:func:`cdpm_env.cli.rigfiles.write_measured_csv`. The calibration runs in a fresh subprocess
(``python -m cdpm_env.calibrate``), timed by the wall clock and by its CPU time (user + system,
``resource.getrusage(RUSAGE_CHILDREN)``: on a shared machine the wall clock includes the waits
for a core); its peak resident memory is the child's ``ru_maxrss``. Issue #11's goal: 200,000 rows
in <= 20 s and <= 300 MB.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def write_log(path: Path, rows: int, seed: int) -> None:
    from cdpm_env.cli.rigfiles import write_measured_csv
    from cdpm_env.identify.planning import nominal_commands
    from cdpm_env.sim.rig import Rig

    rig = Rig("li2023", truth_seed=seed)
    rng = np.random.default_rng(seed)
    P = np.column_stack([rng.uniform(-300, 300, rows), rng.uniform(-400, 400, rows)])
    cmds = nominal_commands(rig.mechanism, P)
    rig.reset()
    res = rig.execute(cmds)
    write_measured_csv(path, cmds, res.measured_mm)


def run(rows: int = 200_000, seed: int = 0, directory: str | None = None) -> dict:
    d = Path(directory or tempfile.mkdtemp(prefix="bench_calibrate_"))
    d.mkdir(parents=True, exist_ok=True)
    csv = d / f"measured_{rows}_{seed}.csv"
    if not csv.is_file():
        write_log(csv, rows, seed)
    from cdpm_env.sim.scenario import scenario_dir

    cmd = [sys.executable, "-m", "cdpm_env.calibrate", str(scenario_dir() / "li2023.toml"),
           str(csv), "--out", str(d / "identified.toml"), "--no-progress"]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, check=False,
                       env={**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"})
    wall = time.perf_counter() - t0
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    rss_mb = usage.ru_maxrss / 1024
    return {"rows": rows, "seed": seed, "wall_s": wall, "peak_rss_mb": rss_mb,
            "cpu_s": usage.ru_utime + usage.ru_stime,
            "returncode": p.returncode, "stdout": p.stdout.strip(), "stderr": p.stderr.strip()}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_calibrate")
    ap.add_argument("--rows", type=int, default=200_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dir", default=None, help="where the CSV is kept (reused if present)")
    args = ap.parse_args(argv)
    r = run(args.rows, args.seed, args.dir)
    print(f"calibrate on {r['rows']} rows (li2023, truth seed {r['seed']}): "
          f"{r['wall_s']:.2f} s wall, {r['cpu_s']:.2f} s CPU, peak RSS {r['peak_rss_mb']:.0f} MB, "
          f"exit {r['returncode']}")
    print(r["stdout"] or r["stderr"])


if __name__ == "__main__":
    main()
