"""The common interface: convergence, budgets, history, determinism, validation, registry."""

import numpy as np
import pytest

import optimizers

NAMES = ["issa", "ssa", "random", "de", "cmaes", "pso", "lsq"]
OFFSET = np.array([1.3, -2.1, 0.7, 3.2])
BOUNDS = np.tile([-5.0, 5.0], (4, 1))


class Counting:
    """Shifted 4-D sphere that counts every row it sees and keeps every value."""

    def __init__(self, offset=OFFSET):
        self.offset = offset
        self.rows = 0
        self.values = []

    def __call__(self, X):
        assert X.ndim == 2 and X.dtype == np.float64
        self.rows += X.shape[0]
        f = np.sum((X - self.offset) ** 2, axis=1)
        self.values.append(f)
        return f

    def residuals(self, X):
        self.rows += X.shape[0]
        R = X - self.offset
        self.values.append(np.sum(R * R, axis=1))
        return R


def test_registry():
    # bo (BoTorch) is registered too; its GP makes the 20 000-evaluation tests below
    # impractical, tests/test_direct.py checks it
    assert optimizers.available() == sorted([*NAMES, "bo"])
    for name in [*NAMES, "bo"]:
        opt = optimizers.get(name)
        assert opt.name == name and callable(opt.minimize)
    with pytest.raises(KeyError, match="available: bo, cmaes, de, issa"):
        optimizers.get("nope")


@pytest.mark.parametrize("name", [n for n in NAMES if n != "random"])
def test_reaches_1e6_on_shifted_sphere(name):
    fun = Counting()
    res = optimizers.get(name).minimize(fun, BOUNDS, 20_000, seed=11)
    assert res.fun < 1e-6
    np.testing.assert_allclose(res.x, OFFSET, atol=1e-3)
    assert res.fun == pytest.approx(np.sum((res.x - OFFSET) ** 2), abs=1e-15)


def test_random_search_matches_order_statistics():
    """Random search cannot reach 1e-6: with N uniform points in the 10^4-volume box, P(f <= t)
    per point is V4 t^2 / 10^4 (V4 = pi^2/2, the 4-ball volume, t = r^2), so 1e-6 needs ~10^15
    points. Instead: the best of N has median t_med = sqrt((1 - 2^(-1/N)) 10^4 / V4)
    (the optimum lies well inside the box, so no boundary loss for t << 1)."""
    N, seeds = 20_000, range(41)
    best = np.array([optimizers.get("random").minimize(Counting(), BOUNDS, N, s).fun
                     for s in seeds])
    t_med = np.sqrt((1 - 0.5 ** (1 / N)) * 1e4 / (np.pi**2 / 2))
    assert t_med == pytest.approx(0.265, abs=0.005)
    frac_below = np.mean(best <= t_med)
    assert 0.25 < frac_below < 0.75  # binomial(41, 0.5): this fails with p < 1e-3
    assert np.min(best) > 1e-6


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("budget", [1, 57, 1000])
def test_budget_and_history(name, budget):
    fun = Counting()
    res = optimizers.get(name).minimize(fun, BOUNDS, budget, seed=3)
    assert res.nfev <= budget
    assert res.nfev == fun.rows
    assert res.history.shape == (res.nfev,)
    assert np.all(np.diff(res.history) <= 0)
    seen = np.concatenate(fun.values)
    np.testing.assert_array_equal(res.history, np.minimum.accumulate(seen))
    assert res.fun == seen.min() == res.history[-1]
    assert res.name == name


@pytest.mark.parametrize("name", ["random", "de", "issa", "ssa", "pso"])
def test_full_budget_used(name):
    fun = Counting()
    res = optimizers.get(name).minimize(fun, BOUNDS, 997, seed=3, **(
        {"iterations": 10_000} if name in ("ssa", "issa") else {}))
    assert res.nfev == fun.rows == 997


@pytest.mark.parametrize("name", NAMES)
def test_determinism(name):
    opt = optimizers.get(name)
    a = opt.minimize(Counting(), BOUNDS, 600, seed=7)
    b = opt.minimize(Counting(), BOUNDS, 600, seed=7)
    c = opt.minimize(Counting(), BOUNDS, 600, seed=8)
    np.testing.assert_array_equal(a.x, b.x)
    assert a.fun == b.fun
    np.testing.assert_array_equal(a.history, b.history)
    assert not np.array_equal(a.history, c.history)
    g = opt.minimize(Counting(), BOUNDS, 600, seed=np.random.default_rng(7))
    np.testing.assert_array_equal(g.history, a.history)


def test_lsq_needs_residuals_and_counts_jacobian():
    with pytest.raises(ValueError, match="residuals"):
        optimizers.get("lsq").minimize(lambda X: np.sum(X**2, 1), BOUNDS, 100)
    rows = []

    def res(X):
        rows.append(X.shape[0])
        return np.concatenate([X - OFFSET, 0.1 * (X - OFFSET) ** 2], axis=1)

    r = optimizers.get("lsq").minimize(lambda X: None, BOUNDS, 500, 0, residuals=res)
    assert r.nfev == sum(rows) <= 500
    assert 4 in rows  # a batched 4-row finite-difference Jacobian was evaluated and counted
    assert r.fun < 1e-12


@pytest.mark.parametrize(
    "bounds, match",
    [([[0, 1, 2]], "shape"), ([[1.0, 0.0]], "low < high"), ([[0.0, np.nan]], "finite"),
     ([[0.0, np.inf]], "finite"), ("abc", "bounds")],
)
def test_bad_bounds(bounds, match):
    with pytest.raises(ValueError, match=match):
        optimizers.get("ssa").minimize(Counting(), bounds, 100)


@pytest.mark.parametrize("budget", [0, -5, 2.5, "10"])
def test_bad_budget(budget):
    with pytest.raises(ValueError, match="budget"):
        optimizers.get("de").minimize(Counting(), BOUNDS, budget)


def test_bad_fun_output():
    with pytest.raises(ValueError, match=r"shape \(k,\)"):
        optimizers.get("random").minimize(lambda X: X, BOUNDS, 10)

    def nan_row(X):
        f = np.sum(X**2, axis=1)
        f[2] = np.nan
        return f

    with pytest.raises(ValueError, match="NaN at row 2"):
        optimizers.get("cmaes").minimize(nan_row, BOUNDS, 100)


def test_every_status_has_one_message_and_success_follows_the_status():
    assert set(optimizers.STATUS_MESSAGES) == set(optimizers.Status)
    assert len(set(optimizers.STATUS_MESSAGES.values())) == len(optimizers.Status)
    for name in NAMES:
        res = optimizers.get(name).minimize(Counting(), BOUNDS, 200, 0)
        assert res.message == optimizers.STATUS_MESSAGES[res.status]
        assert res.success == (res.status in optimizers.SUCCESS_STATUSES)


def test_stop_reasons_are_structured():
    Status = optimizers.Status
    # a budget far below one SSA schedule: the last batch is cut and the budget is the reason
    res = optimizers.get("ssa").minimize(Counting(), BOUNDS, 50, 0)
    assert (res.status, dict(res.stop), res.success) == (Status.BATCH_TRUNCATED, {"budget": 50}, False)
    # SSA's own schedule: 30 + 10 * (30 + 6) evaluations are 10 iterations
    res = optimizers.get("ssa").minimize(Counting(), BOUNDS, 30 + 10 * 36, 0)
    assert (res.status, dict(res.stop), res.success) == (Status.SCHEDULE_DONE, {"iterations": 10}, True)
    # least squares on a sphere converges long before 5000 evaluations, on one of its tolerances
    res = optimizers.get("lsq").minimize(Counting(), BOUNDS, 5000, 0)
    assert res.status == Status.CONVERGED and res.nfev < 5000
    assert set(res.stop) <= {"ftol", "xtol", "gtol"} and res.stop
    # CMA-ES reports pycma's own stop dict, criterion by criterion
    res = optimizers.get("cmaes").minimize(Counting(), BOUNDS, 20000, 0)
    assert res.status == Status.CONVERGED and res.nfev < 20000
    assert "maxfevals" not in res.stop and all(k.startswith("tol") for k in res.stop)
    # random search spends exactly its budget
    res = optimizers.get("random").minimize(Counting(), BOUNDS, 300, 0)
    assert (res.status, res.nfev) == (Status.BUDGET_EXHAUSTED, 300)
