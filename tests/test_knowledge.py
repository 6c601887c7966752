"""Knowledge separation: compensators, planners and identification see only [mechanism] and
[sensor]; the [truth] is reachable only through the simulated rig.

Every method of the registry (experiments.methods: REGISTRY, and each LAYERS entry on top of a
base) is built on a scenario whose truth raises on any read outside the rig
(cdpm_env.sim.scenario.sealed), and runs its calibration and one evaluation run, with small
budgets. (About 30 s, most of it the three SB3 agents' short training.)"""

import numpy as np
import pytest

from cdpm_env.sim.rig import Rig
from cdpm_env.sim.scenario import TruthAccessError, load_scenario, sealed
from experiments.cells import CellSpec, build_env, evaluate
from experiments.methods import LAYERS, REGISTRY, parse_method

SEALED = sealed(load_scenario("li2023"))


def test_the_sealed_truth_raises_outside_the_rig_and_not_inside():
    with pytest.raises(TruthAccessError, match="outside the simulated rig"):
        _ = SEALED.truth.friction_N
    rig = Rig(SEALED, truth_seed=0)
    with pytest.raises(TruthAccessError):
        _ = rig.truth.anchors_mm
    res = rig.execute(rig.mechanism.nominal_command(np.array([[10.0, 20.0]])))
    # the sealed rig is the same machine as the open one
    open_res = Rig("li2023", truth_seed=0).execute(rig.mechanism.nominal_command(
        np.array([[10.0, 20.0]])))
    np.testing.assert_array_equal(res.position_mm, open_res.position_mm)


def _names():
    names = list(REGISTRY)
    names += [f"geometric+{layer.prefix}40" for layer in LAYERS.values()]
    return names


@pytest.mark.parametrize("name", _names())
def test_every_method_calibrates_without_reading_the_truth(name):
    method = parse_method(name)
    spec = CellSpec(method=name, scenario=SEALED, seed=3, trajectory=np.array(
        [[-40.0, -30.0], [0.0, 10.0], [30.0, 40.0]]), budget=60, n_ident_points=12,
        best_points=10, n_runs=1)
    env, layered = build_env(spec)
    policy = None
    if method.kind == "agent":
        from cdpm_env.agents.sb3 import QUICK_CONFIG, RLAgent

        agent = RLAgent(method.base, **{**QUICK_CONFIG[method.base], "learning_starts": 8}
                        if method.base != "ppo" else {**QUICK_CONFIG["ppo"], "n_steps": 16,
                                                       "batch_size": 16})
        agent.train(layered, total_timesteps=32, seed=0)
        policy = agent
    layered.reset(seed=spec.seed)
    calibration_measurements = env.rig.measurements
    measured, true, _ = evaluate(env, layered, 1, policy)
    assert np.all(np.isfinite(measured)) and np.all(np.isfinite(true))
    # the calibration measured the rig (every method but the reference costs measurements)
    assert (calibration_measurements > 0) == (method.kind != "reference")
