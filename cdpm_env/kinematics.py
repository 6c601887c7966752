"""Batched kinematics and the geometric error models of Li et al. 2023 (Eq. 1-11, 18-19).

Conventions: positions ``P`` are ``(n, 2)`` mm, anchors (exit points) ``(m, 2)`` mm or, for a
different geometry per point, ``(n, m, 2)``; cable lengths are ``(n, m)``; Jacobians ``(n, m, 2)``.
A single point is n = 1, never a separate path. u_i = (a_i - P) / l_i is the unit vector from the
end-effector centre G towards exit point A_i (Eq. 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class ForwardKinematicsError(RuntimeError):
    """Forward kinematics did not converge, or converged outside the workspace."""


def _points(P: np.ndarray, name: str = "P") -> np.ndarray:
    P = np.asarray(P, dtype=np.float64)
    if P.ndim == 1 and P.shape == (2,):
        P = P[None, :]
    if P.ndim != 2 or P.shape[1] != 2:
        raise ValueError(f"{name} must have shape (n, 2), got {P.shape}")
    return P


def _anchors(anchors: np.ndarray, n: int) -> np.ndarray:
    a = np.asarray(anchors, dtype=np.float64)
    if a.ndim == 2 and a.shape[1] == 2:
        return a[None, :, :]
    if a.ndim == 3 and a.shape[2] == 2 and a.shape[0] in (1, n):
        return a
    raise ValueError(f"anchors must have shape (m, 2) or ({n}, m, 2), got {a.shape}")


def _solve2(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve the batch of 2x2 systems ``A x = b``, A ``(n, 2, 2)``, b ``(n, 2)``, in closed form."""
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    x0 = (A[:, 1, 1] * b[:, 0] - A[:, 0, 1] * b[:, 1]) / det
    x1 = (A[:, 0, 0] * b[:, 1] - A[:, 1, 0] * b[:, 0]) / det
    return np.stack([x0, x1], axis=1)


def cable_vectors(anchors: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cable lengths ``(n, m)`` and unit vectors u_i ``(n, m, 2)`` (Eq. 1: L_i = l_i u_i = a_i - P)."""
    P = _points(P)
    a = _anchors(anchors, P.shape[0])
    L = a - P[:, None, :]
    lengths = np.hypot(L[..., 0], L[..., 1])
    return lengths, L / lengths[..., None]


def inverse_kinematics(anchors: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Cable lengths l_i = ||a_i - P|| (Eq. 1), ``(n, m)`` mm."""
    return cable_vectors(anchors, P)[0]


def jacobian(anchors: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Velocity Jacobian J, rows u_i^T (Eq. 5), ``(n, m, 2)``, with l_dot = -J v (Eq. 3-4)."""
    return cable_vectors(anchors, P)[1]


def pseudo_inverse(J: np.ndarray) -> np.ndarray:
    """J^+ = (J^T J)^-1 J^T (Eq. 10) of a batch of Jacobians ``(n, m, 2)`` -> ``(n, 2, m)``."""
    JtJ = np.einsum("nmi,nmj->nij", J, J)
    det = JtJ[:, 0, 0] * JtJ[:, 1, 1] - JtJ[:, 0, 1] * JtJ[:, 1, 0]
    inv = np.empty_like(JtJ)
    inv[:, 0, 0] = JtJ[:, 1, 1]
    inv[:, 1, 1] = JtJ[:, 0, 0]
    inv[:, 0, 1] = -JtJ[:, 0, 1]
    inv[:, 1, 0] = -JtJ[:, 1, 0]
    inv /= det[:, None, None]
    return np.einsum("nij,nmj->nim", inv, J)


def exit_point_jacobian(anchors: np.ndarray, P: np.ndarray) -> np.ndarray:
    """J_e of Eq. 9: the block-diagonal ``(n, m, 2m)`` map from exit-point errors
    da = [da_1x, da_1y, ..., da_mx, da_my] to cable-length changes, row i = u_i^T in columns 2i, 2i+1."""
    u = jacobian(anchors, P)
    n, m, _ = u.shape
    Je = np.zeros((n, m, 2 * m))
    idx = np.arange(m)
    Je[:, idx, 2 * idx] = u[..., 0]
    Je[:, idx, 2 * idx + 1] = u[..., 1]
    return Je


def position_error(
    anchors: np.ndarray, P: np.ndarray, da_mm: np.ndarray, dl_mm: np.ndarray
) -> np.ndarray:
    """First-order end-effector position error dP = J^+ (J_e da - dl) (Eq. 10-11), ``(n, 2)``.

    ``da_mm`` ``(m, 2)``: exit-point errors (true minus nominal); ``dl_mm`` ``(m,)`` or ``(n, m)``:
    cable-length errors (true length minus commanded).
    """
    P = _points(P)
    u = jacobian(anchors, P)
    Jp = pseudo_inverse(u)
    da = np.asarray(da_mm, dtype=np.float64)
    if da.shape != (u.shape[1], 2):
        raise ValueError(f"da_mm must have shape ({u.shape[1]}, 2), got {da.shape}")
    dl = np.broadcast_to(np.asarray(dl_mm, dtype=np.float64), u.shape[:2])
    dl_eff = np.einsum("nmk,mk->nm", u, da) - dl
    return np.einsum("nim,nm->ni", Jp, dl_eff)


def error_jacobian(anchors: np.ndarray, P: np.ndarray) -> np.ndarray:
    """The error Jacobian J_m = [J^+ J_e, -J^+] of Eq. 19, ``(n, 2, 3m)``.

    Columns are [da_1x, da_1y, ..., da_mx, da_my, dl_1, ..., dl_m]: dP = J_m dp (Eq. 18).
    """
    P = _points(P)
    u = jacobian(anchors, P)
    Jp = pseudo_inverse(u)
    n, m, _ = u.shape
    Jm = np.empty((n, 2, 3 * m))
    # J^+ J_e: column 2i+k is J^+[:, i] * u_i[k]
    Jm[:, :, : 2 * m] = (Jp[:, :, :, None] * u[:, None, :, :]).reshape(n, 2, 2 * m)
    Jm[:, :, 2 * m :] = -Jp
    return Jm


@dataclass(frozen=True)
class ForwardKinematicsResult:
    """Per-point outcome of :func:`solve_forward_kinematics`."""

    position_mm: np.ndarray  # (n, 2)
    residual_mm: np.ndarray  # (n,) rms of ||a_i - P|| - l_i
    converged: np.ndarray  # (n,) bool
    inside: np.ndarray  # (n,) bool: inside the anchors' convex hull
    iterations: int


def _inside_hull(anchors: np.ndarray, P: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull

    eq = ConvexHull(np.asarray(anchors).reshape(-1, 2)).equations
    return np.all(P @ eq[:, :2].T + eq[:, 2] <= 1e-9, axis=1)


def solve_forward_kinematics(
    anchors: np.ndarray,
    lengths: np.ndarray,
    P0: np.ndarray | None = None,
    *,
    tol_mm: float = 1e-11,
    max_iter: int = 60,
) -> ForwardKinematicsResult:
    """Least-squares forward kinematics over the m lengths, batched Levenberg-Marquardt.

    Minimises sum_i (||a_i - P|| - l_i)^2 for every row of ``lengths`` ``(n, m)``. The default start
    is the centroid of the anchors, from which it converges for any pose inside their convex hull.
    Never returns NaN: points that fail are flagged ``converged = False``.
    """
    lengths = np.asarray(lengths, dtype=np.float64)
    if lengths.ndim == 1:
        lengths = lengths[None, :]
    a = np.asarray(anchors, dtype=np.float64)
    m = a.shape[-2]
    if lengths.ndim != 2 or lengths.shape[1] != m:
        raise ValueError(f"lengths must have shape (n, {m}), got {lengths.shape}")
    if not np.all(np.isfinite(lengths)):
        row = int(np.argwhere(~np.isfinite(lengths))[0, 0])
        raise ValueError(f"lengths row {row} is not finite")
    n = lengths.shape[0]
    a3 = _anchors(a, n)
    if P0 is None:
        P = np.broadcast_to(a3.mean(axis=1), (n, 2)).copy()
    else:
        P = _points(P0, "P0").copy()
        if P.shape[0] == 1 and n > 1:
            P = np.repeat(P, n, axis=0)
    lam = np.full(n, 1e-3)
    eye = np.eye(2)
    active = np.ones(n, dtype=bool)
    converged = np.zeros(n, dtype=bool)

    def residual(Pb, ab, lb):
        L = ab - Pb[:, None, :]
        d = np.hypot(L[..., 0], L[..., 1])
        return d - lb, L / d[..., None]

    r, u = residual(P, a3, lengths)
    cost = np.einsum("nm,nm->n", r, r)
    it = 0
    for it in range(1, max_iter + 1):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        ai = a3 if a3.shape[0] == 1 else a3[idx]
        ri, ui = r[idx], u[idx]
        # dr/dP = -u^T, so the Gauss-Newton system is (U^T U + lam I) dP = U^T r
        JtJ = np.einsum("nmi,nmj->nij", ui, ui)
        g = np.einsum("nmi,nm->ni", ui, ri)
        step = _solve2(JtJ + lam[idx, None, None] * (np.trace(JtJ, axis1=1, axis2=2)[:, None, None] / 2) * eye, g)
        P_new = P[idx] + step
        r_new, u_new = residual(P_new, ai, lengths[idx])
        cost_new = np.einsum("nm,nm->n", r_new, r_new)
        better = cost_new <= cost[idx]
        acc = idx[better]
        P[acc], r[acc], u[acc], cost[acc] = P_new[better], r_new[better], u_new[better], cost_new[better]
        lam[acc] = np.maximum(lam[acc] * 0.2, 1e-12)
        lam[idx[~better]] *= 10.0
        step_norm = np.hypot(step[:, 0], step[:, 1])
        done = (better & (step_norm < tol_mm)) | (lam[idx] > 1e10)
        converged[idx[done & better]] = True
        # a rejected step that is already below tolerance is converged as well
        converged[idx[(~better) & (step_norm < tol_mm)]] = True
        active[idx[done | (step_norm < tol_mm)]] = False
    finite = np.all(np.isfinite(P), axis=1)
    converged &= finite
    P[~finite] = a3.mean(axis=1)[0] if a3.shape[0] == 1 else a3.mean(axis=1)[~finite]
    rms = np.sqrt(cost / m)
    inside = _inside_hull(a3.mean(axis=0), P)
    return ForwardKinematicsResult(P, rms, converged, inside, it)


def forward_kinematics(
    anchors: np.ndarray, lengths: np.ndarray, P0: np.ndarray | None = None
) -> np.ndarray:
    """Positions ``(n, 2)`` mm whose cable lengths best fit ``lengths`` ``(n, m)`` in least squares.

    Raises :class:`ForwardKinematicsError` naming the first bad row if a point did not converge or
    its solution lies outside the anchors' convex hull. Use :func:`solve_forward_kinematics` for
    per-point flags instead of an exception.
    """
    res = solve_forward_kinematics(anchors, lengths, P0)
    bad = ~(res.converged & res.inside)
    if np.any(bad):
        row = int(np.flatnonzero(bad)[0])
        why = "did not converge" if not res.converged[row] else "lies outside the anchors' hull"
        raise ForwardKinematicsError(
            f"forward kinematics row {row} {why} (position {res.position_mm[row].tolist()}, "
            f"residual {res.residual_mm[row]:.3g} mm); {int(bad.sum())} of {bad.size} rows bad"
        )
    return res.position_mm
