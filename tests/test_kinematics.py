"""Kinematics against independent references: finite differences, exact FK, round trips."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdpm_env.model.kinematics import (
    error_jacobian,
    exit_point_jacobian,
    forward_kinematics,
    inverse_kinematics,
    jacobian,
    position_error,
    pseudo_inverse,
    solve_forward_kinematics,
)
from cdpm_env.model.mechanism import li2023

ANCHORS = li2023().anchors_mm


def random_anchors(rng, m):
    """m exit points on a jittered circle of radius ~1000 mm, in angular order (convex, spread)."""
    ang = np.sort(rng.uniform(0, 2 * np.pi / m, m) + np.arange(m) * 2 * np.pi / m)
    rad = rng.uniform(800.0, 1200.0, m)
    return np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1) + rng.uniform(-50, 50, 2)


def points_inside(rng, anchors, n, shrink=0.6):
    """Random convex combinations of the anchors, pulled towards their centroid."""
    w = rng.dirichlet(np.ones(len(anchors)), size=n)
    c = anchors.mean(axis=0)
    return c + shrink * (w @ anchors - c)


def test_inverse_kinematics_hand_value():
    l = inverse_kinematics(ANCHORS, [[0.0, 0.0], [750.0, 0.0]])
    np.testing.assert_allclose(l[0], np.hypot(750.0, 1050.0), rtol=0, atol=1e-12)
    np.testing.assert_allclose(l[1], [np.hypot(1500, 1050), 1050, 1050, np.hypot(1500, 1050)])


def test_jacobian_is_minus_the_derivative_of_inverse_kinematics():
    rng = np.random.default_rng(1)
    P = rng.uniform(-400, 400, (20, 2))
    h = 1e-3
    fd = np.empty((20, 4, 2))
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        fd[..., k] = (inverse_kinematics(ANCHORS, P + e) - inverse_kinematics(ANCHORS, P - e)) / (
            2 * h
        )
    # Eq. 3-4: l_dot = -J v
    np.testing.assert_allclose(jacobian(ANCHORS, P), -fd, rtol=0, atol=1e-9)


def test_pseudo_inverse_matches_numpy():
    rng = np.random.default_rng(2)
    J = jacobian(ANCHORS, rng.uniform(-300, 300, (5, 2)))
    np.testing.assert_allclose(pseudo_inverse(J), np.linalg.pinv(J), rtol=0, atol=1e-12)


def test_exit_point_jacobian_is_minus_ik_derivative_wrt_anchors():
    P = np.array([[100.0, -50.0]])
    Je = exit_point_jacobian(ANCHORS, P)[0]
    h = 1e-3
    for c in range(8):
        da = np.zeros(8)
        da[c] = h
        d = (
            inverse_kinematics(ANCHORS + da.reshape(4, 2), P)
            - inverse_kinematics(ANCHORS - da.reshape(4, 2), P)
        )[0] / (2 * h)
        np.testing.assert_allclose(Je[:, c], d, rtol=0, atol=1e-9)


def test_error_jacobian_against_finite_differences_of_forward_kinematics():
    rng = np.random.default_rng(3)
    P = rng.uniform(-260, 260, (8, 2))
    lengths = inverse_kinematics(ANCHORS, P)
    Jm = error_jacobian(ANCHORS, P)
    h = 1e-3
    for c in range(12):
        dp = np.zeros(12)
        dp[c] = h
        da, dl = dp[:8].reshape(4, 2), dp[8:]
        plus = forward_kinematics(ANCHORS + da, lengths + dl)
        minus = forward_kinematics(ANCHORS - da, lengths - dl)
        np.testing.assert_allclose(Jm[:, :, c], (plus - minus) / (2 * h), rtol=0, atol=1e-7)


def test_position_error_is_second_order_accurate():
    rng = np.random.default_rng(4)
    P = rng.uniform(-260, 260, (10, 2))
    lengths = inverse_kinematics(ANCHORS, P)
    da0 = rng.normal(0, 3.0, (4, 2))
    dl0 = rng.normal(0, 3.0, 4)
    misfit = []
    for s in (1.0, 0.1):
        exact = forward_kinematics(ANCHORS + s * da0, lengths + s * dl0) - P
        linear = position_error(ANCHORS, P, s * da0, s * dl0)
        misfit.append(np.abs(exact - linear).max())
        # first order: the linear model captures the bulk of the error
        assert np.abs(exact - linear).max() < 0.01 * np.abs(exact).max()
    # shrinking the errors 10x shrinks the misfit 100x (second-order agreement)
    assert 70 < misfit[0] / misfit[1] < 130


@pytest.mark.parametrize("m", [3, 4, 6, 8])
def test_fk_inverts_ik_for_random_mechanisms(m):
    rng = np.random.default_rng(10 + m)
    for _ in range(3):
        a = random_anchors(rng, m)
        P = points_inside(rng, a, 500)
        got = forward_kinematics(a, inverse_kinematics(a, P))
        np.testing.assert_allclose(got, P, rtol=0, atol=1e-9)


def test_fk_batch_equals_single_calls():
    rng = np.random.default_rng(5)
    a = random_anchors(rng, 5)
    P = points_inside(rng, a, 30)
    lengths = inverse_kinematics(a, P) + rng.normal(0, 2.0, (30, 5))  # inconsistent lengths
    batch = forward_kinematics(a, lengths)
    single = np.vstack([forward_kinematics(a, lengths[i]) for i in range(30)])
    np.testing.assert_allclose(batch, single, rtol=0, atol=1e-10)


def test_fk_least_squares_solution_has_zero_gradient():
    """With inconsistent lengths the FK minimises sum (||a_i - P|| - l_i)^2: its gradient vanishes."""
    rng = np.random.default_rng(6)
    P = rng.uniform(-260, 260, (50, 2))
    lengths = inverse_kinematics(ANCHORS, P) + rng.normal(0, 3.0, (50, 4))
    res = solve_forward_kinematics(ANCHORS, lengths)
    assert res.converged.all() and res.inside.all()
    r = inverse_kinematics(ANCHORS, res.position_mm) - lengths
    grad = np.einsum("nm,nmk->nk", r, jacobian(ANCHORS, res.position_mm))
    assert np.abs(grad).max() < 1e-9
    np.testing.assert_allclose(res.residual_mm, np.sqrt((r**2).mean(axis=1)), rtol=1e-9)


def test_per_point_anchors_equal_shared_anchors():
    rng = np.random.default_rng(7)
    P = rng.uniform(-260, 260, (6, 2))
    a3 = np.repeat(ANCHORS[None], 6, axis=0)
    np.testing.assert_allclose(inverse_kinematics(a3, P), inverse_kinematics(ANCHORS, P))
    lengths = inverse_kinematics(ANCHORS, P)
    np.testing.assert_allclose(forward_kinematics(a3, lengths), P, rtol=0, atol=1e-9)


def test_fk_outside_the_hull_flags_and_does_not_raise():
    """Issue #16: outside the exits' hull is no error (a suspended rig works there); the flag
    says where the pose is, and only a row that did not converge raises."""
    outside = np.array([[0.0, 0.0], [1200.0, 0.0]])
    lengths = inverse_kinematics(ANCHORS, outside)
    res = solve_forward_kinematics(ANCHORS, lengths)
    assert res.inside.tolist() == [True, False]
    np.testing.assert_allclose(res.position_mm[1], [1200.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(forward_kinematics(ANCHORS, lengths), outside, atol=1e-6)
    flagged = forward_kinematics(ANCHORS, lengths, flags=True)
    assert flagged.inside.tolist() == [True, False] and flagged.converged.all()


def test_fk_random_rigs_of_two_to_eight_cables_recover_every_pose():
    """On main 22 of 64 points on random 3- to 8-cable rigs were refused (outside the hull, 0 mm
    residual). Now every consistent pose, inside the hull or not, is recovered to 1e-6 mm, and
    the two-cable rig returns the intersection below its exits (the hanging one)."""
    rng = np.random.default_rng(16)
    refused = 0
    for trial in range(64):
        m = int(rng.integers(2, 9))
        a = rng.uniform(-1000.0, 1000.0, (m, 2))
        if m == 2:
            a = np.array([[-rng.uniform(200, 1000), 800.0], [rng.uniform(200, 1000), 800.0]])
            P = np.array([[rng.uniform(-500, 500), rng.uniform(-900, 500)]])
        else:
            P = rng.uniform(-1500.0, 1500.0, (1, 2))
        res = forward_kinematics(a, inverse_kinematics(a, P), flags=True)
        refused += int(not res.converged[0])
        np.testing.assert_allclose(res.position_mm, P, atol=1e-6, err_msg=f"trial {trial}, m={m}")
    assert refused == 0


def test_fk_rejects_bad_lengths():
    with pytest.raises(ValueError, match="shape"):
        forward_kinematics(ANCHORS, np.ones((3, 5)))
    with pytest.raises(ValueError, match="row 2"):
        forward_kinematics(ANCHORS, [[1000.0] * 4, [np.nan] * 4])


@settings(max_examples=15, deadline=None)
@given(
    n=st.integers(1, 40),
    m=st.integers(3, 7),
    seed=st.integers(0, 2**31 - 1),
)
def test_property_shapes_and_batching(n, m, seed):
    rng = np.random.default_rng(seed)
    a = random_anchors(rng, m)
    P = points_inside(rng, a, n)
    L = inverse_kinematics(a, P)
    J = jacobian(a, P)
    Jm = error_jacobian(a, P)
    assert L.shape == (n, m) and J.shape == (n, m, 2) and Jm.shape == (n, 2, 3 * m)
    np.testing.assert_allclose(np.linalg.norm(J, axis=2), 1.0, atol=1e-12)
    # batching: row k of the batch equals the single-point call
    k = int(rng.integers(n))
    np.testing.assert_allclose(L[k], inverse_kinematics(a, P[k])[0], rtol=0, atol=0)
    np.testing.assert_allclose(Jm[k], error_jacobian(a, P[k : k + 1])[0], rtol=0, atol=1e-15)
    Pf = forward_kinematics(a, L)
    assert Pf.shape == (n, 2)
    np.testing.assert_allclose(Pf, P, rtol=0, atol=1e-9)
    np.testing.assert_allclose(forward_kinematics(a, L[k])[0], Pf[k], rtol=0, atol=1e-10)


def test_fk_of_two_exits_returns_the_hanging_intersection():
    """Two exits not exactly level: the circles meet twice, above and below the exits' line,
    both with a 0 mm residual; FK returns the lower one (where a suspended mass hangs)."""
    a = np.array([[-752.1, 1051.3], [748.4, 1049.2]])
    P = np.array([[-208.0, 208.0], [0.0, 0.0], [150.0, -300.0], [600.0, 900.0]])
    res = forward_kinematics(a, inverse_kinematics(a, P), flags=True)
    np.testing.assert_allclose(res.position_mm, P, atol=1e-6)
    assert not res.inside.any()
