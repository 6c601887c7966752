"""The elastostatic model: forward = the rig, exact inverse, identification and its covariance."""
# (li2023_rigid: the rig whose physics is exactly the model; li2023 has unmodelled effects)

import numpy as np
import pytest
from scipy.optimize import minimize

from cdpm_env.identify.elastostatic import ElastostaticModel, identify_elastostatic
from cdpm_env.identify.planning import nominal_commands, plan_measurements
from cdpm_env.model.friction import play_operator
from cdpm_env.sim.rig import Rig
from cdpm_env.sim.scenario import load_scenario
from cdpm_env.task import targets


def _noise_free():
    return load_scenario("li2023_rigid").with_changes(sensor={"noise_sigma_mm": 0.0})


def _zigzag():
    line = targets.line_p2p3(20)
    return np.vstack([line, line[::-1], [[100.0, 50.0], [-150.0, -120.0], [100.0, 50.0]],
                      [[100.0, 50.0]], line[::3]])


def test_predict_is_the_rig_and_sensitivity_matches_finite_differences():
    rig = Rig(_noise_free(), 3)
    model = ElastostaticModel.from_truth(rig.mechanism, rig.truth)
    c = nominal_commands(rig.mechanism, targets.static_points(30, seed=1))
    rig.reset()
    res = rig.execute(c)
    np.testing.assert_array_equal(model.predict(c), res.position_mm)
    _, J = model.sensitivity(c)
    th = model.theta
    h = np.r_[np.full(12, 1e-4), np.full(4, 1e-2), np.full(4, 1e-5)]
    for j in range(20):
        tp, tm = th.copy(), th.copy()
        tp[j] += h[j]
        tm[j] -= h[j]
        fd = (model.with_theta(tp).predict(c) - model.with_theta(tm).predict(c)) / (2 * h[j])
        assert np.abs(J[:, :, j] - fd).max() <= 1e-6 * np.abs(fd).max() + 1e-12


@pytest.mark.parametrize("radius", [0.0, 15.0])
def test_commands_for_inverts_predict_with_reversals(radius):
    sc = _noise_free().with_changes(truth={"EA_rel_sigma": 0.2, "friction_N": 6.0,
                                           "pulley_radius_mm": radius})
    rig = Rig(sc, 5)
    model = ElastostaticModel.from_truth(rig.mechanism, rig.truth)
    assert np.all(model.friction_half_width_mm > 0.5)
    targets = _zigzag()
    cmd = model.commands_for(targets)
    # the cables really reverse direction (friction states on both sides are exercised)
    s = np.sign(np.diff(cmd, axis=0))
    assert np.all(np.sum(s[1:] * s[:-1] < 0, axis=0) >= 3)
    np.testing.assert_allclose(model.predict(cmd), targets, rtol=0, atol=1e-9)
    rig.reset()
    np.testing.assert_allclose(rig.execute(cmd).position_mm, targets, rtol=0, atol=1e-9)
    # the play algebra against friction.play_operator: c + delta is the needed effective length
    T = model.tensions_for(targets)
    lam = np.hypot(*(model.anchors_mm[None] - targets[:, None]).transpose(2, 0, 1))
    if radius == 0.0:
        s_needed = lam / (1 + T / model.EA_N) - model.zero_length_mm
        delta, _ = play_operator(cmd, model.friction_half_width_mm, model.home_state())
        np.testing.assert_allclose(cmd + delta, s_needed, rtol=0, atol=1e-9)


def test_tensions_minimum_and_infeasible_target():
    mech = load_scenario("li2023_rigid").mechanism
    model = ElastostaticModel.nominal(mech)
    P = np.array([[0.0, 0.0], [600.0, 950.0], [-650.0, 0.0]])
    T = model.tensions_for(P, min_tension_N=10.0)
    u = (mech.anchors_mm[None] - P[:, None]) / np.hypot(
        *(mech.anchors_mm[None] - P[:, None]).transpose(2, 0, 1))[..., None]
    np.testing.assert_allclose(np.einsum("nmi,nm->ni", u, T) + mech.weight_N, 0, atol=1e-9)
    assert T.min() >= 10.0 - 1e-9
    unconstrained = model.tensions_for(P, min_tension_N=-np.inf)
    assert unconstrained[1:].min() < 10.0  # the constraint was active for some rows
    for k in range(3):  # closest to the pretension: compare with an independent SLSQP solve
        res = minimize(lambda t: np.sum((t - 20.0) ** 2), np.full(4, 20.0), method="SLSQP",
                       constraints=[{"type": "eq", "fun": lambda t, k=k: u[k].T @ t + mech.weight_N},
                                    {"type": "ineq", "fun": lambda t: t - 10.0}],
                       options={"ftol": 1e-14, "maxiter": 500})
        np.testing.assert_allclose(T[k], res.x, atol=1e-5)
    with pytest.raises(ValueError, match="row 1"):
        model.tensions_for(np.array([[0.0, 0.0], [0.0, 1500.0]]))


def test_noise_free_identification_recovers_the_truth():
    mech = load_scenario("li2023_rigid").mechanism
    plan = plan_measurements(mech, 40)
    for seed in (0, 1):
        rig = Rig(_noise_free(), seed)
        rig.reset()
        y = rig.execute(plan.commands_mm).measured_mm
        ident = identify_elastostatic(mech, plan.commands_mm, y, prior=None,
                                      pulley_radius_mm=rig.truth.pulley_radius_mm)
        t = rig.truth
        m = ident.model
        assert np.abs(m.anchors_mm - t.anchors_mm).max() < 1e-6
        assert np.abs(m.zero_length_mm - t.zero_length_mm).max() < 1e-6
        assert np.abs(m.EA_N / t.EA_N - 1).max() < 1e-8
        assert np.abs(m.friction_half_width_mm - t.friction_half_width_mm).max() < 1e-6
        assert ident.rms_residual_mm < 1e-8
        assert np.isfinite(ident.condition_number) and len(ident.singular_values) == 20


def test_covariance_covers_the_true_error():
    # truth drawn from the prior's own distribution (anchors, zero lengths 5 mm, EA 20 %), so
    # the posterior covariance is calibrated: |error| < 2 sigma for ~95 % of the parameters and
    # the mean squared whitened (marginal) error is ~1. (The joint chi^2 with the full inverse
    # covariance is inflated ~3x by the nonlinearity along the weakest combinations.)
    sc = load_scenario("li2023_rigid").with_changes(
        truth={"anchor_sigma_mm": 5.0, "zero_length_sigma_mm": 5.0, "EA_rel_sigma": 0.2})
    mech = sc.mechanism
    plan = plan_measurements(mech, 40)
    inside, chi2, n = 0, 0.0, 0
    seeds = range(20)
    for seed in seeds:
        rig = Rig(sc, seed)
        rig.reset()
        y = rig.execute(plan.commands_mm).measured_mm
        ident = identify_elastostatic(mech, plan.commands_mm, y, noise_sigma_mm=0.16,
                                      pulley_radius_mm=rig.truth.pulley_radius_mm)
        err = ident.model.theta - ElastostaticModel.from_truth(mech, rig.truth).theta
        inside += int(np.sum(np.abs(err) < 2 * ident.x_std))
        chi2 += float(np.sum((err / ident.x_std) ** 2))
        n += err.size
    frac = inside / n
    sd = np.sqrt(0.9545 * 0.0455 / n)
    assert abs(frac - 0.9545) < 4 * sd, frac
    assert 0.7 < chi2 / n < 1.4, chi2 / n
