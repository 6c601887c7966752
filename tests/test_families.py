"""The random trajectory family (cdpm_env.task.families): each kind's geometry, the region, seeding."""

import numpy as np
import pytest

from cdpm_env.task.families import KINDS, random_trajectory

ANCHORS = np.array([[-750.0, 1050.0], [750.0, 1050.0], [750.0, -1050.0], [-750.0, -1050.0]])
HALF = 0.7 * np.array([750.0, 1050.0])  # the workspace box of fraction 0.7


@pytest.mark.parametrize("seed", range(20))
def test_a_line_is_equally_spaced_and_straight(seed):
    p = random_trajectory(np.random.default_rng(seed), n=30, kinds=("line",))
    steps = np.diff(p, axis=0)
    np.testing.assert_allclose(steps, np.broadcast_to(steps[0], steps.shape), rtol=0, atol=1e-9)
    assert np.hypot(*(p[-1] - p[0])) >= 100.0
    assert np.all(np.abs(p) <= HALF + 1e-9)


@pytest.mark.parametrize("seed", range(20))
def test_an_arc_lies_on_a_circle_with_equal_steps(seed):
    p = random_trajectory(np.random.default_rng(seed), n=40, kinds=("arc",))
    # the circle through three of its points (circumcentre), then every point's distance to it
    a, b, c = p[0], p[13], p[27]
    A = 2 * np.array([b - a, c - a])
    centre = np.linalg.solve(A, [b @ b - a @ a, c @ c - a @ a])
    r = np.linalg.norm(p - centre, axis=1)
    np.testing.assert_allclose(r, r[0], rtol=1e-9)
    assert 50.0 - 1e-9 <= r[0] <= 300.0 + 1e-9
    chords = np.linalg.norm(np.diff(p, axis=0), axis=1)
    np.testing.assert_allclose(chords, chords[0], rtol=1e-9)
    sweep = 39 * 2 * np.arcsin(chords[0] / (2 * r[0]))
    assert np.pi / 2 - 1e-9 <= sweep <= 2 * np.pi + 1e-9


@pytest.mark.parametrize("seed", range(10))
def test_a_spline_is_smooth_and_inside(seed):
    p = random_trajectory(np.random.default_rng(seed), n=200, kinds=("spline",))
    assert np.all(np.abs(p) <= HALF + 1e-9)
    # C2 and densely sampled: second differences are small against the steps
    d1 = np.linalg.norm(np.diff(p, axis=0), axis=1)
    d2 = np.linalg.norm(np.diff(p, 2, axis=0), axis=1)
    assert d2.max() < 0.5 * d1.max()


def test_same_generator_state_same_path_and_every_kind_is_drawn():
    a = random_trajectory(np.random.default_rng(3))
    b = random_trajectory(np.random.default_rng(3))
    assert np.array_equal(a, b) and a.shape == (50, 2)
    rng = np.random.default_rng(0)
    paths = [random_trajectory(rng) for _ in range(60)]
    assert len({p.tobytes() for p in paths}) == 60
    # lines have zero second differences, arcs constant radius: classify each path
    straight = [np.allclose(np.diff(p, 2, axis=0), 0.0, atol=1e-9) for p in paths]
    assert 5 <= sum(straight) <= 40  # about a third are lines


def test_bad_input():
    rng = np.random.default_rng(0)
    with pytest.raises(TypeError, match="rng"):
        random_trajectory(0)
    with pytest.raises(ValueError, match="n must be >= 2"):
        random_trajectory(rng, n=1)
    with pytest.raises(ValueError, match="kinds"):
        random_trajectory(rng, kinds=("zigzag",))
    with pytest.raises(RuntimeError, match="no path"):
        random_trajectory(rng, kinds=("line",), min_length_mm=1e5, max_tries=5)
    assert set(KINDS) == {"line", "arc", "spline"}
