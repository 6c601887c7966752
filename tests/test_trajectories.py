"""The paper's trajectories and the IDW grid helpers."""

import numpy as np
import pytest

from cdpm_env.task.targets import (
    cell_vertices,
    circle,
    circle_times_s,
    grid_cells,
    line_endpoints,
    line_p2p3,
    named,
    static_points,
    unique_vertices,
)


def test_circle():
    t = circle_times_s()
    assert t.shape == (51,)
    assert t[0] == 0.0 and t[-1] == pytest.approx(2.5, abs=1e-15)
    np.testing.assert_allclose(np.diff(t), 0.05, rtol=0, atol=1e-15)
    P = circle()
    assert P.shape == (51, 2)
    np.testing.assert_allclose(P[0], [0.0, 200.0], atol=1e-12)
    np.testing.assert_allclose(P[-1], [0.0, 200.0], atol=1e-12)  # phase 2 pi at t = 2.5 s
    np.testing.assert_allclose(np.hypot(P[:, 0], P[:, 1]), 200.0, rtol=0, atol=1e-12)
    # t = 0.625 s is a quarter turn: (200, 0), clockwise
    np.testing.assert_allclose(circle([0.625]), [[200.0, 0.0]], atol=1e-12)
    # consecutive points 0.8 pi * 0.05 = 0.04 pi rad apart
    chord = np.linalg.norm(np.diff(P, axis=0), axis=1)
    np.testing.assert_allclose(chord, 2 * 200 * np.sin(0.02 * np.pi), rtol=1e-12)


def test_line():
    p2, p3 = line_endpoints()
    np.testing.assert_array_equal(p2, [-208.0, 208.0])
    np.testing.assert_array_equal(p3, [208.0, -208.0])
    P = line_p2p3()
    assert P.shape == (50, 2)
    np.testing.assert_array_equal(P[0], p2)
    np.testing.assert_allclose(P[-1], p3, atol=1e-12)
    length = np.linalg.norm(P[-1] - P[0])
    assert length == pytest.approx(0.8 * np.sqrt(2) * 520.0, abs=1e-9)
    np.testing.assert_allclose(np.linalg.norm(np.diff(P, axis=0), axis=1), length / 49, rtol=1e-12)
    np.testing.assert_allclose(P[:, 0], -P[:, 1], atol=1e-12)


def test_static_points_are_seeded_and_in_the_square():
    a = static_points(50, seed=3)
    b = static_points(50, seed=3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, static_points(50, seed=4))
    assert a.shape == (50, 2) and np.all(np.abs(a) <= 260.0)
    np.testing.assert_array_equal(
        static_points(5, seed=np.random.default_rng(7)),
        np.random.default_rng(7).uniform(-260, 260, (5, 2)),
    )


def test_named():
    np.testing.assert_array_equal(named("line"), line_p2p3())
    np.testing.assert_array_equal(named("circle"), circle())
    np.testing.assert_array_equal(named("static", seed=1), static_points(seed=1))
    with pytest.raises(ValueError, match="unknown trajectory"):
        named("square")


def test_grid_hand_worked_case():
    g = 10.0
    pts = np.array([[3.0, 4.0], [-3.0, 14.0], [10.0, -0.0], [-10.0, -20.0], [15.0, 5.0]])
    cells = grid_cells(pts, g)
    # floor(x / g); points on an edge go to the cell above / to the right
    np.testing.assert_array_equal(cells, [[0, 0], [-1, 1], [1, 0], [-1, -2], [1, 0]])
    v = cell_vertices(cells[:1], g)
    np.testing.assert_array_equal(v[0], [[0, 0], [10, 0], [10, 10], [0, 10]])
    verts, index = unique_vertices(pts, g)
    # cells (0,0), (-1,1), (1,0), (-1,-2) -> vertices, row-major (y, then x)
    expected = [
        [-10, -20], [0, -20],
        [-10, -10], [0, -10],
        [0, 0], [10, 0], [20, 0],
        [-10, 10], [0, 10], [10, 10], [20, 10],
        [-10, 20], [0, 20],
    ]  # fmt: skip
    np.testing.assert_array_equal(verts, expected)
    np.testing.assert_array_equal(index[0], [4, 5, 9, 8])
    np.testing.assert_array_equal(index[4], index[2])  # same cell, same vertices
    np.testing.assert_array_equal(verts[index], cell_vertices(cells, g))


@pytest.mark.parametrize("g", [40.0, 20.0, 10.0, 7.3, 0.1])
def test_grid_properties_on_the_paper_paths(g):
    for pts in (line_p2p3(), circle(), static_points(50, seed=0)):
        cells = grid_cells(pts, g)
        v = cell_vertices(cells, g)
        # each point lies in its cell: lower-left <= p < upper-right
        assert np.all(v[:, 0] <= pts) and np.all(pts < v[:, 2])
        np.testing.assert_allclose(v[:, 2] - v[:, 0], g, rtol=1e-12)
        verts, index = unique_vertices(pts, g)
        assert len(np.unique(verts, axis=0)) == len(verts)  # no duplicates
        np.testing.assert_array_equal(verts[index], v)
        # deterministic order: independent of the order of the points
        perm = np.random.default_rng(0).permutation(len(pts))
        np.testing.assert_array_equal(unique_vertices(pts[perm], g)[0], verts)


def test_line_vertex_count_for_the_paper_grids():
    """P2P3 in a 40 mm grid: the line x = -y crosses the diagonal cells plus the cells it enters
    through their corners' neighbours; count checked against a brute-force set of vertices."""
    pts = line_p2p3()
    for g in (40.0, 20.0, 10.0):
        cells = grid_cells(pts, g)
        brute = {
            (int(i + di), int(j + dj))
            for i, j in cells.tolist()
            for di, dj in ((0, 0), (1, 0), (1, 1), (0, 1))
        }
        verts, _ = unique_vertices(pts, g)
        assert len(verts) == len(brute)
        assert {(round(x / g), round(y / g)) for x, y in verts} == brute


def test_grid_edge_cases_in_floating_point():
    # 0.3 / 0.1 = 2.9999999999999996 in floating point; the cell must still contain the point
    cells = grid_cells([[0.3, 0.7]], 0.1)
    v = cell_vertices(cells, 0.1)[0]
    assert v[0, 0] <= 0.3 < v[2, 0] and v[0, 1] <= 0.7 < v[2, 1]
    with pytest.raises(ValueError, match="grid_mm"):
        grid_cells([[0.0, 0.0]], 0.0)
    with pytest.raises(ValueError, match="points_mm"):
        grid_cells(np.zeros((3, 3)), 10.0)
    with pytest.raises(ValueError, match="row 2"):
        grid_cells([[0.0, 0.0], [np.nan, 1.0]], 10.0)
