"""Kinematics of a planar 3-DOF platform: poses (x, y, phi), cables to attachment points.

Cable i runs from the exit point a_i (world frame, mm) to the attachment point b_i of the platform
(platform frame, mm); the pose X = (x, y, phi) puts b_i at p + R(phi) b_i. The vector closure is
Eq. 1 of Li et al. 2023 with the attachment added (Pott, *Cable-Driven Parallel Robots*, Springer
2018, Sec. 3.2):

    L_i = l_i u_i = a_i - p - R(phi) b_i.

Differentiating (Eq. 2-4 with the rotation): l_dot_i = -u_i . (v + omega x r_i), r_i = R b_i, so
l_dot = -J [v; omega] with row i of J equal to [u_i^T, (r_i x u_i)_z]. The same matrix gives the
wrench of the cables on the platform: w = J^T t (force sum t_i u_i, moment sum t_i (r_i x u_i)).

The geometric error model extends Eq. 9-11 and 19 with attachment errors db_i (platform frame):

    J dX = J_e da - J_b db - dl,   dX = J^+ (J_e da - J_b db - dl),

J_e the block rows u_i^T (Eq. 9), J_b the block rows u_i^T R(phi).

Shapes: poses ``(n, 3)`` (mm, mm, rad), exit points ``(m, 2)``, attachments ``(m, 2)``,
lengths ``(n, m)``, Jacobians ``(n, m, 3)``, the error Jacobian ``(n, 3, 5m)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PoseResult:
    """Per-pose outcome of :func:`solve_forward_kinematics`."""

    pose: np.ndarray  # (n, 3) x mm, y mm, phi rad
    residual_mm: np.ndarray  # (n,) rms of ||a_i - p - R b_i|| - l_i
    converged: np.ndarray  # (n,) bool
    inside: np.ndarray  # (n,) bool: every attachment point inside the exit points' convex hull
    iterations: int


def _poses(X: np.ndarray) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim == 1 and X.shape == (3,):
        X = X[None, :]
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"poses must have shape (n, 3) (x_mm, y_mm, phi_rad), got {X.shape}")
    bad = ~np.all(np.isfinite(X), axis=1)
    if np.any(bad):
        row = int(np.flatnonzero(bad)[0]) + 1
        what = "phi" if np.all(np.isfinite(X[row - 1, :2])) else "x, y"
        raise ValueError(f"poses row {row} is not finite ({what}): {X[row - 1].tolist()}")
    return X


def validate_attachments(attachments_mm, m: int, name: str = "attachments_mm") -> np.ndarray:
    """``attachments_mm`` as a float64 ``(m, 2)`` array (platform frame, mm) or ``ValueError``."""
    b = np.asarray(attachments_mm, dtype=np.float64)
    if b.shape != (m, 2):
        raise ValueError(f"{name} must have shape ({m}, 2) (one point per cable, platform "
                         f"frame, mm), got {b.shape}")
    bad = ~np.all(np.isfinite(b), axis=1)
    if np.any(bad):
        raise ValueError(f"{name} row {int(np.flatnonzero(bad)[0]) + 1} is not finite")
    return b


def rotation(phi: np.ndarray) -> np.ndarray:
    """R(phi) for a batch of angles ``(n,)`` -> ``(n, 2, 2)``."""
    c, s = np.cos(phi), np.sin(phi)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def attachment_positions(X: np.ndarray, attachments_mm: np.ndarray) -> np.ndarray:
    """World positions p + R(phi) b_i of the attachment points, ``(n, m, 2)``."""
    X = _poses(X)
    r = np.einsum("nij,mj->nmi", rotation(X[:, 2]), np.asarray(attachments_mm, np.float64))
    return X[:, None, :2] + r


def cable_vectors(anchors_mm, X, attachments_mm):
    """Lengths ``(n, m)``, unit vectors u_i ``(n, m, 2)`` and lever arms r_i = R b_i ``(n, m, 2)``."""
    X = _poses(X)
    a = np.asarray(anchors_mm, dtype=np.float64)
    b = validate_attachments(attachments_mm, a.shape[0])
    r = np.einsum("nij,mj->nmi", rotation(X[:, 2]), b)
    L = a[None] - X[:, None, :2] - r
    lengths = np.hypot(L[..., 0], L[..., 1])
    return lengths, L / lengths[..., None], r


def inverse_kinematics(anchors_mm, X, attachments_mm) -> np.ndarray:
    """Cable lengths l_i = ||a_i - p - R(phi) b_i||, ``(n, m)`` mm."""
    return cable_vectors(anchors_mm, X, attachments_mm)[0]


def _jacobian_from(u: np.ndarray, r: np.ndarray) -> np.ndarray:
    moment = r[..., 0] * u[..., 1] - r[..., 1] * u[..., 0]
    return np.concatenate([u, moment[..., None]], axis=-1)


def jacobian(anchors_mm, X, attachments_mm) -> np.ndarray:
    """J ``(n, m, 3)``, rows [u_i^T, (r_i x u_i)_z], with l_dot = -J [v; omega] (mm, rad)."""
    _, u, r = cable_vectors(anchors_mm, X, attachments_mm)
    return _jacobian_from(u, r)


def wrench_matrix(anchors_mm, X, attachments_mm) -> np.ndarray:
    """W = J^T ``(n, 3, m)``: the wrench (fx N, fy N, mz N mm) of unit cable tensions."""
    return np.swapaxes(jacobian(anchors_mm, X, attachments_mm), 1, 2)


def error_jacobian(anchors_mm, X, attachments_mm) -> np.ndarray:
    """J_m = J^+ [J_e, -J_b, -I] ``(n, 3, 5m)``: pose error of the geometric errors.

    Columns [da_1x, da_1y, ..., da_mx, da_my, db_1x, db_1y, ..., db_mx, db_my, dl_1, ..., dl_m]:
    exit-point errors (world frame), attachment errors (platform frame), cable-length errors (true
    length minus commanded), as Eq. 19 for the point mass.
    """
    X = _poses(X)
    _, u, r = cable_vectors(anchors_mm, X, attachments_mm)
    J = _jacobian_from(u, r)
    n, m, _ = J.shape
    Jp = np.linalg.pinv(J)  # (n, 3, m)
    uR = np.einsum("nmi,nij->nmj", u, rotation(X[:, 2]))  # u_i^T R
    Jm = np.empty((n, 3, 5 * m))
    Jm[:, :, : 2 * m] = (Jp[:, :, :, None] * u[:, None, :, :]).reshape(n, 3, 2 * m)
    Jm[:, :, 2 * m : 4 * m] = -(Jp[:, :, :, None] * uR[:, None, :, :]).reshape(n, 3, 2 * m)
    Jm[:, :, 4 * m :] = -Jp
    return Jm


def solve_forward_kinematics(anchors_mm, lengths_mm, attachments_mm, X0=None, *,
                             tol=1e-10, max_iter=60) -> PoseResult:
    """Least-squares pose ``(n, 3)`` from lengths ``(n, m)``, m >= 3, batched Levenberg-Marquardt.

    Minimises sum_i (||a_i - p - R b_i|| - l_i)^2 over (x, y, phi) from ``X0`` (default: the exit
    points' centroid, phi = 0). The step is scaled so that phi and the positions are comparable:
    a rotation of the attachment radius' size counts like a translation of the same size.
    ``inside`` flags poses whose attachment points all lie in the
    exit points' convex hull.
    """
    a = np.asarray(anchors_mm, dtype=np.float64)
    m = a.shape[0]
    lengths = np.atleast_2d(np.asarray(lengths_mm, dtype=np.float64))
    if lengths.ndim != 2 or lengths.shape[1] != m:
        raise ValueError(f"lengths_mm must have shape (n, {m}), got {lengths.shape}")
    if not np.all(np.isfinite(lengths)):
        row = int(np.argwhere(~np.isfinite(lengths))[0, 0]) + 1
        raise ValueError(f"lengths_mm row {row} is not finite")
    b = validate_attachments(attachments_mm, m)
    n = lengths.shape[0]
    if X0 is None:
        X = np.zeros((n, 3))
        X[:, :2] = a.mean(axis=0)
    else:
        X = np.broadcast_to(_poses(X0), (n, 3)).copy()
    scale = np.array([1.0, 1.0, max(float(np.abs(b).max()), 1.0)])  # mm per unit of each coordinate
    lam = np.full(n, 1e-3)

    def residual(X):
        return inverse_kinematics(a, X, b) - lengths

    res = residual(X)
    cost = np.einsum("nm,nm->n", res, res)
    converged = np.zeros(n, dtype=bool)
    it = 0
    for it in range(1, max_iter + 1):
        J = -jacobian(a, X, b) * scale  # d(residual)/d(scaled pose)
        JtJ = np.einsum("nmi,nmj->nij", J, J)
        g = np.einsum("nmi,nm->ni", J, res)
        A = JtJ + lam[:, None, None] * np.eye(3) * np.trace(JtJ, axis1=1, axis2=2)[:, None, None] / 3
        step = -np.linalg.solve(A, g[..., None])[..., 0] * scale
        Xn = X + np.where(converged[:, None], 0.0, step)
        res_n = residual(Xn)
        cost_n = np.einsum("nm,nm->n", res_n, res_n)
        better = (cost_n <= cost * (1 + 1e-12) + 1e-24) & ~converged
        X = np.where(better[:, None], Xn, X)
        res = np.where(better[:, None], res_n, res)
        cost = np.where(better, cost_n, cost)
        lam = np.where(better, np.maximum(lam * 0.2, 1e-12), lam * 10.0)
        converged |= (np.linalg.norm(step / scale, axis=1) < tol) | (lam > 1e10)
        if np.all(converged):
            break
    from scipy.spatial import ConvexHull, QhullError

    pts = attachment_positions(X, b).reshape(-1, 2)
    try:
        eq = ConvexHull(a).equations
        inside = np.all(pts @ eq[:, :2].T + eq[:, 2] <= 1e-9, axis=1).reshape(n, m).all(axis=1)
    except QhullError:  # two or collinear exits: no interior
        inside = np.zeros(n, dtype=bool)
    return PoseResult(X, np.sqrt(cost / m), converged & np.isfinite(cost), inside, it)
