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


def cable_vectors(anchors: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cable lengths ``(n, m)`` and unit vectors u_i ``(n, m, 2)`` (Eq. 1: L_i = l_i u_i = a_i - P)."""
    P = _points(P)
    a = _anchors(anchors, P.shape[0])
    L = a - P[:, None, :]
    lengths = np.hypot(L[..., 0], L[..., 1])
    return lengths, L / lengths[..., None]


def inverse_kinematics(anchors: np.ndarray, P: np.ndarray, attachments_mm=None) -> np.ndarray:
    """Cable lengths l_i = ||a_i - P|| (Eq. 1), ``(n, m)`` mm.

    With ``attachments_mm`` ``(m, 2)`` (platform frame), ``P`` holds poses ``(n, 3)`` (x mm, y mm,
    phi rad) and l_i = ||a_i - p - R(phi) b_i|| (:mod:`cdpm_env.model.platform`).
    """
    if attachments_mm is not None:
        from cdpm_env.model import platform

        return platform.inverse_kinematics(anchors, P, attachments_mm)
    return cable_vectors(anchors, P)[0]


def jacobian(anchors: np.ndarray, P: np.ndarray, attachments_mm=None) -> np.ndarray:
    """Velocity Jacobian J, rows u_i^T (Eq. 5), ``(n, m, 2)``, with l_dot = -J v (Eq. 3-4).

    With ``attachments_mm``, poses ``(n, 3)`` and rows [u_i^T, (r_i x u_i)_z], ``(n, m, 3)``.
    """
    if attachments_mm is not None:
        from cdpm_env.model import platform

        return platform.jacobian(anchors, P, attachments_mm)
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


_EPS = float(np.finfo(np.float64).eps)


def _fk_terms(ax, ay, Px, Py, lengths):
    """Residuals, cost, gradient and Newton/Gauss-Newton matrices of the FK least squares.

    ``ax, ay`` ``(n or 1, m)``, ``Px, Py`` ``(n,)``, ``lengths`` ``(n, m)``. Returns the cost
    ``sum r^2``, its round-off, the descent right-hand side ``b = sum r_i u_i`` and the symmetric 2x2 matrix
    ``H = sum u u^T + r/d (I - u u^T)`` (the exact Hessian of cost/2), replaced by the Gauss-Newton
    ``J^T J`` where H is not positive definite.
    """
    Lx = ax - Px[:, None]
    Ly = ay - Py[:, None]
    d = np.sqrt(Lx * Lx + Ly * Ly)
    ux = Lx / d
    uy = Ly / d
    r = d - lengths
    cost = np.einsum("nm,nm->n", r, r)
    bx = np.einsum("nm,nm->n", r, ux)
    by = np.einsum("nm,nm->n", r, uy)
    uxx = ux * ux
    uxy = ux * uy
    uyy = uy * uy
    gxx = uxx.sum(axis=1)
    gxy = uxy.sum(axis=1)
    gyy = uyy.sum(axis=1)
    q = r / d
    q_sum = q.sum(axis=1)
    hxx = gxx + q_sum - np.einsum("nm,nm->n", q, uxx)
    hxy = gxy - np.einsum("nm,nm->n", q, uxy)
    hyy = gyy + q_sum - np.einsum("nm,nm->n", q, uyy)
    # round-off of the cost: each d_i carries ~eps * d_i, so sum r^2 carries ~2 eps sum |r_i| d_i
    slack = 8.0 * _EPS * np.einsum("nm,nm->n", np.abs(r), d)
    pd = (hxx > 0) & (hxx * hyy - hxy * hxy > 1e-12 * (hxx + hyy) ** 2)
    hxx = np.where(pd, hxx, gxx)
    hxy = np.where(pd, hxy, gxy)
    hyy = np.where(pd, hyy, gyy)
    return cost, slack, bx, by, hxx, hxy, hyy


def solve_forward_kinematics(
    anchors: np.ndarray,
    lengths: np.ndarray,
    P0: np.ndarray | None = None,
    *,
    tol_mm: float = 1e-11,
    max_iter: int = 60,
) -> ForwardKinematicsResult:
    """Least-squares forward kinematics over the m lengths, batched damped Newton.

    Minimises sum_i (||a_i - P|| - l_i)^2 for every row of ``lengths`` ``(n, m)``. The default start
    is the centroid of the anchors, from which it converges for any pose inside their convex hull.
    Each step solves ``(H + lam tr(H)/2 I) dP = sum_i r_i u_i`` with the exact Hessian H (so the
    convergence is quadratic also when a redundant mechanism's lengths do not meet in one point),
    accepts it if the cost does not increase (beyond round-off), and adapts lam (Levenberg-Marquardt). A point is
    converged when its step is below ``tol_mm``. Never returns NaN: points that fail are flagged
    ``converged = False``.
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
    shared = a3.shape[0] == 1
    centroid = a3.mean(axis=1)  # (1 or n, 2)
    if P0 is None:
        P = np.broadcast_to(centroid, (n, 2)).copy()
    else:
        P = _points(P0, "P0").copy()
        if P.shape[0] == 1 and n > 1:
            P = np.repeat(P, n, axis=0)
        if P.shape[0] != n:
            raise ValueError(f"P0 must have shape (1, 2) or ({n}, 2), got {P.shape}")
    Px, Py = P[:, 0].copy(), P[:, 1].copy()
    AX, AY = a3[..., 0], a3[..., 1]
    cost_all = np.empty(n)
    converged = np.zeros(n, dtype=bool)

    # working set: indices still iterating, compacted only when it has halved (cheap indexing)
    idx = np.arange(n)
    w_ax, w_ay = (AX, AY) if shared else (AX[idx], AY[idx])
    w_l, w_x, w_y = lengths, Px.copy(), Py.copy()
    w_lam = np.full(n, 1e-3)
    w_active = np.ones(n, dtype=bool)
    cost, slack, bx, by, hxx, hxy, hyy = _fk_terms(w_ax, w_ay, w_x, w_y, w_l)
    it = 0
    for it in range(1, max_iter + 1):
        damp = w_lam * 0.5 * (hxx + hyy)
        axx, ayy = hxx + damp, hyy + damp
        det = axx * ayy - hxy * hxy
        sx = (ayy * bx - hxy * by) / det
        sy = (axx * by - hxy * bx) / det
        sx[~w_active] = 0.0
        sy[~w_active] = 0.0
        nx, ny = w_x + sx, w_y + sy
        c_new, slack_n, bx_n, by_n, hxx_n, hxy_n, hyy_n = _fk_terms(w_ax, w_ay, nx, ny, w_l)
        step = np.sqrt(sx * sx + sy * sy)
        # accept a non-increasing cost, up to its round-off (near the minimum the decrease of a
        # Newton step is below the round-off of the cost)
        better = w_active & (c_new <= cost + slack)
        w_x = np.where(better, nx, w_x)
        w_y = np.where(better, ny, w_y)
        cost = np.where(better, c_new, cost)
        slack = np.where(better, slack_n, slack)
        bx = np.where(better, bx_n, bx)
        by = np.where(better, by_n, by)
        hxx = np.where(better, hxx_n, hxx)
        hxy = np.where(better, hxy_n, hxy)
        hyy = np.where(better, hyy_n, hyy)
        w_lam = np.where(better, np.maximum(w_lam * 0.2, 1e-12), w_lam * 10.0)
        small = w_active & (step < tol_mm)
        done = small | (w_lam > 1e10)
        done &= w_active
        # a step below tolerance (accepted, or rejected at round-off level) means converged
        conv_now = small & np.isfinite(step)
        if np.any(done):
            gi = idx[done]
            converged[gi] = conv_now[done]
            Px[gi], Py[gi], cost_all[gi] = w_x[done], w_y[done], cost[done]
            w_active &= ~done
        n_active = int(w_active.sum())
        if n_active == 0:
            break
        if n_active <= w_active.size // 2:
            keep = w_active
            idx = idx[keep]
            if not shared:
                w_ax, w_ay = w_ax[keep], w_ay[keep]
            w_l, w_x, w_y, w_lam = w_l[keep], w_x[keep], w_y[keep], w_lam[keep]
            cost, slack, bx, by = cost[keep], slack[keep], bx[keep], by[keep]
            hxx, hxy, hyy = hxx[keep], hxy[keep], hyy[keep]
            w_active = np.ones(idx.size, dtype=bool)
    if np.any(w_active):  # ran out of iterations
        gi = idx[w_active]
        Px[gi], Py[gi], cost_all[gi] = w_x[w_active], w_y[w_active], cost[w_active]
    P = np.stack([Px, Py], axis=1)
    finite = np.all(np.isfinite(P), axis=1) & np.isfinite(cost_all)
    converged &= finite
    if not np.all(finite):
        bad = ~finite
        P[bad] = centroid[0] if shared else centroid[bad]
        cost_all[bad] = np.inf
    rms = np.sqrt(cost_all / m)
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
