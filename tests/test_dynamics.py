"""The pymunk fidelity (cdpm_env.sim.dynamics): rest = quasi-static equilibrium, conservation,
friction hysteresis, determinism and pickling. Every expected number is computed here
independently (scipy root of the force balance, a scalar symmetric solve, the play recurrence
written out), not with the simulator's own helpers."""

from __future__ import annotations

import pickle
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.optimize import brentq, root

from cdpm_env.model.mechanism import GRAVITY_M_S2, li2023
from cdpm_env.sim.dynamics import DynamicSimulator

MECH = li2023()
MASS = MECH.mass_kg
WEIGHT = np.array([0.0, -MASS * GRAVITY_M_S2])


def make_truth(seed=None, friction=0.0, drive=600.0, radius=0.0, damping=0.03, EA=5000.0):
    """A li2023-like truth (duck-typed, independent of scenario.py)."""
    m = MECH.m
    if seed is None:
        da, dl = np.zeros((m, 2)), np.zeros(m)
    else:
        rng = np.random.default_rng(seed)
        da, dl = 3.0 * rng.standard_normal((m, 2)), 3.0 * rng.standard_normal(m)
    return SimpleNamespace(
        anchors_mm=MECH.anchors_mm + da,
        zero_length_mm=dl,
        EA_N=np.full(m, EA),
        friction_N=np.full(m, friction),
        drive_segment_mm=drive,
        pulley_radius_mm=radius,
        damping_N_s_per_mm=damping,
    )


def nominal_commands(P):
    """The controller's commands for targets P (n, 2): pretension rule on the nominal geometry."""
    P = np.atleast_2d(P)
    d = MECH.anchors_mm[None, :, :] - P[:, None, :]
    L = np.hypot(d[..., 0], d[..., 1])
    return L * (1.0 - MECH.pretension_N / MECH.cable_EA_N)


def equilibrium(anchors, l0, EA, weight=WEIGHT, P0=(0.0, 0.0), geometry=None):
    """Independent solve of sum_i T_i u_i + W = 0, T_i = EA/l0 max(0, lambda - l0)."""

    def geo(P):
        if geometry is not None:
            lam, u, _ = geometry(P)
            return lam, u
        d = anchors - P
        lam = np.hypot(d[:, 0], d[:, 1])
        return lam, d / lam[:, None]

    def force(P):
        lam, u = geo(P)
        T = EA / l0 * np.maximum(lam - l0, 0.0)
        return T @ u + weight

    sol = root(force, np.asarray(P0, dtype=float), method="hybr", tol=1e-14)
    assert np.max(np.abs(force(sol.x))) < 1e-6  # N; the stiffness is >= 1 N/mm
    return sol.x


def play(commands, b, delta0=0.0):
    """The rig contract's play recurrence, written out (first command: no previous one)."""
    commands = np.asarray(commands, dtype=float)
    delta = np.full(commands.shape[1], delta0, dtype=float)
    for k in range(1, commands.shape[0]):
        delta = np.clip(delta - (commands[k] - commands[k - 1]), -b, b)
    return delta


def test_rest_equals_equilibrium_at_20_random_points():
    truth = make_truth(seed=7)
    sim = DynamicSimulator(truth, MASS)
    rng = np.random.default_rng(1)
    P = np.column_stack([rng.uniform(-450, 450, 20), rng.uniform(-650, 650, 20)])
    c = nominal_commands(P)
    res = sim.settle(c, max_s=3.0, tol_mm=1e-5, ramp_s=0.1)
    assert res.settled.all()
    for k in range(20):
        l0 = c[k] + truth.zero_length_mm
        exp = equilibrium(truth.anchors_mm, l0, truth.EA_N, P0=P[k])
        assert np.hypot(*(res.position_mm[k] - exp)) < 0.01
        np.testing.assert_allclose(res.free_length_mm[k], l0, rtol=0, atol=1e-12)
    # the errors are real: the rig misses the targets by millimetres
    assert np.median(np.hypot(*(res.position_mm - P).T)) > 1.0


def test_rest_equals_statics_solve_equilibrium():
    statics = pytest.importorskip("cdpm_env.model.statics")
    truth = make_truth(seed=11)
    sim = DynamicSimulator(truth, MASS)
    rng = np.random.default_rng(2)
    P = np.column_stack([rng.uniform(-450, 450, 20), rng.uniform(-650, 650, 20)])
    c = nominal_commands(P)
    res = sim.settle(c, max_s=3.0, tol_mm=1e-5, ramp_s=0.1)
    eq = statics.solve_equilibrium(truth.anchors_mm, c + truth.zero_length_mm, truth.EA_N, WEIGHT)
    assert np.all(eq.converged)
    err = np.hypot(*(res.position_mm - eq.position_mm).T)
    assert err.max() < 0.01
    np.testing.assert_allclose(res.tensions_N, eq.tensions_N, atol=1e-3)


def test_symmetric_centre_sag_scalar_check():
    truth = make_truth()
    sim = DynamicSimulator(truth, MASS)
    c = nominal_commands([0.0, 0.0])[0]
    res = sim.settle(c, tol_mm=1e-6)
    a = MECH.anchors_mm

    def fy(y):  # by symmetry x = 0; vertical force balance as a scalar equation
        d = a - np.array([0.0, y])
        lam = np.hypot(d[:, 0], d[:, 1])
        T = 5000.0 / c * np.maximum(lam - c, 0.0)
        return np.sum(T * d[:, 1] / lam) - MASS * GRAVITY_M_S2

    y = brentq(fy, -10.0, 10.0, xtol=1e-14)
    assert abs(res.position_mm[0, 0]) < 1e-9
    assert abs(res.position_mm[0, 1] - y) < 1e-4
    assert y < -0.1  # gravity sags it


def test_settles_well_under_a_second():
    sim = DynamicSimulator(make_truth(seed=3), MASS)
    c = nominal_commands([[0.0, 0.0], [100.0, -150.0], [-300.0, 400.0]])
    res = sim.settle(c, max_s=2.0, tol_mm=1e-3)
    assert res.settled.all()
    assert res.settle_time_s.max() < 0.5


def test_energy_conserved_without_damping():
    truth = make_truth()
    sim = DynamicSimulator(truth, MASS, damping_N_s_per_mm=0.0, gravity=False)
    c = nominal_commands([0.0, 0.0])[0]
    sim.reset(position_mm=(4.0, -3.0), command_mm=c)  # equilibrium (no gravity) is the centre
    res = sim.run(np.repeat(c[None], 1000, axis=0), period_s=1e-3)
    x, v = res.position_mm, res.velocity_mm_s
    d = truth.anchors_mm[None] - x[:, None]
    lam = np.hypot(d[..., 0], d[..., 1])
    elastic = 0.5 * 5000.0 / c * np.maximum(lam - c, 0.0) ** 2  # N mm
    E = 0.5 * MASS * np.sum(v**2, axis=1) * 1e-3 + elastic.sum(axis=1)  # N mm
    d0 = truth.anchors_mm - np.array([4.0, -3.0])
    E0 = np.sum(0.5 * 5000.0 / c * np.maximum(np.hypot(d0[:, 0], d0[:, 1]) - c, 0.0) ** 2)
    for axis, a0 in ((0, 4.0), (1, 3.0)):  # each mode keeps its amplitude
        first, last = np.abs(x[:100, axis]).max(), np.abs(x[-100:, axis]).max()
        assert first > 0.98 * a0
        assert abs(last / first - 1.0) < 0.01
    # (modified) energy of the symplectic integrator: bounded, no drift
    assert abs(E[-100:].mean() / E[:100].mean() - 1.0) < 1e-3
    assert np.max(np.abs(E / E0 - 1.0)) < 0.05


def test_damping_decays_the_oscillation():
    truth = make_truth()
    sim = DynamicSimulator(truth, MASS, gravity=False)
    c = nominal_commands([0.0, 0.0])[0]
    sim.reset(position_mm=(4.0, -3.0), command_mm=c)
    res = sim.run(np.repeat(c[None], 300, axis=0), period_s=1e-3)
    amp = np.hypot(*res.position_mm.T)
    assert amp[-50:].max() < 1e-3 * 5.0


@pytest.mark.parametrize("friction", [2.0])
def test_friction_hysteresis_two_directions(friction):
    truth = make_truth(seed=5, friction=friction, drive=1500.0)
    b = truth.friction_N * truth.drive_segment_mm / truth.EA_N  # 0.6 mm
    home = nominal_commands([0.0, 0.0])[0]
    target = np.array([60.0, 40.0])
    c_t = nominal_commands(target)[0]
    out = {}
    for name, via in (("left", target - [60.0, 0.0]), ("right", target + [60.0, 0.0])):
        sim = DynamicSimulator(truth, MASS)
        sim.reset(command_mm=home)
        c_via = nominal_commands(via)[0]
        res = sim.settle([c_via, c_t], max_s=3.0, tol_mm=1e-5, ramp_s=0.2)
        assert res.settled.all()
        # ramps are monotone per cable, so the recurrence on the corner commands is exact
        delta = play(np.stack([home, c_via, c_t]), b)
        np.testing.assert_allclose(sim.friction_state.delta_mm, delta, atol=1e-9)
        l0 = c_t + truth.zero_length_mm + delta
        np.testing.assert_allclose(res.free_length_mm[1], l0, atol=1e-9)
        exp = equilibrium(truth.anchors_mm, l0, truth.EA_N, P0=target)
        assert np.hypot(*(res.position_mm[1] - exp)) < 0.01
        out[name] = res.position_mm[1]
    # two directions, two rest positions
    assert np.hypot(*(out["left"] - out["right"])) > 0.2


def test_friction_matches_friction_module():
    friction = pytest.importorskip("cdpm_env.model.friction")
    truth = make_truth(seed=5, friction=2.0, drive=1500.0)
    b = truth.friction_N * truth.drive_segment_mm / truth.EA_N
    home = nominal_commands([0.0, 0.0])[0]
    t = np.arange(0.0, 0.5 + 1e-9, 0.05)
    P = np.column_stack([200 * np.sin(0.8 * np.pi * t), 200 * np.cos(0.8 * np.pi * t)])
    c = nominal_commands(P)
    sim = DynamicSimulator(truth, MASS)
    sim.reset(command_mm=home)
    sim.run(c, period_s=0.05)
    # the simulator saw every 1 ms substep of the linear ramps; the module sees the same samples
    fine = np.concatenate(
        [home[None]]
        + [
            prev + (nxt - prev) * (np.arange(1, 51)[:, None] / 50)
            for prev, nxt in zip(np.vstack([home, c[:-1]]), c)
        ]
    )
    delta, _ = friction.play_operator(fine[1:], b, friction.PlayState.at(home))
    np.testing.assert_allclose(sim.friction_state.delta_mm, delta[-1], atol=1e-9)
    assert np.any(np.abs(delta[-1]) > 0.5 * b)  # friction actually engaged


def test_pulley_radius_geometry_and_rest():
    cables = pytest.importorskip("cdpm_env.model.cables")
    truth = make_truth(seed=9, radius=25.0)
    sim = DynamicSimulator(truth, MASS)
    rng = np.random.default_rng(4)
    P = np.column_stack([rng.uniform(-400, 400, 8), rng.uniform(-600, 600, 8)])
    lam_ref, u_ref, t_ref = cables.cable_geometry(truth, P)
    for k in range(P.shape[0]):
        lam, ux, uy, t = sim.forces.geometry(*P[k])
        np.testing.assert_allclose(lam, lam_ref[k], rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.column_stack([ux, uy]), u_ref[k], rtol=0, atol=1e-12)
        np.testing.assert_allclose(t, t_ref[k], rtol=0, atol=1e-9)
    c = nominal_commands(P[:4])
    res = sim.settle(c, max_s=3.0, tol_mm=1e-5, ramp_s=0.1)
    for k in range(4):
        exp = equilibrium(
            truth.anchors_mm,
            c[k] + truth.zero_length_mm,
            truth.EA_N,
            P0=P[k],
            geometry=lambda Q: tuple(a[0] for a in cables.cable_geometry(truth, Q[None])),
        )
        assert np.hypot(*(res.position_mm[k] - exp)) < 0.01
    # the radius changes the rest position measurably w.r.t. a point exit
    flat = DynamicSimulator(make_truth(seed=9), MASS).settle(c[:1], tol_mm=1e-5)
    assert np.hypot(*(flat.position_mm[0] - res.position_mm[0])) > 0.01


def _circle(n=20):
    t = np.arange(n) * 0.05
    P = np.column_stack([200 * np.sin(0.8 * np.pi * t), 200 * np.cos(0.8 * np.pi * t)])
    return nominal_commands(P)


def test_deterministic_bit_identical():
    c = _circle()
    runs = []
    for _ in range(2):
        sim = DynamicSimulator(make_truth(seed=2, friction=2.0), MASS)
        sim.reset(command_mm=nominal_commands([0.0, 0.0])[0])
        runs.append(sim.run(c, period_s=0.05))
    assert np.array_equal(runs[0].position_mm, runs[1].position_mm)
    assert np.array_equal(runs[0].tensions_N, runs[1].tensions_N)


def test_pickle_mid_run_continues_identically():
    c = _circle()
    sim = DynamicSimulator(make_truth(seed=2, friction=2.0), MASS)
    sim.reset(command_mm=nominal_commands([0.0, 0.0])[0])
    sim.run(c[:8], period_s=0.05)
    clone = pickle.loads(pickle.dumps(sim))
    assert clone.body.velocity_func is clone.forces
    a = sim.run(c[8:], period_s=0.05)
    b = clone.run(c[8:], period_s=0.05)
    for field in ("position_mm", "velocity_mm_s", "tensions_N", "free_length_mm", "time_s"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert np.array_equal(sim.friction_state.delta_mm, clone.friction_state.delta_mm)


def test_run_tracks_circle_and_reports_tension():
    c = _circle(51)
    truth = make_truth()
    sim = DynamicSimulator(truth, MASS)
    sim.reset(command_mm=c[0])
    sim.settle(c[:1])
    res = sim.run(c, period_s=0.05)
    assert res.position_mm.shape == (51, 2) and res.tensions_N.shape == (51, 4)
    assert np.isclose(res.time_s[-1] - res.time_s[0], 50 * 0.05)
    t = np.arange(51) * 0.05
    P = np.column_stack([200 * np.sin(0.8 * np.pi * t), 200 * np.cos(0.8 * np.pi * t)])
    err = np.hypot(*(res.position_mm - P).T)
    assert err.max() < 5.0  # a perfect rig follows within the dynamic lag + sag
    assert not res.slack.any() and np.all(res.tensions_N > 5.0)


def test_slack_cable_is_reported():
    sim = DynamicSimulator(make_truth(), MASS)
    c = nominal_commands([0.0, 0.0])[0].copy()
    c[3] += 30.0  # bottom-left cable paid out far too long
    res = sim.settle(c, tol_mm=1e-4)
    assert res.slack[0, 3] and res.tensions_N[0, 3] == 0.0
    assert not res.slack[0, :3].any()


def test_stiff_cables_substep_and_stay_stable():
    truth = make_truth(EA=1e9)
    sim = DynamicSimulator(truth, MASS)
    assert sim.n_inner > 1
    c = np.hypot(*(MECH.anchors_mm).T) * (1 - 20.0 / 1e9)
    res = sim.settle(c[None], max_s=1.0, tol_mm=1e-4)
    exp = equilibrium(truth.anchors_mm, c, truth.EA_N)
    assert res.settled[0] and np.hypot(*(res.position_mm[0] - exp)) < 0.01


def test_bad_inputs_raise():
    sim = DynamicSimulator(make_truth(), MASS)
    with pytest.raises(ValueError):
        sim.run(np.zeros((3, 3)), period_s=0.05)
    with pytest.raises(ValueError):
        sim.run(nominal_commands([0.0, 0.0]), period_s=0.0505)
    with pytest.raises(ValueError):
        DynamicSimulator(make_truth(), -1.0)


def test_with_scenario_truth():
    scenario = pytest.importorskip("cdpm_env.sim.scenario")
    # the shipped file by path (independent of how the package was installed)
    sc = scenario.load_scenario(scenario.scenario_dir() / "li2023.toml")
    truth = scenario.draw_truth(sc, np.random.default_rng(0))
    sim = DynamicSimulator(truth, sc.mechanism.mass_kg)
    rng = np.random.default_rng(1)
    P = np.column_stack([rng.uniform(-400, 400, 10), rng.uniform(-600, 600, 10)])
    res = sim.settle(nominal_commands(P), tol_mm=1e-4)
    assert res.settled.all()
    assert res.settle_time_s.max() < 0.6  # the shipped damping
    statics = pytest.importorskip("cdpm_env.model.statics")
    eq = statics.solve_equilibrium(truth.anchors_mm, res.free_length_mm, truth.EA_N, truth.weight_N,
                                   truth.pulley_radius_mm, law=truth.cable_law)
    assert np.hypot(*(res.position_mm - eq.position_mm).T).max() < 0.01


def test_friction_state_round_trip_and_step_commands():
    truth = make_truth(seed=2, friction=2.0, drive=1500.0)
    b = truth.friction_N * truth.drive_segment_mm / truth.EA_N
    home = nominal_commands([0.0, 0.0])[0]
    c = nominal_commands([[40.0, 0.0], [0.0, 30.0]])
    sim = DynamicSimulator(truth, MASS)
    sim.reset(command_mm=home)
    res = sim.run(c, period_s=0.1, ramp=False)  # steps: the play operator sees only corners
    expected = play(np.vstack([home, c]), b)
    np.testing.assert_allclose(sim.friction_state.delta_mm, expected, atol=1e-12)
    assert np.array_equal(res.command_mm, c)
    state = sim.friction_state
    other = DynamicSimulator(truth, MASS)
    other.reset(position_mm=sim.position_mm, velocity_mm_s=sim.velocity_mm_s,
                friction_state=state, command_mm=c[-1])
    a = sim.settle(home, tol_mm=1e-5)
    b2 = other.settle(home, tol_mm=1e-5)
    np.testing.assert_allclose(a.position_mm, b2.position_mm, atol=1e-9)
    np.testing.assert_allclose(a.free_length_mm, b2.free_length_mm, atol=1e-12)
