"""Geometric identification (Eq. 18-20) on data from a hidden rigid model."""

import numpy as np
import pytest
from scipy import stats

from cdpm_env.identify.rigid import (
    RigidModel,
    identify_rigid,
    retained_covariance,
    rigid_model_jacobian,
    stacked_error_jacobian,
)
from cdpm_env.model.kinematics import error_jacobian, inverse_kinematics
from cdpm_env.model.mechanism import Mechanism, li2023
from cdpm_env.task.targets import static_points

MECH = li2023()
P50 = static_points(50, seed=0)
L50 = RigidModel.nominal(MECH).lengths_for(P50)
SIGMA = 0.16


def hidden(seed, scale=3.0):
    return np.random.default_rng(seed).normal(0.0, scale, 3 * MECH.m)


def test_rigid_model_conventions():
    dp = hidden(1)
    model = RigidModel.from_dp(MECH, dp)
    np.testing.assert_allclose(model.dp(MECH), dp, rtol=0, atol=1e-12)
    # a cable commanded to l is l + dl long: lengths_for = ||a + da - P|| - dl
    a = MECH.anchors_mm + dp[:8].reshape(4, 2)
    np.testing.assert_allclose(
        model.lengths_for(P50), inverse_kinematics(a, P50) - dp[8:], rtol=0, atol=1e-12
    )
    # lengths_for and predict invert each other
    np.testing.assert_allclose(model.predict(model.lengths_for(P50)), P50, rtol=0, atol=1e-9)
    nominal = RigidModel.nominal(MECH)
    np.testing.assert_array_equal(nominal.zero_length_mm, np.zeros(4))
    with pytest.raises(ValueError, match="zero_length_mm"):
        RigidModel(MECH.anchors_mm, np.zeros(3))


def test_rigid_model_jacobian_is_the_fk_derivative_and_eq19_when_consistent():
    rng = np.random.default_rng(2)
    model = RigidModel.from_dp(MECH, hidden(2))
    P = model.predict(L50[:6])  # the model's lengths do not meet in one point: residual ~ mm
    J = rigid_model_jacobian(model.anchors_mm, L50[:6] + model.zero_length_mm, P)
    h = 1e-4
    for c in range(12):
        e = np.zeros(12)
        e[c] = h
        plus = RigidModel.from_dp(MECH, model.dp(MECH) + e).predict(L50[:6])
        minus = RigidModel.from_dp(MECH, model.dp(MECH) - e).predict(L50[:6])
        np.testing.assert_allclose(J[:, :, c], (plus - minus) / (2 * h), rtol=0, atol=1e-7)
    # consistent lengths: identical to J_m of Eq. 19
    Q = rng.uniform(-260, 260, (6, 2))
    Jc = rigid_model_jacobian(MECH.anchors_mm, inverse_kinematics(MECH.anchors_mm, Q), Q)
    np.testing.assert_allclose(Jc, error_jacobian(MECH.anchors_mm, Q), rtol=0, atol=1e-14)


def test_condition_number_of_the_paper_setup_is_about_2e3():
    """50 static points in the 520 mm square: full rank 12, condition number ~ 1.3e3 - 2e3."""
    conds = []
    for seed in range(3):
        s = np.linalg.svd(
            stacked_error_jacobian(MECH.anchors_mm, static_points(50, seed=seed)),
            compute_uv=False,
        )
        assert s[-1] > 1e-3  # no null direction
        conds.append(s[0] / s[-1])
    np.testing.assert_allclose(conds, [1324.6, 2047.6, 1745.6], rtol=1e-3)


def test_weak_directions_are_slides_along_the_cables():
    """The 4 weakest directions: exit point i slides along its cable, zero length i follows."""
    _, s, Vt = np.linalg.svd(stacked_error_jacobian(MECH.anchors_mm, P50))
    weak = Vt[-4:].T
    u0 = MECH.anchors_mm / np.linalg.norm(MECH.anchors_mm, axis=1, keepdims=True)  # from (0,0)
    slides = np.zeros((12, 4))
    for i in range(4):
        slides[2 * i : 2 * i + 2, i] = u0[i]
        slides[8 + i, i] = 1.0
    slides /= np.sqrt(2.0)
    cosines = np.linalg.svd(weak.T @ slides, compute_uv=False)  # principal angles
    assert cosines.min() > 0.97  # measured: 0.9999, 0.9999, 0.985, 0.983
    # and the default threshold sits in the gap above them
    assert s[-5] > 5e-3 * s[0] > s[-4]


def test_noise_free_recovery_is_exact_when_every_direction_is_kept():
    dp_true = hidden(3)
    truth = RigidModel.from_dp(MECH, dp_true)
    measured = truth.predict(L50)
    res = identify_rigid(MECH, L50, measured, rcond=0.0)
    assert res.converged and res.iterations <= 8 and res.rank == 12
    np.testing.assert_allclose(res.dp, dp_true, rtol=0, atol=1e-8)
    assert np.abs(res.residuals_mm).max() < 1e-9
    Q = static_points(200, seed=99)
    np.testing.assert_allclose(res.model.lengths_for(Q), truth.lengths_for(Q), rtol=0, atol=1e-8)
    assert 1.2e3 < res.condition_number < 2.5e3


def test_noise_free_tsvd_recovers_errors_inside_the_retained_subspace():
    _, _, Vt = np.linalg.svd(stacked_error_jacobian(MECH.anchors_mm, P50))
    dp_true = Vt[:8].T @ np.random.default_rng(4).normal(0, 3.0, 8)
    truth = RigidModel.from_dp(MECH, dp_true)
    res = identify_rigid(MECH, L50, truth.predict(L50))
    assert res.converged and res.rank == 8
    # the rigid data are reproduced to ~1e-7 mm (not 1e-12: the retained subspace turns slightly
    # with the linearisation point, leaving a second-order bit in the truncated directions)
    assert res.rms_residual_mm < 1e-5
    np.testing.assert_allclose(res.dp, dp_true, rtol=0, atol=1e-3)


def test_noise_free_tsvd_residual_is_the_truncated_part_of_the_truth():
    dp_true = hidden(5)
    truth = RigidModel.from_dp(MECH, dp_true)
    res = identify_rigid(MECH, L50, truth.predict(L50))
    assert res.converged and res.rank == 8
    J = stacked_error_jacobian(truth.anchors_mm, P50)
    _, s, Vt = np.linalg.svd(J, full_matrices=False)
    expected = np.linalg.norm(s[8:] * (Vt[8:] @ dp_true))
    got = np.linalg.norm(res.residuals_mm)
    assert 0.8 * expected < got < 1.2 * expected
    # and that part is small: the weak directions barely move the end-effector
    assert res.rms_residual_mm < 0.05


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_noisy_recovery_within_the_covariance_bound(seed):
    rng = np.random.default_rng(seed)
    dp_true = rng.normal(0, 3.0, 12)
    truth = RigidModel.from_dp(MECH, dp_true)
    measured = truth.predict(L50) + rng.normal(0, SIGMA, (50, 2))
    res = identify_rigid(MECH, L50, measured)
    assert res.converged
    V = res.retained_directions
    C = V.T @ retained_covariance(res, L50, SIGMA) @ V  # (r, r) covariance of V^T dp
    err = V.T @ (res.dp - dp_true)
    # Mahalanobis distance of the retained error: chi^2 with r degrees of freedom
    assert err @ np.linalg.solve(C, err) < stats.chi2.ppf(0.999, res.rank)
    assert np.all(np.abs(err) < 4.0 * np.sqrt(np.diag(C)))
    # the fit's residual is the noise: rms ~ sigma * sqrt(2 (1 - r / 2N))
    expected = SIGMA * np.sqrt(2 * (1 - res.rank / 100))
    assert 0.75 * expected < res.rms_residual_mm < 1.25 * expected


def test_lm_damping_option():
    dp_true = hidden(6)
    truth = RigidModel.from_dp(MECH, dp_true)
    measured = truth.predict(L50) + np.random.default_rng(6).normal(0, SIGMA, (50, 2))
    lm = identify_rigid(MECH, L50, measured, method="lm")
    full = identify_rigid(MECH, L50, measured, rcond=0.0)
    assert lm.converged and lm.rank == int((lm.singular_values > 0.05).sum())
    # damping keeps the weak directions near nominal where the plain fit runs off
    assert np.linalg.norm(lm.dp - dp_true) < 0.5 * np.linalg.norm(full.dp - dp_true)
    assert lm.rms_residual_mm < 1.3 * full.rms_residual_mm
    # vanishing damping gives the plain least-squares fit
    tiny = identify_rigid(MECH, L50, measured, method="lm", damping=1e-9)
    np.testing.assert_allclose(tiny.dp, full.dp, rtol=0, atol=1e-5)


def test_eq19_linearisation_also_converges_to_the_same_fit():
    truth = RigidModel.from_dp(MECH, hidden(7))
    measured = truth.predict(L50)
    a = identify_rigid(MECH, L50, measured, rcond=0.0, linearisation="eq19", max_iter=60)
    b = identify_rigid(MECH, L50, measured, rcond=0.0)
    assert b.iterations < a.iterations
    np.testing.assert_allclose(a.dp, b.dp, rtol=0, atol=1e-6)


def test_input_validation():
    with pytest.raises(ValueError, match="too few points"):
        identify_rigid(MECH, L50[:5], P50[:5])
    identify_rigid(MECH, L50[:6], RigidModel.from_dp(MECH, hidden(8)).predict(L50[:6]))
    with pytest.raises(ValueError, match="lengths_mm must have shape"):
        identify_rigid(MECH, L50[:, :3], P50)
    with pytest.raises(ValueError, match="measured_mm must have shape"):
        identify_rigid(MECH, L50, P50[:, :1])
    with pytest.raises(ValueError, match="N = 50 rows but measured_mm has 49"):
        identify_rigid(MECH, L50, P50[:49])
    bad = P50.copy()
    bad[17, 1] = np.nan
    with pytest.raises(ValueError, match="measured_mm row 18"):
        identify_rigid(MECH, L50, bad)
    badl = L50.copy()
    badl[3, 0] = np.inf
    with pytest.raises(ValueError, match="lengths_mm row 4"):
        identify_rigid(MECH, badl, P50)
    with pytest.raises(ValueError, match="method"):
        identify_rigid(MECH, L50, P50, method="svd")
    with pytest.raises(ValueError, match="rcond"):
        identify_rigid(MECH, L50, P50, rcond=-1.0)
    with pytest.raises(ValueError, match="damping"):
        identify_rigid(MECH, L50, P50, method="lm", damping=0.0)
    with pytest.raises(TypeError, match="mechanism"):
        identify_rigid(MECH.anchors_mm, L50, P50)


def test_three_cable_mechanism_is_identified_too():
    mech = Mechanism([[-800.0, 900.0], [800.0, 900.0], [0.0, -1100.0]], 0.3, 5000.0, 20.0)
    P = static_points(30, seed=3, side_mm=400.0)
    L = RigidModel.nominal(mech).lengths_for(P)
    dp_true = np.random.default_rng(9).normal(0, 2.0, 9)
    truth = RigidModel.from_dp(mech, dp_true)
    res = identify_rigid(mech, L, truth.predict(L), rcond=0.0)
    assert res.converged and res.rank == 9
    np.testing.assert_allclose(res.dp, dp_true, rtol=0, atol=1e-7)
