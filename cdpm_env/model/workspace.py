"""The wrench-feasible workspace of a planar CDPM (point mass or 3-DOF platform), batched.

A pose is wrench-feasible when cable tensions within their limits hold the platform against
gravity (Gouttefarde & Gosselin, IEEE T-RO 22(3), 2006; Bouchard, Gosselin & Moore, ASME J.
Mechanisms Robotics 2(1), 2010): there is t with T_min <= t <= T_max and W t = -w_g, W the wrench
matrix (columns the unit wrenches of the cables: u_i for a point mass, [u_i; (r_i x u_i)_z] for a
platform, see :mod:`cdpm_env.model.platform`) and w_g the gravity wrench.

The set of wrenches the cables can produce, {W t : T_min <= t <= T_max}, is a zonotope: the centre
c = W (T_min + T_max) / 2 plus the Minkowski sum of the segments +-(T_max - T_min)_i / 2 w_i. In
d = 2 or 3 dimensions its facets are normal to the (d - 1)-tuples of generators (d = 2: n_j
perpendicular to w_j; d = 3: n_jk = w_j x w_k), so a wrench q lies in it if and only if, for every
such normal (the hyperplane-shifting method of Bouchard et al.),

    |n . (q - c)| <= sum_i (T_max - T_min)_i / 2 |n . w_i|.

For a point mass this is exact and closed-form, O(m^2) per pose; the smallest slack over the unit
normals is the capacity margin (N): how much extra force, in the worst direction, the cables
could still balance. A pose whose generators do not span the wrench space (a singular pose) is
reported infeasible.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from cdpm_env.model.kinematics import jacobian as point_jacobian
from cdpm_env.model.mechanism import GRAVITY_M_S2

_REL_TOL = 1e-9


@dataclass(frozen=True)
class WorkspaceResult:
    """Per pose: ``feasible`` (n,) bool, ``margin_N`` (n,) capacity margin (point mass; NaN for a
    platform, whose wrench space mixes N and N mm), ``singular`` (n,) bool."""

    feasible: np.ndarray
    margin_N: np.ndarray
    singular: np.ndarray


def _limits(t, m: int, name: str) -> np.ndarray:
    v = np.broadcast_to(np.asarray(t, dtype=np.float64), (m,))
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be finite (a zonotope needs finite limits), got {v.tolist()}")
    return v


def _facet_normals(W: np.ndarray) -> np.ndarray:
    """Candidate facet normals ``(n, k, d)`` of the zonotope of the columns of W ``(n, d, m)``."""
    d, m = W.shape[1:]
    if d == 2:
        return np.stack([-W[:, 1, :], W[:, 0, :]], axis=-1)  # (n, m, 2)
    if d == 3:
        pairs = np.array(list(combinations(range(m), 2)))
        return np.cross(W[:, :, pairs[:, 0]].transpose(0, 2, 1), W[:, :, pairs[:, 1]].transpose(0, 2, 1))
    raise ValueError(f"wrench space of dimension {d}: only planar rigs (d = 2 or 3) are supported")


def zonotope_test(W: np.ndarray, q: np.ndarray, t_min, t_max) -> WorkspaceResult:
    """Is ``q`` ``(n, d)`` in {W t : t_min <= t <= t_max} for each ``W`` ``(n, d, m)``?"""
    W = np.asarray(W, dtype=np.float64)
    n, d, m = W.shape
    q = np.broadcast_to(np.asarray(q, dtype=np.float64), (n, d))
    lo, hi = _limits(t_min, m, "T_min_N"), _limits(t_max, m, "T_max_N")
    if np.any(hi < lo):
        raise ValueError(f"T_max_N must be >= T_min_N per cable, got {hi.tolist()} < {lo.tolist()}")
    c = W @ ((lo + hi) / 2)
    half = (hi - lo) / 2
    N = _facet_normals(W)  # (n, k, d)
    norm = np.linalg.norm(N, axis=-1)
    scale = np.max(np.linalg.norm(W, axis=1), axis=1)  # (n,)
    valid = norm > _REL_TOL * scale[:, None] ** (d - 1)
    Nu = N / np.where(valid, norm, 1.0)[..., None]
    reach = np.einsum("nkd,ndm->nkm", Nu, W)
    radius = np.abs(reach) @ half  # (n, k)
    offset = np.abs(np.einsum("nkd,nd->nk", Nu, q - c))
    slack = np.where(valid, radius - offset, np.inf)
    gram = np.linalg.det(np.einsum("nim,njm->nij", W, W))
    col = np.einsum("nim,nim->nm", W, W)  # squared column norms
    singular = gram <= 1e-12 * np.prod(np.sort(col, axis=1)[:, -d:], axis=1)
    margin = np.min(slack, axis=1)
    feasible = (margin >= -_REL_TOL * np.maximum(1.0, np.max(radius, axis=1))) & ~singular
    return WorkspaceResult(feasible, np.where(singular, -np.inf, margin), singular)


def wrench_feasible(anchors_mm, points_mm, mass_kg: float, T_min_N, T_max_N,
                    attachments_mm=None) -> WorkspaceResult:
    """The wrench-feasible test of poses under gravity (-y, 9.81 m/s^2).

    ``points_mm`` ``(n, 2)`` for a point mass (``attachments_mm`` None), or poses ``(n, 3)``
    (x mm, y mm, phi rad) for a platform with attachment points ``attachments_mm`` ``(m, 2)``
    (platform frame; the centre of mass at the platform origin). Tension limits are scalars or
    ``(m,)`` N, finite, 0 <= T_min <= T_max.
    """
    weight = mass_kg * GRAVITY_M_S2
    if attachments_mm is None:
        W = np.swapaxes(point_jacobian(anchors_mm, points_mm), 1, 2)
        need = np.array([0.0, weight])
    else:
        from cdpm_env.model.platform import wrench_matrix

        W = wrench_matrix(anchors_mm, points_mm, attachments_mm)
        need = np.array([0.0, weight, 0.0])
    res = zonotope_test(W, need, T_min_N, T_max_N)
    if attachments_mm is not None:
        res = WorkspaceResult(res.feasible, np.full(res.feasible.shape, np.nan), res.singular)
    return res
