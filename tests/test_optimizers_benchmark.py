"""experiments.optimizer_benchmark: COCO measures by hand, BBOB problems from ioh, twins, logs."""

import json

import numpy as np
import pytest

from experiments import optimizer_benchmark as bm


def test_targets_are_cocos_51():
    assert bm.TARGETS.size == 51
    assert bm.TARGETS[0] == pytest.approx(100.0) and bm.TARGETS[-1] == pytest.approx(1e-8)
    np.testing.assert_allclose(np.diff(np.log10(bm.TARGETS)), -0.2)


def test_hit_evaluations_by_hand_and_f_opt():
    history = np.array([5.0, 3.0, 0.5, 0.5, 1e-3])  # best-so-far after evaluations 1..5
    targets = [10.0, 1.0, 1e-2, 1e-9]
    np.testing.assert_array_equal(bm.hit_evaluations(history, 0.0, targets), [1, 3, 5, np.inf])
    # the same run on a function whose optimum value is -462.09: errors are f - f_opt
    np.testing.assert_array_equal(bm.hit_evaluations(history - 462.09, -462.09, targets),
                                  [1, 3, 5, np.inf])
    # an exactly reached target counts (<=)
    assert bm.hit_evaluations(np.array([2.0, 1.0]), 0.0, [1.0])[0] == 2


def test_ecdf_and_ert_by_hand():
    hits = np.array([[1.0, 3.0, np.inf], [2.0, np.inf, np.inf]])
    np.testing.assert_allclose(bm.ecdf(hits, [1, 2, 3, 100]), [1 / 6, 2 / 6, 3 / 6, 3 / 6])
    # ERT: (10 + 30 + 100) evaluations spent over 2 successes
    assert bm.ert([10.0, np.inf, 30.0], [100, 100, 100]) == pytest.approx(70.0)
    assert bm.ert([np.inf, np.inf], [5, 5]) == np.inf


def test_bbob_problem_and_its_recentred_twin():
    rng = np.random.default_rng(3)
    for fid, d in ((1, 2), (15, 5), (21, 3)):
        p = bm.bbob_problem(fid, 2, d)
        t = bm.bbob_problem(fid, 2, d, recentred=True)
        assert p.shifted and not t.shifted and p.group == t.group
        assert t.f_opt == p.f_opt
        assert p.fun(p.x_opt[None])[0] == pytest.approx(p.f_opt, abs=1e-9)
        # the twin's optimum is at the origin, with the same value
        assert t.fun(np.zeros((1, d)))[0] == pytest.approx(p.f_opt, abs=1e-9)
        X = rng.uniform(-4, 4, (6, d))
        np.testing.assert_allclose(t.fun(X - p.x_opt), p.fun(X), rtol=1e-12)
        assert np.linalg.norm(p.x_opt) > 0.1
        assert p.suite == bm.bbob_group(fid)


def test_run_records_hits_consistent_with_history_and_summary():
    probs = bm.bbob_problems((1, 15), (1,), (2,), recentred_dims=(2,))
    recs = bm.run_benchmark(("de", "ssa"), probs, 200, seeds=(1, 2))
    assert len(recs) == 2 * 4 * 2
    for r in recs:
        assert r["nfev"] <= 200
        h = np.array([np.inf if x is None else x for x in r["hits"]])
        # a target is hit iff the final error is within it
        np.testing.assert_array_equal(np.isfinite(h), r["error"] <= bm.TARGETS)
    s = bm.summarize(recs)
    for opt in ("de", "ssa"):
        rr = [r for r in recs if r["optimizer"] == opt and r["shifted"]]
        frac = np.mean([[x is not None for x in r["hits"]] for r in rr])
        assert s["hit_fraction"][opt]["2"] == pytest.approx(frac)
        assert s["ecdf"][opt]["2"][-1] <= frac + 1e-12  # 1000 d > 200 evaluations: equal
        assert s["ecdf"][opt]["2"][-1] == pytest.approx(frac)
        cen = [r["error"] for r in recs if r["optimizer"] == opt and not r["shifted"]]
        sh = [r["error"] for r in rr]
        expect = max(np.median(sh), 1e-12) / max(np.median(cen), 1e-12)
        assert s["centre_bias"][opt]["ratio"] == pytest.approx(expect)
        # ERT of the separable group (f1) at the ERT target, by hand from the records
        t_idx = int(np.argmin(np.abs(bm.TARGETS - bm.ERT_TARGET)))
        f1 = [r for r in rr if r["fid"] == 1]
        hits = [np.inf if r["hits"][t_idx] is None else r["hits"][t_idx] for r in f1]
        assert s["ert"][opt]["2"]["separable"] == pytest.approx(
            bm.ert(hits, [r["nfev"] for r in f1]) / 2)


def test_ioh_logs_in_iohprofiler_format(tmp_path):
    probs = bm.bbob_problems((1,), (1,), (2,))
    # two optimisers and two seeds on the same problem objects: four separate runs
    recs = bm.run_benchmark(("random", "de"), probs, 50, seeds=(1, 2), log_dir=tmp_path)
    for name in ("random", "de"):
        dats = list((tmp_path / name).rglob("IOHprofiler_f1_DIM2.dat"))
        assert len(dats) == 1
        text = dats[0].read_text()
        runs = [r.strip().splitlines() for r in text.split("evaluations raw_y") if r.strip()]
        assert len(runs) == 2
        for run, rec in zip(runs, [r for r in recs if r["optimizer"] == name]):
            rows = np.array([line.split()[:2] for line in run], dtype=float)
            assert rows[0, 0] == 1  # the first evaluation of a run is its first improvement
            assert np.all(np.diff(rows[:, 0]) > 0) and rows[-1, 0] <= 50
            # logged on improvement (and the run's last evaluation when it closes); raw_y is
            # ioh's f - f_opt here
            assert np.all(np.diff(rows[:-1, 1]) < 0)
            assert rows[:, 1].min() == pytest.approx(rec["error"], rel=1e-6, abs=1e-9)
    meta = [f for f in (tmp_path / "random").iterdir() if f.suffix in (".json", ".info")]
    text = meta[0].read_text()
    assert "random" in text
    if meta[0].suffix == ".json":
        assert json.loads(text)["function_id"] == 1


def test_configs():
    q, d = bm.QUICK_CONFIG, bm.DEFAULT_CONFIG
    assert set(d.dims) == {2, 5, 10, 20} and d.functions == tuple(range(1, 25))
    assert d.instances == (1, 2, 3) and d.budget_per_dim == 1000
    assert set(q.functions) <= set(d.functions)
    p2 = bm.bbob_problem(1, 1, 2)
    p5 = bm.bbob_problem(1, 1, 5)
    assert q.budget("bo", p2) == q.bo_budget_per_dim * 2 and q.budget("bo", p5) is None
    assert q.budget("ssa", p5) == 500
    comp = [p for p in q.problems() if p.suite == "cdpm"]
    assert len(comp) == 2 * q.compensation_targets
    for p in comp:  # the known optimum: Phi = 0 at dl'' = J e0 (shifted: J e0 - o)
        assert p.fun(p.x_opt[None, :])[0] == pytest.approx(0.0, abs=1e-9)
        assert q.budget("lsq", p) == q.compensation_budget and q.budget("bo", p) is None
