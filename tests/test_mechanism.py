"""Validation of the nominal Mechanism, its TOML reader and the pretension rule."""

import numpy as np
import pytest

from cdpm_env.model.mechanism import Mechanism, li2023

GOOD = {
    "anchors_mm": [[-750.0, 1050.0], [750.0, 1050.0], [750.0, -1050.0], [-750.0, -1050.0]],
    "mass_kg": 0.3,
    "cable_EA_N": 5000.0,
    "pretension_N": 20.0,
}


def make(**changes):
    kw = dict(GOOD)
    kw.update(changes)
    return Mechanism(**kw)


@pytest.mark.parametrize(
    "field, value",
    [
        ("anchors_mm", [[-750.0, 1050.0], [np.nan, 1050.0], [750.0, -1050.0], [-750.0, -1050.0]]),
        ("anchors_mm", [[-750.0, np.inf], [750.0, 1050.0], [750.0, -1050.0]]),
        ("anchors_mm", [[0.0, 0.0]]),  # m < 2
        ("anchors_mm", [[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [0.0, 10.0]]),  # duplicate
        ("anchors_mm", [[0.0, 0.0], [0.0, 10.0], [0.0, 20.0], [0.0, -5.0]]),  # one vertical line
        ("anchors_mm", np.zeros((4, 3))),  # wrong shape
        ("anchors_mm", np.zeros(8)),  # wrong shape
        ("anchors_mm", "abc"),
        ("mass_kg", 0.0),
        ("mass_kg", -0.3),
        ("mass_kg", np.nan),
        ("mass_kg", np.inf),
        ("cable_EA_N", 0.0),
        ("cable_EA_N", -1.0),
        ("cable_EA_N", np.nan),
        ("pretension_N", -1e-3),
        ("pretension_N", np.nan),
        ("pretension_N", "x"),
    ],
)
def test_bad_input_raises_value_error_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        make(**{field: value})


def test_zero_pretension_is_allowed_and_fields_are_float64():
    mech = make(pretension_N=0.0)
    assert mech.pretension_N == 0.0
    assert mech.anchors_mm.dtype == np.float64 and mech.anchors_mm.shape == (4, 2)
    assert not mech.anchors_mm.flags.writeable
    assert mech.m == 4
    np.testing.assert_allclose(mech.weight_N, [0.0, -0.3 * 9.81])


def test_pretension_rule_values_and_round_trip():
    mech = li2023()
    l = np.array([[1000.0, 1200.0, 1300.0, 1400.0]])
    cmd = mech.command_from_geometric(l)
    # l - T_pre * l / EA with T_pre = 20 N, EA = 5000 N
    np.testing.assert_allclose(cmd, l - 20.0 * l / 5000.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(mech.geometric_from_command(cmd), l, rtol=0, atol=1e-12)


def test_contains_with_margin():
    mech = li2023()
    pts = np.array([[0.0, 0.0], [749.0, 0.0], [751.0, 0.0], [0.0, 1049.0]])
    np.testing.assert_array_equal(mech.contains(pts), [True, True, False, True])
    np.testing.assert_array_equal(mech.contains(pts, margin_mm=2.0), [True, False, False, False])


def _write(tmp_path, body):
    path = tmp_path / "scenario.toml"
    path.write_text(body)
    return path


TOML_OK = """
name = "t"
[mechanism]
anchors_mm = [[-750.0, 1050.0], [750.0, 1050.0], [750.0, -1050.0], [-750.0, -1050.0]]
mass_kg = 0.3
cable_EA_N = 5000.0
pretension_N = 20.0
"""


def test_from_toml_reads_the_mechanism_table(tmp_path):
    mech = Mechanism.from_toml(_write(tmp_path, TOML_OK))
    ref = li2023()
    np.testing.assert_array_equal(mech.anchors_mm, ref.anchors_mm)
    assert (mech.mass_kg, mech.cable_EA_N, mech.pretension_N) == (0.3, 5000.0, 20.0)
    back = Mechanism.from_mapping(ref.to_mapping())
    np.testing.assert_array_equal(back.anchors_mm, ref.anchors_mm)
    assert (back.mass_kg, back.cable_EA_N, back.pretension_N) == (0.3, 5000.0, 20.0)


def test_from_toml_unknown_key(tmp_path):
    path = _write(tmp_path, TOML_OK + "mass_g = 300.0\n")
    with pytest.raises(ValueError, match="mass_g"):
        Mechanism.from_toml(path)


def test_from_toml_missing_key(tmp_path):
    path = _write(tmp_path, TOML_OK.replace("cable_EA_N = 5000.0\n", ""))
    with pytest.raises(ValueError, match="cable_EA_N"):
        Mechanism.from_toml(path)


def test_from_toml_bad_value_names_field_and_file(tmp_path):
    path = _write(tmp_path, TOML_OK.replace("mass_kg = 0.3", "mass_kg = -0.3"))
    with pytest.raises(ValueError, match=r"scenario\.toml.*mass_kg"):
        Mechanism.from_toml(path)


def test_from_toml_without_mechanism_table(tmp_path):
    path = _write(tmp_path, 'name = "t"\n')
    with pytest.raises(ValueError, match="mechanism"):
        Mechanism.from_toml(path)
