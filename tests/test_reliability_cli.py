"""Issue #11, defects 2, 5, 6, 7 and 9 on the real-rig tools and the sweep's command line:
no garbage with exit 0, one strict value parser, messages instead of tracebacks, messages that
name the file and the 1-based row."""

from __future__ import annotations

import math
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from scipy import stats

from cdpm_env import values
from cdpm_env.cli import calibrate, compensate
from cdpm_env.cli.rigfiles import RigIOError, read_measured_csv, write_measured_csv
from cdpm_env.identify import selfcheck, streaming
from cdpm_env.identify.elastostatic import ElastostaticPrior, identify_elastostatic
from cdpm_env.identify.planning import plan_measurements
from cdpm_env.model.mechanism import li2023
from cdpm_env.sim.rig import Rig
from cdpm_env.sim.scenario import load_scenario, scenario_dir
from cdpm_env.task import targets

RIG_TOML = str(scenario_dir() / "li2023.toml")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def measured():
    mech = li2023()
    plan = plan_measurements(mech, 40)
    rig = Rig("li2023_rigid", truth_seed=3)  # the world the model describes
    rig.reset()
    return plan.commands_mm, rig.execute(plan.commands_mm).measured_mm


def _csv(tmp_path, commands, positions, name="measured.csv"):
    p = tmp_path / name
    write_measured_csv(p, commands, positions)
    return p


def _line(tmp_path):
    p = tmp_path / "trajectory.csv"
    P = targets.line_p2p3()
    p.write_text("x_mm,y_mm\n" + "".join(f"{x!r},{y!r}\n" for x, y in P.tolist()))
    return p


# ------------------------------------------------------------------------ the self-check


def test_chi_square_p_value_is_the_closed_form_for_two_dof():
    # 2 observations, 0 parameters: S ~ chi2(2), P(chi2_2 >= S) = exp(-S / 2)
    r = np.array([0.3, -0.4])  # sigma 0.1: S = 9 + 16 = 25
    check, S, dof, p = selfcheck.check_residual(r, 0.1, 0)
    assert dof == 2 and S == pytest.approx(25.0)
    assert p == pytest.approx(math.exp(-12.5), rel=1e-12)
    assert not check.passed  # p = 3.7e-6 < 1e-4 and reduced 12.5 > 4
    assert selfcheck.check_residual(r, 0.3, 0)[0].passed  # S = 2.8: p = 0.25


def test_residual_check_needs_significance_and_size():
    rng = np.random.default_rng(0)
    noise = 0.1 * rng.standard_normal(200_000)
    # a 5 % excess of the rms over 2e5 values is significant but not material: passes
    check, S, dof, p = selfcheck.check_residual(1.05 * noise, 0.1, 20)
    assert p < 1e-4 and S / dof < 4 and check.passed
    check = selfcheck.check_residual(3.0 * noise, 0.1, 20)[0]
    assert not check.passed and "does not explain the data" in check.message


def test_plausibility_and_conditioning_by_hand():
    b = [selfcheck.Bound("EA_N", np.array([5000.0, 1000.0, 16000.0]), 5000.0, factor=3.0),
         selfcheck.Bound("anchors_mm", np.array([[0.0, 0.0], [30.0, 40.0]]), np.zeros((2, 2)),
                         tolerance=49.0, unit=" mm")]
    c = selfcheck.check_plausibility(b)
    assert not c.passed and c.value == 3.0  # 1000 < 5000/3, 16000 > 15000, |(30,40)| = 50 > 49
    assert "EA_N[2] = 1000" in c.message and "EA_N[3] = 16000" in c.message
    assert "anchors_mm[2] = (30, 40) mm is 50 mm from the nominal" in c.message
    f = selfcheck.check_plausibility([selfcheck.Bound("b", np.array([0.0, 20.0, 20.5]), 0.0,
                                                      unit=" mm", low=0.0, high=20.0)])
    assert f.message == "b[3] = 20.5 mm is outside [0, 20] mm"
    assert selfcheck.condition_of(np.diag([2.0, 1e-12])) == pytest.approx(2e12)
    res = selfcheck.check_fit(np.zeros(10), 0.1, [], n_fitted=2, jacobian=np.diag([2.0, 1e-12]))
    assert [x.name for x in res.failed] == ["conditioning"]
    with pytest.raises(ValueError, match="exactly one"):
        selfcheck.check_fit(np.zeros(10), 0.1, [], n_fitted=2)


def test_good_identification_passes_its_check(measured):
    c, y = measured
    ident = identify_elastostatic(li2023(), c, y, noise_sigma_mm=0.16)
    chk = selfcheck.check_elastostatic(ident, y, ident.model.predict(c))
    assert chk.passed, chk.reason
    r = (y - ident.model.predict(c)).ravel()
    # with the prior's 20 rows as pseudo-observations: dof = 80 + 20 - 20
    rp = (ident.x - ident.parameter_map.x_of(ElastostaticPrior().mean_model(li2023()).theta)) / \
        ident.parameter_map.x_of(ElastostaticPrior().sigma_theta(li2023()))
    assert chk.dof == 80
    assert chk.chi2 == pytest.approx(np.sum((r / 0.16) ** 2) + np.sum(rp**2))
    assert chk.p_value == pytest.approx(stats.chi2.sf(chk.chi2, 80))
    no_prior = selfcheck.check_elastostatic(ident, y, ident.model.predict(c), prior=None)
    assert no_prior.dof == 60 and no_prior.chi2 == pytest.approx(np.sum((r / 0.16) ** 2))


# --------------------------------------------------------- defect 2: garbage with exit 0


def test_calibrate_refuses_all_zero_positions_and_force_marks_the_file(tmp_path, measured,
                                                                       capsys):
    c, y = measured
    f = _csv(tmp_path, c, np.zeros_like(y))
    out = tmp_path / "identified.toml"
    assert calibrate.main([RIG_TOML, str(f), "--out", str(out), "--no-progress"]) == 3
    err = capsys.readouterr().err
    assert "failed its self-check" in err and "residual:" in err and "plausibility:" in err
    assert not out.exists()
    assert calibrate.main([RIG_TOML, str(f), "--out", str(out), "--force",
                           "--no-progress"]) == 0
    assert "SELF-CHECK FAILED" in capsys.readouterr().out
    text = out.read_text()
    assert text.splitlines()[1].startswith("# SELF-CHECK FAILED")
    data = tomllib.loads(text)
    assert data["selfcheck"]["passed"] is False and "residual" in data["selfcheck"]["failed"]
    cmds = tmp_path / "commands.csv"
    assert compensate.main([str(out), str(_line(tmp_path)), "--out", str(cmds)]) == 2
    assert "failed its self-check" in capsys.readouterr().err and not cmds.exists()


def test_calibrate_refuses_degenerate_drive_lengths(tmp_path, measured, capsys):
    c, y = measured
    f = _csv(tmp_path, np.full_like(c, 0.001), y)
    out = tmp_path / "identified.toml"
    assert calibrate.main([RIG_TOML, str(f), "--out", str(out), "--no-progress"]) == 3
    assert "conditioning: condition number" in capsys.readouterr().err
    assert not out.exists()


def _identified(tmp_path, measured, edit=None):
    c, y = measured
    out = tmp_path / "identified.toml"
    assert calibrate.main([RIG_TOML, str(_csv(tmp_path, c, y)), "--out", str(out),
                           "--no-progress"]) == 0
    if edit is not None:
        text = out.read_text()
        out.write_text(edit(text))
    return out


def test_compensate_refuses_unconverged_and_implausible_models(tmp_path, measured, capsys):
    line = _line(tmp_path)
    cmds = tmp_path / "commands.csv"
    # converged = false (an older file without [selfcheck])
    f = _identified(tmp_path, measured, lambda t: t.split("\n[selfcheck]")[0].replace(
        "converged = true", "converged = false"))
    assert compensate.main([str(f), str(line), "--out", str(cmds)]) == 2
    assert "converged = false" in capsys.readouterr().err and not cmds.exists()
    # zero_length_mm = [1e6, 0, 0, 0]: implausible (it would give negative commands)
    data = tomllib.loads(f.read_text())
    data["identified"]["converged"] = True
    data["identified"]["zero_length_mm"] = [1e6, 0.0, 0.0, 0.0]
    f.write_text(tomli_w.dumps(data))
    assert compensate.main([str(f), str(line), "--out", str(cmds)]) == 2
    err = capsys.readouterr().err
    assert "implausible" in err and "zero_length_mm[1] = 1e+06 mm" in err and not cmds.exists()


def test_compensate_names_the_row_of_a_non_positive_command(tmp_path, measured):
    f = _identified(tmp_path, measured)
    from cdpm_env.cli.rigfiles import read_identified_toml, read_trajectory_table
    from cdpm_env.compensation.elastostatic_layer import compensated_commands

    model, _ = read_identified_toml(f)
    table = read_trajectory_table(_line(tmp_path), model.mechanism)
    cmds = compensated_commands(model, table.values)
    good = cmds[6, 2]
    cmds[6, 2] = -3.0  # as an implausible model would give
    with pytest.raises(RigIOError, match=r"line 8 \(data row 7\), target .*: the command of "
                                         r"cable 3 is -3.0 mm <= 0"):
        compensate.check_commands("trajectory.csv", table, model, cmds)
    cmds[6, 2] = good + 50.0  # a cable 50 mm too long is slack
    with pytest.raises(RigIOError, match=r"line 8 \(data row 7\).*cable 3 would go slack"):
        compensate.check_commands("trajectory.csv", table, model, cmds)


# ------------------------------------------------------------- defect 5: strict values


@pytest.mark.parametrize("value,match", [
    ("true", r"\[mechanism\]: mass_kg must be a number, got True \(a boolean\)"),
    ('"0.3"', r"\[mechanism\]: mass_kg must be a number, got '0.3' \(a string\)"),
])
def test_mass_as_boolean_or_string_is_rejected(tmp_path, value, match):
    p = tmp_path / "s.toml"
    p.write_text(Path(RIG_TOML).read_text().replace("mass_kg = 0.3", f"mass_kg = {value}"))
    with pytest.raises(ValueError, match=match):
        load_scenario(p)


@pytest.mark.parametrize("text,match", [("nan", "must be finite, got nan"),
                                        ("-5", "must be > 0, got -5.0"),
                                        ("abc", "must be a number, got 'abc'")])
def test_min_tension_option_is_strict(tmp_path, measured, capsys, text, match):
    f = _identified(tmp_path, measured)
    out = tmp_path / "c.csv"
    assert compensate.main([str(f), str(_line(tmp_path)), "--out", str(out),
                            "--min-tension-N", text]) == 2
    err = capsys.readouterr().err
    assert "argument --min-tension-N" in err and match in err and not out.exists()


def test_zero_noise_sigma_in_the_rig_file_is_an_error_not_016(tmp_path, measured, capsys):
    rig = tmp_path / "rig.toml"
    rig.write_text(Path(RIG_TOML).read_text().replace("noise_sigma_mm = 0.16",
                                                      "noise_sigma_mm = 0.0"))
    assert "noise_sigma_mm = 0.0" in rig.read_text()
    c, y = measured
    out = tmp_path / "i.toml"
    assert calibrate.main([str(rig), str(_csv(tmp_path, c, y)), "--out", str(out)]) == 2
    assert "[sensor] noise_sigma_mm = 0.0" in capsys.readouterr().err and not out.exists()
    assert calibrate.main([str(rig), str(_csv(tmp_path, c, y)), "--out", str(out),
                           "--noise-sigma-mm", "0.2", "--no-progress"]) == 0
    assert tomllib.loads(out.read_text())["identified"]["noise_sigma_mm"] == 0.2


def test_values_parser_rules():
    assert values.number(3, "k", integer=True, ge=0) == 3
    for bad, match in [(2.0, "must be an integer"), (True, "a boolean"), (-1, ">= 0")]:
        with pytest.raises(ValueError, match=match):
            values.number(bad, "k", integer=True, ge=0)
    with pytest.raises(ValueError, match=r"x must be > 0, got -5.0$"):
        values.number(np.float64(-5.0), "x", gt=0)  # a plain number, no np.float64(...)
    with pytest.raises(ValueError, match=r"a has a non-finite entry at row 2, column 1"):
        values.array([[1.0, 2.0], [float("inf"), 0.0]], "a")


# ------------------------------------------------------ defect 6: messages, not tracebacks


def _main_exit(fn, argv, capsys):
    try:
        code = fn(argv)
    except SystemExit as exc:
        code = exc.code
    return code, capsys.readouterr().err


def test_calibrate_empty_fit(tmp_path, measured, capsys):
    c, y = measured
    code, err = _main_exit(calibrate.main, [RIG_TOML, str(_csv(tmp_path, c, y)), "--out",
                                            str(tmp_path / "o.toml"), "--fit", ""], capsys)
    assert code == 2 and "--fit: give at least one group" in err


def test_compare_bad_arguments_are_messages(tmp_path, capsys):
    from experiments import compare

    bad = tmp_path / "invalid.toml"
    bad.write_text("name = 'x'\n[mechanism]\nmass_kg = 1\n")
    afile = tmp_path / "afile"
    afile.write_text("x")
    base = ["--methods", "none", "--no-benchmark", "--executor", "serial"]
    cases = [
        (["--scenario", str(bad), "--out", str(tmp_path / "o")], "scenario: "),
        (["--out", str(afile)], "is an existing file, not a directory"),
        (["--seeds", "-1", "--out", str(tmp_path / "o")], "seeds: -1 is negative"),
        (["--seeds", "1-x", "--out", str(tmp_path / "o")], "is not an integer or a range"),
        (["--workers", "0", "--out", str(tmp_path / "o")], "must be >= 1"),
    ]
    for argv, match in cases:
        code, err = _main_exit(compare.main, base + argv, capsys)
        assert code == 2 and match in err and "Traceback" not in err, (argv, err)
    assert not (tmp_path / "o").exists()


def test_unreachable_dask_scheduler_is_one_clear_error(tmp_path):
    from experiments.executor import DASK_CONNECT_TIMEOUT_S, dask_available

    if not dask_available():
        pytest.skip("dask[distributed] not installed")
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "experiments.compare", "--methods", "none",
                        "--seeds", "0", "--no-benchmark", "--no-progress", "--executor",
                        "dask://127.0.0.1:1", "--out", str(tmp_path / "never-written")],
                       cwd=ROOT, capture_output=True, text=True, check=False,
                       env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert time.monotonic() - t0 < DASK_CONNECT_TIMEOUT_S + 40
    assert p.returncode == 2, p.stderr
    assert "cannot reach the Dask scheduler at tcp://127.0.0.1:1" in p.stderr
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "never-written").exists()


def test_negative_seed_and_nan_control_period_are_messages():
    with pytest.raises(ValueError, match="truth_seed must be >= 0, got -1"):
        Rig("li2023", truth_seed=-1)
    with pytest.raises(ValueError, match="control_period_s must be finite, got nan"):
        Rig("li2023", control_period_s=float("nan"))


# ------------------------------------------------------------ defect 7: better messages


def test_bom_csv_reads_like_plain(tmp_path, measured):
    c, y = measured
    f = _csv(tmp_path, c, y)
    g = tmp_path / "bom.csv"
    g.write_bytes(b"\xef\xbb\xbf" + f.read_bytes())
    a, b = read_measured_csv(f, li2023()), read_measured_csv(g, li2023())
    np.testing.assert_array_equal(a.commands_mm, b.commands_mm)
    np.testing.assert_array_equal(a.measured_mm, b.measured_mm)


def test_negative_drive_length_message_is_plain_and_one_based(tmp_path, measured):
    c, y = measured
    c = c.copy()
    c[4, 1] = -5.0
    with pytest.raises(RigIOError, match=r"line 6 \(data row 5\), column 2 'c2': drive length "
                                         r"-5.0 must be > 0") as exc:
        read_measured_csv(_csv(tmp_path, c, y), li2023())
    assert "np.float64" not in str(exc.value)


def test_library_row_numbers_become_file_lines(tmp_path, measured, capsys):
    c = plan_measurements(li2023(), 40)
    cmds = c.commands_mm.copy()
    cmds[5] = 0.2  # a drive length of 0.2 mm: the free length goes non-positive in the fit
    f = _csv(tmp_path, cmds, c.points_mm)
    assert calibrate.main([RIG_TOML, str(f), "--out", str(tmp_path / "o.toml"),
                           "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert str(f) in err and "line 7 (data row 6)" in err and "row 5" not in err


def test_missing_out_directory_is_named(tmp_path, measured, capsys):
    c, y = measured
    out = tmp_path / "no" / "such" / "identified.toml"
    assert calibrate.main([RIG_TOML, str(_csv(tmp_path, c, y)), "--out", str(out),
                           "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"the directory {out.parent} does not exist" in err and ".tmp" not in err


def test_de_keeps_the_projects_nan_and_shape_errors():
    import optimizers

    de = optimizers.get("de")
    bounds = np.array([[-1.0, 1.0], [-1.0, 1.0]])
    with pytest.raises(ValueError, match="returned NaN"):
        de.minimize(lambda X: np.full(X.shape[0], np.nan), bounds, 200, 0)
    with pytest.raises(ValueError, match=r"must return shape \(k,\)"):
        de.minimize(lambda X: np.zeros((X.shape[0], 2)), bounds, 200, 0)


# ------------------------------------------------------------- defect 9: long logs


def test_streaming_identification_matches_the_direct_one(monkeypatch):
    """The two-stage, chunked path (thresholds lowered so that 3000 rows take it) gives the
    direct identification's parameters to within a small fraction of their standard errors."""
    mech = li2023()
    rng = np.random.default_rng(7)
    P = np.column_stack([rng.uniform(-300, 300, 3000), rng.uniform(-400, 400, 3000)])
    rig = Rig("li2023_rigid", truth_seed=5)
    rig.reset()
    cmds = mech.nominal_command(P)
    y = rig.execute(cmds).measured_mm
    direct = identify_elastostatic(mech, cmds, y, noise_sigma_mm=0.16)
    monkeypatch.setattr(streaming, "DIRECT_MAX_ROWS", 1000)
    monkeypatch.setattr(streaming, "PREFIX_ROWS", 500)
    monkeypatch.setattr(streaming, "CHUNK_ROWS", 700)
    seen = []
    two = streaming.identify(mech, cmds, y, noise_sigma_mm=0.16,
                             progress=lambda stage, n: seen.append(stage))
    assert two.success and two.n_measurements == 3000
    assert np.all(np.abs(two.x - direct.x) < 0.1 * direct.x_std)
    np.testing.assert_allclose(two.x_std, direct.x_std, rtol=0.02)
    np.testing.assert_allclose(two.singular_values, direct.singular_values, rtol=0.02)
    assert two.rms_residual_mm == pytest.approx(direct.rms_residual_mm, rel=1e-4)
    assert seen.count("refine") >= 2 and "basin" in seen
