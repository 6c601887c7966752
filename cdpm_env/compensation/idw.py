"""Interpolation of measured errors in cable-length space (Li et al. 2023, Section 3.3, Eq. 26-29).

Usable without Gymnasium: build a :class:`CableSpaceIDW` from the grid vertices, the positions the
rig reached when commanded to them, and the model used for inverse kinematics; then ask it for the
cable-length correction of any target inside the measured cells.

Sign. Eq. 26 writes the vertex error as Delta l_tK = l_trK - l_tK ("actual minus theoretical")
and Eq. 29 adds it, l_c = l_d + Delta l, which would double the error rather than cancel it. We
keep Eq. 29's plus sign and define the vertex error as theoretical minus reached,
Delta l_tK = l(x_tK) - l(x_trK): the command that reached x_trK instead of x_tK must be moved by
that much in cable-length space to land on x_tK (to first order).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpm_env import validation
from cdpm_env.model import kinematics
from cdpm_env.task import targets


def idw_weights(distances: np.ndarray, power: float = 1.0) -> np.ndarray:
    """Inverse-distance weights w_K = (1/d_K)^r / sum_K (1/d_K)^r (Eq. 27) along the last axis.

    A zero distance (the target on a vertex) gives that vertex weight 1 (the limit of Eq. 27).
    """
    d = np.asarray(distances, dtype=np.float64)
    if np.any(d < 0) or not np.all(np.isfinite(d)):
        raise ValueError("distances must be finite and >= 0")
    zero = d == 0.0
    with np.errstate(divide="ignore"):
        inv = np.where(zero, 0.0, 1.0 / np.where(zero, 1.0, d)) ** power
    any_zero = zero.any(axis=-1, keepdims=True)
    inv = np.where(any_zero, zero.astype(np.float64), inv)
    return inv / inv.sum(axis=-1, keepdims=True)


def _grid_keys(points_mm: np.ndarray, grid_mm: float) -> np.ndarray:
    """One int64 per grid vertex (its integer grid coordinates packed), for vectorised look-up."""
    ij = np.round(np.asarray(points_mm) / grid_mm).astype(np.int64)
    return ij[:, 0] * (1 << 32) + ij[:, 1]


@dataclass(frozen=True)
class CableSpaceIDW:
    """Cable-length-space IDW compensation on a square grid (Eq. 26-29).

    Parameters
    ----------
    anchors_mm : (m, 2) exit points of the model used for inverse kinematics (the nominal design).
    grid_mm : cell size of the square grid (aligned with the world origin).
    vertices_mm : (K, 2) measured grid vertices x_tK.
    reached_mm : (K, 2) where the rig went (measured) when commanded to x_tK.
    power : the weighting exponent r of Eq. 27 (the paper: 1).
    """

    anchors_mm: np.ndarray
    grid_mm: float
    vertices_mm: np.ndarray
    reached_mm: np.ndarray
    power: float = 1.0

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices_mm, dtype=np.float64)
        r = np.asarray(self.reached_mm, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 2 or r.shape != v.shape:
            raise ValueError(f"vertices_mm and reached_mm must both be (K, 2), got {v.shape} and {r.shape}")
        validation.check_finite_rows(v, "vertices_mm")
        validation.check_finite_rows(r, "reached_mm")
        validation.grid_size(self.grid_mm)
        object.__setattr__(self, "vertices_mm", v)
        object.__setattr__(self, "reached_mm", r)

    @property
    def vertex_lengths_mm(self) -> np.ndarray:
        """l_tK, theoretical cable lengths of the vertices, (K, m)."""
        return kinematics.inverse_kinematics(self.anchors_mm, self.vertices_mm)

    @property
    def vertex_errors_mm(self) -> np.ndarray:
        """Delta l_tK = l(x_tK) - l(x_trK) (Eq. 26, sign as in the module docstring), (K, m)."""
        return self.vertex_lengths_mm - kinematics.inverse_kinematics(self.anchors_mm, self.reached_mm)

    def _vertex_index(self, points_mm: np.ndarray) -> np.ndarray:
        """(n, 4) indices into ``vertices_mm`` of the 4 vertices of each point's cell."""
        cells = targets.grid_cells(points_mm, self.grid_mm)
        corners = targets.cell_vertices(cells, self.grid_mm)  # (n, 4, 2)
        known = _grid_keys(self.vertices_mm, self.grid_mm)
        order = np.argsort(known)
        wanted = _grid_keys(corners.reshape(-1, 2), self.grid_mm)
        pos = np.clip(np.searchsorted(known, wanted, sorter=order), 0, len(known) - 1)
        idx = order[pos]
        missing = known[idx] != wanted
        if np.any(missing):
            j = int(np.flatnonzero(missing)[0])
            raise ValueError(
                f"point {validation.row_label(j // 4)} {np.asarray(points_mm)[j // 4].tolist()}: vertex "
                f"{corners.reshape(-1, 2)[j].tolist()} of its cell was not measured"
            )
        return idx.reshape(corners.shape[:2])

    def weights(self, points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vertex indices (n, 4) and weights (n, 4) of Eq. 27, d_K = ||l_tK - l||_2^2."""
        pts = np.atleast_2d(np.asarray(points_mm, dtype=np.float64))
        idx = self._vertex_index(pts)
        lengths = kinematics.inverse_kinematics(self.anchors_mm, pts)  # (n, m)
        lt = self.vertex_lengths_mm[idx]  # (n, 4, m)
        d = np.sum((lt - lengths[:, None, :]) ** 2, axis=-1)
        return idx, idw_weights(d, self.power)

    def correction_mm(self, points_mm: np.ndarray) -> np.ndarray:
        """Delta l = sum_K w_K Delta l_tK (Eq. 28): the cable-length correction, (n, m)."""
        idx, w = self.weights(points_mm)
        return np.einsum("nk,nkm->nm", w, self.vertex_errors_mm[idx])
