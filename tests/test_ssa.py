"""SSA / ISSA update rules on hand-computed cases, and tests aimed at the porting bugs of
notes/ssa.md (0-based rank, starving exponent parenthesisation, uniform Q, fixed-slice scouts,
unreachable K branch, budget overshoot)."""

import numpy as np
import pytest

import optimizers
from optimizers.issa import ISSAState, dynamic_weight, issa_producer_update
from optimizers.ssa import (
    SSA,
    SSAState,
    producer_update,
    scout_update,
    scrounger_update,
    ssa_iterations,
)


def sphere(X):
    return np.sum((X - 0.3) ** 2, axis=1)


def drive(state, fun, steps):
    """Run ``steps`` ask/tell rounds; yield (phase, X_asked, state) before each tell."""
    for _ in range(steps):
        phase = state.phase
        X = state.ask()
        yield phase, X
        state.tell(X, fun(X))


# ---------------------------------------------------------------------- hand-computed rules


def test_producer_contraction_hand_computed():
    X = np.array([[1.0, 2.0], [3.0, -4.0]])
    out = producer_update(X, ranks=[1, 2], alpha=[0.5, 0.25], R2=0.1, Q=[9.0, 9.0], ST=0.8, T=4)
    # rank 1: exp(-1 / (0.5 * 4)) = exp(-0.5); rank 2: exp(-2 / (0.25 * 4)) = exp(-2)
    expected = np.array([[np.exp(-0.5), 2 * np.exp(-0.5)], [3 * np.exp(-2), -4 * np.exp(-2)]])
    np.testing.assert_allclose(out, expected, rtol=1e-15)


def test_producer_alarm_branch_hand_computed():
    X = np.array([[1.0, 2.0], [3.0, -4.0]])
    out = producer_update(X, ranks=[1, 2], alpha=[0.5, 0.25], R2=0.8, Q=[-0.5, 1.25], ST=0.8,
                          T=4)  # R2 >= ST: x + Q L
    np.testing.assert_array_equal(out, [[0.5, 1.5], [4.25, -2.75]])


def test_scrounger_hand_computed():
    n = 4
    X = np.array([[1.0, 3.0], [0.5, -1.0]])
    ranks = [2, 3]  # 2 <= n/2: fed; 3 > n/2: starving
    xp, xw = np.array([2.0, 1.0]), np.array([4.0, 0.0])
    A = np.array([[1.0, -1.0], [1.0, 1.0]])
    Q = np.array([0.7, -1.5])
    out = scrounger_update(X, ranks, n, xp, xw, A, Q)
    # fed: |x - xP| = [1, 2], A+ = A^T (A A^T)^-1 = [0.5, -0.5]^T -> step 0.5 - 1 = -0.5
    np.testing.assert_allclose(out[0], [1.5, 0.5], rtol=1e-15)
    # starving: Q exp((x_worst - x) / i^2) with i = 3
    np.testing.assert_allclose(out[1], -1.5 * np.exp(np.array([3.5, 1.0]) / 9.0), rtol=1e-15)
    # the common port bug exp(x_worst - x / i^2) gives a very different point
    wrong = -1.5 * np.exp(xw - X[1] / 9.0)
    assert not np.allclose(out[1], wrong, rtol=1e-3)


def test_scrounger_aplus_matches_matrix_formula():
    rng = np.random.default_rng(5)
    d = 5
    X = rng.normal(size=(3, d))
    xp = rng.normal(size=d)
    A = rng.integers(0, 2, size=(3, d)) * 2.0 - 1.0
    out = scrounger_update(X, [1, 2, 3], 10, xp, np.zeros(d), A, np.ones(3))
    for k in range(3):
        a = A[k][None, :]                      # 1 x d
        a_plus = a.T @ np.linalg.inv(a @ a.T)  # d x 1
        expect = xp + (np.abs(X[k] - xp)[None, :] @ a_plus @ np.ones((1, d)))[0]
        np.testing.assert_allclose(out[k], expect, rtol=1e-13)


def test_scout_hand_computed_both_branches():
    X = np.array([[1.0, 1.0], [0.0, 2.0]])
    f = np.array([5.0, 1.0])
    out = scout_update(X, f, x_best=np.array([0.0, 2.0]), f_best=1.0, x_worst=np.array([3.0, -1.0]),
                       f_worst=9.0, beta=np.array([[0.5, -2.0], [9.0, 9.0]]),
                       K=np.array([9.0, 0.5]), eps=0.0)
    np.testing.assert_allclose(out[0], [0.5, 0.0])            # x_best + beta |x - x_best|
    np.testing.assert_allclose(out[1], [-0.1875, 1.8125])     # x + K |x - x_w| / (f - f_w)


def test_issa_weight_eq23():
    assert dynamic_weight(0, 10, 0.5) == pytest.approx(0.9)
    assert dynamic_weight(10, 10, 0.123) == pytest.approx(0.4)
    # t/T = 0.5, q = 0: 0.9 - 0.5 * 0.5 + 0.5 * 0.25
    assert dynamic_weight(5, 10, 0.0) == pytest.approx(0.775)
    assert dynamic_weight(5, 10, 1.0) == pytest.approx(0.525)


def test_issa_producer_eq24():
    X = np.array([[1.0, 2.0]])
    out = issa_producer_update(X, np.array([3.0, 0.0]), omega=0.5, R2=0.1, Q=[7.0], ST=0.8)
    np.testing.assert_allclose(out, [[2.0, 1.0]])
    out = issa_producer_update(X, np.array([3.0, 0.0]), omega=0.5, R2=0.9, Q=[-0.25], ST=0.8)
    np.testing.assert_allclose(out, [[0.75, 1.75]])


# ----------------------------------------------------------------- porting-bug detectors


def test_best_producer_moves_one_based_rank():
    """0-based i gives exp(0) = 1: the best producer would never move. With 1-based i its factor
    is exp(-1/(alpha T)) <= exp(-1/T) < 1, and rank k's factor is <= exp(-k/T)."""
    bounds = np.tile([-100.0, 100.0], (3, 1))
    state = SSAState(bounds, np.random.default_rng(0), 10_000, ST=1.0, iterations=5)
    seen = 0
    for phase, X in drive(state, sphere, 9):
        if phase == "producers":
            old = state.pX[state._idx]
            factor = X / old
            np.testing.assert_allclose(factor, factor[:, :1] * np.ones((1, 3)), rtol=1e-12)
            ranks = np.arange(1, factor.shape[0] + 1)
            assert np.all(factor[:, 0] <= np.exp(-ranks / state.T) * (1 + 1e-12))
            assert factor[0, 0] < 1.0
            seen += 1
    assert seen >= 2


def test_producer_and_starving_Q_are_standard_normal():
    """Q ~ N(0,1): about half negative, ~31.7 % beyond |1|, std ~ 1. A uniform Q on (0,1) has no
    negative value, on (-1,1) none beyond 1."""
    bounds = np.tile([-1e4, 1e4], (2, 1))
    state = SSAState(bounds, np.random.default_rng(1), 10**6, ST=0.0, iterations=300)
    qs, starving_signs = [], []
    for phase, X in drive(state, sphere, 2 * 250):
        if phase == "producers":
            d = X - state.pX[state._idx]
            np.testing.assert_allclose(d[:, 0], d[:, 1], atol=1e-9)
            qs.append(d[:, 0])
        if phase == "followers":  # rows: the n - PD scroungers in rank order, then the scouts
            ranks = np.arange(state.n_prod + 1, state.n + 1)
            starving_signs.append(np.sign(X[: ranks.size][ranks > state.n / 2, 0]))
    q = np.concatenate(qs)
    assert q.size >= 1000
    assert 0.45 < np.mean(q < 0) < 0.55
    assert 0.28 < np.mean(np.abs(q) > 1.0) < 0.36
    assert 0.93 < np.std(q) < 1.07
    s = np.concatenate(starving_signs)
    assert 0.45 < np.mean(s < 0) < 0.55


def test_scouts_are_random_sd_fraction_and_K_branch_reached():
    bounds = np.tile([-5.0, 5.0], (4, 1))
    state = SSAState(bounds, np.random.default_rng(2), 10**6, iterations=200)
    assert (state.n_prod, state.n_scout) == (6, 6)
    sets, best_chosen, k_hits = set(), 0, 0
    for phase, _ in drive(state, sphere, 1 + 2 * 150):
        if phase == "followers":
            idx = state.last_scouts
            assert idx.size == 6 and np.unique(idx).size == 6
            sets.add(tuple(sorted(idx.tolist())))
            best = int(np.argmin(state.pfit))
            best_chosen += best in idx
            k_hits += int(state.last_scout_k_branch.sum())
            # the K branch is exactly the chosen sparrows whose personal best is the best
            assert np.array_equal(state.last_scout_k_branch, state.pfit[idx] == state.best_f)
    assert len(sets) > 100          # not a fixed slice
    # the best sparrow is a scout with probability 6/30 each iteration: ~30 of 150
    assert 15 <= best_chosen <= 50
    assert k_hits >= best_chosen > 0


@pytest.mark.parametrize("budget", [1, 29, 31, 37, 100, 1001])
@pytest.mark.parametrize("name", ["ssa", "issa"])
def test_budget_never_overshoots(budget, name):
    rows = []

    def f(X):
        rows.append(X.shape[0])
        return sphere(X)

    # iterations=1000 asks for far more than the budget: the last batch must be truncated
    res = optimizers.get(name).minimize(f, np.tile([-5.0, 5.0], (3, 1)), budget, 0,
                                        iterations=1000)
    assert res.nfev == sum(rows) == budget


def test_iterations_from_budget():
    assert ssa_iterations(30 + 500 * 36, 30, 6) == 500
    res = SSA().minimize(sphere, np.tile([-5.0, 5.0], (2, 1)), 30 + 10 * 36 + 20, 0)
    assert res.nit == 10 and res.nfev == 30 + 10 * 36
    assert SSA().default_budget(2, {}) == 18_030


def test_issa_uses_eq23_weight_in_state():
    bounds = np.tile([-5.0, 5.0], (2, 1))
    state = ISSAState(bounds, np.random.default_rng(3), 10**6, ST=1.0, iterations=50)
    for phase, X in drive(state, sphere, 1 + 2 * 40):
        if phase == "producers":
            old = state.pX[state._idx]
            step = state.best_x - old
            free = (np.abs(X) < 5) & (np.abs(step) > 1e-6)  # not clipped, weight observable
            if not np.any(free):
                continue
            w = float(np.median((X - old)[free] / step[free]))  # the producers' one weight
            t = state.t
            lo = 0.9 - 0.5 * t / 50 - 0.5 * (1 - t / 50) ** 2
            hi = 0.9 - 0.5 * t / 50 + 0.5 * (1 - t / 50) ** 2
            assert lo - 1e-12 <= w <= hi + 1e-12
            np.testing.assert_allclose(X, np.clip(old + w * (state.best_x - old), -5, 5))
