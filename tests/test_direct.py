"""Tuning on the rig: the rig's measure mask, DirectTuning, the direct-* methods, BO, UH-CMA-ES."""

import numpy as np
import pytest

import optimizers
from cdpm_env.compensation.direct import DirectTuning, secant_root
from cdpm_env.envs.compensation import CompensationEnv
from cdpm_env.sim.rig import Rig
from experiments import methods

TARGETS = np.array([[-150.0, 150.0], [-138.0, 138.0], [-126.0, 126.0]])


def _commands(rig, n=6):
    P = np.column_stack([np.linspace(-200, 200, n), np.linspace(100, -100, n)])
    return rig.mechanism.nominal_command(P)


def test_measure_mask_counts_and_moves_like_unmasked():
    a, b = Rig("li2023", truth_seed=4), Rig("li2023", truth_seed=4)
    C = _commands(a)
    mask = np.array([False, True, False, False, True, True])
    ra = a.execute(C, measure=mask)
    rb = b.execute(C, measure=False)
    assert a.measurements == 3 and b.measurements == 0
    np.testing.assert_array_equal(ra.position_mm, rb.position_mm)  # moves do not depend on it
    assert np.all(np.isnan(ra.measured_mm[~mask])) and np.all(np.isfinite(ra.measured_mm[mask]))
    # the noise of the measured rows: the next 3 draws of the noise stream
    c = Rig("li2023", truth_seed=4)
    z = c._noise_rng.standard_normal((3, 2))
    np.testing.assert_allclose(ra.measured_mm[mask], ra.position_mm[mask]
                               + c.truth.noise_sigma_mm * z)
    with pytest.raises(ValueError, match="measure"):
        a.execute(C, measure=np.ones(5, dtype=bool))


def _layer(opt="random", budget=6, seed=0, **kw):
    # li2023_rigid: without creep the final run repeats a tuning approach exactly
    env = CompensationEnv(scenario="li2023_rigid", trajectory=TARGETS, rig_seed=seed)
    return env, DirectTuning(env, optimizer=opt, measurements_per_point=budget, seed=seed, **kw)


def test_direct_tuning_counts_measurements_and_reproduces_the_final_run():
    env, lay = _layer("random", budget=6)
    lay.reset(seed=0)
    assert env.rig.measurements == 3 * 6  # the moves of each approach are not measurements
    assert [r.nfev for r in lay.optimization_results] == [6, 6, 6]
    # the final run from home executes the tuned commands; each target's true position is
    # the one the chosen candidate had while tuning (same approach, same friction state)
    env.rig.reset()
    res = env.rig.execute(env.nominal_commands_mm + env.feedforward_mm, measure=False)
    final = np.linalg.norm(res.position_mm - TARGETS, axis=1)
    chosen = [t["true_mm"][np.argmin(t["measured_mm"])] for t in lay.traces]
    np.testing.assert_allclose(final, chosen, atol=1e-6)
    # the search box: first target +-12 mm around the nominal command, then around the last
    assert np.all(np.abs(lay.offsets_mm[0]) <= 12.0)
    assert np.all(np.abs(lay.offsets_mm[2] - lay.offsets_mm[1]) <= 4.0 + 1e-12)


def test_direct_tuning_is_reproducible_and_rejects_other_points():
    _, a = _layer("issa", budget=10, seed=3)
    _, b = _layer("issa", budget=10, seed=3)
    a.reset(seed=3)
    b.reset(seed=3)
    np.testing.assert_array_equal(a.offsets_mm, b.offsets_mm)
    with pytest.raises(ValueError, match="targets"):
        a.command_for(TARGETS[:2])
    with pytest.raises(ValueError, match="optimizer"):
        _layer("nope")


def test_direct_methods_registered_once():
    names = [m for m in methods.REGISTRY if m.startswith("direct-")]
    assert sorted(names) == sorted(f"direct-{o}" for o in (*methods.DIRECT_OPTIMIZERS,
                                                             *methods.DIRECT_RESIDUAL))
    assert {"issa", "ssa", "cmaes", "de", "pso", "random", "bo"} == set(methods.DIRECT_OPTIMIZERS)
    for n in names:
        spec = methods.parse_method(n)
        assert spec.kind == "direct" and methods.REGISTRY[n].budget == 20
    from experiments.cells import build_cells

    cells = build_cells(["direct-de", "issa"], ["li2023"], [0], ["line", "circle"], quick=True,
                        direct_budget=50)
    direct = [c for c in cells if c.method == "direct-de"]
    assert [c.budget for c in direct] == [50] and direct[0].trajectory == "line"


def test_bo_reproducible_no_global_torch_state_and_recommends_an_evaluated_point():
    torch = pytest.importorskip("torch")
    seen = []

    def f(X):
        seen.append(X.copy())
        return np.sum((X - 0.7) ** 2, axis=1)

    state = torch.get_rng_state()
    threads = torch.get_num_threads()
    r1 = optimizers.get("bo").minimize(f, [[-2, 2]] * 2, 12, seed=5, num_restarts=2,
                                       raw_samples=32, mc_samples=32)
    assert torch.equal(state, torch.get_rng_state()) and torch.get_num_threads() == threads
    r2 = optimizers.get("bo").minimize(f, [[-2, 2]] * 2, 12, seed=5, num_restarts=2,
                                       raw_samples=32, mc_samples=32)
    np.testing.assert_array_equal(r1.history, r2.history)
    assert r1.nfev == 12 and [len(x) for x in seen[:4]] == [4, 4, 4, 4]  # LHS of 4, batches of 4
    X = np.vstack(seen[:4])
    row = np.flatnonzero(np.all(X == r1.x, axis=1))
    assert row.size >= 1 and r1.fun == pytest.approx(f(r1.x[None])[0])
    # with the best observed value as the recommendation, x is the argmin of the history
    r3 = optimizers.get("bo").minimize(f, [[-2, 2]] * 2, 12, seed=5, num_restarts=2,
                                       raw_samples=32, mc_samples=32, recommend="best")
    assert r3.fun == r3.history[-1]


def test_cmaes_noise_handling_reevaluates_points_of_the_generation():
    batches = []

    def f(X):
        batches.append(X.copy())
        return np.sum(X ** 2, axis=1)

    optimizers.get("cmaes").minimize(f, [[-3, 3]] * 2, 60, seed=2, noise_handling=True)
    lam = len(batches[0])
    assert lam == 6  # pycma's 4 + 3 ln 2
    re = batches[1]
    assert 1 <= len(re) < lam
    for x in re:  # every re-evaluated point is a point of the generation just evaluated
        assert np.any(np.all(batches[0] == x, axis=1))
    assert len(batches[2]) == lam  # then the next generation


A_MAP = np.array([[1.1, 0.2], [-0.1, 0.9]])
U_STAR = np.array([0.7, -0.4])


def test_secant_root_exact_with_the_maps_jacobian_and_counts_its_calls():
    calls = []

    def residual(u):
        calls.append(u.copy())
        return A_MAP @ (u - U_STAR)

    r = secant_root(residual, np.zeros(2), 1.5, 1, jacobian=A_MAP)
    np.testing.assert_allclose(r.x, U_STAR, atol=1e-12)  # one Newton step on an affine map
    calls.clear()
    r = secant_root(residual, np.zeros(2), 1.5, 7)
    assert len(calls) == 7 and r.points.shape == (7, 2)
    np.testing.assert_array_equal(r.points, np.array(calls))
    # the box: a root outside it is clipped to the box
    r = secant_root(lambda u: u - np.array([5.0, 0.0]), np.zeros(2), 1.5, 3)
    np.testing.assert_allclose(r.x, [1.5, 0.0])


def test_secant_root_averages_the_noise_as_the_ideal_estimator():
    # e = A (u - u*) + sigma z, prior J = I (wrong): the RMS error of the root after n
    # measurements against the ideal estimator's, which knows A and measures at u* itself:
    # sigma sqrt(tr((A^T A)^-1) / n)
    sigma, n = 0.16, 20
    errs = []
    for s in range(400):
        rng = np.random.default_rng(s)
        r = secant_root(lambda u: A_MAP @ (u - U_STAR) + sigma * rng.standard_normal(2),
                        np.zeros(2), 1.5, n)
        errs.append(r.x - U_STAR)
    rms = np.sqrt(np.mean(np.sum(np.square(errs), axis=1)))
    ideal = sigma * np.sqrt(np.trace(np.linalg.inv(A_MAP.T @ A_MAP)) / n)
    assert 0.8 * ideal < rms < 1.25 * ideal


def test_direct_secant_counts_measurements_exactly_and_is_reproducible():
    env, lay = _layer("secant", budget=7, seed=2)
    lay.reset(seed=2)
    assert env.rig.measurements == 3 * 7
    assert [r.nfev for r in lay.optimization_results] == [7, 7, 7]
    _, again = _layer("secant", budget=7, seed=2)
    again.reset(seed=2)
    np.testing.assert_array_equal(lay.offsets_mm, again.offsets_mm)
    # on the creep-free rig each target's final true error is below the best it measured
    env.rig.reset()
    res = env.rig.execute(env.nominal_commands_mm + env.feedforward_mm, measure=False)
    final = np.linalg.norm(res.position_mm - TARGETS, axis=1)
    assert np.all(final < [np.min(t["true_mm"]) + 0.05 for t in lay.traces])


# ------------------------------------------------------------- budgets and the optimiser report


def test_direct_budget_option_and_one_cell_per_budget():
    import argparse

    from experiments.cells import build_cells
    from experiments.compare import build_parser, parse_budgets

    assert parse_budgets("10,20,50") == [10, 20, 50] and parse_budgets("20") == [20]
    for bad in ("0", "x", ","):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_budgets(bad)
    assert build_parser().parse_args(["--direct-budget", "10,50"]).direct_budget == [10, 50]
    cells = build_cells(["direct-pso", "none"], ["li2023"], [0, 1], ["line"], quick=True,
                        direct_budget=[10, 50])
    assert sorted((c.budget, c.seed) for c in cells if c.method == "direct-pso") == [
        (10, 0), (10, 1), (50, 0), (50, 1)]
    assert len([c for c in cells if c.method == "none" and c.trajectory == "line"]) == 2


def _rec(method, budget, seed, atp, measured, true):
    return {"method": method, "budget": budget, "seed": seed, "trajectory": "line",
            "atp_mm": atp, "measurements": budget * len(true),
            "direct_trace": {"measured_mm": measured, "true_mm": true},
            "errors_xy_mm": [[atp, 0.0]] * len(true)}


def test_optimizer_report_incumbent_and_budget_table():
    from experiments import optimizer_report as rep
    from experiments.compare import label_direct_budgets

    # the incumbent is the best *measured* point so far; its true error is reported
    inc = rep.incumbent_true_errors({"measured_mm": [[3.0, 1.0, 2.0, np.nan]],
                                     "true_mm": [[0.3, 0.1, 0.2, np.nan]]})
    np.testing.assert_allclose(inc[0, :3], [0.3, 0.1, 0.1])
    recs = [_rec("direct-a", b, s, atp, [[1.0] * b], [[0.5] * b])
            for b, vals in ((2, (4.0, 2.0, 3.0)), (4, (1.0, 3.0, 2.0))) for s, atp in
            enumerate(vals)]
    recs.append({"method": "best", "seed": 0, "trajectory": "line", "atp_mm": 0.25,
                 "measurements": 40})
    labelled = label_direct_budgets(recs)
    assert {r["method"] for r in labelled} == {"direct-a@2", "direct-a@4", "best"}
    assert label_direct_budgets(recs[:3]) == recs[:3]  # one budget: unchanged
    tab = rep.budget_table(labelled)
    assert tab["direct-a"][2]["median"] == 3.0 and tab["direct-a"][4]["median"] == 2.0
    md = rep.budget_md(labelled)
    assert "| `direct-a` | 3 [2.5, 3.5] (3) | 2 [1.5, 2.5] (3) |" in md
    assert "`best` 0.25 mm with 40 measurements" in md
    at2 = rep.at_budget(labelled, 2)
    assert sorted(r["atp_mm"] for r in at2 if r["method"] == "direct-a") == [2.0, 3.0, 4.0]
    text, files = rep.optimizer_section(labelled, None, None, plots=False)
    assert "#### 2 measurements per target" in text and "#### 4 measurements per target" in text
