"""Cable geometry: effector-side geometric length, direction and tangent length, batched.

Pulley radius 0 (Eq. 1): the cable runs straight from exit point a_i to the end-effector centre P,
``lambda_i = ||a_i - P||``, ``u_i = (a_i - P) / lambda_i``, ``t_i = lambda_i``.

Pulley radius r > 0: the cable leaves pulley i tangentially. The pulley centre C_i is placed so
that at the home pose H = (0, 0) the tangent point is exactly a_i, i.e. ``C_i = a_i + r n_i`` with
n_i perpendicular to the home cable direction (a_i - H)/||a_i - H||, on the side that points out of
the frame horizontally (sign of n_i . x equals the sign of a_i . x; for a_i on the vertical axis
the sign of n_i . y equals that of a_i . y). For a point P at distance d from C_i the tangent length
is ``t = sqrt(d^2 - r^2)``, the tangent point T is on the same side of the line C_i P as at home,
and the effector-side length is

    lambda_i(P) = t_i(P) - s_i r (beta_i(P) - beta_i(H)),

beta the polar angle of T about C_i, s_i = +-1 the side. With this sign the wrap term is exactly
the material wound on or off the pulley, so that ``grad lambda_i = -u_i`` (u_i the unit vector
from P to T) and the Hessian is ``(I - u_i u_i^T) / t_i``; ``lambda_i(H) = ||a_i - H||``. Angles
are wrapped to (-pi, pi], so the model is valid for wrap changes below half a turn (any pose in
a frame whose pulleys are small compared with it). With r = 0 every function reduces exactly
(bit for bit) to Eq. 1.

The tension law of a cable (:class:`LinearElasticLaw`) is the other half of a cable: the
equilibrium solvers take it as an object, so that another law (e.g. an elastic catenary) plugs
in without touching them.

All functions are pure: nothing is cached at module level.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from cdpm_env import validation

HOME_MM = (0.0, 0.0)


@dataclass(frozen=True)
class LinearElasticLaw:
    """Tension-only linear elastic cable with a compliance in series:

        T_i = k_i max(0, lambda_i - l0_i),   k_i = 1 / (l0_i / EA_i + c_i),

    ``c_i`` = ``series_compliance_mm_per_N`` (m,) or scalar: the elastic routing between drive and
    exit pulley (``L_r / EA_i``) and the frame at the exit point (``1 / k_frame``); with c = 0,
    ``k_i = EA_i / l0_i`` exactly (the contract's law, computed as that quotient, bit for bit).

    The hook for other laws (used by :mod:`cdpm_env.model.statics` and
    :mod:`cdpm_env.sim.dynamics`): a law object has ``linear`` (bool) and
    ``stiffness_N_per_mm(EA (m,), l0 (m, n)) -> k (m, n)``; a law with ``linear = False`` also
    has ``tension(lam (m, n), l0 (m, n), k (m, n)) -> (T, dT/dlambda, energy)``, each (m, n), with
    T >= 0, the energy's lambda-derivative equal to T, and convex energy (the statics minimise
    its sum).
    """

    series_compliance_mm_per_N: Any = 0.0
    linear = True

    def stiffness_N_per_mm(self, EA_N: np.ndarray, free_length_mm: np.ndarray) -> np.ndarray:
        """k (m, n) for cable-major free lengths (m, n) (or (m,) for one pose)."""
        EA = np.asarray(EA_N, dtype=np.float64)
        l0 = np.asarray(free_length_mm, dtype=np.float64)
        c = np.asarray(self.series_compliance_mm_per_N, dtype=np.float64)
        col = (slice(None), None) if l0.ndim == 2 else (slice(None),)
        if not np.any(c):
            return EA[col] / l0
        c = np.broadcast_to(c, EA.shape)
        return 1.0 / (l0 / EA[col] + c[col])

    @property
    def is_plain(self) -> bool:
        """True when there is no series compliance (k = EA / l0)."""
        return not np.any(np.asarray(self.series_compliance_mm_per_N))


@dataclass(frozen=True)
class PulleyLayout:
    """Exit points and pulley geometry of one rig, precomputed once (cheap for small m).

    Attributes: ``anchors_mm`` (m, 2) tangent points at the home pose, ``radius_mm`` (>= 0),
    ``centres_mm`` (m, 2) pulley centres (== anchors for r = 0), ``side`` (m,) +-1,
    ``beta_home`` (m,) polar angle of the home tangent point about the centre.
    """

    anchors_mm: np.ndarray
    radius_mm: float
    centres_mm: np.ndarray
    side: np.ndarray
    beta_home: np.ndarray

    @classmethod
    def build(cls, anchors_mm: Any, radius_mm: float = 0.0, home_mm=HOME_MM) -> PulleyLayout:
        a = np.asarray(anchors_mm, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 2:
            raise ValueError(f"anchors_mm must have shape (m, 2), got {a.shape}")
        r = float(radius_mm)
        if not np.isfinite(r) or r < 0:
            raise ValueError(f"pulley_radius_mm must be finite and >= 0, got {radius_mm!r}")
        m = a.shape[0]
        if r == 0.0:
            return cls(a, 0.0, a, np.ones(m), np.zeros(m))
        h = np.asarray(home_mm, dtype=np.float64)
        v = a - h
        dist = np.hypot(v[:, 0], v[:, 1])
        if np.any(dist <= r):
            raise ValueError("pulley_radius_mm must be smaller than every anchor's distance to home")
        u0 = v / dist[:, None]
        n = np.stack([-u0[:, 1], u0[:, 0]], axis=1)
        ref = np.where(a[:, 0] != 0.0, np.sign(a[:, 0]) * n[:, 0], np.sign(a[:, 1]) * n[:, 1])
        n = n * np.where(ref < 0, -1.0, 1.0)[:, None]
        centres = a + r * n
        # side s: the home tangent direction -n equals R(s * alpha) e_home, e = (H - C)/|H - C|
        e = h - centres
        e /= np.hypot(e[:, 0], e[:, 1])[:, None]
        # cross(e, -n) > 0 means -n is counter-clockwise from e
        cross = e[:, 0] * (-n[:, 1]) - e[:, 1] * (-n[:, 0])
        side = np.where(cross >= 0, 1.0, -1.0)
        beta_home = np.arctan2(-n[:, 1], -n[:, 0])
        return cls(a, r, centres, side, beta_home)


def layout_of(params: Any) -> PulleyLayout:
    """A :class:`PulleyLayout` from a layout, a truth-like object (attributes ``anchors_mm`` and
    optionally ``pulley_radius_mm``), a mapping with those keys, or a bare ``(m, 2)`` anchors array
    (radius 0)."""
    if isinstance(params, PulleyLayout):
        return params
    if isinstance(params, Mapping):
        return PulleyLayout.build(params["anchors_mm"], params.get("pulley_radius_mm", 0.0))
    if hasattr(params, "anchors_mm"):
        return PulleyLayout.build(params.anchors_mm, getattr(params, "pulley_radius_mm", 0.0))
    return PulleyLayout.build(params, 0.0)


def cable_geometry(params: Any, P: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Effector-side geometric lengths, unit directions and tangent lengths of every cable.

    Parameters
    ----------
    params : RigTruth-like (``anchors_mm``, ``pulley_radius_mm``), mapping, :class:`PulleyLayout`,
        or an ``(m, 2)`` anchors array (pulley radius 0).
    P : (n, 2) end-effector positions, mm.

    Returns
    -------
    lam : (n, m) geometric lengths lambda_i(P), mm.
    u : (n, m, 2) unit vectors from P towards the exit (tangent) point; grad lambda_i = -u_i.
    t : (n, m) straight (tangent) lengths, mm; the Hessian of lambda_i is (I - u u^T) / t.
    """
    lay = layout_of(params)
    P = validation.as_points(P, "P", finite=False)
    return _geometry(lay, P[:, 0:1], P[:, 1:2])


def _geometry(lay: PulleyLayout, px: np.ndarray, py: np.ndarray):
    """Core of :func:`cable_geometry`; ``px``, ``py`` are (n, 1) columns."""
    if lay.radius_mm == 0.0:
        dx = lay.anchors_mm[:, 0] - px
        dy = lay.anchors_mm[:, 1] - py
        lam = np.hypot(dx, dy)
        u = np.stack([dx / lam, dy / lam], axis=-1)
        return lam, u, lam
    r = lay.radius_mm
    ex = px - lay.centres_mm[:, 0]
    ey = py - lay.centres_mm[:, 1]
    d = np.hypot(ex, ey)
    if np.any(d <= r):
        raise ValueError("a point lies inside a pulley (distance to its centre <= radius)")
    ex = ex / d
    ey = ey / d
    t = np.sqrt((d - r) * (d + r))
    s = lay.side
    # unit vector from the centre to the tangent point: c = (r/d) e + s (t/d) e_perp
    cos_a = r / d
    sin_a = s * t / d
    cx = cos_a * ex - sin_a * ey
    cy = cos_a * ey + sin_a * ex
    beta = np.arctan2(cy, cx)
    dbeta = np.remainder(beta - lay.beta_home + np.pi, 2 * np.pi) - np.pi
    lam = t - s * r * dbeta
    # u = (T - P) / t with T = C + r c and P = C + d e
    ux = (r * cx - d * ex) / t
    uy = (r * cy - d * ey) / t
    return lam, np.stack([ux, uy], axis=-1), t


def geometry_cable_major(lay: PulleyLayout, px: np.ndarray, py: np.ndarray):
    """:func:`cable_geometry` for positions ``px``, ``py`` (n,), returning cable-major (m, n)
    arrays ``lam, ux, uy, t`` (the statics' layout), the same formulas written with fewer
    temporaries: the wrap change is ``atan2(c_home x c, c_home . c)`` with c the unit vector
    from the centre to the tangent point (equal to the wrapped difference of polar angles)."""
    if lay.radius_mm == 0.0:
        lam, u, t = _geometry(lay, px[:, None], py[:, None])
        return lam.T, u[..., 0].T, u[..., 1].T, t.T
    r = lay.radius_mm
    C = lay.centres_mm
    # the formulas of _geometry, evaluated in place (a few buffers instead of ~30 temporaries;
    # every element sees the same operations in the same order)
    ex = px[None, :] - C[:, 0:1]
    ey = py[None, :] - C[:, 1:2]
    d2 = ex * ex
    tmp = np.multiply(ey, ey)
    d2 += tmp
    d = np.sqrt(d2)
    if d.min(initial=np.inf) <= r:
        raise ValueError("a point lies inside a pulley (distance to its centre <= radius)")
    inv = np.divide(1.0, d)
    ex *= inv
    ey *= inv
    d2 -= r * r
    t = np.sqrt(d2, out=d2)
    sin_a = t * inv
    sin_a *= lay.side[:, None]
    cos_a = np.multiply(inv, r, out=inv)
    cx = cos_a * ex
    cx -= np.multiply(sin_a, ey, out=tmp)
    cy = cos_a * ey
    cy += np.multiply(sin_a, ex, out=tmp)
    hx = np.cos(lay.beta_home)[:, None]
    hy = np.sin(lay.beta_home)[:, None]
    num = cy * hx
    num -= np.multiply(cx, hy, out=tmp)
    den = np.multiply(cx, hx, out=cos_a)
    den += np.multiply(cy, hy, out=tmp)
    dbeta = np.arctan2(num, den, out=num)
    dbeta *= (lay.side * r)[:, None]
    lam = np.subtract(t, dbeta, out=dbeta)
    inv_t = np.divide(1.0, t, out=sin_a)
    cx *= r
    cx -= np.multiply(d, ex, out=ex)
    ux = np.multiply(cx, inv_t, out=cx)
    cy *= r
    cy -= np.multiply(d, ey, out=ey)
    uy = np.multiply(cy, inv_t, out=cy)
    return lam, ux, uy, t
