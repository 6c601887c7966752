"""Exact, batched sensitivities of the elastostatic model in one pass, for long logs.

:meth:`cdpm_env.identify.elastostatic.ElastostaticModel.sensitivity_at` computes the exit-point
columns by central differences when the pulley radius is > 0 (16 extra equilibrium solves for
m = 4), and the drive-scale column by a Python loop over the rows. For the streaming
identification (:mod:`cdpm_env.identify.streaming`) both are written here in closed form:

* :func:`free_lengths_and_derivatives`: one clamp scan of the play operator
  (:func:`cdpm_env.model.friction.clamp_scan`) gives the free lengths ``l0 = c' + dl + delta``,
  ``d l0 / d b`` (the sign of the last active clamp, as
  :func:`~cdpm_env.model.friction.play_operator_with_derivative`) and ``d l0 / d s`` of the drive
  scales (``c_k - c_h`` at the last row where the pulley slid, 0 before the first: the forward
  fill of :meth:`~cdpm_env.identify.elastostatic.ElastostaticModel.drive_scale_sensitivity`'s
  recurrence), the same numbers as the model's methods bit for bit;
* :func:`position_jacobian`: the equilibrium and dP/dx of the fitted coordinates x by the
  implicit function theorem, dP/dtheta = H^-1 dF/dtheta, with the exit-point columns analytic
  also for a pulley radius r > 0.

Exit points with a pulley (:class:`cdpm_env.model.cables.PulleyLayout`): the exit point a is the
home tangent point, the centre is C = a + r n with n = sigma R u0 the unit normal of
u0 = (a - h) / |a - h| (R the rotation by +90 deg, sigma = +-1 fixed), and the home tangent
angle is that of -n. At a pose P the wrapped length lambda = t - s r (beta - beta_h) depends on
C only through P - C (so d lambda / dC = -d lambda / dP = u, du/dC = (I - u u^T) / t) and on
beta_h, with d lambda / d beta_h = s r. With dn/da = sigma R (I - u0 u0^T) / |a - h| and
d beta_h / da = n x dn/da = (R u0)^T / |a - h|:

    dC/da = I + r dn/da,   d lambda / da = u^T dC/da + s r (R u0)^T / |a - h|,
    dF_i/da_i = k_i u_i (d lambda_i / da_i) + (T_i / t_i) (I - u_i u_i^T) dC_i/da_i,

which is ``H_i`` (the cable's stiffness matrix) at r = 0. Tested against central differences.
"""

from __future__ import annotations

import numpy as np

from cdpm_env.identify.elastostatic import ElastostaticModel, ParameterMap
from cdpm_env.model.cables import HOME_MM, PulleyLayout, cable_geometry
from cdpm_env.model.friction import PlayState, clamp_scan
from cdpm_env.model.statics import solve_equilibrium


def free_lengths_and_derivatives(model: ElastostaticModel, commands: np.ndarray,
                                 state: PlayState, drive_scale: bool = False):
    """``l0`` (n, m), ``d l0 / d b`` (n, m) and, with ``drive_scale``, ``d l0 / d s`` (n, m)
    (else None) of ``commands`` executed in order from ``state`` (module docstring)."""
    c = np.asarray(commands, dtype=np.float64)
    cp = model.drive_commands(c)
    b = model.friction_half_width_mm
    n = c.shape[0]
    g0 = state.last_command_mm + state.delta_mm
    lo = cp - b
    hi = cp + b
    g = clamp_scan(g0, lo, hi)
    prev = np.vstack([g0[None, :], g[:-1]])
    below, above = prev < lo, prev > hi
    event = np.where(below, -1.0, np.where(above, 1.0, 0.0))
    last = np.maximum.accumulate(np.where(below | above, np.arange(n)[:, None], -1), axis=0)
    ok = last >= 0
    at = np.maximum(last, 0)
    D = np.where(ok, np.take_along_axis(event, at, axis=0), 0.0)
    dS = None
    if drive_scale:
        dc = c - model.mechanism.home_command_mm
        dS = np.where(ok, np.take_along_axis(dc, at, axis=0), 0.0)
    g -= cp
    np.clip(g, -b, b, out=g)
    return cp + model.zero_length_mm + g, D, dS


def _exit_point_terms(lay: PulleyLayout):
    """Per cable: dC/da (m, 2, 2) and s r d beta_h / da (m, 2) (module docstring)."""
    m = lay.anchors_mm.shape[0]
    if lay.radius_mm == 0.0:
        return np.broadcast_to(np.eye(2), (m, 2, 2)), np.zeros((m, 2))
    r = lay.radius_mm
    v = lay.anchors_mm - np.asarray(HOME_MM, dtype=np.float64)
    dist = np.hypot(v[:, 0], v[:, 1])
    u0 = v / dist[:, None]
    Ru0 = np.column_stack([-u0[:, 1], u0[:, 0]])  # R u0
    nrm = (lay.centres_mm - lay.anchors_mm) / r
    sigma = np.sign(np.einsum("mi,mi->m", nrm, Ru0))
    # R (I - u0 u0^T) = R - (R u0) u0^T
    R = np.array([[0.0, -1.0], [1.0, 0.0]])
    dn = sigma[:, None, None] * (R[None] - Ru0[:, :, None] * u0[:, None, :]) / dist[:, None, None]
    return np.eye(2)[None] + r * dn, (lay.side * r / dist)[:, None] * Ru0


def position_jacobian(model: ElastostaticModel, pmap: ParameterMap, l0, D, dS=None, P0=None):
    """Equilibrium positions (n, 2) and dP/dx (n, 2, k) of the fitted coordinates x of ``pmap``
    at free lengths ``l0`` (n, m) with d l0 / d b = ``D`` and d l0 / d s = ``dS`` (needed when
    the drive scales are fitted); ``P0`` an optional start of the equilibrium solve."""
    eq = solve_equilibrium(model.anchors_mm, l0, model.EA_N, model.weight_N,
                           model.pulley_radius_mm, P0=P0, law=model.law)
    P = eq.position_mm
    lay = PulleyLayout.build(model.anchors_mm, model.pulley_radius_mm)
    lam, u, t = cable_geometry(lay, P)
    ux, uy = u[..., 0], u[..., 1]
    n, m = l0.shape
    taut = (~eq.slack).astype(np.float64)
    T = eq.tensions_N
    EA = model.EA_N
    if model.has_compliance:
        k = 1.0 / (l0 / EA + model.series_compliance_mm_per_N)
        q = k * (1.0 + T / EA) * taut  # dF/dl0 = -q u
        e = k * T * l0 / EA**2  # dF/dEA = e u
    else:
        k = EA / l0
        q = EA * lam / l0**2 * taut
        e = T / EA
    kt = k * taut
    g = T / t
    # the cables' stiffness matrices H_i = k u u^T + g (I - u u^T) (taut), summed: H
    d = kt - g
    hxx, hxy, hyy = d * ux * ux + g, d * ux * uy, d * uy * uy + g
    Gt = np.empty((n, 2, 5 * m))
    dC, sb = _exit_point_terms(lay)
    for j in range(2):  # exit-point coordinate j of every cable: dF_i / da_ij
        w = ux * dC[:, 0, j] + uy * dC[:, 1, j]
        dl = w + sb[:, j]
        Gt[:, 0, j : 2 * m : 2] = kt * ux * dl + g * (dC[:, 0, j] - ux * w)
        Gt[:, 1, j : 2 * m : 2] = kt * uy * dl + g * (dC[:, 1, j] - uy * w)
    Gt[:, 0, 2 * m : 3 * m] = -q * ux
    Gt[:, 1, 2 * m : 3 * m] = -q * uy
    Gt[:, 0, 3 * m : 4 * m] = e * ux
    Gt[:, 1, 3 * m : 4 * m] = e * uy
    Gt[:, :, 4 * m :] = Gt[:, :, 2 * m : 3 * m] * D[:, None, :]
    kx = pmap.G.shape[1]
    dF = (Gt.reshape(2 * n, 5 * m) @ pmap.G).reshape(n, 2, kx)
    if pmap.S is not None:
        Ge = np.zeros((n, 2, 2 * m))
        if dS is not None:
            Ge[:, :, :m] = Gt[:, :, 2 * m : 3 * m] * dS[:, None, :]
        Ge[:, 0, m:] = -(kt * T) * ux
        Ge[:, 1, m:] = -(kt * T) * uy
        dF += (Ge.reshape(2 * n, 2 * m) @ pmap.S).reshape(n, 2, kx)
    Hxx, Hxy, Hyy = (h.sum(axis=1) for h in (hxx * taut, hxy * taut, hyy * taut))
    det = Hxx * Hyy - Hxy * Hxy
    J = np.empty((n, 2, kx))
    J[:, 0] = (Hyy[:, None] * dF[:, 0] - Hxy[:, None] * dF[:, 1]) / det[:, None]
    J[:, 1] = (Hxx[:, None] * dF[:, 1] - Hxy[:, None] * dF[:, 0]) / det[:, None]
    return P, J


__all__ = ["free_lengths_and_derivatives", "position_jacobian"]
