"""Geometric identification of the rigid kinematic model (Li et al. 2023, Eq. 18-20).

The *rigid model* is the paper's kinematic model with geometric errors (Eq. 13): exit points
``a_i + da_i`` and cable zero-length errors ``dl_i``, so that a cable commanded to the geometric
length ``l_i`` is really ``l_i + dl_i`` long and the end-effector sits where the m cable lengths are
met in least squares. The parameter vector follows :func:`cdpm_env.model.kinematics.error_jacobian`:
``dp = [da_1x, da_1y, ..., da_mx, da_my, dl_1, ..., dl_m]`` (3m,), with ``dP = J_m dp`` (Eq. 18).

:func:`identify_rigid` fits ``dp`` to measured positions by Gauss-Newton: at every iteration it
linearises with J_m (Eq. 19) at the positions the current model predicts and solves the stacked
least squares of Eq. 20 for the update.

Weak directions
---------------
For the paper's rig (anchors at the corners of a 1500 x 2100 mm frame) and 50 points uniform in
the 520 mm test square the stacked J_m (100 x 12) has full rank 12, but its condition number is
about 1.3e3 - 2e3 (seed dependent; 1325, 2048, 1746 for seeds 0, 1, 2 of
:func:`cdpm_env.task.targets.static_points`), as the paper says. There is no exactly null direction
in the nonlinear problem: the camera fixes the world frame, so a common shift of the anchors moves
the measured points one for one (the two *strongest* directions, s ~ sqrt(N)), and the circles
``||a_i - P|| = const`` determine every a_i once P covers an area. The singular values fall into
three groups (seed 0: 8.4, 6.1 | 1.2, 0.96, 0.53, 0.43, 0.16, 0.084 | 0.029, 0.022, 0.0076, 0.0063):

* 2 strong: the common translation of all exit points;
* 6 medium: constant length errors ``u_i . da_i - dl_i`` and the exit-point errors normal to the
  cables, seen through the first-order change of the cable directions over the workspace;
* 4 weak, one per cable: *slide exit point i along its own cable by s and lengthen its zero length
  by the same s*. The cable length changes by ``s (u_i(P) . u_i(0) - 1) ~ -s theta^2 / 2``: only
  second order in the angle theta by which the cable turns over the workspace (~ +-15 degrees), so
  a 3 mm slide moves the end-effector by ~ 0.003 mm. The 4 weakest singular vectors span these
  slides (principal-angle cosines 0.98 - 0.9999; checked in the tests).

Under the camera noise of the paper (0.16 mm per axis) the weak directions would be estimated with
a standard deviation sigma / s_k of 5 - 25 mm, far worse than not estimating them at all (the true
errors are a few mm and barely move the end-effector). They are therefore dropped explicitly:

* ``method="tsvd"`` (default): truncated SVD of the stacked J_m, keeping the directions with
  ``s_k > rcond * s_max``. The default ``rcond = 5e-3`` sits in the gap between the medium and the
  weak group (threshold ~ 0.042 for 50 points; medium >= 0.068, weak <= 0.029 for seeds 0-2). In
  absolute terms it is the "signal above noise" rule ``s_k > sigma / tau`` with sigma = 0.16 mm noise
  and tau = 3 mm prior parameter scale. The update is the minimum-norm one, so the truncated
  components stay at their nominal value (zero). Give ``rcond=0`` to keep every numerically nonzero
  direction (machine-precision threshold): then noise-free data are fitted exactly.
* ``method="lm"``: damped Gauss-Newton towards the nominal geometry, every step solves
  ``min ||r - J_m d||^2 + damping^2 ||dp + d||^2``; its fixed point is the Tikhonov (MAP, Gaussian
  prior of scale sigma / damping) estimate, which shrinks the weak directions smoothly instead of
  cutting them. (Damping only the step, as textbook Levenberg-Marquardt does, converges to the same
  ill-conditioned least-squares solution and would not help.) Its ``rank`` reports the number of
  directions with ``s_k > damping``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpm_env import validation
from cdpm_env.model.kinematics import (
    error_jacobian,
    forward_kinematics,
    inverse_2x2,
    inverse_kinematics,
    solve_forward_kinematics,
)
from cdpm_env.model.mechanism import Mechanism, validate_anchors

METHODS = ("tsvd", "lm")
LINEARISATIONS = ("exact", "eq19")
DEFAULT_RCOND = 5e-3
DEFAULT_DAMPING = 0.05


@dataclass(frozen=True)
class RigidModel:
    """The rigid kinematic model with geometric errors (Eq. 13: ``F_r = f(a + da, l + dl)``).

    Attributes
    ----------
    anchors_mm : (m, 2) exit points of the model (nominal + identified error), mm.
    zero_length_mm : (m,) zero-length errors dl_i: a cable commanded to the geometric length l_i
        is ``l_i + dl_i`` long, mm.
    """

    anchors_mm: np.ndarray
    zero_length_mm: np.ndarray

    def __post_init__(self) -> None:
        a = validate_anchors(self.anchors_mm)
        dl = np.array(self.zero_length_mm, dtype=np.float64)
        if dl.shape != (a.shape[0],):
            raise ValueError(f"zero_length_mm must have shape ({a.shape[0]},), got {dl.shape}")
        if not np.all(np.isfinite(dl)):
            raise ValueError(f"zero_length_mm is not finite: {dl.tolist()}")
        dl.setflags(write=False)
        object.__setattr__(self, "anchors_mm", a)
        object.__setattr__(self, "zero_length_mm", dl)

    @property
    def m(self) -> int:
        """Number of cables."""
        return int(self.anchors_mm.shape[0])

    @classmethod
    def nominal(cls, mechanism: Mechanism) -> RigidModel:
        """The model as designed: nominal exit points, no zero-length error."""
        return cls(mechanism.anchors_mm, np.zeros(mechanism.m))

    @classmethod
    def from_dp(cls, mechanism: Mechanism, dp: np.ndarray) -> RigidModel:
        """The model ``nominal + dp``, dp = [da_1x, da_1y, ..., da_mx, da_my, dl_1..dl_m] (3m,)."""
        m = mechanism.m
        dp = np.asarray(dp, dtype=np.float64)
        if dp.shape != (3 * m,):
            raise ValueError(f"dp must have shape ({3 * m},), got {dp.shape}")
        return cls(mechanism.anchors_mm + dp[: 2 * m].reshape(m, 2), dp[2 * m :])

    def dp(self, mechanism: Mechanism) -> np.ndarray:
        """The parameter errors of this model relative to ``mechanism``'s nominal geometry, (3m,)."""
        if mechanism.m != self.m:
            raise ValueError(f"mechanism has m = {mechanism.m} cables, model has m = {self.m}")
        da = (self.anchors_mm - mechanism.anchors_mm).reshape(-1)
        return np.concatenate([da, self.zero_length_mm])

    def lengths_for(self, P_mm: np.ndarray) -> np.ndarray:
        """Geometric lengths ``(n, m)`` to command so the model reaches ``P_mm`` (n, 2):
        the inverse kinematics of the identified model, ``||a_i + da_i - P|| - dl_i`` (Eq. 1, 13)."""
        return inverse_kinematics(self.anchors_mm, P_mm) - self.zero_length_mm

    def predict(self, lengths_mm: np.ndarray, P0_mm: np.ndarray | None = None) -> np.ndarray:
        """Positions ``(n, 2)`` the model reaches for commanded geometric lengths ``(n, m)``: forward
        kinematics of ``a + da`` with lengths ``l + dl`` (Eq. 13). Raises
        :class:`~cdpm_env.model.kinematics.ForwardKinematicsError` for a row that did not
        converge (a pose outside the exits' hull is no error)."""
        lengths = validation.as_rows(lengths_mm, self.m, "lengths_mm", finite=False)
        return forward_kinematics(self.anchors_mm, lengths + self.zero_length_mm, P0_mm)


@dataclass(frozen=True)
class GeometricIdentification:
    """Outcome of :func:`identify_rigid`.

    ``singular_values`` (3m,) and ``condition_number`` belong to the stacked J_m (2N x 3m) at the
    final linearisation; ``rank`` is the number of directions the estimate used (retained by the
    truncation, or above the damping); ``retained_directions`` (3m, rank) is an orthonormal basis
    of those directions in parameter space (the leading right singular vectors);
    ``residuals_mm`` (N, 2) = measured - predicted by ``model``.
    """

    model: RigidModel
    dp: np.ndarray
    residuals_mm: np.ndarray
    rank: int
    condition_number: float
    singular_values: np.ndarray
    retained_directions: np.ndarray
    iterations: int
    converged: bool
    method: str

    @property
    def rms_residual_mm(self) -> float:
        """Root mean square of the Euclidean residuals, mm."""
        r = self.residuals_mm
        return float(np.sqrt(np.mean(np.einsum("ni,ni->n", r, r))))


def stacked_error_jacobian(anchors_mm: np.ndarray, P_mm: np.ndarray) -> np.ndarray:
    """J_m of Eq. 19 for all points stacked into one ``(2N, 3m)`` matrix, rows x_1, y_1, x_2, ..."""
    Jm = error_jacobian(anchors_mm, P_mm)
    return Jm.reshape(-1, Jm.shape[-1])


def rigid_model_jacobian(
    anchors_mm: np.ndarray, total_lengths_mm: np.ndarray, P_mm: np.ndarray
) -> np.ndarray:
    """Exact derivative ``(n, 2, 3m)`` of the least-squares forward kinematics with respect to
    dp = [da_1x, da_1y, ..., da_mx, da_my, dl_1..dl_m], at its solution ``P_mm`` (n, 2).

    ``P`` solves ``g = -sum_i r_i u_i = 0`` with ``r_i = ||a_i - P|| - (l_i + dl_i)``; implicit
    differentiation gives ``dP = H^-1 (sum_i K_i da_i - u_i dl_i)`` with
    ``K_i = u_i u_i^T + r_i (I - u_i u_i^T) / d_i`` and ``H = sum_i K_i``. When the m lengths are
    consistent (r = 0) ``H = J^T J`` and this is exactly J_m = [J^+ J_e, -J^+] of Eq. 19; for a
    redundant mechanism whose model lengths do not meet in one point (r ~ mm) it keeps
    Gauss-Newton quadratic where Eq. 19 converges only linearly.
    """
    P = np.asarray(P_mm, dtype=np.float64)
    a = np.asarray(anchors_mm, dtype=np.float64)
    L = a[None, :, :] - P[:, None, :]
    d = np.hypot(L[..., 0], L[..., 1])
    u = L / d[..., None]
    r = d - total_lengths_mm
    n, m = d.shape
    uu = u[..., :, None] * u[..., None, :]
    K = uu + (r / d)[..., None, None] * (np.eye(2) - uu)
    Hinv = inverse_2x2(K.sum(axis=1))
    J = np.empty((n, 2, 3 * m))
    # column block of da_i: H^-1 K_i (2 x 2), laid out as [da_ix, da_iy]
    J[:, :, : 2 * m] = np.einsum("nij,nmjk->nimk", Hinv, K).reshape(n, 2, 2 * m)
    J[:, :, 2 * m :] = -np.einsum("nij,nmj->nim", Hinv, u)
    return J


def _linearise(
    model: RigidModel, lengths: np.ndarray, predicted: np.ndarray, linearisation: str
) -> np.ndarray:
    if linearisation == "eq19":
        return stacked_error_jacobian(model.anchors_mm, predicted)
    J = rigid_model_jacobian(model.anchors_mm, lengths + model.zero_length_mm, predicted)
    return J.reshape(-1, J.shape[-1])


def _predict_all(model: RigidModel, lengths: np.ndarray, P0: np.ndarray) -> np.ndarray:
    res = solve_forward_kinematics(model.anchors_mm, lengths + model.zero_length_mm, P0)
    bad = ~res.converged
    if np.any(bad):
        row = int(np.flatnonzero(bad)[0])
        raise RuntimeError(
            f"identification: the model's forward kinematics failed at point {row} "
            f"({int(bad.sum())} of {bad.size}); the data are far from the rigid model"
        )
    return res.position_mm


def identify_rigid(
    mechanism: Mechanism,
    lengths_mm: np.ndarray,
    measured_mm: np.ndarray,
    *,
    method: str = "tsvd",
    rcond: float = DEFAULT_RCOND,
    damping: float = DEFAULT_DAMPING,
    max_iter: int = 20,
    tol: float = 1e-10,
    linearisation: str = "exact",
) -> GeometricIdentification:
    """Identify exit-point and zero-length errors by Gauss-Newton on Eq. 18-20.

    Parameters
    ----------
    mechanism : the nominal mechanism (start of the iteration, reference of ``dp``).
    lengths_mm : (N, m) the geometric lengths the controller intended at each measurement
        (``mechanism.geometric_from_command(commands)``).
    measured_mm : (N, 2) the measured end-effector positions.
    method : ``"tsvd"`` (truncated SVD, default) or ``"lm"`` (damping towards the nominal); see the
        module docstring for the weak directions this handles.
    rcond : relative singular-value threshold of ``"tsvd"``; ``0`` keeps every direction above
        machine precision.
    damping : absolute Tikhonov damping of ``"lm"`` (in the units of J_m's singular values).
    max_iter, tol : at most ``max_iter`` Gauss-Newton steps; converged when the step norm < ``tol``
        mm.
    linearisation : ``"exact"`` (default) uses :func:`rigid_model_jacobian`, the exact derivative of
        the least-squares forward kinematics, which equals Eq. 19 where the model's m lengths are
        consistent; ``"eq19"`` uses the paper's J_m (:func:`cdpm_env.model.kinematics.error_jacobian`)
        as is. For m = 4 the model's lengths generally do not meet in one point (the redundant
        cables disagree by ~ mm), and with Eq. 19 Gauss-Newton then converges only linearly
        (noise-free, 3 mm errors: 7 steps to 1e-11 mm, vs. 4 with "exact").

    Each step linearises at the positions the current model predicts, ``r = measured - predicted``,
    ``J = J_m(a + da, predicted)`` (Eq. 19), and solves ``J d = r`` in least squares (Eq. 20) with
    the chosen regularisation; ``dp += d``.
    """
    lengths, measured = _identification_data(mechanism, lengths_mm, measured_mm)
    _check_settings(method, rcond, damping, max_iter, linearisation)
    dp = np.zeros(3 * mechanism.m)
    model = RigidModel.nominal(mechanism)
    predicted = _predict_all(model, lengths, measured)
    converged = False
    iterations = 0
    V_kept = np.zeros((dp.size, 0))
    for iterations in range(1, int(max_iter) + 1):
        r = (measured - predicted).reshape(-1)
        J = _linearise(model, lengths, predicted, linearisation)
        step, V_kept = _regularised_step(J, r, dp, method, rcond, damping)
        dp = dp + step
        model = RigidModel.from_dp(mechanism, dp)
        predicted = _predict_all(model, lengths, predicted)
        if np.linalg.norm(step) < tol:
            converged = True
            break
    # report the spectrum at the final model
    s_final = np.linalg.svd(_linearise(model, lengths, predicted, linearisation), compute_uv=False)
    cond = float(s_final[0] / s_final[-1]) if s_final[-1] > 0 else float("inf")
    return GeometricIdentification(
        model=model,
        dp=dp,
        residuals_mm=measured - predicted,
        rank=int(V_kept.shape[1]),
        condition_number=cond,
        singular_values=s_final,
        retained_directions=V_kept,
        iterations=iterations,
        converged=converged,
        method=method,
    )


def _identification_data(mechanism: Mechanism, lengths_mm, measured_mm
                         ) -> tuple[np.ndarray, np.ndarray]:
    """The checked data of :func:`identify_rigid`: lengths (N, m) and measured positions (N, 2),
    finite, with enough points (2N equations) for the 3m parameters."""
    if not isinstance(mechanism, Mechanism):
        raise TypeError(f"mechanism must be a Mechanism, got {type(mechanism).__name__}")
    m = mechanism.m
    lengths = validation.as_rows(lengths_mm, m, "lengths_mm", finite=False)
    measured = validation.as_points(measured_mm, "measured_mm", finite=False)
    if measured.shape[0] != lengths.shape[0]:
        raise ValueError(
            f"lengths_mm has N = {lengths.shape[0]} rows but measured_mm has {measured.shape[0]}"
        )
    validation.check_finite_rows(lengths, "lengths_mm")
    validation.check_finite_rows(measured, "measured_mm")
    n_params = 3 * m
    n = lengths.shape[0]
    if 2 * n < n_params:
        raise ValueError(
            f"too few points: N = {n} gives {2 * n} equations for {n_params} parameters "
            f"(need N >= {(n_params + 1) // 2})"
        )
    return lengths, measured


def _check_settings(method: str, rcond: float, damping: float, max_iter: int,
                    linearisation: str) -> None:
    """The solver settings of :func:`identify_rigid`, or a ValueError naming the bad one."""
    if linearisation not in LINEARISATIONS:
        raise ValueError(
            f"linearisation must be one of {list(LINEARISATIONS)}, got {linearisation!r}"
        )
    if method not in METHODS:
        raise ValueError(f"method must be one of {list(METHODS)}, got {method!r}")
    if not (np.isfinite(rcond) and rcond >= 0):
        raise ValueError(f"rcond must be finite and >= 0, got {rcond}")
    if not (np.isfinite(damping) and damping > 0):
        raise ValueError(f"damping must be finite and > 0, got {damping}")
    if int(max_iter) < 1:
        raise ValueError(f"max_iter must be >= 1, got {max_iter}")


def _regularised_step(J: np.ndarray, r: np.ndarray, dp: np.ndarray, method: str, rcond: float,
                      damping: float) -> tuple[np.ndarray, np.ndarray]:
    """One Gauss-Newton step d of Eq. 20, ``J d = r`` in least squares, regularised by ``method``;
    returns d and the retained right singular vectors (3m, rank).

    ``"tsvd"``: the directions with singular values above ``rcond * s_max`` (and machine
    precision); ``"lm"``: min ||r - J d||^2 + damping^2 ||dp + d||^2 (damping towards the
    nominal), solved in J's SVD basis.
    """
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    Utr = U.T @ r
    if method == "tsvd":
        floor = np.finfo(float).eps * max(J.shape) * s[0]
        keep = s > max(rcond * s[0], floor)
        step = Vt[keep].T @ (Utr[keep] / s[keep])
    else:
        keep = s > damping
        Vdp = Vt @ dp
        step = Vt.T @ ((s * Utr - damping**2 * Vdp) / (s**2 + damping**2))
    return step, Vt[keep].T


def retained_covariance(
    result: GeometricIdentification, lengths_mm: np.ndarray, noise_sigma_mm: float
) -> np.ndarray:
    """Covariance ``sigma^2 V_r S_r^-2 V_r^T`` (3m, 3m) of ``dp`` in the retained directions, for
    independent Gaussian measurement noise of ``noise_sigma_mm`` per axis (first order, Eq. 20)."""
    predicted = result.model.predict(lengths_mm)
    J = stacked_error_jacobian(result.model.anchors_mm, predicted)
    Jr = J @ result.retained_directions
    inv = np.linalg.inv(Jr.T @ Jr)
    V = result.retained_directions
    return noise_sigma_mm**2 * V @ inv @ V.T
