"""The compensation-under-mismatch layers (issue #13): +gp, active measurement, self-check, ILC."""

import warnings

import numpy as np
import pytest

from cdpm_env.compensation.elastostatic_layer import ElastostaticCompensation
from cdpm_env.compensation.gp_residual import (
    GPResidualCompensation,
    ResidualGP,
    atp_bound_mm,
    next_pose,
)
from cdpm_env.compensation.ilc import ILCCompensation
from cdpm_env.envs.compensation import CompensationEnv
from cdpm_env.identify.elastostatic import DEFAULT_FIT, ElastostaticModel
from cdpm_env.identify.heldout import select_model
from cdpm_env.identify.planning import nominal_commands, plan_measurements
from cdpm_env.model.friction import PlayState
from cdpm_env.sim.rig import Rig
from cdpm_env.sim.scenario import load_scenario
from cdpm_env.task import targets


def test_atp_bound_matches_the_closed_form_of_equal_variances():
    # P(max of n Rayleigh(v) <= t) = (1 - exp(-t^2 / 2v))^n  =>  t = sqrt(-2 v ln(1 - L^(1/n)))
    n, s, e = 50, 0.06, 0.05
    v = s**2 + e**2
    expected = np.sqrt(-2 * v * np.log(1 - 0.95 ** (1 / n)))
    assert atp_bound_mm(np.full(n, s), e) == pytest.approx(expected, rel=1e-9)
    # one point: the Rayleigh quantile
    assert atp_bound_mm([0.1]) == pytest.approx(0.1 * np.sqrt(-2 * np.log(0.05)), rel=1e-9)


def test_active_measurement_picks_the_largest_predicted_std():
    assert next_pose([0.1, 0.5, 0.3, 0.5]) == 1
    assert next_pose([0.1, 0.5, 0.3], exclude=[1]) == 2
    # a hand case through the GP: data at the ends of a line, the middle is least known
    gp = ResidualGP(0.05).fit(np.array([[-200.0, 0.0], [-190.0, 0.0], [200.0, 0.0]]),
                              np.array([[0.1, 0.0], [0.12, 0.0], [-0.1, 0.0]]))
    line = np.stack([np.linspace(-200, 200, 41), np.zeros(41)], axis=1)
    _, std = gp.predict(line)
    k = next_pose(std)
    assert k == int(np.argmax(std))
    assert 10 <= k <= 35  # between the data, far from both ends


def test_gp_recovers_a_smooth_residual_field_within_its_2_sigma():
    rng = np.random.default_rng(7)
    sigma = 0.05

    def field(X):
        return np.stack([0.5 * np.sin(X[:, 0] / 150.0), 0.3 * np.cos(X[:, 1] / 200.0)], axis=1)

    X = rng.uniform(-260, 260, size=(60, 2))
    E = field(X) + sigma * rng.standard_normal(X.shape)
    gp = ResidualGP(sigma, seed=0).fit(X, E)
    T = rng.uniform(-220, 220, size=(200, 2))
    mean, std = gp.predict(T)
    z = np.abs(mean - field(T)) / std[:, None]
    assert np.mean(z < 2) >= 0.9
    assert np.max(np.abs(mean - field(T))) < 0.1  # and the field itself is learnt (amplitude 0.5)


def _drive_scale_scenario(sigma=0.01):
    return load_scenario("li2023_rigid").with_changes(truth={"drive_scale_sigma": sigma})


def _calibration(sc, seed):
    rig = Rig(sc, seed)
    plan = plan_measurements(rig.mechanism, 40)
    rig.reset()
    y = rig.execute(plan.commands_mm).measured_mm
    return rig, plan.commands_mm, y


def test_self_check_fires_on_a_missing_effect_and_is_quiet_without_one():
    kw = {"noise_sigma_mm": 0.16}
    rig, c, y = _calibration(_drive_scale_scenario(), 1)
    kw["start_state"] = PlayState.at(rig.home_command_mm)
    narrow = select_model(rig.mechanism, c, y, candidates=(DEFAULT_FIT,), **kw)
    assert not narrow.check.passed, narrow.check.message
    # model selection widens the model (a drive scale error is explained by the drive scales
    # or, nearly as well, by series compliances) and then the check passes
    wide = select_model(rig.mechanism, c, y, **kw)
    assert set(wide.identification.fit) > set(DEFAULT_FIT) and wide.check.passed
    quiet = 0
    for seed in range(3):
        rig, c, y = _calibration(load_scenario("li2023_rigid"), seed)
        sel = select_model(rig.mechanism, c, y, **kw)
        quiet += sel.check.passed
        assert sel.identification.fit == DEFAULT_FIT  # the extra parameters were not bought
    assert quiet == 3


def test_drive_scale_sensitivity_matches_finite_differences():
    rig = Rig("li2023_rigid", 3)
    model = ElastostaticModel.from_truth(rig.mechanism, rig.truth).with_drive_scale(
        [0.004, -0.003, 0.006, -0.002])
    line = targets.line_p2p3(20)
    c = nominal_commands(rig.mechanism, np.vstack([line, line[::-1], line[::4]]))
    _, _, Js = model.drive_scale_sensitivity(c)
    for i in range(4):
        sp, sm = model.drive_scale.copy(), model.drive_scale.copy()
        sp[i] += 1e-6
        sm[i] -= 1e-6
        fd = (model.with_drive_scale(sp).predict(c) - model.with_drive_scale(sm).predict(c)) / 2e-6
        assert np.abs(fd - Js[:, :, i]).max() <= 1e-5 * np.abs(fd).max()
    cmd = model.commands_for(line)
    np.testing.assert_allclose(model.predict(cmd), line, atol=1e-9)


def test_layers_compose_and_measurement_counts_add_up():
    env = CompensationEnv(scenario="li2023_rigid", trajectory="line", rig_seed=2)
    best = ElastostaticCompensation(env, n_points=40)
    gp = GPResidualCompensation(best, 6, seed=2)
    ilc = ILCCompensation(gp, 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, info = ilc.reset(seed=2)
    n = len(env.targets_mm)
    assert best.calibration_measurements == 40
    assert gp.calibration_measurements == gp.report["active_measurements"] <= 6
    assert ilc.calibration_measurements == n
    assert info["measurements"] == env.rig.measurements == 40 + gp.report["active_measurements"] + n
    # the chain's command is the ILC feed-forward on top of gp on top of best
    x = env.targets_mm
    np.testing.assert_allclose(ilc.command_for(x), gp.command_for(x) + ilc.feedforward_mm)
    np.testing.assert_allclose(env.nominal_commands_mm + env.feedforward_mm, ilc.command_for(x))


def test_ilc_converges_to_the_noise_floor_on_li2023_rigid_in_5_runs():
    env = CompensationEnv(scenario="li2023_rigid", trajectory="line", rig_seed=4)
    sigma = env.scenario.sensor.noise_sigma_mm
    ilc = ILCCompensation(env, 5)
    ilc.reset(seed=4)
    hist = ilc.report["history"]
    assert hist[0]["measured_atp_mm"] > 5.0  # it starts far away (nominal commands)
    env.rig.reset()
    true = env.rig.execute(ilc.command_for(env.targets_mm), measure=False).position_mm
    err = np.hypot(*(true - env.targets_mm).T)
    # after J runs at the noise level the correction carries the mean of J noise draws:
    # per-axis std sigma / sqrt(J), radial rms sigma sqrt(2 / J); J = 1 / last gain
    J = 1.0 / hist[-1]["gain"]
    floor = sigma * np.sqrt(2.0 / J)
    assert J >= 2
    assert np.sqrt(np.mean(err**2)) <= 1.5 * floor
