"""Check that two ``experiments.compare`` runs give the same numbers (a refactor's regression check).

``python -m benchmarks.same_results REF_SUMMARY REF_RECORDS NEW_DIR`` compares ``summary.json``
and ``records.json`` of ``NEW_DIR`` with the reference files, value for value: every float must
be equal (NaN equals NaN), every key present on both sides. Keys that are timings or code hashes
(``wall_s``, ``*_s`` durations, ``code``, ``code_hash``, ``n_cached``) are ignored. Exit status 0
when equal; otherwise the first differences are printed and the status is 1.

``--allow METHOD_REGEX:FIELD`` accepts a difference that a change means to make: in the field
``FIELD`` (and below it) of every method whose name matches ``METHOD_REGEX`` (a record's
``method``, or a key under ``methods`` in the summary). The accepted differences are counted.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path

IGNORED_KEYS = frozenset({"wall_s", "code", "code_hash", "source_hash", "n_cached", "timestamp"})


def _ignored(key: str) -> bool:
    return key in IGNORED_KEYS or key.endswith("_s") and key.startswith(("wall", "time", "train"))


def differences(ref, new, path: str = "$", method: str = "", field: str = "") -> list[tuple]:
    """Every place where ``new`` differs from ``ref`` (JSON values), as ``(method, field, text)``:
    ``method`` is the enclosing method's name (a record's ``method``, or a key whose value
    has an ``atp_mm``: a method's summary), ``field`` the key just below it."""
    if isinstance(ref, dict) and isinstance(new, dict):
        out = []
        if isinstance(ref.get("method"), str):
            method, field = ref["method"], ""
        for key in sorted(set(ref) | set(new)):
            if _ignored(key):
                continue
            sub_method, sub_field = method, field or (key if method else "")
            if isinstance(ref[key], dict) and "atp_mm" in ref[key]:
                sub_method, sub_field = key, ""  # a method's summary
            if key not in new:
                out.append((sub_method, sub_field, f"{path}.{key}: missing in the new run"))
            elif key not in ref:
                out.append((sub_method, sub_field, f"{path}.{key}: not in the reference"))
            else:
                out += differences(ref[key], new[key], f"{path}.{key}", sub_method, sub_field)
        return out
    if isinstance(ref, list) and isinstance(new, list):
        if len(ref) != len(new):
            return [(method, field, f"{path}: length {len(ref)} != {len(new)}")]
        return [d for i, (a, b) in enumerate(zip(ref, new))
                for d in differences(a, b, f"{path}[{i}]", method, field)]
    if isinstance(ref, float) and isinstance(new, float) and math.isnan(ref) and math.isnan(new):
        return []
    if ref != new or type(ref) is not type(new):
        return [(method, field, f"{path}: {ref!r} != {new!r}")]
    return []


def _allowance(text: str) -> tuple[re.Pattern, str]:
    pattern, sep, field = text.rpartition(":")
    if not sep or not field:
        raise argparse.ArgumentTypeError(f"--allow wants METHOD_REGEX:FIELD, got {text!r}")
    return re.compile(pattern), field


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ref_summary", type=Path)
    ap.add_argument("ref_records", type=Path)
    ap.add_argument("new_dir", type=Path, help="the --out directory of the new run")
    ap.add_argument("--allow", type=_allowance, action="append", default=[],
                    metavar="METHOD_REGEX:FIELD", help="accept differences in this field")
    args = ap.parse_args(argv)
    diffs, allowed = [], 0
    for ref_path, name in ((args.ref_summary, "summary.json"), (args.ref_records, "records.json")):
        ref = json.loads(ref_path.read_text())
        new = json.loads((args.new_dir / name).read_text())
        for method, field, text in differences(ref, new):
            if any(p.search(method) and f == field for p, f in args.allow):
                allowed += 1
            else:
                diffs.append(f"{name} {text}")
    for d in diffs[:40]:
        print(d)
    if diffs:
        print(f"{len(diffs)} differences ({allowed} allowed)", file=sys.stderr)
        return 1
    print(f"same numbers (timings and code hashes ignored; {allowed} allowed differences)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
