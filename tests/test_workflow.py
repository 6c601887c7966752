"""The real-rig workflow: CSV/TOML round trip through the calibrate and compensate CLIs, the
best compensator on li2023, and the errors of malformed input files."""

import subprocess
import sys

import numpy as np
import pytest

from cdpm_env.cli import calibrate, compensate
from cdpm_env.cli.rigfiles import RigIOError, read_measured_csv, write_measured_csv
from cdpm_env.compensation.elastostatic_layer import ElastostaticCompensation, compensated_commands
from cdpm_env.envs.compensation import CompensationEnv
from cdpm_env.identify.elastostatic import identify_elastostatic
from cdpm_env.identify.planning import nominal_commands, plan_measurements
from cdpm_env.sim.rig import Rig
from cdpm_env.sim.scenario import load_scenario, scenario_dir
from cdpm_env.task import metrics, targets

# li2023_rigid: the world the elastostatic model describes (li2023 adds unmodelled effects that
# no model here has, docs/physics.md), so these accuracy bounds hold there
RIG_TOML = str(scenario_dir() / "li2023_rigid.toml")


def _write_line(path):
    line = targets.line_p2p3()
    path.write_text("x_mm,y_mm\n" + "".join(f"{float(x)!r},{float(y)!r}\n" for x, y in line))
    return line


def test_round_trip_matches_the_python_pipeline(tmp_path):
    mech = load_scenario("li2023_rigid").mechanism
    plan = plan_measurements(mech, 40)
    rig = Rig("li2023_rigid", truth_seed=3)
    rig.reset()
    res = rig.execute(plan.commands_mm)
    meas_csv = tmp_path / "measured.csv"
    write_measured_csv(meas_csv, plan.commands_mm, res.measured_mm)
    line = _write_line(tmp_path / "trajectory.csv")
    ident_toml = tmp_path / "identified.toml"
    cmd_csv = tmp_path / "commands.csv"
    assert calibrate.main([RIG_TOML, str(meas_csv), "--out", str(ident_toml)]) == 0
    assert compensate.main([str(ident_toml), str(tmp_path / "trajectory.csv"),
                            "--out", str(cmd_csv)]) == 0
    out = np.loadtxt(cmd_csv, delimiter=",", skiprows=1)
    np.testing.assert_array_equal(out[:, :2], line)
    # the same pipeline in Python
    ident = identify_elastostatic(mech, plan.commands_mm, res.measured_mm, noise_sigma_mm=0.16,
                                  pulley_radius_mm=mech.pulley_radius_mm)
    ref = compensated_commands(ident.model, line)
    np.testing.assert_allclose(out[:, 2:], ref, rtol=0, atol=1e-9)
    rig.reset()
    err_comp = np.hypot(*(rig.execute(out[:, 2:], measure=False).position_mm - line).T).max()
    rig.reset()
    err_nom = np.hypot(*(rig.execute(nominal_commands(mech, line), measure=False).position_mm
                         - line).T).max()
    assert err_comp < 0.35
    assert err_nom > 2.0
    # once through a subprocess: same file contents
    ident2, cmd2 = tmp_path / "identified2.toml", tmp_path / "commands2.csv"
    for args in (["cdpm_env.calibrate", RIG_TOML, str(meas_csv), "--out", str(ident2)],
                 ["cdpm_env.compensate", str(ident2), str(tmp_path / "trajectory.csv"),
                  "--out", str(cmd2)]):
        p = subprocess.run([sys.executable, "-m", *args], check=False, capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
    assert ident2.read_text() == ident_toml.read_text()
    assert cmd2.read_text() == cmd_csv.read_text()


def test_best_compensator_on_li2023():
    env = CompensationEnv(scenario="li2023_rigid", trajectory="line", rig_seed=0)
    layer = ElastostaticCompensation(env, n_points=40)
    layer.reset(seed=0)
    assert layer.calibration_measurements == 40 and env.rig.measurements == 40
    cmds = layer.command_for(env.targets_mm)
    runs = []
    for _ in range(10):
        env.rig.reset()
        runs.append(env.rig.execute(cmds).measured_mm)
    atp = float(metrics.path_accuracy(env.targets_mm, np.array(runs)))
    assert atp < 0.35  # paper: 1.548 mm after ~180 measurements; uncompensated 6.3 mm
    np.testing.assert_allclose(env.unwrapped.feedforward_mm + env.nominal_commands_mm, cmds)


GOOD = "c1,c2,c3,c4,x_meas_mm,y_meas_mm\n"


def _good_rows(n=12):
    mech = load_scenario("li2023").mechanism
    plan = plan_measurements(mech, n)
    return [",".join(repr(float(v)) for v in [*c, *p]) for c, p in
            zip(plan.commands_mm, plan.points_mm)]


def _bad_files():
    rows = _good_rows()
    body = "\n".join(rows) + "\n"
    r3 = rows[2].split(",")
    cases = {
        "missing_column": ("c1,c2,c3,c4,x_meas_mm\n" + "\n".join(
            ",".join(r.split(",")[:5]) for r in rows) + "\n", r"missing column 'y_meas_mm'"),
        "extra_column": ("c1,c2,c3,c4,x_meas_mm,y_meas_mm,temp\n" + "\n".join(
            r + ",1.0" for r in rows) + "\n", r"line 1, column 7: unknown column 'temp'"),
        "non_numeric": (GOOD + "\n".join(rows[:2]) + "\n" + ",".join(r3[:2] + ["abc"] + r3[3:])
                        + "\n" + "\n".join(rows[3:]) + "\n",
                        r"line 4 \(data row 3\), column 3 'c3': 'abc' is not a number"),
        "nan": (GOOD + "\n".join(rows[:2]) + "\n" + ",".join(r3[:5] + ["nan"]) + "\n"
                + "\n".join(rows[3:]) + "\n",
                r"line 4 \(data row 3\), column 6 'y_meas_mm': 'nan' is not finite"),
        "short_row": (GOOD + "\n".join(rows[:4]) + "\n" + ",".join(rows[4].split(",")[:5])
                      + "\n" + "\n".join(rows[5:]) + "\n",
                      r"line 6 \(data row 5\) has 5 cells, the header has 6"),
        "wrong_cables": ("c1,c2,c3,x_meas_mm,y_meas_mm\n" + "\n".join(
            ",".join(r.split(",")[:3] + r.split(",")[4:]) for r in rows) + "\n",
            r"3 cable columns c1..c3 but the rig has m = 4 cables"),
        "too_few_rows": (GOOD + "\n".join(rows[:4]) + "\n",
                         r"4 data row\(s\); at least 10 are needed"),
        "no_command_columns": ("x_meas_mm,y_meas_mm\n1.0,2.0\n", r"missing the command columns"),
    }
    assert body  # the good file is valid (checked below)
    return cases


@pytest.mark.parametrize("case", sorted(_bad_files()))
def test_malformed_csv_names_row_and_column_and_writes_nothing(tmp_path, case, capsys):
    text, pattern = _bad_files()[case]
    f = tmp_path / "measured.csv"
    f.write_text(text)
    out = tmp_path / "identified.toml"
    mech = load_scenario("li2023").mechanism
    with pytest.raises(RigIOError, match=pattern):
        read_measured_csv(f, mech, min_rows=10)
    assert calibrate.main([RIG_TOML, str(f), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("calibrate: error:") and "measured.csv" in err
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["measured.csv"]


def test_good_csv_and_position_columns(tmp_path):
    mech = load_scenario("li2023").mechanism
    f = tmp_path / "m.csv"
    f.write_text(GOOD + "\n".join(_good_rows()) + "\n")
    d = read_measured_csv(f, mech, min_rows=10)
    assert d.commands_mm.shape == (12, 4) and d.kind == "lengths"
    plan = plan_measurements(mech, 12)
    g = tmp_path / "p.csv"
    g.write_text("x_cmd_mm,y_cmd_mm,x_meas_mm,y_meas_mm\n" + "".join(
        f"{float(x)!r},{float(y)!r},{float(x)!r},{float(y)!r}\n" for x, y in plan.points_mm))
    d2 = read_measured_csv(g, mech)
    np.testing.assert_allclose(d2.commands_mm, plan.commands_mm, rtol=0, atol=1e-12)


def test_compensate_rejects_bad_trajectory(tmp_path, capsys):
    t = tmp_path / "trajectory.csv"
    t.write_text("x_mm,y_mm\n0.0,0.0\n0.0,5000.0\n")
    out = tmp_path / "commands.csv"
    ident = tmp_path / "identified.toml"
    mech = load_scenario("li2023").mechanism
    plan = plan_measurements(mech, 12)
    meas = tmp_path / "measured.csv"
    write_measured_csv(meas, plan.commands_mm, plan.points_mm)
    assert calibrate.main([RIG_TOML, str(meas), "--out", str(ident)]) == 0
    assert compensate.main([str(ident), str(t), "--out", str(out)]) == 2
    assert "line 3 (data row 2)" in capsys.readouterr().err
    assert not out.exists()
