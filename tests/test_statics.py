"""Cable geometry, the friction play operator and the quasi-static equilibrium."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

from cdpm_env.model.cables import PulleyLayout, cable_geometry
from cdpm_env.model.friction import PlayState, half_width_mm, play_operator
from cdpm_env.model.kinematics import inverse_kinematics
from cdpm_env.model.mechanism import GRAVITY_M_S2, li2023
from cdpm_env.model.statics import solve_equilibrium, trilateration

MECH = li2023()
W = MECH.weight_N


def random_points(n, seed=0, half=(600.0, 900.0)):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-half[0], half[0], n), rng.uniform(-half[1], half[1], n)])


# -- cables -----------------------------------------------------------------------------------
def test_radius_zero_reduces_exactly_to_eq1():
    P = random_points(200)
    lam, u, t = cable_geometry(MECH.anchors_mm, P)
    L = MECH.anchors_mm[None] - P[:, None]
    np.testing.assert_array_equal(lam, inverse_kinematics(MECH.anchors_mm, P))
    np.testing.assert_array_equal(t, lam)
    np.testing.assert_allclose(u, L / np.linalg.norm(L, axis=2)[..., None], rtol=0, atol=1e-15)
    lam_r, _, _ = cable_geometry({"anchors_mm": MECH.anchors_mm, "pulley_radius_mm": 0.0}, P)
    np.testing.assert_array_equal(lam_r, lam)


@pytest.mark.parametrize("r", [5.0, 40.0])
def test_radius_gradient_and_hessian_match_finite_differences(r):
    lay = PulleyLayout.build(MECH.anchors_mm, r)
    P = random_points(50, seed=1)
    _, u, t = cable_geometry(lay, P)
    h = 1e-4
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        lp, up, _ = cable_geometry(lay, P + e)
        lm, um, _ = cable_geometry(lay, P - e)
        np.testing.assert_allclose((lp - lm) / (2 * h), -u[..., k], atol=1e-7)
        hess_col = -(up - um) / (2 * h)  # d(grad lambda)/dP_k = -du/dP_k
        expect = (np.eye(2)[k] - u * u[..., k : k + 1]) / t[..., None]
        np.testing.assert_allclose(hess_col, expect, atol=1e-9)
    # home pose: tangent point == nominal exit point, length == Eq. 1
    lam0, _, t0 = cable_geometry(lay, np.zeros((1, 2)))
    np.testing.assert_allclose(lam0[0], np.hypot(*MECH.anchors_mm.T), rtol=0, atol=1e-9)
    np.testing.assert_allclose(t0[0], np.hypot(*MECH.anchors_mm.T), rtol=0, atol=1e-9)


def test_radius_wrap_term_is_the_arc():
    # moving P round a circle about the pulley centre keeps the tangent length and changes
    # lambda by r * (change of wrap angle)
    r = 30.0
    lay = PulleyLayout.build(MECH.anchors_mm, r)
    C = lay.centres_mm[0]
    d = np.hypot(*(C - 0.0))
    ang = np.arctan2(-C[1], -C[0]) + np.array([0.0, 0.05])
    P = C + d * np.column_stack([np.cos(ang), np.sin(ang)])
    lam, _, t = cable_geometry(lay, P)
    assert t[1, 0] == pytest.approx(t[0, 0], abs=1e-9)
    assert abs(lam[1, 0] - lam[0, 0]) == pytest.approx(r * 0.05, rel=1e-9)


# -- friction ---------------------------------------------------------------------------------
def play_reference(c, b, d0, c0):
    out = []
    d, last = d0, c0
    for ck in c:
        d = min(max(d - (ck - last), -b), b)
        last = ck
        out.append(d)
    return np.array(out)


commands = st.lists(st.floats(900.0, 1400.0), min_size=1, max_size=30)


@settings(max_examples=60, deadline=None)
@given(commands, st.floats(0.0, 2.0))
def test_play_operator_bounds_and_reference(cs, b):
    c = np.column_stack([cs, cs[::-1], np.full(len(cs), 1000.0)])
    bw = np.array([b, 0.5 * b, b])
    state = PlayState(np.zeros(3), np.full(3, 1100.0))
    delta, new = play_operator(c, bw, state)
    assert np.all(np.abs(delta) <= bw)
    for j in range(3):
        np.testing.assert_allclose(delta[:, j], play_reference(c[:, j], bw[j], 0.0, 1100.0),
                                   rtol=0, atol=1e-9)
    np.testing.assert_array_equal(new.delta_mm, delta[-1])
    np.testing.assert_array_equal(new.last_command_mm, c[-1])
    np.testing.assert_array_equal(state.delta_mm, 0.0)  # input state untouched


@settings(max_examples=30, deadline=None)
@given(commands)
def test_play_operator_zero_width_is_identity(cs):
    c = np.column_stack([cs] * 4)
    delta, _ = play_operator(c, np.zeros(4), PlayState.at(np.full(4, 1000.0)))
    np.testing.assert_array_equal(delta, 0.0)


def test_play_operator_monotone_reaches_bounds_after_2b():
    b = np.array([0.24, 0.5, 1.0, 0.1])
    state = PlayState(b.copy(), np.full(4, 1000.0))  # start at the opposite bound
    c = 1000.0 + np.linspace(0, 2.0, 201)[:, None] * np.ones(4)  # pay out 2 mm
    delta, st_ = play_operator(c, b, state)
    for j in range(4):
        k = int(np.searchsorted(c[:, j] - 1000.0, 2 * b[j] - 1e-12))
        assert np.all(delta[k:, j] == pytest.approx(-b[j], abs=1e-12))
        assert np.all(delta[:k, j] > -b[j] + 1e-12)
    delta2, _ = play_operator(c[::-1], b, st_)  # reel back in
    np.testing.assert_allclose(delta2[-1], b, atol=1e-12)
    np.testing.assert_allclose(half_width_mm(2.0, 600.0, 5000.0), 0.24)


def test_play_operator_rejects_bad_shapes():
    with pytest.raises(ValueError, match="shape"):
        play_operator(np.ones((3, 2)), np.zeros(4), PlayState.at(np.ones(4)))


# -- statics ----------------------------------------------------------------------------------
def truth_problem(n, seed=0):
    rng = np.random.default_rng(seed)
    P = random_points(n, seed)
    a = MECH.anchors_mm + rng.normal(0, 3, (4, 2))
    EA = 5000.0 * (1 + 0.05 * rng.standard_normal(4))
    l0 = MECH.command_from_geometric(inverse_kinematics(MECH.anchors_mm, P)) + rng.normal(0, 3, 4)
    return a, l0, EA, P


def independent_residual(a, l0, EA, P):
    L = a[None] - P[:, None]  # (n, m, 2)
    d = np.sqrt((L**2).sum(axis=2))
    T = EA / l0 * np.clip(d - l0, 0, None)
    F = (T[..., None] * L / d[..., None]).sum(axis=1) + W
    return np.sqrt((F**2).sum(axis=1)), T


def test_force_balance_to_1e9_N():
    a, l0, EA, _ = truth_problem(3000)
    eq = solve_equilibrium(a, l0, EA, W)
    assert eq.converged.all()
    res, T = independent_residual(a, l0, EA, eq.position_mm)
    assert res.max() < 1e-9
    np.testing.assert_allclose(eq.tensions_N, T, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(eq.slack, T == 0)
    assert np.all(np.isfinite(eq.position_mm))
    assert eq.residual_N.max() < 1e-9


def test_single_point_is_the_batch_case():
    a, l0, EA, _ = truth_problem(10)
    eq = solve_equilibrium(a, l0, EA, W)
    one = solve_equilibrium(a, l0[3], EA, W)
    np.testing.assert_allclose(one.position_mm[0], eq.position_mm[3], atol=1e-9)


def test_symmetric_rig_sag_closed_form():
    A, B, EA, mass = 700.0, 900.0, 3000.0, 0.5
    anchors = np.array([[-A, B], [A, B], [A, -B], [-A, -B]])
    l0 = np.hypot(A, B) - 4.0
    Wy = mass * GRAVITY_M_S2

    def fy(s):  # net upward force at (0, -s)
        lt, lb = np.hypot(A, B + s), np.hypot(A, B - s)
        Tt, Tb = EA / l0 * (lt - l0), EA / l0 * (lb - l0)
        return 2 * Tt * (B + s) / lt + 2 * Tb * (s - B) / lb - Wy

    sag = brentq(fy, 0.0, 5.0, xtol=1e-14, rtol=1e-15)
    eq = solve_equilibrium(anchors, np.full((1, 4), l0), EA, [0.0, -Wy])
    assert eq.converged.all()
    assert abs(eq.position_mm[0, 0]) < 1e-9
    assert eq.position_mm[0, 1] == pytest.approx(-sag, abs=1e-6)
    assert sag > 0.1  # a real sag, not a trivial test


def test_pendulum_one_taut_cable_regularised():
    # only cable 0 can be taut: the mass hangs straight below exit point 0 with stretch W l0/EA
    a = MECH.anchors_mm
    l0 = np.array([[1000.0, 5000.0, 5000.0, 5000.0]])
    eq = solve_equilibrium(a, l0, 5000.0, W)
    assert eq.converged.all()
    np.testing.assert_array_equal(eq.slack[0], [False, True, True, True])
    Wy = -W[1]
    expect = a[0] - [0.0, 1000.0 * (1 + Wy / 5000.0)]
    np.testing.assert_allclose(eq.position_mm[0], expect, atol=1e-6)
    assert eq.tensions_N[0, 0] == pytest.approx(Wy, abs=1e-9)


def test_partly_slack_and_all_slack_never_nan():
    a, l0, EA, _ = truth_problem(4, seed=3)
    l0 = l0.copy()
    l0[0, 2:] += 50.0  # bottom cables slack: hangs from the top ones
    l0[1] *= 3.0  # every cable far too long: falls out of the frame
    eq = solve_equilibrium(a, l0, EA, W)
    assert np.all(np.isfinite(eq.position_mm)) and np.all(np.isfinite(eq.tensions_N))
    assert eq.converged[0] and eq.slack[0, 2:].all() and not eq.slack[0, :2].any()
    res, _ = independent_residual(a, l0, EA, eq.position_mm)
    assert res[0] < 1e-9
    assert eq.position_mm[1, 1] < -1050.0  # hangs below the frame (the rig reports it)


def test_pulley_radius_equilibrium_balances_forces():
    a, l0, EA, _ = truth_problem(500, seed=2)
    eq = solve_equilibrium(a, l0, EA, W, pulley_radius_mm=25.0)
    assert eq.converged.all()
    lam, u, _ = cable_geometry(PulleyLayout.build(a, 25.0), eq.position_mm)
    T = EA / l0 * np.clip(lam - l0, 0, None)
    F = np.einsum("nm,nmk->nk", T, u) + W
    assert np.abs(F).max() < 1e-9


def test_stiff_cables_converge_at_the_float_floor():
    a, l0, _, _ = truth_problem(200, seed=4)
    eq = solve_equilibrium(a, l0, 1e9, W)
    assert eq.converged.all()
    np.testing.assert_allclose(eq.position_mm, solve_equilibrium(a, l0, 1e9, W,
                               P0=eq.position_mm + 0.1).position_mm, atol=1e-9)


def test_trilateration_exact_for_rigid_lengths():
    P = random_points(100)
    np.testing.assert_allclose(trilateration(MECH.anchors_mm,
                                             inverse_kinematics(MECH.anchors_mm, P)), P, atol=1e-9)


def test_bad_free_lengths_raise():
    with pytest.raises(ValueError, match="row 2"):
        solve_equilibrium(MECH.anchors_mm, [[1e3] * 4, [np.nan, 1, 1, 1]], 5000.0, W)
    with pytest.raises(ValueError, match="shape"):
        solve_equilibrium(MECH.anchors_mm, np.ones((2, 3)), 5000.0, W)
    with pytest.raises(ValueError, match="non-positive"):
        solve_equilibrium(MECH.anchors_mm, [[1e3, 1e3, -1.0, 1e3]], 5000.0, W)
