"""The play operator's prefix scan equals the sequential recurrence bit for bit (issue #11, 9)."""

import numpy as np
import pytest

from cdpm_env.model.friction import PlayState, play_operator, play_operator_with_derivative


def _sequential(c, b, state):
    """The recurrence of the module docstring, one command at a time (the reference)."""
    g = state.last_command_mm + state.delta_mm
    d = np.zeros(c.shape[1])
    out, D = np.empty_like(c), np.empty_like(c)
    for k in range(c.shape[0]):
        d = np.where(g < c[k] - b, -1.0, np.where(g > c[k] + b, 1.0, d))
        g = np.minimum(np.maximum(g, c[k] - b), c[k] + b)
        out[k], D[k] = g, d
    return np.clip(out - c, -b, b), D


@pytest.mark.parametrize("n", [1, 2, 3, 7, 64, 1000, 1025])
def test_scan_equals_the_recurrence(n):
    rng = np.random.default_rng(n)
    # a random walk with steps comparable to the play width: the bounds are hit many times
    c = 2000.0 + np.cumsum(rng.normal(0.0, 1.0, (n, 4)), axis=0)
    b = np.array([0.0, 0.3, 1.2, 5.0])
    state = PlayState(rng.uniform(-0.2, 0.2, 4) * [0, 1, 1, 1], c[0] + rng.normal(0, 1, 4))
    ref, Dref = _sequential(c, b, state)
    out, D, end = play_operator_with_derivative(c, b, state)
    np.testing.assert_array_equal(out, ref)
    np.testing.assert_array_equal(D, Dref)
    out2, end2 = play_operator(c, b, state)
    np.testing.assert_array_equal(out2, ref)
    np.testing.assert_array_equal(end.delta_mm, ref[-1])
    np.testing.assert_array_equal(end2.last_command_mm, c[-1])
    if n >= 64:  # the walk reaches both bounds: the test exercises both branches
        assert {-1.0, 1.0} <= set(np.unique(D[:, 2]))
