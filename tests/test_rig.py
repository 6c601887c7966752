"""The simulated rig: truth, noise, friction, faults, pickling."""

import pickle

import numpy as np
import pytest

from cdpm_env.model.kinematics import inverse_kinematics
from cdpm_env.sim.rig import Rig, RigFault, RigResult
from cdpm_env.sim.scenario import load_scenario, simulation
from cdpm_env.task.targets import line_p2p3, static_points

LI = load_scenario("li2023_rigid")  # the contract law l0 = c + dl + delta without effects


def nominal(rig, P):
    return rig.mechanism.command_from_geometric(inverse_kinematics(rig.mechanism.anchors_mm, P))


def test_ideal_stiff_rig_reaches_the_commanded_point():
    rig = Rig("ideal", truth_seed=0)
    P = np.vstack([line_p2p3(), static_points(50, 0), [[500.0, 800.0], [-600.0, -900.0]]])
    res = rig.execute(nominal(rig, P))
    assert isinstance(res, RigResult) and res.ok.all()
    assert np.abs(res.position_mm - P).max() < 1e-3
    np.testing.assert_array_equal(res.measured_mm, res.position_mm)  # zero noise
    assert not res.slack.any()
    np.testing.assert_allclose(res.tensions_N.mean(), 20.0, rtol=0.1)  # pretension rule


def hysteresis_gap(friction_N):
    s = LI.with_changes(truth={"friction_N": friction_N, "anchor_sigma_mm": 0.0,
                               "zero_length_sigma_mm": 0.0})
    rig = Rig(s, truth_seed=1)
    target = np.array([[0.0, 0.0]])
    rig.reset()
    from_left = rig.execute(nominal(rig, np.array([[-80.0, -60.0], [0.0, 0.0]])))
    rig.reset()
    from_right = rig.execute(nominal(rig, np.array([[80.0, 60.0], [0.0, 0.0]])))
    a, b = from_left.position_mm[1], from_right.position_mm[1]
    assert target.shape == (1, 2)
    return float(np.hypot(*(a - b)))


def test_friction_hysteresis_grows_with_friction_and_vanishes_without():
    gaps = [hysteresis_gap(f) for f in (0.0, 1.0, 2.0, 3.0)]
    assert gaps[0] < 1e-9
    assert 0 < gaps[1] < gaps[2] < gaps[3]
    # linear in the friction (the play width b = F L_d / EA scales the gap)
    assert gaps[2] == pytest.approx(2 * gaps[1], rel=0.05)


def test_free_length_law_and_friction_state():
    rig = Rig("li2023_rigid", truth_seed=3)
    c = nominal(rig, line_p2p3(10))
    res = rig.execute(c)
    b = rig.truth.friction_half_width_mm
    delta = res.free_length_mm - c - rig.truth.zero_length_mm
    assert np.all(np.abs(delta) <= b + 1e-12)
    np.testing.assert_allclose(rig.friction_state.delta_mm, delta[-1], atol=1e-12)
    rig.reset()
    np.testing.assert_array_equal(rig.friction_state.delta_mm, 0.0)
    np.testing.assert_array_equal(rig.friction_state.last_command_mm, rig.home_command_mm)
    np.testing.assert_allclose(rig.home_command_mm, nominal(rig, np.zeros((1, 2)))[0])
    # no friction: l0 = c + dl exactly
    rig0 = Rig(LI.with_changes(truth={"friction_N": 0.0}), truth_seed=3)
    r0 = rig0.execute(c)
    np.testing.assert_array_equal(r0.free_length_mm, c + rig0.truth.zero_length_mm)


def test_li2023_errors_are_millimetres():
    rig = Rig("li2023", truth_seed=0)
    P = line_p2p3()
    err = np.hypot(*(rig.execute(nominal(rig, P)).position_mm - P).T)
    assert 0.5 < err.mean() < 20.0


def test_seeds_reproducible_bit_for_bit():
    c = nominal(Rig("li2023", 0), static_points(20, 1))
    r1, r2 = Rig("li2023", truth_seed=5), Rig("li2023", truth_seed=5)
    assert r1.truth == r2.truth
    a, b = r1.execute(c), r2.execute(c)
    np.testing.assert_array_equal(a.position_mm, b.position_mm)
    np.testing.assert_array_equal(a.measured_mm, b.measured_mm)
    r3 = Rig("li2023", truth_seed=6)
    assert r3.truth != r1.truth
    assert not np.array_equal(r3.execute(c).measured_mm, a.measured_mm)
    # noise seed: same truth, different noise; noise - position is N(0, sigma^2)
    r4 = Rig("li2023", truth_seed=5, noise_seed=99)
    assert r4.truth == r1.truth
    d = r4.execute(c)
    np.testing.assert_array_equal(d.position_mm, a.position_mm)
    assert not np.array_equal(d.measured_mm, a.measured_mm)
    z = np.random.default_rng(99).standard_normal((20, 2))
    np.testing.assert_array_equal(d.measured_mm, d.position_mm + 0.16 * z)
    # reseed_noise
    r1.reseed_noise(99)
    r2.reseed_noise(99)
    r1.reset()
    r2.reset()
    np.testing.assert_array_equal(r1.execute(c).measured_mm, r2.execute(c).measured_mm)


def test_default_noise_seed_is_the_spawned_child():
    rig = Rig("li2023", truth_seed=11)
    _, noise_ss = np.random.SeedSequence(11).spawn(2)
    res = rig.execute(nominal(rig, np.zeros((3, 2))))
    z = np.random.default_rng(noise_ss).standard_normal((3, 2))
    np.testing.assert_array_equal(res.measured_mm, res.position_mm + 0.16 * z)


def test_pickle_round_trip_continues_identically():
    rig = Rig("li2023", truth_seed=2)
    c = nominal(rig, static_points(30, 2))
    rig.execute(c[:10])
    clone = pickle.loads(pickle.dumps(rig))
    a, b = rig.execute(c[10:]), clone.execute(c[10:])
    np.testing.assert_array_equal(a.position_mm, b.position_mm)
    np.testing.assert_array_equal(a.measured_mm, b.measured_mm)
    assert rig.measurements == clone.measurements == 30


def test_measurement_count():
    rig = Rig("li2023", truth_seed=0)
    c = nominal(rig, static_points(7, 0))
    rig.execute(c)
    assert rig.measurements == 7
    res = rig.execute(c, measure=False)
    assert rig.measurements == 7 and np.isnan(res.measured_mm).all()
    rig.reset()
    assert rig.measurements == 7


def test_bad_commands_raise_naming_shape_or_row():
    rig = Rig("li2023", truth_seed=0)
    c = nominal(rig, np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"shape \(n, 4\), got \(4,\)"):
        rig.execute(c[0])
    with pytest.raises(ValueError, match=r"got \(3, 3\)"):
        rig.execute(c[:, :3])
    bad = c.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="row 3 is not finite"):
        rig.execute(bad)
    bad[2, 1] = -5.0
    with pytest.raises(ValueError, match="row 3 has a non-positive"):
        rig.execute(bad)
    assert rig.measurements == 0


def test_unreachable_commands_are_reported_then_raised_on_request():
    """Issue #16: the fault test is the wrench-feasible workspace. With every cable twice too
    long the end-effector drops below the frame and hangs on the two top cables (the bottom ones
    slack): with the default limits [0, inf) N that pose is feasible (the force balance of the
    two top cables, checked here by hand); with T_min = 2 N it is not (four upward pulls of at
    least 2 N, vertical components >= 0.44 and 0.96 there, exceed the 2.94 N weight), a fault."""
    rig = Rig("li2023_rigid", truth_seed=0)  # fixed exit points (no pulley wrap): a hand balance
    c = nominal(rig, np.array([[0.0, 0.0], [0.0, 0.0], [100.0, 0.0]]))
    c[1] *= 2.0  # every cable much too long: the end-effector drops out of the frame
    res = rig.execute(c)
    np.testing.assert_array_equal(res.ok, [True, True, True])
    P, T = res.position_mm[1], res.tensions_N[1]
    assert P[1] < -1050.0 and res.slack[1].tolist() == [False, False, True, True]
    with simulation():
        a, mass = rig.truth.anchors_mm, rig.truth.mass_kg
    u = (a[:2] - P) / np.linalg.norm(a[:2] - P, axis=1)[:, None]
    t_hand = np.linalg.solve(u.T, [0.0, mass * 9.81])  # the two taut cables hold the weight
    np.testing.assert_allclose(T[:2], t_hand, rtol=1e-6)
    taut = rig.scenario.with_changes(mechanism={"tension_min_N": 2.0})
    res = Rig(taut, truth_seed=0).execute(c)
    np.testing.assert_array_equal(res.ok, [True, False, True])
    assert res.messages[0] == "" and "row 2" in res.messages[1]
    assert "outside the wrench-feasible workspace" in res.messages[1]
    assert "tensions in [2, inf] N" in res.messages[1]
    assert np.all(np.isfinite(res.position_mm))
    strict = Rig(taut, truth_seed=0, on_fault="raise")
    before = strict.friction_state
    with pytest.raises(RigFault, match="row 2"):
        strict.execute(c)
    assert strict.friction_state is before and strict.measurements == 0


def test_dynamic_fidelity_agrees_at_rest():
    pytest.importorskip("pymunk")
    q = Rig("li2023", truth_seed=4)
    d = Rig("li2023", truth_seed=4, fidelity="dynamic")
    c = nominal(q, line_p2p3(4))
    a, b = q.execute(c), d.execute(c)
    assert b.ok.all()
    assert np.abs(a.position_mm - b.position_mm).max() < 0.01
    np.testing.assert_array_equal(a.measured_mm - a.position_mm, b.measured_mm - b.position_mm)
    clone = pickle.loads(pickle.dumps(d))
    np.testing.assert_array_equal(d.execute(c[:1]).position_mm, clone.execute(c[:1]).position_mm)


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="fidelity"):
        Rig("li2023", 0, fidelity="fast")
    with pytest.raises(ValueError, match="truth_seed"):
        Rig("li2023", truth_seed=1.5)
