"""The one set of input checks (cdpm_env.validation): shapes, finite rows, grid size, workspace."""

import numpy as np
import pytest

from cdpm_env import validation

SQUARE = np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]]) * 100.0


def test_points_shape_single_point_and_1_based_rows():
    P = validation.as_points([3.0, 4.0])
    assert P.shape == (1, 2) and P.dtype == np.float64
    with pytest.raises(ValueError, match=r"points_mm must have shape \(n, 2\).*got \(3, 3\)"):
        validation.as_points(np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"target must have shape.*got \(2,\)"):
        validation.as_points([1.0, 2.0], "target", allow_single=False)
    with pytest.raises(ValueError, match=r"got \(0, 2\)"):
        validation.as_points(np.zeros((0, 2)), min_rows=1)
    bad = np.zeros((4, 2))
    bad[2, 1] = np.inf  # the third row
    with pytest.raises(ValueError, match=r"points_mm row 3 is not finite: \[0.0, inf\]"):
        validation.as_points(bad)
    assert validation.as_points(bad, finite=False) is bad  # shape-only check: no copy
    assert validation.as_points(bad, finite=False, copy=True) is not bad
    with pytest.raises(ValueError, match="array of numbers"):
        validation.as_points([[1.0, 2.0], [3.0]])


def test_commands_are_positive_finite_rows_of_m():
    c = validation.as_commands(np.full(4, 900.0), 4)
    assert c.shape == (1, 4)
    with pytest.raises(ValueError, match=r"commands_mm must have shape \(n, 4\), got \(2, 3\)"):
        validation.as_commands(np.ones((2, 3)), 4)
    with pytest.raises(ValueError, match=r"commands_mm must have shape \(n, 4\), got \(4,\)"):
        validation.as_commands(np.ones(4), 4, allow_single=False)
    c = np.full((3, 4), 900.0)
    c[1, 3] = 0.0
    with pytest.raises(ValueError, match=r"commands_mm row 2 has a non-positive length"):
        validation.as_commands(c, 4)
    c[1, 3] = np.nan
    with pytest.raises(ValueError, match=r"commands_mm row 2 is not finite"):
        validation.as_commands(c, 4)
    # lengths that may be anything finite (no positivity), named as the caller says
    assert validation.as_rows(-np.ones((2, 4)), 4, "delta_mm").shape == (2, 4)


def test_grid_size():
    assert validation.grid_size(10) == 10.0
    for bad in (0.0, -5.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="grid_mm must be finite and > 0"):
            validation.grid_size(bad)
    with pytest.raises(ValueError, match="cell_mm must be a number"):
        validation.grid_size("ten", "cell_mm")


def test_workspace_is_the_convex_hull_with_a_margin():
    eq = validation.hull_equations(SQUARE)
    P = np.array([[0.0, 0.0], [99.5, 0.0], [100.0, 100.0], [100.5, 0.0], [0.0, -101.0]])
    # signed distance to the square's sides (|n| = 1): max(|x|, |y|) - 100
    dist = np.max(np.abs(P), axis=1) - 100.0
    for slack in (-1.0, 0.0, 0.75):
        np.testing.assert_array_equal(validation.inside_hull(eq, P, slack), dist <= slack)
    ok = validation.check_inside_workspace(SQUARE, P[:2], "trajectory", margin_mm=0.25)
    assert ok is not None
    with pytest.raises(ValueError, match=r"trajectory row 2 \[99.5, 0.0\] lies outside"):
        validation.check_inside_workspace(SQUARE, P[:2], "trajectory", margin_mm=1.0)


def test_first_row_and_labels():
    assert validation.row_label(0) == "row 1"
    assert validation.first_row(np.array([False, False, True, True])) == 2
    assert validation.first_row(np.array([[False, False], [False, True]])) == 1
    assert validation.first_row(np.zeros((3, 2), bool)) is None
