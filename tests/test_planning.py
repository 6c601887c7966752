"""Measurement planning: the D-optimal plan beats random plans (log det computed independently)."""

import numpy as np

from cdpm_env.identify.elastostatic import ElastostaticPrior
from cdpm_env.identify.planning import (
    candidate_grid,
    compare_with_random,
    nominal_commands,
    plan_measurements,
)
from cdpm_env.model.mechanism import li2023


def _logdet_fd(mech, commands):
    """log det(I + J^T J) in prior-scaled, noise-whitened coordinates, J by central differences
    of ElastostaticModel.predict (independent of the analytic sensitivities)."""
    pri = ElastostaticPrior()
    model = pri.mean_model(mech)
    scale = pri.sigma_theta(mech)
    th = model.theta
    cols = []
    for j in range(th.size):
        h = 1e-3 * scale[j]
        tp, tm = th.copy(), th.copy()
        tp[j] += h
        tm[j] -= h
        d = model.with_theta(tp).predict(commands) - model.with_theta(tm).predict(commands)
        cols.append((d / (2 * h)).ravel() * scale[j] / 0.16)
    J = np.array(cols).T
    return np.linalg.slogdet(np.eye(th.size) + J.T @ J)[1]


def test_d_optimal_beats_random_plans_and_is_deterministic():
    mech = li2023()
    plan = plan_measurements(mech, 40)
    again = plan_measurements(mech, 40)
    np.testing.assert_array_equal(plan.points_mm, again.points_mm)
    ld_plan = _logdet_fd(mech, plan.commands_mm)
    assert abs(ld_plan - plan.logdet) < 1e-3 * abs(ld_plan)
    cand = candidate_grid()
    rng = np.random.default_rng(7)
    for _ in range(5):
        pts = cand[rng.choice(len(cand), 40, replace=False)]
        assert ld_plan > _logdet_fd(mech, nominal_commands(mech, pts)) + 1.0
    # every cable reverses direction often (friction identifiable)
    assert np.all(plan.reversals >= 10)


def test_compare_with_random_reports_both_plans():
    out = compare_with_random(li2023(), 40)
    assert out["d_optimal"]["n"] == 40 and out["random"]["n"] == 50
    assert out["d_optimal"]["logdet"] > out["random"]["logdet"]
    assert out["d_optimal"]["line_std_max_mm"] < out["random"]["line_std_max_mm"]
