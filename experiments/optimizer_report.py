"""The optimiser section of the report: BBOB tables and ECDFs, and the direct-tuning results.

:func:`optimizer_section` returns the Markdown (and writes its PNGs); ``experiments.report`` calls
it. Two parts:

- BBOB (:mod:`experiments.optimizer_benchmark`): the fraction of (run, target) pairs hit at the
  final budget per dimension, ERT / d per function group, the centre-bias ratio (instance vs
  re-centred twin), and the runtime ECDFs against evaluations / d, one panel per dimension;
- direct tuning (``direct-*`` methods, :mod:`cdpm_env.compensation.direct`): AT_p per method
  (median [quartiles] over seeds), the anytime AT_p against measurements per target (the largest
  true error, over the targets, of each target's incumbent after j measurements: the best
  measured point so far), the ECDF of (target, precision) pairs for the precisions 2, 1, 0.5,
  0.3 mm against measurements, paired Wilcoxon tests between the direct methods (by seed,
  :func:`experiments.stats.paired_wilcoxon`) and ISSA against SSA; ``best`` and ``ilc``, where
  they ran, are reference lines.

With several budgets (``experiments.compare --direct-budget 10,20,50``: the direct records are
labelled ``<method>@<budget>``, :func:`budget_label`), a table and a plot of AT_p against the
budget (median over seeds per method and budget; the references with their own measurements)
come first, then the above per budget.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from experiments import stats

#: Precisions (mm) of the direct-tuning ECDF.
DIRECT_PRECISIONS_MM = (2.0, 1.0, 0.5, 0.3)
#: Reference methods drawn as lines on the direct-tuning plot, where present.
REFERENCES = ("best", "ilc")


def _fmt(v, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "inf" if isinstance(v, float) and np.isinf(v) else "-"
    return f"{v:.{digits}g}"


def _table(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _figure(figsize):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path) -> Path:
    import io

    from cdpm_env.fileio import atomic_write

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return atomic_write(path, buf.getvalue())


# ------------------------------------------------------------------------------------ BBOB


def bbob_md(summary: Mapping) -> str:
    """Tables of the BBOB summary (:func:`experiments.optimizer_benchmark.summarize`)."""
    hf = summary.get("hit_fraction", {})
    dims = sorted({int(d) for v in hf.values() for d in v})
    parts = [("Fraction of (run, target) pairs hit at the final budget (COCO's 51 targets "
             "10^2 ... 10^-8; f1-f24 x instances; BO at its own, smaller, budget):\n"),
             _table(["method", *(f"d={d}" for d in dims)],
                    [[f"`{o}`", *(_fmt(v.get(str(d)), 2) for d in dims)]
                     for o, v in hf.items() if v])]
    er = summary.get("ert", {})
    groups = [g for g in ("separable", "moderate", "ill-conditioned", "multimodal",
                          "weakly structured")]
    def ert_cell(v, g):  # absent: not run; None (inf through JSON): never hit
        if g not in v:
            return "-"
        return "inf" if v[g] is None else _fmt(v[g])

    rows = [[f"`{o}`", d, *(ert_cell(v[d], g) for g in groups)]
            for o, v in er.items() for d in v]
    if rows:
        parts.append(f"\nERT / d (evaluations per dimension) to Delta f = "
                     f"{summary.get('ert_target', 0.1):.0e}, pooled over the functions of each "
                     f"group (inf: no run hit it; -: not run):\n")
        parts.append(_table(["method", "d", *groups], rows))
    cb = summary.get("centre_bias", {})
    rows = [[f"`{o}`", _fmt(b.get("ratio")), ", ".join(f"{k}: {_fmt(x)}" for k, x in
                                                       b.get("pairs", {}).items())]
            for o, b in cb.items() if b.get("pairs")]
    if rows:
        parts.append("\nCentre-bias ratio (Kudela 2022): median final error on the BBOB "
                     "instances / on their re-centred twins (optimum moved to the origin, same "
                     "f_opt), all dimensions with twins pooled and per dimension (cdpm: the "
                     "compensation problems, shifted / as they are); > 10 flags a pull towards "
                     "the origin:\n")
        parts.append(_table(["method", "ratio", "per dimension"], rows))
    return "\n".join(parts)


def plot_bbob_ecdf(summary: Mapping, path) -> Path | None:
    ec = summary.get("ecdf", {})
    dims = sorted({int(d) for v in ec.values() for d in v})
    if not dims:
        return None
    b = np.asarray(summary["ecdf_budgets"])
    fig = _figure((3.2 * len(dims), 3.2))
    axes = fig.subplots(1, len(dims), sharey=True, squeeze=False)[0]
    for ax, d in zip(axes, dims):
        for opt, v in ec.items():
            if str(d) in v:
                ax.step(b, v[str(d)], where="post", label=opt)
        ax.set_xscale("log")
        ax.set_title(f"BBOB f1-f24, d = {d}")
        ax.set_xlabel("evaluations / d")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("fraction of (run, target) pairs")
    axes[-1].legend(fontsize=7)
    return _save(fig, path)


# ---------------------------------------------------------------------------- direct tuning


def _direct_records(records):
    return [r for r in records if str(r.get("method", "")).startswith("direct-")
            and "direct_trace" in r]


def budget_label(method: str, budget: int) -> str:
    """The record label of a direct method run with ``budget`` measurements per target, when a
    run has several budgets: ``direct-pso@10``."""
    return f"{method}@{int(budget)}"


def base_method(label: str) -> str:
    """``direct-pso@10`` -> ``direct-pso`` (any other label as it is)."""
    return str(label).split("@", 1)[0]


def direct_budgets(records) -> list[int]:
    """The budgets (measurements per target) of the direct records, ascending."""
    return sorted({int(r["budget"]) for r in _direct_records(records) if "budget" in r})


def at_budget(records, budget: int) -> list:
    """The records of one budget: the direct ones run with ``budget`` (their labels back to the
    method names) and every other record (the references) as it is."""
    out = []
    for r in records:
        if str(r.get("method", "")).startswith("direct-"):
            if int(r.get("budget", -1)) == int(budget):
                out.append({**r, "method": base_method(r["method"])})
        else:
            out.append(r)
    return out


def _references(records):
    """``{reference: (AT_p values on the line, median measurements)}`` of the references run."""
    out = {}
    for ref in REFERENCES:
        rs = [r for r in records if r.get("method") == ref and r.get("trajectory") == "line"]
        if rs:
            out[ref] = ([r["atp_mm"] for r in rs], float(np.median([r["measurements"]
                                                                      for r in rs])))
    return out


def budget_table(records) -> dict:
    """``{method: {budget: quartiles of AT_p over seeds}}`` of the direct methods (line)."""
    out: dict = {}
    for r in _direct_records(records):
        if r.get("trajectory") != "line":
            continue
        out.setdefault(base_method(r["method"]), {}).setdefault(int(r["budget"]), []).append(
            r["atp_mm"])
    return {m: {b: stats.quartiles(v) for b, v in sorted(d.items())} for m, d in out.items()}


def budget_md(records) -> str:
    """The AT_p-against-budget table (rows: methods by their median at the largest budget)."""
    tab = budget_table(records)
    budgets = direct_budgets(records)
    if not tab or len(budgets) < 2:
        return ""
    n_targets = {int(r["budget"]): len(r["direct_trace"]["true_mm"])
                 for r in _direct_records(records)}

    def key(m):
        q = tab[m].get(budgets[-1])
        return q["median"] if q is not None and np.isfinite(q["median"]) else np.inf

    rows = []
    for m in sorted(tab, key=key):
        cells = []
        for b in budgets:
            q = tab[m].get(b)
            cells.append("-" if q is None or q["n"] == 0 else
                         f"{_fmt(q['median'])} [{_fmt(q['q25'])}, {_fmt(q['q75'])}] ({q['n']})")
        rows.append([f"`{m}`", *cells])
    text = ("AT_p (mm) against the budget, median [quartiles] (seeds) per method, the budget in "
            "rig measurements per target (in all: times the targets, "
            + ", ".join(f"{b} x {n_targets[b]} = {b * n_targets[b]}" for b in budgets) + "):\n\n")
    text += _table(["method", *(f"{b} / target" for b in budgets)], rows)
    refs = _references(records)
    if refs:
        text += ("\nReferences (their own measurements, on the same seeds where run): "
                 + "; ".join(f"`{ref}` {_fmt(stats.quartiles(v)['median'])} mm with "
                             f"{_fmt(n, 4)} measurements ({len(v)} seeds)"
                             for ref, (v, n) in refs.items()) + ".\n")
    return text


def plot_direct_budgets(records, path) -> Path | None:
    tab = budget_table(records)
    if not tab or len(direct_budgets(records)) < 2:
        return None
    fig = _figure((5.5, 4.0))
    ax = fig.subplots()
    for m, d in tab.items():
        b = sorted(d)
        ax.plot(b, [d[x]["median"] for x in b], marker="o", label=m)
    for ref, (v, n) in _references(records).items():
        ax.axhline(float(np.median(v)), ls="--", color="k" if ref == "best" else "grey",
                   label=f"{ref} ({_fmt(n, 4)} measurements)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    budgets = direct_budgets(records)
    ax.set_xticks(budgets, [str(b) for b in budgets])
    from matplotlib.ticker import NullLocator

    ax.xaxis.set_minor_locator(NullLocator())
    ax.set_xlabel("rig measurements per target (budget)")
    ax.set_ylabel("AT_p (mm), median over seeds")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    return _save(fig, path)


def incumbent_true_errors(trace: Mapping) -> np.ndarray:
    """``(n_targets, budget)``: true error of each target's best measured point after j
    measurements (NaN-padded rows carry their last value)."""
    meas = np.asarray(trace["measured_mm"], dtype=np.float64)
    true = np.asarray(trace["true_mm"], dtype=np.float64)
    meas = np.where(np.isnan(meas), np.inf, meas)
    out = np.empty_like(true)
    for j in range(true.shape[1]):  # budget columns (tens), targets batched
        k = np.argmin(meas[:, : j + 1], axis=1)
        out[:, j] = true[np.arange(true.shape[0]), k]
    return out


def direct_curves(records) -> dict:
    """``{method: {"atp": (budget,) median over seeds of the anytime AT_p, "ecdf": {precision:
    (budget,)}}}`` from the records' traces."""
    out = {}
    for m in stats.ordered_unique(r["method"] for r in _direct_records(records)):
        incs = [incumbent_true_errors(r["direct_trace"]) for r in _direct_records(records)
                if r["method"] == m]
        n = min(i.shape[1] for i in incs)
        stack = np.stack([i[:, :n] for i in incs])  # (seeds, targets, budget)
        out[m] = {"atp": np.median(stack.max(axis=1), axis=0).tolist(),
                  "ecdf": {str(p): np.mean(stack <= p, axis=(0, 1)).tolist()
                           for p in DIRECT_PRECISIONS_MM}}
    return out


def plot_direct(records, curves: Mapping, path) -> Path | None:
    if not curves:
        return None
    fig = _figure((10.0, 4.0))
    ax1, ax2 = fig.subplots(1, 2)
    for m, c in curves.items():
        j = np.arange(1, len(c["atp"]) + 1)
        ax1.plot(j, c["atp"], label=m)
        ax2.plot(j, np.mean([c["ecdf"][str(p)] for p in DIRECT_PRECISIONS_MM], axis=0),
                 label=m)
    for ref in REFERENCES:
        v = [r["atp_mm"] for r in records if r.get("method") == ref
             and r.get("trajectory") == "line"]
        if v:
            ax1.axhline(float(np.median(v)), ls="--", color="k" if ref == "best" else "grey",
                        label=f"{ref} (AT_p, median)")
    ax1.set_yscale("log")
    ax1.set_xlabel("rig measurements per target")
    ax1.set_ylabel("anytime AT_p (mm)")
    ax1.set_title("max over targets of the incumbent's true error", fontsize=9)
    ax1.legend(fontsize=7)
    ax1.grid(alpha=0.3)
    ax2.set_xlabel("rig measurements per target")
    ax2.set_ylabel("fraction of (target, precision) pairs")
    ax2.set_title("ECDF, precisions 2, 1, 0.5, 0.3 mm", fontsize=9)
    ax2.grid(alpha=0.3)
    return _save(fig, path)


def _per_target_errors(records, method) -> dict:
    """``{(seed, target index): barycentre error (mm)}`` of one method."""
    out = {}
    for r in records:
        if r.get("method") == method and "errors_xy_mm" in r:
            e = np.linalg.norm(np.asarray(r["errors_xy_mm"], dtype=np.float64), axis=1)
            out.update({(r.get("seed"), k): float(v) for k, v in enumerate(e)})
    return out


def _black_box(method: str) -> bool:
    """A ``direct-<optimizer>`` of the optimiser registry (not ``direct-secant``)."""
    import optimizers

    return base_method(method).removeprefix("direct-") in optimizers.available()


def _wilcoxon_rows(pairs, data) -> list[list]:
    """One table row per distinct pair (a, b): the paired Wilcoxon test of ``data[a]`` against
    ``data[b]`` (n, median a - b, p or why there is none)."""
    rows = []
    for a, b in dict.fromkeys(pairs):
        w = stats.paired_wilcoxon(data[a], data[b])
        rows.append([f"`{a}`", f"`{b}`", w["n"], _fmt(w["median_diff"]),
                     _fmt(w["pvalue"]) if w["status"] == "ok" else w["reason"]])
    return rows


def direct_md(records: Sequence[Mapping], curves: Mapping) -> str:
    recs = [r for r in records if r.get("trajectory") == "line"]
    methods = stats.ordered_unique(r["method"] for r in _direct_records(recs))
    if not methods:
        return ""
    rows = []
    for m in [*methods, *(x for x in REFERENCES if any(r.get("method") == x for r in recs))]:
        v = [r["atp_mm"] for r in recs if r.get("method") == m]
        q = stats.quartiles(v)
        meas = [r["measurements"] for r in recs if r.get("method") == m]
        c = curves.get(m, {}).get("ecdf", {})
        rows.append([f"`{m}`", f"{_fmt(q['median'])} [{_fmt(q['q25'])}, {_fmt(q['q75'])}]",
                     _fmt(float(np.median(meas)), 4), len(v),
                     *(_fmt(c[str(p)][-1], 2) if str(p) in c else "-"
                       for p in DIRECT_PRECISIONS_MM)])
    text = ("AT_p on P2P3 (the evaluation protocol of every method: barycentre of the repeated "
            "runs) per method, median [quartiles] over seeds; measurements: rig measurements "
            "that built the compensation; the last columns: fraction of (seed, target) pairs "
            "whose incumbent (best measured point) has a true error within the precision after "
            "the last measurement.\n\n")
    text += _table(["method", "AT_p mm", "measurements", "seeds",
                    *(f"<= {p} mm" for p in DIRECT_PRECISIONS_MM)], rows)
    atp = {m: stats.by_seed(recs, m) for m in methods}
    med = {m: stats.median(atp[m].values()) for m in methods}
    order = sorted(methods, key=lambda m: med[m])
    if len(order) >= 2:
        text += (f"\nSpread of the medians: {_fmt(med[order[0]])} mm (`{order[0]}`) to "
                 f"{_fmt(med[order[-1]])} mm (`{order[-1]}`).\n")
    pairs = [(order[0], m) for m in order[1:]]
    # the black-box optimisers among themselves too (direct-secant uses the error vector)
    black = [m for m in order if _black_box(m)]
    if black and black[0] != order[0]:
        pairs += [(black[0], m) for m in black[1:]]
    if "direct-issa" in methods and "direct-ssa" in methods:
        pairs.append(("direct-issa", "direct-ssa"))
    wrows = _wilcoxon_rows(pairs, atp)
    if wrows:
        text += ("\nPaired Wilcoxon signed-rank tests of AT_p (by seed; median a - b in mm):\n\n"
                 + _table(["a", "b", "n", "median a - b", "p"], wrows))
    # per target: the barycentre error of every (seed, target) pair, paired across methods
    per = {m: _per_target_errors(recs, m) for m in methods}
    common = set.intersection(*(set(v) for v in per.values()))
    if len(methods) >= 3 and common:
        from scipy.stats import friedmanchisquare

        keys = sorted(common)
        fr = friedmanchisquare(*([per[m][k] for k in keys] for m in methods))
        text += (f"\nPer (seed, target) pair (barycentre error of each target, {len(keys)} pairs): "
                 f"Friedman test across the {len(methods)} direct methods, p = "
                 f"{_fmt(float(fr.pvalue))}")
        bb = [m for m in methods if _black_box(m)]
        if 3 <= len(bb) < len(methods):
            fr = friedmanchisquare(*([per[m][k] for k in keys] for m in bb))
            text += (f"; across the {len(bb)} black-box optimisers only, p = "
                     f"{_fmt(float(fr.pvalue))}")
        text += ".\n"
    prow = _wilcoxon_rows(pairs, per)
    if prow:
        text += ("\nPaired Wilcoxon signed-rank tests of the per-target error, paired by (seed, "
                 "target):\n\n" + _table(["a", "b", "pairs", "median a - b mm", "p"], prow))
    if "direct-issa" in methods and "direct-ssa" in methods:
        w = stats.paired_wilcoxon(per["direct-issa"], per["direct-ssa"])
        if w["status"] != "ok":
            verdict = "cannot be decided (" + w["reason"] + ")"
        elif w["pvalue"] >= 0.05:
            verdict = (f"no significant difference (median difference "
                       f"{_fmt(w['median_diff'])} mm, p = {_fmt(w['pvalue'])})")
        else:
            verdict = (("ISSA is better" if w["median_diff"] < 0 else "ISSA is worse")
                       + f" (median difference {_fmt(w['median_diff'])} mm, p = "
                         f"{_fmt(w['pvalue'])}, significant at 5 %)")
        text += (f"\nISSA against SSA on the rig (the paper's Fig. 4 claim), per (seed, target) "
                 f"pair: {verdict}.\n")
    return text


def optimizer_section(records: Sequence[Mapping], bench: Mapping | None, out_dir=None,
                      plots: bool = True) -> tuple[str, list[Path]]:
    """The section's Markdown and the PNGs it wrote."""
    parts, files = [], []
    out = Path(out_dir) if out_dir is not None else None
    if bench is not None:
        summary = bench.get("summary", bench)
        if "hit_fraction" in summary:
            parts.append("### BBOB (COCO conventions, through ioh)\n\n" + bbob_md(summary))
            if plots and out is not None:
                f = plot_bbob_ecdf(summary, out / "bbob_ecdf.png")
                if f is not None:
                    files.append(f)
                    parts.append(f"![bbob_ecdf]({f.name})\n")
    budgets = direct_budgets(records)
    if len(budgets) <= 1:
        sets = [(None, records)]
    else:
        sets = [(b, at_budget(records, b)) for b in budgets]
        md = budget_md(records)
        if md:
            parts.append("### Tuning directly on the rig (budget: measurements)\n\n" + md)
            if plots and out is not None:
                f = plot_direct_budgets(records, out / "direct_budgets.png")
                if f is not None:
                    files.append(f)
                    parts.append(f"![direct_budgets]({f.name})\n")
    for b, recs in sets:
        curves = direct_curves(recs)
        md = direct_md(recs, curves)
        if not md:
            continue
        head = ("### Tuning directly on the rig (budget: measurements)" if b is None else
                f"#### {b} measurements per target")
        parts.append(head + "\n\n" + md)
        if plots and out is not None:
            name = "direct_tuning.png" if b is None else f"direct_tuning_{b}.png"
            f = plot_direct(recs, curves, out / name)
            if f is not None:
                files.append(f)
                parts.append(f"![direct_tuning]({f.name})\n")
    if not parts:
        return "", files
    return "## Optimisers\n\n" + "\n".join(parts), files
