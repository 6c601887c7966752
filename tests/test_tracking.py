"""experiments.tracking: the command profile in time, the lag estimate, the camera frames."""

import numpy as np
import pytest

from cdpm_env.task import targets
from experiments import tracking


@pytest.mark.parametrize("speed, delay_s", [(1.0, 0.0042), (4.0, -0.0013)])
def test_lag_recovers_a_known_delay(speed, delay_s):
    t = np.arange(0.0, 2.5 / speed, 1 / 340)
    xy = tracking.circle_at(t - delay_s, speed)
    assert tracking.lag_s(t, xy, speed) == pytest.approx(delay_s, abs=1e-4)


def test_command_profile_goes_through_the_targets_at_their_times():
    rng = np.random.default_rng(0)
    commands = 1000.0 + rng.uniform(-50, 50, size=(5, 4))
    home = np.full(4, 1100.0)
    rows, start = tracking.command_profile(commands, 0.025, home)
    n_app, n_hold = round(tracking.APPROACH_S / 1e-3), round(tracking.HOLD_S / 1e-3)
    assert start == n_app + n_hold and len(rows) == start + 4 * 25
    np.testing.assert_allclose(rows[0], home + (commands[0] - home) / n_app)
    np.testing.assert_allclose(rows[start - 1], commands[0])
    for k in range(1, 5):  # target k at t = k * 25 ms = row start - 1 + 25 k
        np.testing.assert_allclose(rows[start - 1 + 25 * k], commands[k], rtol=0, atol=1e-9)
    np.testing.assert_allclose(rows[start - 1 + 10], commands[0] + 0.4 * (commands[1] - commands[0]))


def test_a_slow_circle_on_a_rig_without_errors_errs_as_the_static_rig_plus_the_chords():
    """Without geometric errors, friction or noise, the nominal command at the paper's speed
    leaves the gravity sag (the static rig's error at the targets) plus the chords: the command
    moves linearly between targets 0.126 rad apart, whose sagitta is 200 (1 - cos 0.063) = 0.39
    mm. Faster, the start from rest to speed excites the body: AT_p grows."""
    from cdpm_env.sim.rig import Rig
    from cdpm_env.sim.scenario import load_scenario

    sc = load_scenario("li2023_rigid").with_changes(
        truth={"anchor_sigma_mm": 0.0, "zero_length_sigma_mm": 0.0, "friction_N": 0.0,
               "EA_rel_sigma": 0.0, "pulley_radius_mm": 0.0},
        sensor={"noise_sigma_mm": 0.0})
    points = targets.circle()
    cmd = sc.mechanism.nominal_command(points)
    static = Rig(sc, 0).execute(cmd)
    static_mean = float(np.mean(np.hypot(*(static.position_mm - points).T)))
    sagitta = 200.0 * (1 - np.cos(0.8 * np.pi * 0.05 / 2))
    runs = {s: tracking.track("none", 0, s, sc, cmd) for s in (1.0, 4.0)}
    slow, fast = runs[1.0], runs[4.0]
    assert slow["frames"] == round(2.5 * 340) + 1 and fast["frames"] == round(2.5 / 4 * 340) + 1
    assert slow["atp_mm"] == slow["true_max_error_mm"]  # no noise
    assert 0.0 <= slow["mean_error_mm"] - static_mean <= sagitta
    assert abs(slow["lag_ms"]) <= 0.1  # no friction: no lag at the paper's speed
    assert fast["atp_mm"] > 2 * slow["atp_mm"]
