"""Batched kinematics and the geometric error models of Li et al. 2023 (Eq. 1-11, 18-19).

Conventions: positions ``P`` are ``(n, 2)`` mm, anchors (exit points) ``(m, 2)`` mm or, for a
different geometry per point, ``(n, m, 2)``; cable lengths are ``(n, m)``; Jacobians ``(n, m, 2)``.
A single point is n = 1, never a separate path. u_i = (a_i - P) / l_i is the unit vector from the
end-effector centre G towards exit point A_i (Eq. 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpm_env import validation


class ForwardKinematicsError(RuntimeError):
    """Forward kinematics did not converge."""


def _anchors(anchors: np.ndarray, n: int) -> np.ndarray:
    a = np.asarray(anchors, dtype=np.float64)
    if a.ndim == 2 and a.shape[1] == 2:
        return a[None, :, :]
    if a.ndim == 3 and a.shape[2] == 2 and a.shape[0] in (1, n):
        return a
    raise ValueError(f"anchors must have shape (m, 2) or ({n}, m, 2), got {a.shape}")


def cable_vectors(anchors: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cable lengths ``(n, m)`` and unit vectors u_i ``(n, m, 2)`` (Eq. 1: L_i = l_i u_i = a_i - P)."""
    P = validation.as_points(P, "P", finite=False)  # hot path: shape only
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


def inverse_2x2(A: np.ndarray) -> np.ndarray:
    """The inverses of a batch of 2 x 2 matrices ``(n, 2, 2)``, by the adjugate over the determinant."""
    det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    inv = np.empty_like(A)
    inv[:, 0, 0] = A[:, 1, 1]
    inv[:, 1, 1] = A[:, 0, 0]
    inv[:, 0, 1] = -A[:, 0, 1]
    inv[:, 1, 0] = -A[:, 1, 0]
    inv /= det[:, None, None]
    return inv


def pseudo_inverse(J: np.ndarray) -> np.ndarray:
    """J^+ = (J^T J)^-1 J^T (Eq. 10) of a batch of Jacobians ``(n, m, 2)`` -> ``(n, 2, m)``."""
    return np.einsum("nij,nmj->nim", inverse_2x2(np.einsum("nmi,nmj->nij", J, J)), J)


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
    P = validation.as_points(P, "P", finite=False)  # hot path: shape only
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
    P = validation.as_points(P, "P", finite=False)  # hot path: shape only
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
    """(n,) bool inside the exits' convex hull; all False when the hull has no interior (two
    or collinear exits, a suspended beam)."""
    from scipy.spatial import QhullError

    try:
        eq = validation.hull_equations(anchors)
    except QhullError:
        return np.zeros(P.shape[0], dtype=bool)
    return validation.inside_hull(eq, P, 1e-9)


_EPS = float(np.finfo(np.float64).eps)
#: rms residual, relative to the mean length, above which a row inside the hull is re-solved
RETRY_RESIDUAL = 1e-2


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
    Without ``P0``, a row that did not converge or ended outside the hull is solved again from
    the linear trilateration (exact for consistent lengths, m >= 3 non-collinear exits) and from
    the hanging start, the centroid lowered by the row's mean length (a suspended rig's pose,
    below its exits; with two exits the lower of the two circle intersections), and the best
    (the lowest residual, by more than 1e-9 mm; of equal ones the lowest y, where a suspended
    end-effector hangs: two exits' circles meet twice) is kept; a row inside the hull whose rms residual is below
    ``RETRY_RESIDUAL`` times its mean length is not re-solved.
    Each step solves ``(H + lam tr(H)/2 I) dP = sum_i r_i u_i`` with the exact Hessian H (so the
    convergence is quadratic also when a redundant mechanism's lengths do not meet in one point),
    accepts it if the cost does not increase (beyond round-off), and adapts lam (Levenberg-Marquardt). A point is
    converged when its step is below ``tol_mm``. Never returns NaN: points that fail are flagged
    ``converged = False``.
    """
    a = np.asarray(anchors, dtype=np.float64)
    m = a.shape[-2]
    lengths = validation.as_rows(lengths, m, "lengths")
    n = lengths.shape[0]
    a3 = _anchors(a, n)
    centroid = a3.mean(axis=1)  # (1 or n, 2)
    P = _start_positions(centroid, n, P0)
    res = _newton_fk(a3, lengths, P, centroid, m, tol_mm, max_iter)
    # a row inside the hull with a small residual is the global minimum; the others may be a
    # local one (far outside the hull, or a suspended rig's mirror image above its exits)
    retry = ~(res.converged & res.inside) | (res.residual_mm > RETRY_RESIDUAL * lengths.mean(axis=1))
    if P0 is not None or not np.any(retry):
        return res
    rows = np.flatnonzero(retry)
    c_rows = np.broadcast_to(centroid, (n, 2))[rows]
    a_rows = a3 if a3.shape[0] == 1 else a3[rows]
    c_arg = c_rows if a3.shape[0] > 1 else centroid
    hanging = c_rows - np.stack([np.zeros(rows.size), lengths[rows].mean(axis=1)], axis=1)
    for start in (_trilateration(a_rows, lengths[rows]), hanging):
        if start is None:
            continue
        alt = _newton_fk(a_rows, lengths[rows], start, c_arg, m, tol_mm, max_iter)
        res = _keep_better(res, rows, alt)
    return res


def _trilateration(a3: np.ndarray, lengths: np.ndarray) -> np.ndarray | None:
    """The linear least-squares position (n, 2) of ||a_i - P||^2 = l_i^2 minus their mean
    (exact for consistent lengths), or None when the exits are collinear (rank 1)."""
    A = -2.0 * (a3 - a3.mean(axis=1, keepdims=True))  # (1 or n, m, 2)
    if np.any(np.linalg.svd(A, compute_uv=False)[:, 1] <= 1e-9 * np.abs(A).max()):
        return None
    a2 = np.einsum("nij,nij->ni", a3, a3)
    L2 = lengths * lengths
    b = L2 - L2.mean(axis=1, keepdims=True) - (a2 - a2.mean(axis=1, keepdims=True))
    return np.einsum("nji,nj->ni", np.linalg.pinv(A).transpose(0, 2, 1), b) if A.shape[0] > 1 \
        else b @ np.linalg.pinv(A[0]).T


def _keep_better(res: ForwardKinematicsResult, rows: np.ndarray, alt: ForwardKinematicsResult
                 ) -> ForwardKinematicsResult:
    """``res`` with rows ``rows`` replaced where ``alt`` (their solution from another start) is
    better: a lower cost (a "converged" row of a large residual is a stationary point that is
    not the minimum, e.g. a two-cable rig's start on the line of its exits), or as low a cost
    and a lower y."""
    first = res.residual_mm[rows]
    tie = np.abs(alt.residual_mm - first) <= 1e-9 * first + 1e-9
    # equal fits (two exits: the two intersections of the circles; exits on a beam: the mirror
    # images about it): the lower pose, where a suspended end-effector hangs under gravity
    better = (alt.residual_mm < first * (1 - 1e-9) - 1e-9) | (
        tie & (alt.position_mm[:, 1] < res.position_mm[rows, 1] - 1e-9))
    pick = rows[better]
    out = [np.array(x, copy=True) for x in (res.position_mm, res.residual_mm, res.converged,
                                            res.inside)]
    for arr, new in zip(out, (alt.position_mm, alt.residual_mm, alt.converged, alt.inside)):
        arr[pick] = new[better]
    return ForwardKinematicsResult(*out, max(res.iterations, alt.iterations))


def _newton_fk(a3, lengths, P, centroid, m, tol_mm, max_iter) -> ForwardKinematicsResult:
    out = _FKSolution(P)
    work = _NewtonWorkingSet(a3, lengths, P)
    it = 0
    for it in range(1, max_iter + 1):
        done, converged_now = work.step(tol_mm)
        if np.any(done):
            work.retire(done, converged_now, out)
        if not np.any(work.active):
            break
        work.compact()
    work.retire(work.active, np.zeros_like(work.active), out)  # ran out of iterations
    return out.result(a3, centroid, m, it)


def _start_positions(centroid: np.ndarray, n: int, P0) -> np.ndarray:
    """The start (n, 2) of every row: the anchors' centroid, or ``P0`` ((2,), (1, 2) or (n, 2))."""
    if P0 is None:
        return np.broadcast_to(centroid, (n, 2)).copy()
    P = validation.as_points(P0, "P0", finite=False).copy()
    if P.shape[0] == 1 and n > 1:
        P = np.repeat(P, n, axis=0)
    if P.shape[0] != n:
        raise ValueError(f"P0 must have shape (1, 2) or ({n}, 2), got {P.shape}")
    return P


class _FKSolution:
    """The rows' final positions, costs and convergence flags, filled as rows finish."""

    def __init__(self, P: np.ndarray) -> None:
        n = P.shape[0]
        self.Px, self.Py = P[:, 0].copy(), P[:, 1].copy()
        self.cost = np.empty(n)
        self.converged = np.zeros(n, dtype=bool)

    def result(self, a3: np.ndarray, centroid: np.ndarray, m: int, iterations: int
               ) -> ForwardKinematicsResult:
        """The result; a row that ended non-finite is put at the centroid, unconverged."""
        P = np.stack([self.Px, self.Py], axis=1)
        cost = self.cost
        finite = np.all(np.isfinite(P), axis=1) & np.isfinite(cost)
        converged = self.converged & finite
        if not np.all(finite):
            bad = ~finite
            P[bad] = centroid[0] if a3.shape[0] == 1 else centroid[bad]
            cost[bad] = np.inf
        rms = np.sqrt(cost / m)
        inside = _inside_hull(a3.mean(axis=0), P)
        return ForwardKinematicsResult(P, rms, converged, inside, iterations)


class _NewtonWorkingSet:
    """The rows still iterating and their damped-Newton state, compacted only when it has
    halved (cheap indexing). ``terms`` are :func:`_fk_terms` at the current positions."""

    def __init__(self, a3: np.ndarray, lengths: np.ndarray, P: np.ndarray) -> None:
        n = lengths.shape[0]
        self.shared = a3.shape[0] == 1
        self.idx = np.arange(n)
        self.ax, self.ay = a3[..., 0], a3[..., 1]
        self.lengths = lengths
        self.x, self.y = P[:, 0].copy(), P[:, 1].copy()
        self.lam = np.full(n, 1e-3)
        self.active = np.ones(n, dtype=bool)
        self.terms = _fk_terms(self.ax, self.ay, self.x, self.y, self.lengths)

    def step(self, tol_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """One damped Newton step ``(H + lam tr(H)/2 I) dP = b`` of every active row; accepted
        where the cost does not increase beyond its round-off (near the minimum the decrease of
        a Newton step is below the round-off of the cost), lam adapted (Levenberg-Marquardt).
        Returns the rows that are done and those of them that converged."""
        cost, slack, bx, by, hxx, hxy, hyy = self.terms
        damp = self.lam * 0.5 * (hxx + hyy)
        axx, ayy = hxx + damp, hyy + damp
        det = axx * ayy - hxy * hxy
        sx = (ayy * bx - hxy * by) / det
        sy = (axx * by - hxy * bx) / det
        sx[~self.active] = 0.0
        sy[~self.active] = 0.0
        nx, ny = self.x + sx, self.y + sy
        new = _fk_terms(self.ax, self.ay, nx, ny, self.lengths)
        step = np.sqrt(sx * sx + sy * sy)
        better = self.active & (new[0] <= cost + slack)
        self.x = np.where(better, nx, self.x)
        self.y = np.where(better, ny, self.y)
        self.terms = tuple(np.where(better, t_new, t) for t_new, t in zip(new, self.terms))
        self.lam = np.where(better, np.maximum(self.lam * 0.2, 1e-12), self.lam * 10.0)
        small = self.active & (step < tol_mm)
        done = (small | (self.lam > 1e10)) & self.active
        # a step below tolerance (accepted, or rejected at round-off level) means converged
        return done, small & np.isfinite(step)

    def retire(self, done: np.ndarray, converged: np.ndarray, out: _FKSolution) -> None:
        """Copy the rows ``done`` to ``out`` and stop iterating them."""
        if not np.any(done):
            return
        gi = self.idx[done]
        out.converged[gi] = converged[done]
        out.Px[gi], out.Py[gi], out.cost[gi] = self.x[done], self.y[done], self.terms[0][done]
        self.active &= ~done

    def compact(self) -> None:
        """Drop the finished rows once at most half of the working set is active."""
        if int(self.active.sum()) > self.active.size // 2:
            return
        keep = self.active
        self.idx = self.idx[keep]
        if not self.shared:
            self.ax, self.ay = self.ax[keep], self.ay[keep]
        self.lengths, self.x, self.y = self.lengths[keep], self.x[keep], self.y[keep]
        self.lam = self.lam[keep]
        self.terms = tuple(t[keep] for t in self.terms)
        self.active = np.ones(self.idx.size, dtype=bool)


def forward_kinematics(
    anchors: np.ndarray, lengths: np.ndarray, P0: np.ndarray | None = None, *,
    flags: bool = False,
):
    """Positions ``(n, 2)`` mm whose cable lengths best fit ``lengths`` ``(n, m)`` in least squares.

    A pose outside the exits' convex hull is no error (a suspended rig works there): with
    ``flags=True`` the :class:`ForwardKinematicsResult` is returned (``converged``, ``inside``
    the hull, ``residual_mm`` per row) and nothing is raised; otherwise the positions, and
    :class:`ForwardKinematicsError` naming the first row that did not converge.
    """
    res = solve_forward_kinematics(anchors, lengths, P0)
    if flags:
        return res
    bad = ~res.converged
    if np.any(bad):
        row = int(np.flatnonzero(bad)[0])
        raise ForwardKinematicsError(
            f"forward kinematics {validation.row_label(row)} did not converge (position "
            f"{res.position_mm[row].tolist()}, residual {res.residual_mm[row]:.3g} mm); "
            f"{int(bad.sum())} of {bad.size} rows bad"
        )
    return res.position_mm
