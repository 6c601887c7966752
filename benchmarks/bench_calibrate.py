"""Time and peak memory of ``python -m cdpm_env.calibrate`` on a long measurement log.

    python -m benchmarks.bench_calibrate [--rows 200000] [--seed 0] [--dir DIR]
        [--reference SRC] [--repeats 1]

Workload: the li2023 scenario's simulated rig (truth seed ``--seed``), ``--rows`` commands to
points uniform in the central +-300 x +-400 mm of the frame (nominal commands, executed in this
order from home, each measured with the camera noise), written as ``measured.csv`` by
:func:`cdpm_env.cli.rigfiles.write_measured_csv`. Each calibration runs in a fresh subprocess
(``python -m cdpm_env.calibrate``, BLAS at one thread); its CPU time (user + system) and peak
resident memory are the child's own (``os.wait4``), next to the wall clock: on a shared machine
the wall clock includes the waits for a core, so the CPU time is the number to compare.

Two runs of this tree: the default pipeline (model selection and held-out check on the log's
first rows, refinement on every row) and ``--no-model-selection`` (the model class of the
previous versions). With ``--reference SRC`` (another checkout, e.g. the previous version) its
``calibrate`` runs too, in the same session and alternating with this tree's, so that the ratio
of CPU times holds on a loaded machine; the identified parameters of the runs with the same
model class are compared (largest difference of exit points / zero lengths in mm, of EA in N,
of the friction half widths in mm, and of the rms residual). Issue #11's goal: 200,000 rows in
<= 20 s and <= 300 MB.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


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


def run_cli(src: Path, csv: Path, out: Path, extra=()) -> dict:
    """One ``calibrate`` in a subprocess with ``PYTHONPATH=src``: wall, CPU, peak RSS."""
    rig_toml = src / "cdpm_env" / "scenarios" / "li2023.toml"
    cmd = [sys.executable, "-m", "cdpm_env.calibrate", str(rig_toml), str(csv), "--out",
           str(out), "--no-progress", *extra]
    env = {**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": "1",
           "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as fo, tempfile.TemporaryFile("w+") as fe:
        p = subprocess.Popen(cmd, stdout=fo, stderr=fe, text=True, env=env, cwd=src)
        _, status, usage = os.wait4(p.pid, 0)  # the child's own resource use
        p.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        fo.seek(0)
        fe.seek(0)
        stdout, stderr = fo.read(), fe.read()
    return {"src": str(src), "extra": list(extra), "wall_s": wall,
            "cpu_s": usage.ru_utime + usage.ru_stime, "peak_rss_mb": usage.ru_maxrss / 1024,
            "returncode": p.returncode, "stdout": stdout.strip(), "stderr": stderr.strip(),
            "out": str(out)}


def identified(path) -> dict:
    return tomllib.loads(Path(path).read_text())["identified"]


def compare(a: dict, b: dict) -> dict:
    """Largest differences between two identified tables."""
    d = {k: float(np.max(np.abs(np.asarray(a[k]) - np.asarray(b[k]))))
         for k in ("anchors_mm", "zero_length_mm", "EA_N", "friction_half_width_mm")}
    d["rms_residual_mm"] = abs(float(a["rms_residual_mm"]) - float(b["rms_residual_mm"]))
    return d


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_calibrate")
    ap.add_argument("--rows", type=int, default=200_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dir", default=None, help="where the CSV is kept (reused if present)")
    ap.add_argument("--reference", action="append", default=[],
                    help="another source tree whose calibrate runs alternately (ratios); the "
                         "first one given is the reference of the ratios; repeatable")
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args(argv)
    d = Path(args.dir or tempfile.mkdtemp(prefix="bench_calibrate_"))
    d.mkdir(parents=True, exist_ok=True)
    csv = d / f"measured_{args.rows}_{args.seed}.csv"
    if not csv.is_file():
        write_log(csv, args.rows, args.seed)
    print(f"calibrate on {args.rows} rows (li2023, truth seed {args.seed}); load average "
          f"{os.getloadavg()[0]:.2f}")
    runs = {}
    configs = [("this tree, default (selection + held-out check)", ROOT, ()),
               ("this tree, --no-model-selection", ROOT, ("--no-model-selection",))]
    for j, ref in enumerate(args.reference):
        configs.insert(j, ("reference" if j == 0 else f"tree {ref}", Path(ref).resolve(), ()))
    for rep in range(args.repeats):
        for j, (name, src, extra) in enumerate(configs):
            r = run_cli(src, csv, d / f"identified_{j}_{rep}.toml", extra)
            runs.setdefault(name, []).append(r)
            print(f"  {name}: {r['cpu_s']:.2f} s CPU, {r['wall_s']:.2f} s wall, peak RSS "
                  f"{r['peak_rss_mb']:.0f} MB, exit {r['returncode']}; load "
                  f"{os.getloadavg()[0]:.2f}", flush=True)
            if r["returncode"] != 0:
                print(r["stderr"])
    for name, rs in runs.items():
        cpu = [r["cpu_s"] for r in rs]
        print(f"{name}: CPU median {np.median(cpu):.2f} s (runs {', '.join(f'{c:.2f}' for c in cpu)}"
              f"), peak RSS {max(r['peak_rss_mb'] for r in rs):.0f} MB")
        print("   " + rs[-1]["stdout"].replace("\n", "\n   "))
    if args.reference:
        ref = runs["reference"]
        for name in list(runs)[1:]:
            ratio = [r["cpu_s"] / q["cpu_s"] for r, q in zip(runs[name], ref, strict=True)]
            print(f"CPU ratio {name} / reference: {np.median(ratio):.3f} "
                  f"({', '.join(f'{x:.3f}' for x in ratio)})")
        same = runs["this tree, --no-model-selection"][-1]
        if same["returncode"] == 0 and ref[-1]["returncode"] == 0:
            diff = compare(identified(same["out"]), identified(ref[-1]["out"]))
            print("largest |difference| --no-model-selection vs reference: " + ", ".join(
                f"{k} {v:.3g}" for k, v in diff.items()))


if __name__ == "__main__":
    main()
