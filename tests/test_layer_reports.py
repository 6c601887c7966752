"""Layers of the earlier protocol (calibrate/command_for) report their evaluations too."""

from __future__ import annotations

from cdpm_env.compensation.elastostatic_layer import ElastostaticCompensation
from cdpm_env.envs.compensation import CompensationEnv


def test_best_reports_its_fit_evaluations_and_measurements():
    env = CompensationEnv(scenario="li2023_rigid", trajectory="line", rig_seed=1)
    best = ElastostaticCompensation(env, n_points=20, model_selection=False)
    best.reset(seed=1)
    (report,) = best.chain_reports()
    assert report.measurements == 20 == env.rig.measurements
    assert report.evaluations == best.identification.nfev > 0
