"""experiments.optimizer_benchmark: problems, records, summary statistics and the centre-bias ratio."""

import numpy as np
import pytest

from experiments import optimizer_benchmark as bm


def test_problems_have_optimum_zero_where_stated():
    probs = bm.make_problems(dims=(4, 12))
    assert len(probs) == 4 * 2 * 2
    for p in probs:
        x = p.x_opt[None, :]
        assert p.fun(x)[0] == pytest.approx(0.0, abs=1e-12), p.name
        assert p.fun(x + 0.1)[0] > 1e-6
        if p.residuals is not None:
            np.testing.assert_allclose(np.sum(p.residuals(x + 0.3) ** 2, axis=1),
                                       p.fun(x + 0.3), rtol=1e-12)
        if p.shifted:
            assert np.all(np.abs(p.x_opt) <= 4.0) and np.linalg.norm(p.x_opt) > 0.1
        else:
            np.testing.assert_array_equal(p.x_opt, 0.0)


def test_rotation_is_orthogonal():
    R = bm.random_rotation(12, np.random.default_rng(0))
    np.testing.assert_allclose(R @ R.T, np.eye(12), atol=1e-12)


def test_tiny_benchmark_reports_centre_bias_for_every_optimizer():
    probs = bm.make_problems(("sphere",), (4,))

    def extra_fun(Y):  # an extra user problem, shifted coordinates y = x - o
        return np.sum((Y - 0.5) ** 2, axis=1)

    extra = bm.Problem("extra-shifted", extra_fun, np.tile([-1.0, 1.0], (4, 1)), 0.0, True,
                       "sphere-4d")
    records = bm.run_benchmark(bm.ALL, probs + [extra], budget=300, seeds=(1, 2))
    # lsq runs only where residuals exist: 2 of the 3 problems
    assert len(records) == 6 * 3 * 2 + 2 * 2
    assert all(r["nfev"] <= 300 for r in records)
    s = bm.summarize(records)
    for name in bm.ALL:
        ratio = s["centre_bias"][name]["ratio"]
        assert np.isfinite(ratio) and ratio > 0, name
        errs = [r["error"] for r in records if r["optimizer"] == name and r["shifted"]]
        cen = [r["error"] for r in records if r["optimizer"] == name and not r["shifted"]]
        expect = max(np.median(errs), 1e-12) / max(np.median(cen), 1e-12)
        assert ratio == pytest.approx(expect)
    cell = s["cells"]["de"]["sphere-4d-shifted"]
    vals = [r["error"] for r in records if r["optimizer"] == "de" and
            r["problem"] == "sphere-4d-shifted"]
    assert cell["median"] == pytest.approx(np.median(vals))
    assert cell["iqr"] == pytest.approx(np.subtract(*np.percentile(vals, [75, 25])))


def test_configs():
    assert len(bm.DEFAULT_CONFIG.seeds) >= 15
    assert set(bm.DEFAULT_CONFIG.dims) == {4, 12}
    problems = bm.QUICK_CONFIG.problems()
    # 2 functions x 1 dim x {centred, shifted}, plus 2 compensation targets x {as is, shifted}
    assert len(problems) == 4 + 2 * bm.QUICK_CONFIG.compensation_targets
    comp = [p for p in problems if p.name.startswith("cdpm")]
    assert sum(p.shifted for p in comp) == len(comp) // 2
    for p in comp:  # the known optimum: Phi = 0 at dl'' = J e0 (shifted: J e0 - o)
        assert p.fun(p.x_opt[None, :])[0] == pytest.approx(0.0, abs=1e-9)
        assert np.all(p.x_opt > p.bounds[:, 0]) and np.all(p.x_opt < p.bounds[:, 1])
