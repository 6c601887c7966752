"""ISO 9283 metrics and the paper's statistics on hand-computed cases."""

import numpy as np
import pytest

from cdpm_env.task.metrics import (
    error_statistics,
    mean_error,
    paper_atp,
    path_accuracy,
    path_repeatability,
    pose_accuracy,
    pose_repeatability,
    position_errors,
)


def test_pose_accuracy_known_barycentre():
    attained = np.array([[1.0, 0.0], [3.0, 0.0], [2.0, 3.0], [2.0, 1.0]])  # barycentre (2, 1)
    assert pose_accuracy([-1.0, -3.0], attained) == pytest.approx(5.0)  # 3-4-5
    # 3-D and batched over poses
    att3 = np.stack([np.c_[attained, np.zeros(4)], np.c_[attained, np.full(4, 12.0)]])
    np.testing.assert_allclose(pose_accuracy([[2, 1, 0], [2, 1, 0]], att3), [0.0, 12.0])


def test_pose_repeatability_known_value():
    # four visits at distance 1 from their barycentre (0, 0): l_bar = 1, S_l = 0
    att = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    assert pose_repeatability(att) == pytest.approx(1.0)
    # distances 1, 1, 3, 3 from barycentre (0, 0): l_bar = 2, S_l = sqrt(4/3)
    att = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 3.0], [0.0, -3.0]])
    assert pose_repeatability(att) == pytest.approx(2.0 + 3.0 * np.sqrt(4.0 / 3.0))


def test_path_accuracy_and_repeatability_known_values():
    commanded = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    run1 = commanded + [[0.0, 1.0], [0.0, 2.0], [1.0, 0.0]]
    run2 = commanded + [[0.0, 3.0], [0.0, -2.0], [1.0, 0.0]]
    attained = np.stack([run1, run2])  # (n=2, m=3, 2)
    # barycentres: (0, 2), (10, 0), (21, 0) -> distances 2, 0, 1 -> AT_p = 2
    assert path_accuracy(commanded, attained) == pytest.approx(2.0)
    # distances from the barycentres: point 0: 1, 1; point 1: 2, 2; point 2: 0, 0 -> RT_p = 2
    assert path_repeatability(attained) == pytest.approx(2.0)
    # batched over two experiments
    # shifted by (0, 5): barycentres (0, 7), (10, 5), (21, 5) -> distances 7, 5, sqrt(26)
    both = np.stack([attained, attained + [0.0, 5.0]])
    np.testing.assert_allclose(path_accuracy(commanded, both), [2.0, 7.0])
    np.testing.assert_allclose(path_repeatability(both), [2.0, 2.0])


def test_paper_atp_is_the_max_error_of_one_run():
    commanded = np.zeros((4, 2))
    attained = np.array([[3.0, 4.0], [1.0, 0.0], [0.0, -6.0], [0.5, 0.5]])
    assert paper_atp(commanded, attained) == pytest.approx(6.0)
    assert paper_atp(commanded, attained) == path_accuracy(commanded, attained[None])


def test_mean_error_and_statistics():
    errors = np.array([[3.0, 4.0], [0.0, 1.0], [0.0, -6.0], [2.0, 0.0]])  # norms 5, 1, 6, 2
    assert mean_error(errors) == pytest.approx(3.5)  # Eq. 17
    stats = error_statistics(errors)
    assert stats.max_mm == pytest.approx(6.0)
    assert stats.mean_mm == pytest.approx(3.5)
    # sum of squared deviations: 2.25 + 6.25 + 6.25 + 2.25 = 17
    assert stats.variance_mm2 == pytest.approx(17.0 / 3.0)
    assert stats.std_mm == pytest.approx(np.sqrt(17.0 / 3.0))
    assert error_statistics(errors, ddof=0).variance_mm2 == pytest.approx(17.0 / 4.0)
    np.testing.assert_allclose(position_errors(np.zeros(2), errors), [5, 1, 6, 2])


def test_paper_variance_is_in_mm2():
    """Bhatia-Davis: errors in [0, max] with mean mu have variance <= mu (max - mu)."""
    bound = 4.228 * (10.064 - 4.228)
    assert 4.461 < bound < 4.461**2 * 1.25  # std 4.461 would use ~80 % of the extreme bound


def test_validation_names_shapes():
    with pytest.raises(ValueError, match="attained_mm"):
        pose_accuracy([0.0, 0.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="d = 2.*d = 3"):
        pose_accuracy([0.0, 0.0], np.zeros((3, 3)))
    with pytest.raises(ValueError, match="m = 3 path points.*m = 4"):
        path_accuracy(np.zeros((3, 2)), np.zeros((2, 4, 2)))
    with pytest.raises(ValueError, match="n >= 2"):
        pose_repeatability(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="n >= 2"):
        path_repeatability(np.zeros((1, 5, 2)))
    with pytest.raises(ValueError, match="errors_mm"):
        mean_error(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="non-finite"):
        error_statistics([[np.nan, 0.0], [1.0, 1.0]])
    with pytest.raises(ValueError, match="m = 3 path points"):
        paper_atp(np.zeros((3, 2)), np.zeros((4, 2)))
