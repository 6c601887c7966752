"""Issue #13's evaluation: cells of experiments.cells (same protocol as experiments.compare,
the compensators' measurements counted, the scoring runs not) for methods x scenarios x seeds,
one JSON line per cell appended to ``--out`` (partial runs survive), then a summary table.

``python -m experiments.mismatch_eval --methods best,best+gp --scenarios li2023 --seeds 0-9 --out f.jsonl``
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np

from experiments.cells import CellSpec, run_cell

KEEP = ("method", "scenario", "seed", "atp_mm", "atp_true_mm", "measurements", "wall_s")


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def summary(rows: list[dict]) -> str:
    out = ["| scenario | method | seeds | AT_p median | q90 | max | measurements (median) |",
           "|---|---|---|---|---|---|---|"]
    keys = sorted({(r["scenario"], r["method"]) for r in rows})
    for sc, m in keys:
        a = np.array([r["atp_mm"] for r in rows if (r["scenario"], r["method"]) == (sc, m)])
        n = [r["measurements"] for r in rows if (r["scenario"], r["method"]) == (sc, m)]
        out.append(f"| {sc} | {m} | {a.size} | {np.median(a):.3f} | {np.quantile(a, 0.9):.3f} | "
                   f"{a.max():.3f} | {int(np.median(n))} |")
    out += ["", worse_than(rows)]
    return "\n".join(out)


def worse_than(rows: list[dict], reference: str = "issa+idw10") -> str:
    """Per scenario and method: the seeds on which the method's AT_p is above ``reference``'s."""
    ref = {(r["scenario"], r["seed"]): r["atp_mm"] for r in rows if r["method"] == reference}
    lines = []
    for sc, m in sorted({(r["scenario"], r["method"]) for r in rows if r["method"] != reference}):
        mine = [r for r in rows if (r["scenario"], r["method"]) == (sc, m)
                and (sc, r["seed"]) in ref]
        if not mine:
            continue
        bad = [r["seed"] for r in mine if r["atp_mm"] > ref[(sc, r["seed"])]]
        lines.append(f"{sc} {m}: worse than {reference} on {len(bad)} of {len(mine)} seeds"
                     + (f" ({', '.join(map(str, bad))})" if bad else ""))
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.mismatch_eval")
    p.add_argument("--methods", required=True)
    p.add_argument("--scenarios", required=True)
    p.add_argument("--seeds", required=True, help="a-b or a,b,c")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    out = Path(args.out)
    warnings.simplefilter("ignore")
    for seed in _seeds(args.seeds):
        for sc in args.scenarios.split(","):
            for m in args.methods.split(","):
                rec = run_cell(CellSpec(method=m, scenario=sc, seed=seed))
                row = {k: rec[k] for k in KEEP}
                rep = rec.get("reports", {})
                best, gp = rep.get("best", {}), rep.get("gp", {})
                row["best_fit"] = best.get("fit")
                row["check_passed"] = best.get("check", {}).get("passed")
                row["outlier_rows"] = best.get("outlier_rows")
                row["actions"] = [a["action"] for a in best.get("actions", [])]
                row["gp_rejected"] = gp.get("rejected")
                with open(out, "a") as fh:
                    fh.write(json.dumps(row) + "\n")
                print(json.dumps(row), flush=True)
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    print(summary(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
