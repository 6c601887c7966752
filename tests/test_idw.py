"""Inverse-distance weighting in cable-length space (Eq. 26-29): cdpm_env.compensation.idw."""

import numpy as np
import pytest

from cdpm_env.compensation.idw import CableSpaceIDW, idw_weights
from cdpm_env.task.targets import line_p2p3, unique_vertices

ANCHORS = np.array([[-750.0, 1050.0], [750.0, 1050.0], [750.0, -1050.0], [-750.0, -1050.0]])


def lengths(P):
    """Cable lengths |a_i - P|, written out (n, m)."""
    return np.linalg.norm(ANCHORS[None, :, :] - np.atleast_2d(P)[:, None, :], axis=2)


# --- idw_weights --------------------------------------------------------------------------------
def test_weights_sum_to_one():
    d = np.random.default_rng(0).uniform(0.1, 50.0, size=(200, 4))
    for r in (0.5, 1.0, 2.0):
        w = idw_weights(d, r)
        np.testing.assert_allclose(w.sum(axis=-1), 1.0, rtol=0, atol=1e-15)
        assert np.all(w > 0)
        # the nearest vertex has the largest weight
        assert np.array_equal(np.argmax(w, axis=1), np.argmin(d, axis=1))


def test_weights_on_a_hand_computed_case():
    d = np.array([1.0, 2.0, 4.0, 4.0])
    # r = 1: 1/d = 1, 1/2, 1/4, 1/4, sum 2
    np.testing.assert_allclose(idw_weights(d, 1.0), [0.5, 0.25, 0.125, 0.125], rtol=1e-15)
    # r = 2: 1, 1/4, 1/16, 1/16, sum 11/8
    np.testing.assert_allclose(idw_weights(d, 2.0), np.array([16, 4, 1, 1]) / 22, rtol=1e-15)
    # batched: rows are independent
    w = idw_weights(np.stack([d, 2 * d, [3.0, 3.0, 3.0, 3.0]]))
    np.testing.assert_allclose(w[0], w[1], rtol=1e-15)
    np.testing.assert_allclose(w[2], 0.25, rtol=1e-15)


def test_zero_distance_gives_weight_one_on_that_vertex():
    w = idw_weights(np.array([[3.0, 0.0, 1.0, 2.0], [0.0, 1e-300, 5.0, 5.0]]))
    np.testing.assert_array_equal(w, [[0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    # two coincident vertices at distance 0 share the weight
    np.testing.assert_array_equal(idw_weights(np.array([0.0, 0.0, 1.0, 1.0])), [0.5, 0.5, 0, 0])


@pytest.mark.parametrize("bad", [-1.0, np.nan, np.inf])
def test_bad_distances_raise(bad):
    with pytest.raises(ValueError, match="finite and >= 0"):
        idw_weights(np.array([1.0, bad, 2.0, 3.0]))


# --- CableSpaceIDW ------------------------------------------------------------------------------
class LinearField(CableSpaceIDW):
    """A CableSpaceIDW whose vertex errors come from a field linear in cable-length space,
    Delta l(l) = A l + b, instead of from measured positions (which cannot realise an arbitrary
    field: reached positions give only errors l(x) - l(x') on the 2-D length manifold)."""

    def with_field(self, A, b):
        object.__setattr__(self, "A", np.asarray(A, dtype=np.float64))
        object.__setattr__(self, "b", np.asarray(b, dtype=np.float64))
        return self

    @property
    def vertex_errors_mm(self):
        return self.vertex_lengths_mm @ self.A.T + self.b


A_FIELD = np.random.default_rng(1).normal(scale=1e-3, size=(4, 4))
B_FIELD = np.array([0.5, -1.0, 2.0, 0.25])


def test_linear_field_reproduced_at_vertices_and_bounded_inside():
    grid_mm = 20.0
    pts = line_p2p3()
    vertices, _ = unique_vertices(pts, grid_mm)
    idw = LinearField(ANCHORS, grid_mm, vertices, vertices.copy()).with_field(A_FIELD, B_FIELD)
    # at the vertices: exactly the vertex values (a target on a vertex has weight 1 there); a
    # point on a vertex belongs to the cell of which it is the lower-left corner, so take those
    on_vertices = np.unique(np.floor(pts / grid_mm) * grid_mm, axis=0)
    expected = lengths(on_vertices) @ A_FIELD.T + B_FIELD
    np.testing.assert_allclose(idw.correction_mm(on_vertices), expected, rtol=0, atol=1e-12)
    # inside the cells the line crosses (4 random points in each):
    # interpolated - true = A (sum_K w_K l_K - l), so |.| <= |A|_2 max_K |l_K - l|_2
    rng = np.random.default_rng(2)
    inside = np.repeat(np.floor(pts / grid_mm) * grid_mm, 4, axis=0)
    inside = inside + rng.uniform(0.0, grid_mm, size=inside.shape)
    got = idw.correction_mm(inside)
    truth = lengths(inside) @ A_FIELD.T + B_FIELD
    idx, _ = idw.weights(inside)
    corner_lengths = lengths(vertices[idx.reshape(-1)]).reshape(len(inside), 4, 4)
    spread = np.linalg.norm(corner_lengths - lengths(inside)[:, None, :], axis=2).max(axis=1)
    bound = np.linalg.norm(A_FIELD, 2) * spread
    err = np.linalg.norm(got - truth, axis=1)
    assert np.all(err <= bound + 1e-12)
    assert err.max() > 0  # IDW is not exact for a linear field, only bounded
    # each cable changes by at most the distance moved: spread <= sqrt(m) * cell diagonal
    assert spread.max() <= 2.0 * np.sqrt(2.0) * grid_mm
    # a convex combination: inside the range of the cell's 4 vertex values, per cable
    values = idw.vertex_errors_mm[idx]  # (n, 4, m)
    assert np.all(got >= values.min(axis=1) - 1e-12) and np.all(got <= values.max(axis=1) + 1e-12)
    # the constant part passes through exactly (the weights sum to 1)
    const = LinearField(ANCHORS, grid_mm, vertices, vertices).with_field(np.zeros((4, 4)), B_FIELD)
    np.testing.assert_allclose(const.correction_mm(inside), np.tile(B_FIELD, (len(inside), 1)),
                               rtol=0, atol=1e-12)


def test_weights_use_squared_cable_space_distances():
    grid_mm = 10.0
    vertices = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    idw = CableSpaceIDW(ANCHORS, grid_mm, vertices, vertices)
    p = np.array([[2.0, 3.0]])
    idx, w = idw.weights(p)
    d = np.sum((lengths(vertices[idx[0]]) - lengths(p)) ** 2, axis=1)  # d_K = |l_tK - l|^2
    np.testing.assert_allclose(w[0], (1 / d) / np.sum(1 / d), rtol=1e-12)
    np.testing.assert_array_equal(vertices[idx[0]], vertices)  # cell_vertices order
    # perfect measurements (reached = vertex): no correction anywhere
    np.testing.assert_array_equal(idw.correction_mm(p), np.zeros((1, 4)))


def test_measured_errors_give_the_cable_length_difference_at_vertices():
    """Eq. 26 with the sign of the module docstring: Delta l_tK = l(x_tK) - l(x_trK)."""
    grid_mm = 40.0
    vertices, _ = unique_vertices(line_p2p3(), grid_mm)
    shift = np.array([1.5, -2.0])  # the rig lands 2.5 mm off every vertex
    idw = CableSpaceIDW(ANCHORS, grid_mm, vertices, vertices + shift)
    expected = lengths(vertices) - lengths(vertices + shift)
    np.testing.assert_allclose(idw.vertex_errors_mm, expected, rtol=0, atol=1e-12)
    corners = np.floor(line_p2p3() / grid_mm) * grid_mm  # vertices whose cell was measured
    rows = [int(np.flatnonzero((vertices == c).all(axis=1))[0]) for c in corners]
    np.testing.assert_allclose(idw.correction_mm(corners), expected[rows], rtol=0, atol=1e-12)
    # adding the correction moves the lengths of x + shift back towards those of x: to first order
    # the correction is -J shift (J rows u_i^T pointing from the exit point to the end-effector)
    u = (vertices[:, None, :] - ANCHORS[None]) / lengths(vertices)[:, :, None]
    np.testing.assert_allclose(expected, -u @ shift, rtol=0, atol=0.01)


def test_missing_vertex_raises_naming_the_point_row():
    grid_mm = 10.0
    vertices = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    idw = CableSpaceIDW(ANCHORS, grid_mm, vertices, vertices)
    with pytest.raises(ValueError, match=r"point row 3 \[15.0, 5.0\]: vertex \[20.0, 0.0\]"):
        idw.correction_mm(np.array([[1.0, 1.0], [9.0, 9.0], [15.0, 5.0]]))
    with pytest.raises(ValueError, match=r"\(K, 2\)"):
        CableSpaceIDW(ANCHORS, grid_mm, vertices, vertices[:3])
    with pytest.raises(ValueError, match="finite"):
        CableSpaceIDW(ANCHORS, grid_mm, vertices, np.full((4, 2), np.nan))
    with pytest.raises(ValueError, match="grid_mm"):
        CableSpaceIDW(ANCHORS, 0.0, vertices, vertices)
