"""3-DOF platform kinematics and the wrench-feasible workspace, against independent computations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog

from cdpm_env.model import platform
from cdpm_env.model.mechanism import GRAVITY_M_S2
from cdpm_env.model.workspace import wrench_feasible, zonotope_test

ANCHORS = np.array([[-750.0, 1050.0], [750.0, 1050.0], [750.0, -1050.0], [-750.0, -1050.0]])
# a rectangular 100 x 60 mm platform, cables crossed as on many planar rigs
ATTACH = np.array([[-50.0, 30.0], [50.0, 30.0], [50.0, -30.0], [-50.0, -30.0]])


def _random_poses(rng, n):
    return np.column_stack([rng.uniform(-400, 400, n), rng.uniform(-600, 600, n),
                            rng.uniform(-0.4, 0.4, n)])


def test_inverse_kinematics_is_the_vector_closure():
    rng = np.random.default_rng(1)
    X = _random_poses(rng, 20)
    got = platform.inverse_kinematics(ANCHORS, X, ATTACH)
    for k, (x, y, phi) in enumerate(X):
        R = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
        want = [np.linalg.norm(a - (np.array([x, y]) + R @ b)) for a, b in zip(ANCHORS, ATTACH)]
        np.testing.assert_allclose(got[k], want, rtol=0, atol=1e-9)


def test_jacobian_against_finite_differences():
    rng = np.random.default_rng(2)
    X = _random_poses(rng, 10)
    J = platform.jacobian(ANCHORS, X, ATTACH)
    h = np.array([1e-4, 1e-4, 1e-7])
    for c in range(3):
        dX = np.zeros(3)
        dX[c] = h[c]
        fd = (platform.inverse_kinematics(ANCHORS, X + dX, ATTACH)
              - platform.inverse_kinematics(ANCHORS, X - dX, ATTACH)) / (2 * h[c])
        np.testing.assert_allclose(-J[:, :, c], fd, rtol=1e-6, atol=1e-6)  # l_dot = -J X_dot


def test_zero_attachments_reduce_to_the_point_mass():
    from cdpm_env.model import kinematics

    rng = np.random.default_rng(3)
    X = _random_poses(rng, 8)
    zero = np.zeros_like(ATTACH)
    np.testing.assert_array_equal(platform.inverse_kinematics(ANCHORS, X, zero),
                                  kinematics.inverse_kinematics(ANCHORS, X[:, :2]))
    J = platform.jacobian(ANCHORS, X, zero)
    np.testing.assert_array_equal(J[..., :2], kinematics.jacobian(ANCHORS, X[:, :2]))
    assert np.all(J[..., 2] == 0)


def test_forward_kinematics_recovers_the_pose():
    rng = np.random.default_rng(4)
    X = _random_poses(rng, 30)
    res = platform.solve_forward_kinematics(ANCHORS, platform.inverse_kinematics(ANCHORS, X, ATTACH),
                                            ATTACH)
    assert res.converged.all() and res.inside.all()
    np.testing.assert_allclose(res.pose, X, atol=1e-7)


def test_error_jacobian_predicts_the_pose_error_to_first_order():
    rng = np.random.default_rng(5)
    X = _random_poses(rng, 6)
    m = ANCHORS.shape[0]
    direction = rng.normal(0, 1, 5 * m)  # da (world), db (platform), dl (mm)
    l_cmd = platform.inverse_kinematics(ANCHORS, X, ATTACH)
    misfit = []
    for size in (1e-2, 1e-3):
        p = size * direction
        da, db, dl = p[: 2 * m].reshape(m, 2), p[2 * m : 4 * m].reshape(m, 2), p[4 * m :]
        # the real machine has a + da, b + db and cables dl longer than commanded
        true = platform.solve_forward_kinematics(ANCHORS + da, l_cmd + dl, ATTACH + db, X0=X)
        assert true.converged.all()
        dX = np.einsum("nij,j->ni", platform.error_jacobian(ANCHORS, X, ATTACH), p)
        misfit.append(np.abs(true.pose - X - dX).max() / np.abs(dX).max())
    # what the linear model misses is second order: relative to dX it shrinks like the errors
    assert misfit[0] < 1e-3 and misfit[1] < misfit[0] / 8


@pytest.mark.parametrize("bad, match", [
    (np.zeros((3, 2)), r"attachments_mm must have shape \(4, 2\)"),
    (np.array([[0.0, 0.0]] * 3 + [[np.nan, 0.0]]), "attachments_mm row 4 is not finite"),
])
def test_bad_attachments_are_refused_naming_the_field(bad, match):
    with pytest.raises(ValueError, match=match):
        platform.inverse_kinematics(ANCHORS, np.zeros((1, 3)), bad)


def test_non_finite_phi_is_refused():
    with pytest.raises(ValueError, match=r"poses row 2 is not finite \(phi\)"):
        platform.inverse_kinematics(ANCHORS, [[0.0, 0.0, 0.0], [0.0, 0.0, np.inf]], ATTACH)


# ---------------------------------------------------------------------------------- workspace


def _lp_feasible(W, q, lo, hi):
    out = linprog(np.zeros(W.shape[1]), A_eq=W, b_eq=q, bounds=list(zip(lo, hi)), method="highs")
    return out.status == 0


def test_zonotope_test_agrees_with_a_linear_program_on_random_rigs():
    rng = np.random.default_rng(6)
    checked = 0
    for trial in range(40):
        m = int(rng.integers(3, 9))
        ang = np.sort(rng.uniform(0, 2 * np.pi, m))
        anchors = np.column_stack([1000 * np.cos(ang), 800 * np.sin(ang)])
        pts = rng.uniform(-700, 700, (20, 2))
        lo, hi = rng.uniform(0, 5, m), rng.uniform(20, 80, m)
        res = wrench_feasible(anchors, pts, 1.5, lo, hi)
        W = np.swapaxes(-(pts[:, None, :] - anchors[None]) / np.linalg.norm(
            pts[:, None, :] - anchors[None], axis=-1, keepdims=True), 1, 2)
        for k in range(len(pts)):
            if abs(res.margin_N[k]) < 1e-6:
                continue  # on the boundary both answers are round-off
            assert res.feasible[k] == _lp_feasible(W[k], [0, 1.5 * GRAVITY_M_S2], lo, hi), (trial, k)
            checked += 1
    assert checked > 600


def test_platform_zonotope_agrees_with_a_linear_program():
    rng = np.random.default_rng(7)
    X = _random_poses(rng, 200)
    res = wrench_feasible(ANCHORS, X, 0.5, 1.0, 60.0, attachments_mm=ATTACH)
    W = platform.wrench_matrix(ANCHORS, X, ATTACH)
    q = [0.0, 0.5 * GRAVITY_M_S2, 0.0]
    agree = [res.feasible[k] == _lp_feasible(W[k], q, [1.0] * 4, [60.0] * 4) for k in range(200)]
    assert np.mean(agree) == 1.0
    assert 0 < res.feasible.sum() < 200  # the test is not trivially all-in or all-out


def test_two_cable_suspended_point_mass_by_hand():
    # cables at +-theta from the vertical, symmetric: t = m g / (2 cos theta) each
    anchors = np.array([[-500.0, 0.0], [500.0, 0.0]])
    depth = np.array([100.0, 500.0, 2000.0])
    pts = np.column_stack([np.zeros(3), -depth])
    mass = 2.0
    t_hand = mass * GRAVITY_M_S2 / (2 * depth / np.hypot(500.0, depth))
    for t_max in (5.0, 12.0, 60.0):
        res = wrench_feasible(anchors, pts, mass, 0.0, t_max)
        np.testing.assert_array_equal(res.feasible, t_hand <= t_max)
    # above the exits no tension can hold it up
    assert not wrench_feasible(anchors, [[0.0, 100.0]], mass, 0.0, 1e6).feasible[0]


def test_capacity_margin_is_the_distance_to_the_boundary_for_one_generator_pair():
    # two orthogonal unit cables: the zonotope is the box [lo, hi]^2; margin = distance of q to it
    W = np.array([[[1.0, 0.0], [0.0, 1.0]]])
    res = zonotope_test(W, [3.0, 7.0], 0.0, 10.0)
    assert res.feasible[0] and res.margin_N[0] == pytest.approx(3.0)
    res = zonotope_test(W, [3.0, 12.0], 0.0, 10.0)
    assert not res.feasible[0] and res.margin_N[0] == pytest.approx(-2.0)


def test_bad_limits_are_refused():
    # no upper limit is the cone test (every cable inf); a mix of inf and finite limits is refused
    with pytest.raises(ValueError, match="T_max_N must be finite"):
        wrench_feasible(ANCHORS, [[0.0, 0.0]], 0.3, 0.0, [np.inf, 10.0, 10.0, 10.0])
    with pytest.raises(ValueError, match="T_min_N must be finite"):
        wrench_feasible(ANCHORS, [[0.0, 0.0]], 0.3, np.nan, np.inf)
    with pytest.raises(ValueError, match="T_max_N must be >= T_min_N"):
        wrench_feasible(ANCHORS, [[0.0, 0.0]], 0.3, 10.0, 5.0)


def test_public_kinematics_take_attachments():
    from cdpm_env import kinematics

    X = np.array([[10.0, -20.0, 0.1]])
    np.testing.assert_array_equal(kinematics.inverse_kinematics(ANCHORS, X, attachments_mm=ATTACH),
                                  platform.inverse_kinematics(ANCHORS, X, ATTACH))
    assert kinematics.jacobian(ANCHORS, X, attachments_mm=ATTACH).shape == (1, 4, 3)


def test_a_pose_on_the_line_of_two_exits_is_singular():
    # both cables horizontal: they cannot hold any weight, whatever the tension limits
    res = wrench_feasible([[-500.0, 0.0], [500.0, 0.0]], [[0.0, 0.0]], 1.0, 0.0, 1e6)
    assert res.singular[0] and not res.feasible[0]


# ------------------------------------------------------------------------ platform statics


def _statics(mass=0.5, com=(0.0, 0.0), EA=5000.0):
    from cdpm_env.model.platform_statics import PlatformStatics

    return PlatformStatics(ANCHORS, ATTACH, EA, mass, com)


def test_platform_equilibrium_balances_forces_and_moments():
    rng = np.random.default_rng(8)
    X = _random_poses(rng, 50)
    st = _statics(mass=0.5, com=(5.0, -3.0))
    l0 = platform.inverse_kinematics(ANCHORS, X, ATTACH) * (1 - 20.0 / 5000.0)  # pretension rule
    eq = st.solve(l0)
    assert eq.converged.all()
    # the balance checked independently, cable by cable, with explicit cross products
    for k in range(0, 50, 7):
        x, y, phi = eq.pose[k]
        R = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
        force, moment = np.array([0.0, -0.5 * GRAVITY_M_S2]), 0.0
        rc = R @ np.array([5.0, -3.0])
        moment += rc[0] * force[1] - rc[1] * force[0]
        for a, b, L0 in zip(ANCHORS, ATTACH, l0[k]):
            r = R @ b
            vec = a - np.array([x, y]) - r
            lam = np.linalg.norm(vec)
            t = 5000.0 / L0 * max(lam - L0, 0.0)
            force = force + t * vec / lam
            moment += t * (r[0] * vec[1] - r[1] * vec[0]) / lam
        assert np.linalg.norm(force) < 1e-8 and abs(moment) < 1e-6


def test_two_cable_suspended_platform_against_a_hand_solution():
    # symmetric: exits (+-d, 0), attachments (+-b, 0), equal free lengths: phi = 0, x = 0 and the
    # depth h solves 2 k (lambda(h) - l0) cos(theta) = m g with lambda = sqrt((d - b)^2 + h^2)
    from scipy.optimize import brentq

    from cdpm_env.model.platform_statics import PlatformStatics

    d, b, EA, mass, l0 = 600.0, 80.0, 4000.0, 2.0, 700.0
    st = PlatformStatics([[-d, 0.0], [d, 0.0]], [[-b, 0.0], [b, 0.0]], EA, mass)
    k = EA / l0

    def balance(h):
        lam = np.hypot(d - b, h)
        return 2 * k * (lam - l0) * h / lam - mass * GRAVITY_M_S2

    h = brentq(balance, np.sqrt(l0**2 - (d - b) ** 2), 2 * l0)
    eq = st.solve([[l0, l0]], X0=[[5.0, -h + 10.0, 0.01]])
    assert eq.converged[0]
    np.testing.assert_allclose(eq.pose[0], [0.0, -h, 0.0], atol=1e-8)


def test_coincident_attachments_give_the_point_mass_equilibrium():
    from cdpm_env.model.platform_statics import PlatformStatics
    from cdpm_env.model.statics import solve_equilibrium

    rng = np.random.default_rng(9)
    P = rng.uniform(-300, 300, (10, 2))
    from cdpm_env.model import kinematics

    l0 = kinematics.inverse_kinematics(ANCHORS, P) * (1 - 20.0 / 5000.0)
    point = solve_equilibrium(ANCHORS, l0, 5000.0, np.array([0.0, -0.3 * GRAVITY_M_S2]))
    plat = PlatformStatics(ANCHORS, np.zeros((4, 2)), 5000.0, 0.3).solve(l0)
    assert plat.converged.all()
    np.testing.assert_allclose(plat.pose[:, :2], point.position_mm, atol=1e-8)
    np.testing.assert_allclose(plat.tensions_N, point.tensions_N, atol=1e-7)


def test_pymunk_platform_settles_onto_the_quasi_static_pose():
    from cdpm_env.sim.platform_dynamics import PlatformSimulator

    rng = np.random.default_rng(10)
    X = _random_poses(rng, 4) * np.array([0.5, 0.5, 0.5])
    l0 = platform.inverse_kinematics(ANCHORS, X, ATTACH) * (1 - 20.0 / 5000.0)
    static = _statics(mass=0.5).solve(l0)
    inertia = 0.5 * (100.0**2 + 60.0**2) / 12  # a 100 x 60 mm plate, kg mm^2
    sim = PlatformSimulator(ANCHORS, ATTACH, 5000.0, 0.5, inertia)
    sim.reset(X[0])
    res = sim.settle(l0, max_s=8.0)
    assert res.settled.all()
    assert np.abs(res.pose[:, :2] - static.pose[:, :2]).max() < 0.01  # mm
    assert np.degrees(np.abs(res.pose[:, 2] - static.pose[:, 2])).max() < 0.01
    np.testing.assert_allclose(res.tensions_N, static.tensions_N, atol=1e-3)
