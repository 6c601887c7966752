"""Check that two ``experiments.compare`` runs give the same numbers (a refactor's regression check).

``python -m benchmarks.same_results REF_SUMMARY REF_RECORDS NEW_DIR`` compares ``summary.json``
and ``records.json`` of ``NEW_DIR`` with the reference files, value for value: every float must
be equal (NaN equals NaN), every key present on both sides. Keys that are timings or code hashes
(``wall_s``, ``*_s`` durations, ``code``, ``code_hash``, ``n_cached``) are ignored. Exit status 0
when equal; otherwise the first differences are printed and the status is 1.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

IGNORED_KEYS = frozenset({"wall_s", "code", "code_hash", "source_hash", "n_cached", "timestamp"})


def _ignored(key: str) -> bool:
    return key in IGNORED_KEYS or key.endswith("_s") and key.startswith(("wall", "time", "train"))


def differences(ref, new, path: str = "$") -> list[str]:
    """Every place where ``new`` differs from ``ref`` (JSON values), as ``path: ref != new``."""
    if isinstance(ref, dict) and isinstance(new, dict):
        out = []
        for key in sorted(set(ref) | set(new)):
            if _ignored(key):
                continue
            if key not in new:
                out.append(f"{path}.{key}: missing in the new run")
            elif key not in ref:
                out.append(f"{path}.{key}: not in the reference")
            else:
                out += differences(ref[key], new[key], f"{path}.{key}")
        return out
    if isinstance(ref, list) and isinstance(new, list):
        if len(ref) != len(new):
            return [f"{path}: length {len(ref)} != {len(new)}"]
        return [d for i, (a, b) in enumerate(zip(ref, new)) for d in differences(a, b, f"{path}[{i}]")]
    if isinstance(ref, float) and isinstance(new, float) and math.isnan(ref) and math.isnan(new):
        return []
    if ref != new or type(ref) is not type(new):
        return [f"{path}: {ref!r} != {new!r}"]
    return []


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ref_summary", type=Path)
    ap.add_argument("ref_records", type=Path)
    ap.add_argument("new_dir", type=Path, help="the --out directory of the new run")
    args = ap.parse_args(argv)
    diffs = []
    for ref_path, name in ((args.ref_summary, "summary.json"), (args.ref_records, "records.json")):
        ref = json.loads(ref_path.read_text())
        new = json.loads((args.new_dir / name).read_text())
        diffs += [f"{name} {d}" for d in differences(ref, new)]
    for d in diffs[:40]:
        print(d)
    if diffs:
        print(f"{len(diffs)} differences", file=sys.stderr)
        return 1
    print("same numbers (timings and code hashes ignored)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
