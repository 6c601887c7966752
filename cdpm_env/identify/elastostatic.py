"""The elastostatic model: the rig's own physics as an identifiable, invertible model.

Where the rigid model of :mod:`cdpm_env.identify.rigid` (the paper's Eq. 13) stops, this model
has exactly the physics of the simulated rig (``docs/physics.md``):

* tension-only elastic cables ``T_i = EA_i / l0_i * max(0, lambda_i(P) - l0_i)``;
* free lengths ``l0_i = c_i + dl_i + delta_i`` with the zero-length errors dl_i and the pulley
  friction shift delta_i of the play operator
  ``delta_i[k] = clip(delta_i[k-1] - (c_i[k] - c_i[k-1]), -b_i, b_i)``
  (:func:`cdpm_env.model.friction.play_operator`, run from the home state delta = 0);
* gravity on the end-effector of the known mass; the equilibrium of
  :func:`cdpm_env.model.statics.solve_equilibrium`;
* an optional pulley radius (a fixed, known design value; the exit points are then the tangent
  points at the home pose, :mod:`cdpm_env.model.cables`).

Parameters: exit points ``anchors_mm (m, 2)``, zero-length errors ``zero_length_mm (m,)``,
stiffness ``EA_N (m,)``, friction play half-widths ``friction_half_width_mm (m,)`` (b_i). The full
parameter vector (``theta``) is ordered ``[a_1x, a_1y, ..., a_mx, a_my, dl_1..dl_m, EA_1..EA_m,
b_1..b_m]`` (5m values).

Forward: :meth:`ElastostaticModel.predict` (commands in execution order -> positions).
Inverse: :meth:`ElastostaticModel.commands_for` (targets in execution order -> commands), the
direction-aware inverse:

1. for each target P choose the tension distribution closest to the pretension that balances
   gravity, ``T = T_pre - A^+ (A T_pre + w)``, ``A = [u_1 .. u_m]`` (2 x m). If a tension falls
   below ``min_tension_N`` (5 N by default) the distribution is replaced by the one closest to
   T_pre (least squares) among those that balance gravity with every ``T_i >= min_tension_N``
   (an exact active-set solve over the (m - 2)-dimensional null space of A). If no such
   distribution exists (a target outside the wrench-feasible workspace for that minimum),
   ``ValueError`` names the target row;
2. free lengths ``l0 = lambda / (1 + T / EA)`` (then T is exactly the cable law's tension at P, and
   because the potential is strictly convex P is the unique equilibrium);
3. the play operator is inverted exactly and sequentially: with ``s_k = l0_k - dl`` the needed
   effective length ``c + delta`` and ``q = c[k-1] + delta[k-1]``, the command is ``s_k + b`` if
   ``s_k > q`` (paying out: friction holds back b), ``s_k - b`` if ``s_k < q``, and the previous
   command if they are equal.

Identification: :func:`identify_elastostatic`, regularised nonlinear least squares
(``scipy.optimize.least_squares``) of the measured positions, with residuals
``[(measured - predicted) / sigma, (x - x_prior) / prior_sigma]``, analytic Jacobians (implicit
function theorem at the equilibrium: ``dP/dtheta = H^-1 dF/dtheta``), the covariance
``(J^T J)^-1`` of the whitened problem and an identifiability report.

Default prior (:class:`ElastostaticPrior`), documented in ``docs/beyond_paper.md``: exit points
nominal +- 5 mm per coordinate, zero-length errors 0 +- 5 mm, EA nominal +- 20 %,
b ~ N(0.3 mm, 0.5 mm) truncated at 0. (The calibrated li2023 truth draws exit points with
sigma 6 mm, zero lengths with 2.9 mm, EA with 11 %, and has b = 4.12 N * 1500 mm / 5000 N
= 1.24 mm: the prior is a weak one, not the truth's distribution.)
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from cdpm_env import validation
from cdpm_env.model.cables import LinearElasticLaw, PulleyLayout, cable_geometry
from cdpm_env.model.friction import PlayState, play_operator_with_derivative
from cdpm_env.model.mechanism import Mechanism
from cdpm_env.model.statics import solve_equilibrium

GROUPS = ("anchors", "zero_length", "EA", "EA_common", "friction", "friction_common",
          "drive_scale", "compliance")
#: the wider models of the model selection: the default plus series compliances (frame,
#: routing), plus the drive scale errors
COMPLIANT_FIT = ("anchors", "zero_length", "EA", "friction", "compliance")
WIDE_FIT = ("anchors", "zero_length", "EA", "friction", "compliance", "drive_scale")
LOSSES = ("linear", "huber", "soft_l1", "cauchy")
#: robust losses act on whitened residuals: a residual beyond this many sigma is down-weighted
ROBUST_F_SCALE = 3.0
DEFAULT_FIT = ("anchors", "zero_length", "EA", "friction")
DEFAULT_MIN_TENSION_N = 5.0
#: singular value (noise sigmas per prior sigma) below which the data are weaker than the prior
WEAK_THRESHOLD = 1.0
# starts of the identification in log-compliance ln(EA_nom / EA): EA x 1, x 0.7, x 1.4, x 0.5
STIFFNESS_STARTS = (0.0, float(np.log(1 / 0.7)), float(np.log(1 / 1.4)), float(np.log(2.0)))


# --------------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------------
def home_command(mechanism: Mechanism) -> np.ndarray:
    """The nominal pretension command of the home pose (0, 0), (m,) (== ``Rig.home_command_mm``)."""
    return mechanism.home_command_mm


def home_state(mechanism: Mechanism) -> PlayState:
    """The friction state after ``Rig.reset()``: delta = 0 at the home command."""
    return PlayState.at(home_command(mechanism))


@dataclass(frozen=True, eq=False)
class ElastostaticModel:
    """The rig's physics with explicit parameters (see the module docstring).

    Attributes
    ----------
    mechanism : the nominal :class:`Mechanism` (mass, pretension, home command).
    anchors_mm : (m, 2) exit points (home tangent points if ``pulley_radius_mm`` > 0).
    zero_length_mm : (m,) zero-length errors dl_i (l0 = c + dl + delta).
    EA_N : (m,) cable stiffness.
    friction_half_width_mm : (m,) play half width b_i >= 0.
    pulley_radius_mm : fixed, known pulley radius.
    drive_scale : (m,) relative length-scale error s_i of each drive (a drum-radius error, the
        cosine error of a misaligned guide, an encoder scale error): the drive moves the cable
        by (1 + s_i) times the commanded change from the home command, c' = c_h + (1 + s)(c - c_h),
        and the play operator and the cable see c'. Not part of ``theta`` (default 0: exactly
        the model without it).
    series_compliance_mm_per_N : (m,) compliance c_i >= 0 in series with each cable: the elastic
        routing between drive and exit pulley (L_r / EA) and the frame at the exit point
        (1 / k_frame), T = (lambda - l0) / (l0 / EA + c) (:class:`LinearElasticLaw`). Not part
        of ``theta`` (default 0).
    """

    mechanism: Mechanism
    anchors_mm: np.ndarray
    zero_length_mm: np.ndarray
    EA_N: np.ndarray
    friction_half_width_mm: np.ndarray
    pulley_radius_mm: float = 0.0
    drive_scale: np.ndarray = 0.0
    series_compliance_mm_per_N: np.ndarray = 0.0

    def __post_init__(self) -> None:
        m = self.mechanism.m
        shapes = {
            "anchors_mm": (m, 2),
            "zero_length_mm": (m,),
            "EA_N": (m,),
            "friction_half_width_mm": (m,),
            "drive_scale": (m,),
            "series_compliance_mm_per_N": (m,),
        }
        for k, shape in shapes.items():
            a = np.array(np.broadcast_to(np.asarray(getattr(self, k), dtype=np.float64), shape))
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{k} must be finite")
            a.setflags(write=False)
            object.__setattr__(self, k, a)
        if np.any(self.EA_N <= 0):
            raise ValueError("EA_N must be > 0")
        if np.any(self.friction_half_width_mm < 0):
            raise ValueError("friction_half_width_mm must be >= 0")
        if np.any(np.abs(self.drive_scale) >= 0.5):
            raise ValueError("drive_scale must be in (-0.5, 0.5)")
        if np.any(self.series_compliance_mm_per_N < 0):
            raise ValueError("series_compliance_mm_per_N must be >= 0")
        r = float(self.pulley_radius_mm)
        if not np.isfinite(r) or r < 0:
            raise ValueError(f"pulley_radius_mm must be finite and >= 0, got {r}")
        object.__setattr__(self, "pulley_radius_mm", r)

    # -- construction --------------------------------------------------------------------------
    @classmethod
    def nominal(
        cls, mechanism: Mechanism, pulley_radius_mm: float = 0.0, friction_half_width_mm=0.0
    ) -> ElastostaticModel:
        """The design values: nominal exit points, dl = 0, nominal EA, the given b."""
        m = mechanism.m
        return cls(
            mechanism,
            mechanism.anchors_mm,
            np.zeros(m),
            np.full(m, mechanism.cable_EA_N),
            np.broadcast_to(np.asarray(friction_half_width_mm, dtype=np.float64), (m,)),
            pulley_radius_mm,
        )

    @classmethod
    def from_truth(cls, mechanism: Mechanism, truth) -> ElastostaticModel:
        """The model with a rig's hidden truth (for tests and diagnostics)."""
        return cls(
            mechanism,
            truth.anchors_mm,
            truth.zero_length_mm,
            truth.EA_N,
            truth.friction_half_width_mm,
            truth.pulley_radius_mm,
        )

    @property
    def m(self) -> int:
        return self.mechanism.m

    @property
    def weight_N(self) -> np.ndarray:
        return self.mechanism.weight_N

    @property
    def theta(self) -> np.ndarray:
        """The full parameter vector (5m,) (order: module docstring)."""
        return np.concatenate(
            [self.anchors_mm.ravel(), self.zero_length_mm, self.EA_N, self.friction_half_width_mm]
        )

    def with_theta(self, theta: np.ndarray) -> ElastostaticModel:
        m = self.m
        th = np.asarray(theta, dtype=np.float64).reshape(5 * m)
        return ElastostaticModel(
            self.mechanism,
            th[: 2 * m].reshape(m, 2),
            th[2 * m : 3 * m],
            th[3 * m : 4 * m],
            th[4 * m :],
            self.pulley_radius_mm,
            self.drive_scale,
            self.series_compliance_mm_per_N,
        )

    def with_drive_scale(self, drive_scale) -> ElastostaticModel:
        """The same model with another drive scale error (m,)."""
        return self.with_extras(np.concatenate(
            [np.broadcast_to(drive_scale, (self.m,)), self.series_compliance_mm_per_N]))

    @property
    def extras(self) -> np.ndarray:
        """The parameters outside theta, (2m,): [drive scales, series compliances]."""
        return np.concatenate([self.drive_scale, self.series_compliance_mm_per_N])

    def with_extras(self, extras) -> ElastostaticModel:
        e = np.asarray(extras, dtype=np.float64).reshape(2 * self.m)
        return ElastostaticModel(self.mechanism, self.anchors_mm, self.zero_length_mm, self.EA_N,
                                 self.friction_half_width_mm, self.pulley_radius_mm,
                                 e[: self.m], e[self.m :])

    @property
    def has_compliance(self) -> bool:
        return bool(np.any(self.series_compliance_mm_per_N != 0.0))

    @property
    def law(self):
        """The cables' tension law for the statics (None: the plain law T = EA/l0 (lambda - l0))."""
        if not self.has_compliance:
            return None
        return LinearElasticLaw(self.series_compliance_mm_per_N)

    @property
    def has_drive_scale(self) -> bool:
        return bool(np.any(self.drive_scale != 0.0))

    def drive_commands(self, commands: np.ndarray) -> np.ndarray:
        """What the drives really do, c' = c_h + (1 + s)(c - c_h) (c itself when s = 0)."""
        if not self.has_drive_scale:
            return commands
        ch = self.mechanism.home_command_mm
        return ch + (1.0 + self.drive_scale) * (commands - ch)

    def home_state(self) -> PlayState:
        return home_state(self.mechanism)

    def _commands(self, commands) -> np.ndarray:
        return validation.as_commands(commands, self.m, "commands")

    # -- forward --------------------------------------------------------------------------------
    def free_lengths(self, commands, start_state: PlayState | None = None):
        """``l0 = c + dl + delta`` (n, m), d delta / d b (n, m) and the end state."""
        c = self.drive_commands(self._commands(commands))
        state = self.home_state() if start_state is None else start_state
        delta, D, end = play_operator_with_derivative(c, self.friction_half_width_mm, state)
        return c + self.zero_length_mm + delta, D, end

    def extended_sensitivity(self, commands, start_state: PlayState | None = None):
        """Positions (n, 2), dP/dtheta (n, 2, 5m) and dP/d extras (n, 2, 2m): the drive scales
        (as :meth:`drive_scale_sensitivity`) and the series compliances,
        dF/dc_i = -k_i T_i u_i (module docstring's sign convention)."""
        c = self._commands(commands)
        state = self.home_state() if start_state is None else start_state
        l0, D, _ = self.free_lengths(c, state)
        P, J, Jc = self.sensitivity_at(l0, D, compliance=True)
        m = self.m
        Js = J[:, :, 2 * m : 3 * m] * self._drive_scale_dl0(c, state)[:, None, :]
        return P, J, np.concatenate([Js, Jc], axis=2)

    def drive_scale_sensitivity(self, commands, start_state: PlayState | None = None):
        """Positions (n, 2), dP/dtheta (n, 2, 5m) and dP/ds (n, 2, m) w.r.t. the drive scales.

        dl0_i/ds_i is the derivative of the play output g = c' + delta along the sequence:
        g_k = clip(g_{k-1}, c'_k - b, c'_k + b), so dg_k/ds = dc'_k/ds = c_k - c_h where the
        pulley slid (clipped) and dg_{k-1}/ds where it stuck; dP/dl0 = dP/d dl."""
        c = self._commands(commands)
        state = self.home_state() if start_state is None else start_state
        l0, D, _ = self.free_lengths(c, state)
        P, J = self.sensitivity_at(l0, D)
        m = self.m
        return P, J, J[:, :, 2 * m : 3 * m] * self._drive_scale_dl0(c, state)[:, None, :]

    def _drive_scale_dl0(self, c: np.ndarray, state: PlayState) -> np.ndarray:
        """d l0 / d s (n, m) through the play operator (see :meth:`drive_scale_sensitivity`)."""
        cp = self.drive_commands(c)
        b = self.friction_half_width_mm
        dc = c - self.mechanism.home_command_mm
        g = state.last_command_mm + state.delta_mm
        dg = np.zeros(self.m)
        dl0 = np.empty_like(c)
        for k in range(c.shape[0]):
            slid = (g < cp[k] - b) | (g > cp[k] + b)
            dg = np.where(slid, dc[k], dg)
            g = np.minimum(np.maximum(g, cp[k] - b), cp[k] + b)
            dl0[k] = dg
        return dl0

    def equilibrium(self, commands, start_state: PlayState | None = None, P0=None):
        """The :class:`cdpm_env.model.statics.Equilibrium` of each command, in execution order."""
        l0, _, _ = self.free_lengths(commands, start_state)
        return solve_equilibrium(
            self.anchors_mm, l0, self.EA_N, self.weight_N, self.pulley_radius_mm, P0=P0,
            law=self.law,
        )

    def predict(self, commands, start_state: PlayState | None = None) -> np.ndarray:
        """Positions (n, 2) the rig with these parameters reaches for ``commands`` (n, m) executed
        in order from ``start_state`` (default: the home state, as after ``Rig.reset()``)."""
        return self.equilibrium(commands, start_state).position_mm

    def sensitivity(self, commands, start_state: PlayState | None = None):
        """Positions (n, 2) and their Jacobian dP/dtheta (n, 2, 5m) w.r.t. the full parameters.

        At the equilibrium F(P, theta) = sum T_i u_i + w = 0, so dP/dtheta = H^-1 dF/dtheta with
        H the potential's Hessian (:mod:`cdpm_env.model.statics`); dF/dl0_i = -EA_i lambda_i / l0_i^2 u_i,
        dF/dEA_i = T_i / EA_i u_i, dF/da_i = H_i (radius 0; central differences otherwise) and
        dl0_i/db_i = d delta_i / d b_i from the play operator."""
        l0, D, _ = self.free_lengths(commands, start_state)
        return self.sensitivity_at(l0, D)

    def sensitivity_at(self, l0: np.ndarray, D: np.ndarray, compliance: bool = False):
        """:meth:`sensitivity` for given free lengths l0 (n, m) and d l0 / d b = D (n, m);
        with ``compliance`` also dP/dc (n, 2, m) of the series compliances.

        With a series compliance c the cable law is T = k (lambda - l0), k = 1 / (l0/EA + c):
        dT/dlambda = k, dT/dl0 = -k (1 + T/EA), dT/dEA = k T l0 / EA^2, dT/dc = -k T (which
        reduce to EA/l0, -EA lambda/l0^2, T/EA, . at c = 0)."""
        eq = solve_equilibrium(
            self.anchors_mm, l0, self.EA_N, self.weight_N, self.pulley_radius_mm, law=self.law
        )
        P = eq.position_mm
        lay = PulleyLayout.build(self.anchors_mm, self.pulley_radius_mm)
        lam, u, t = cable_geometry(lay, P)
        n, m = l0.shape
        taut = (~eq.slack).astype(np.float64)
        T = eq.tensions_N
        EA = self.EA_N
        uu = u[..., :, None] * u[..., None, :]
        eye = np.eye(2)
        if self.has_compliance:
            k = 1.0 / (l0 / EA + self.series_compliance_mm_per_N)
            Hi = k[..., None, None] * uu + (T / t)[..., None, None] * (eye - uu)
            dF_dl0 = -(k * (1.0 + T / EA) * taut)[..., None] * u
            dF_dEA = (k * T * l0 / EA**2)[..., None] * u
        else:
            k = EA / l0
            Hi = (EA / l0)[..., None, None] * uu + (T / t)[..., None, None] * (eye - uu)
            dF_dl0 = -(EA * lam / l0**2 * taut)[..., None] * u  # (n, m, 2)
            dF_dEA = (T / EA)[..., None] * u
        Hi *= taut[..., None, None]
        H = Hi.sum(axis=1)
        G = np.zeros((n, 2, 5 * m))
        if self.pulley_radius_mm == 0.0:
            for i in range(m):
                G[:, :, 2 * i : 2 * i + 2] = Hi[:, i]
        G[:, :, 2 * m : 3 * m] = np.transpose(dF_dl0, (0, 2, 1))
        G[:, :, 3 * m : 4 * m] = np.transpose(dF_dEA, (0, 2, 1))
        G[:, :, 4 * m :] = np.transpose(dF_dl0 * D[..., None], (0, 2, 1))
        J = np.linalg.solve(H, G)
        if self.pulley_radius_mm > 0.0:
            # dF/da_i at the fixed equilibrium P by central differences of cable i's force
            # T_i u_i alone (the exit point moves the pulley and its home wrap angle), then
            # dP/da = H^-1 dF/da as for every other parameter: no equilibrium solves
            h = 1e-4
            Ga = np.zeros((n, 2, 2 * m))
            for j in range(2 * m):
                i = j // 2
                f = []
                for sgn in (1.0, -1.0):
                    a = self.anchors_mm.copy()
                    a[i, j % 2] += sgn * h
                    lam_i, u_i, _ = cable_geometry(PulleyLayout.build(a, self.pulley_radius_mm), P)
                    Ti = k[:, i] * np.maximum(lam_i[:, i] - l0[:, i], 0.0)
                    f.append(Ti[:, None] * u_i[:, i])
                Ga[:, :, j] = (f[0] - f[1]) / (2 * h)
            J[:, :, : 2 * m] = np.linalg.solve(H, Ga)
        if compliance:
            Gc = np.transpose(-(k * T * taut)[..., None] * u, (0, 2, 1))
            return P, J, np.linalg.solve(H, Gc)
        return P, J

    # -- inverse --------------------------------------------------------------------------------
    def tensions_for(
        self,
        targets_mm,
        pretension_N: float | None = None,
        min_tension_N: float = DEFAULT_MIN_TENSION_N,
        reference_tensions_N=None,
    ) -> np.ndarray:
        """The tension distribution (n, m) closest to the pretension (or to
        ``reference_tensions_N`` (n, m) if given) that balances gravity at each target with every
        tension >= ``min_tension_N`` (see the module docstring)."""
        P = np.atleast_2d(np.asarray(targets_mm, dtype=np.float64))
        Tp = self.mechanism.pretension_N if pretension_N is None else float(pretension_N)
        _, u, _ = cable_geometry(PulleyLayout.build(self.anchors_mm, self.pulley_radius_mm), P)
        A = np.transpose(u, (0, 2, 1))  # (n, 2, m)
        m, n = self.m, P.shape[0]
        if reference_tensions_N is None:
            T0 = np.full((n, m), Tp)
        else:
            T0 = np.array(np.broadcast_to(np.asarray(reference_tensions_N, float), (n, m)))
        Ap = np.linalg.pinv(A)  # (n, m, 2)
        imbalance = np.einsum("nij,nj->ni", A, T0) + self.weight_N  # (n, 2)
        T = T0 - np.einsum("nij,nj->ni", Ap, imbalance)
        low = np.any(T < min_tension_N, axis=1)
        for k in np.flatnonzero(low):
            T[k] = _constrained_tensions(A[k], T[k], T0[k], min_tension_N, k)
        return T

    def commands_for(
        self,
        targets_mm,
        start_state: PlayState | None = None,
        *,
        pretension_N: float | None = None,
        min_tension_N: float = DEFAULT_MIN_TENSION_N,
        reference_tensions_N=None,
    ) -> np.ndarray:
        """Direction-aware commands (n, m) that put the model's end-effector exactly on the
        targets (n, 2) when executed in this order from ``start_state`` (default: home).

        The tensions are the distribution closest to the pretension (or to
        ``reference_tensions_N``) that balances gravity, every one >= ``min_tension_N``."""
        P = validation.as_points(targets_mm, "targets_mm")
        T = self.tensions_for(P, pretension_N, min_tension_N, reference_tensions_N)
        lam, _, _ = cable_geometry(PulleyLayout.build(self.anchors_mm, self.pulley_radius_mm), P)
        l0 = (lam - T * self.series_compliance_mm_per_N) / (1.0 + T / self.EA_N)
        s = l0 - self.zero_length_mm
        cp = invert_play(s, self.friction_half_width_mm,
                         self.home_state() if start_state is None else start_state)
        if not self.has_drive_scale:
            return cp
        ch = self.mechanism.home_command_mm
        return ch + (cp - ch) / (1.0 + self.drive_scale)


def invert_play(effective_mm: np.ndarray, half_width: np.ndarray, state: PlayState) -> np.ndarray:
    """Commands c (n, m) whose play-operator output ``c + delta`` equals ``effective_mm`` (n, m).

    With q = c[k-1] + delta[k-1]: c = s + b if s > q, s - b if s < q, c[k-1] if s == q."""
    s = np.asarray(effective_mm, dtype=np.float64)
    b = np.asarray(half_width, dtype=np.float64)
    out = np.empty_like(s)
    q = state.last_command_mm + state.delta_mm
    prev = state.last_command_mm.copy()
    for k in range(s.shape[0]):
        sk = s[k]
        c = np.where(sk > q, sk + b, np.where(sk < q, sk - b, prev))
        out[k] = c
        prev = c
        q = sk
    return out


def _constrained_tensions(A, T, T0, tmin, row):
    """min ||T - T0|| s.t. A T = -w (T already satisfies it), T >= tmin: exact active-set search
    over the null space of A (small m)."""
    m = T.shape[0]
    _, _, Vt = np.linalg.svd(A)
    N = Vt[2:].T  # (m, m - 2) orthonormal null-space basis
    # T = T + N z; minimise ||T - T0 + N z||^2 = ||N^T (T - T0) + z||^2 (+ const)
    z0 = -N.T @ (T - T0)
    r = tmin - T  # need N z >= r
    best, best_cost = None, np.inf
    for size in range(m - 1):
        for S in itertools.combinations(range(m), size):
            if size == 0:
                z = z0
            else:
                NS = N[list(S)]
                try:
                    lamb = np.linalg.solve(NS @ NS.T, r[list(S)] - NS @ z0)
                except np.linalg.LinAlgError:
                    continue
                z = z0 + NS.T @ lamb
            if np.all(N @ z >= r - 1e-9):
                cost = float(np.sum((z - z0) ** 2))
                if cost < best_cost:
                    best, best_cost = z, cost
    if best is None:
        raise ValueError(
            f"targets_mm {validation.row_label(row)}: no tension distribution balances gravity with every cable "
            f">= {tmin} N (target outside the wrench-feasible workspace)"
        )
    return np.maximum(T + N @ best, tmin)


# --------------------------------------------------------------------------------------------
# identification
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ElastostaticPrior:
    """Gaussian prior of the identification (means: the nominal design, b = friction_mean_mm)."""

    anchor_sigma_mm: float = 5.0
    zero_length_sigma_mm: float = 5.0
    EA_rel_sigma: float = 0.2
    friction_mean_mm: float = 0.3
    friction_sigma_mm: float = 0.5
    #: drive scale errors s ~ N(0, 1 %): a guide 8 degrees out of line, or a drum radius 1 % off
    drive_scale_sigma: float = 0.01
    #: series compliance c >= 0 ~ N(0, 0.5 mm/N) truncated: 1.5 m of routing of a 5 kN cable is
    #: 0.3 mm/N, an exit point on a 30 N/mm profile frame 0.03 mm/N
    compliance_sigma_mm_per_N: float = 0.5

    def sigma_extras(self, m: int) -> np.ndarray:
        return np.concatenate([np.full(m, self.drive_scale_sigma),
                               np.full(m, self.compliance_sigma_mm_per_N)])

    def mean_model(self, mechanism: Mechanism, pulley_radius_mm: float = 0.0) -> ElastostaticModel:
        return ElastostaticModel.nominal(mechanism, pulley_radius_mm, self.friction_mean_mm)

    def sigma_theta(self, mechanism: Mechanism) -> np.ndarray:
        m = mechanism.m
        return np.concatenate(
            [
                np.full(2 * m, self.anchor_sigma_mm),
                np.full(m, self.zero_length_sigma_mm),
                np.full(m, self.EA_rel_sigma * mechanism.cable_EA_N),
                np.full(m, self.friction_sigma_mm),
            ]
        )


def _resolve_prior(prior) -> tuple[ElastostaticPrior, bool]:
    if prior is None:
        return ElastostaticPrior(), False
    if isinstance(prior, str):
        if prior != "default":
            raise ValueError(f"prior must be 'default', None or an ElastostaticPrior, got {prior!r}")
        return ElastostaticPrior(), True
    if isinstance(prior, ElastostaticPrior):
        return prior, True
    raise ValueError(f"prior must be 'default', None or an ElastostaticPrior, got {prior!r}")


@dataclass(frozen=True)
class ParameterMap:
    """theta = base + G x: which parameters are fitted (``fit`` groups) and how."""

    fit: tuple
    G: np.ndarray  # (5m, k)
    names: tuple  # k names of x
    groups: tuple  # k group names
    S: np.ndarray | None = None  # (2m, k): x -> extras [drive scales, compliances] (None: none)

    @classmethod
    def build(cls, m: int, fit) -> ParameterMap:
        fit = tuple(fit)
        bad = [g for g in fit if g not in GROUPS]
        if bad:
            raise ValueError(f"unknown fit group(s) {bad}; known: {list(GROUPS)}")
        if "EA" in fit and "EA_common" in fit:
            raise ValueError("fit 'EA' or 'EA_common', not both")
        if "friction" in fit and "friction_common" in fit:
            raise ValueError("fit 'friction' or 'friction_common', not both")
        cols, names, groups = [], [], []

        def unit(j):
            e = np.zeros(5 * m)
            e[j] = 1.0
            return e

        if "anchors" in fit:
            for i in range(m):
                for ax, j in (("x", 0), ("y", 1)):
                    cols.append(unit(2 * i + j))
                    names.append(f"a{i + 1}{ax}")
                    groups.append("anchors")
        for grp, off, label in (("zero_length", 2, "dl"), ("EA", 3, "EA"), ("friction", 4, "b")):
            if grp in fit:
                for i in range(m):
                    cols.append(unit(off * m + i))
                    names.append(f"{label}{i + 1}")
                    groups.append(grp)
            if grp + "_common" in fit:
                e = np.zeros(5 * m)
                e[off * m : (off + 1) * m] = 1.0
                cols.append(e)
                names.append(f"{label}_common")
                groups.append(grp + "_common")
        G = np.array(cols).T if cols else np.zeros((5 * m, 0))
        S = None
        for grp, off, label in (("compliance", m, "c"), ("drive_scale", 0, "s")):
            if grp in fit:
                k0 = G.shape[1]
                G = np.hstack([G, np.zeros((5 * m, m))])
                block = np.zeros((2 * m, m))
                block[off : off + m] = np.eye(m)
                S = np.hstack([np.zeros((2 * m, k0)) if S is None else S, block])
                names += [f"{label}{i + 1}" for i in range(m)]
                groups += [grp] * m
        if S is not None and S.shape[1] < G.shape[1]:
            S = np.hstack([np.zeros((2 * m, G.shape[1] - S.shape[1])), S])
        return cls(fit, G, tuple(names), tuple(groups), S)

    def x_of_extras(self, extras) -> np.ndarray:
        """The fitted coordinates' share of an extras vector (2m,) (0 if none is fitted)."""
        if self.S is None:
            return np.zeros(self.G.shape[1])
        return self.S.T @ np.asarray(extras, dtype=np.float64)

    def extras_of(self, x, base_extras) -> np.ndarray:
        """The extras (2m,) of fitted coordinates x, the unfitted ones from ``base_extras``."""
        base = np.asarray(base_extras, dtype=np.float64)
        if self.S is None:
            return base
        fitted = np.any(self.S != 0, axis=1)
        return np.where(fitted, self.S @ x, base)

    def base(self, theta_fixed: np.ndarray) -> np.ndarray:
        """theta with the fitted entries zeroed (the fixed part)."""
        mask = np.any(self.G != 0, axis=1)
        out = np.array(theta_fixed, dtype=np.float64)
        out[mask] = 0.0
        return out

    def x_of(self, theta: np.ndarray) -> np.ndarray:
        """The fitted coordinates of theta (a common parameter: the mean over its cables)."""
        w = self.G / np.maximum(self.G.sum(axis=0), 1.0)
        return w.T @ theta


@dataclass(frozen=True, eq=False)
class ElastostaticIdentification:
    """Outcome of :func:`identify_elastostatic`.

    model : the identified :class:`ElastostaticModel`.
    names : names of the fitted coordinates x; x, x_std : their values and standard deviations.
    covariance : (k, k) covariance of x, (J^T J)^-1 of the whitened problem (data + prior rows).
    std_model : an :class:`ElastostaticModel`-shaped set of standard deviations (0 = not fitted):
        ``anchors_mm``, ``zero_length_mm``, ``EA_N``, ``friction_half_width_mm`` attributes.
    singular_values : of the whitened data Jacobian in prior-scaled coordinates (x / prior sigma),
        i.e. how many noise sigmas of position one prior sigma of each combination moves.
    condition_number : s_max / s_min of that matrix.
    weak : descriptions of the combinations with s < ``WEAK_THRESHOLD`` (data weaker than prior).
    rms_residual_mm, n_measurements, nfev, success, fit, noise_sigma_mm, start_state.
    """

    model: ElastostaticModel
    names: tuple
    x: np.ndarray
    x_std: np.ndarray
    covariance: np.ndarray
    std: dict
    singular_values: np.ndarray
    condition_number: float
    weak: tuple
    rms_residual_mm: float
    n_measurements: int
    nfev: int
    success: bool
    fit: tuple
    noise_sigma_mm: float
    parameter_map: ParameterMap = field(repr=False)
    #: whitened data chi-square sum ((measured - predicted) / sigma)^2 and the rows it is over
    chi2: float = float("nan")
    n_dropped: int = 0
    loss: str = "linear"
    #: the fit's objective: the sum of squares of the whitened data and prior rows (with a
    #: robust loss, of the least-squares rows at its solution)
    cost: float = float("nan")

    @property
    def n_parameters(self) -> int:
        return len(self.names)

    @property
    def bic(self) -> float:
        """Bayesian information criterion chi^2 + k ln(2N) of the data rows (Schwarz 1978)."""
        return float(self.chi2 + self.n_parameters * np.log(2 * self.n_measurements))

    def prediction_std(self, commands, start_state: PlayState | None = None) -> np.ndarray:
        """Radial standard deviation (n,) mm of the predicted positions of ``commands``."""
        Jx = fitted_jacobian(self.model, self.parameter_map, commands, start_state)[1]
        C = np.einsum("nik,kl,njl->nij", Jx, self.covariance, Jx)
        return np.sqrt(np.maximum(C[:, 0, 0] + C[:, 1, 1], 0.0))


def fitted_jacobian(model: ElastostaticModel, pmap: ParameterMap, commands, start_state):
    """Positions (n, 2) and dP/dx (n, 2, k) w.r.t. the fitted coordinates."""
    if pmap.S is None:
        P, J = model.sensitivity(commands, start_state)
        return P, J @ pmap.G
    P, J, Je = model.extended_sensitivity(commands, start_state)
    return P, J @ pmap.G + Je @ pmap.S


def describe_combination(v: np.ndarray, pmap: ParameterMap, mechanism: Mechanism,
                         threshold: float = 0.25, max_terms: int = 4) -> str:
    """Name a combination ``v`` (k,) of the prior-scaled fitted coordinates in terms of the
    parameters: exit points are expressed along / normal to their cable at the home pose."""
    m = mechanism.m
    # unit vectors from the home pose (0, 0) towards the exit points
    home_u = np.asarray(mechanism.anchors_mm) / np.hypot(*mechanism.anchors_mm.T)[:, None]
    terms: list[tuple[float, int | None, str]] = []
    names = pmap.names
    idx = {nm: j for j, nm in enumerate(names)}
    for i in range(m):
        jx, jy = idx.get(f"a{i + 1}x"), idx.get(f"a{i + 1}y")
        if jx is not None:
            ux, uy = home_u[i]
            along = ux * v[jx] + uy * v[jy]
            normal = -uy * v[jx] + ux * v[jy]
            terms.append((along, i, "exit point along its cable"))
            terms.append((normal, i, "exit point normal to its cable"))
    labels = {"dl": "zero length", "EA": "EA", "b": "friction", "s": "drive scale",
              "c": "series compliance"}
    for j, nm in enumerate(names):
        if nm.startswith("a"):
            continue
        label, rest = (nm.split("_")[0], "common") if nm.endswith("_common") else (
            nm.rstrip("0123456789"), nm[len(nm.rstrip("0123456789")):])
        if rest == "common":
            terms.append((v[j], None, f"common {labels[label]}"))
        else:
            terms.append((v[j], int(rest) - 1, labels[label]))
    big = [t for t in terms if abs(t[0]) >= threshold]
    big.sort(key=lambda t: -abs(t[0]))
    big = big[:max_terms]
    if not big:
        big = sorted(terms, key=lambda t: -abs(t[0]))[:2]
    cables = {t[1] for t in big}
    if len(cables) == 1 and None not in cables:
        (i,) = cables
        return f"cable {i + 1}: " + " vs ".join(f"{t[2]} ({t[0]:+.2f})" for t in big)
    return " vs ".join(
        (f"cable {t[1] + 1} " if t[1] is not None else "") + f"{t[2]} ({t[0]:+.2f})" for t in big
    )


def _validated_data(mechanism: Mechanism, commands, measured, noise_sigma_mm):
    """Commands (N, m), measured (N, 2) and the mask of usable rows (sensor dropouts: a row of
    NaN in ``measured`` is dropped from the residuals, its command still executed in order)."""
    c = np.asarray(commands, dtype=np.float64)
    y = np.asarray(measured, dtype=np.float64)
    m = mechanism.m
    if c.ndim != 2 or c.shape[1] != m:
        raise ValueError(f"commands must have shape (N, {m}), got {c.shape}")
    if y.shape != (c.shape[0], 2):
        raise ValueError(f"measured must have shape ({c.shape[0]}, 2), got {y.shape}")
    if not np.all(np.isfinite(c)):
        row = int(np.argwhere(~np.isfinite(c))[0, 0])
        raise ValueError(f"commands row {row} is not finite")
    nan_rows = np.all(np.isnan(y), axis=1)
    bad = ~nan_rows & ~np.all(np.isfinite(y), axis=1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise ValueError(f"measured row {row} is not finite (a dropout is a row of NaN)")
    if nan_rows.all():
        raise ValueError("measured has no detected row (every row is NaN)")
    if not (np.isfinite(noise_sigma_mm) and noise_sigma_mm > 0):
        raise ValueError(f"noise_sigma_mm must be finite and > 0, got {noise_sigma_mm}")
    return c, y, ~nan_rows


class _Coordinates:
    """The internal coordinates xi of the fit and the map to natural units x.

    EA as a log-compliance eta = ln(EA_nom / EA) (the stretch T l0 / EA is linear in the
    compliance and EA stays positive), the friction half width as b = |xi| (b >= 0 without
    bounds), everything else as is; unbounded Levenberg-Marquardt. (Fitted in EA itself with a
    bounded trust-region method, the problem stalled in local minima at low EA on draws with
    +-20 % EA.) Prior, covariance and report are in natural units."""

    def __init__(self, pmap: ParameterMap, ea_nom: float, x_sigma: np.ndarray):
        self.ea = np.array([grp.startswith("EA") for grp in pmap.groups], dtype=bool)
        self.fr = np.array([grp.startswith("friction") or grp == "compliance"
                            for grp in pmap.groups], dtype=bool)
        self.ea_nom = float(ea_nom)
        self.scale = np.where(self.ea, x_sigma / self.ea_nom, x_sigma)

    def nat(self, xi):
        ea, fr = self.ea, self.fr
        return np.where(ea, self.ea_nom * np.exp(-np.where(ea, xi, 0.0)),
                        np.where(fr, np.abs(xi), xi))

    def dnat(self, xi):
        ea, fr = self.ea, self.fr
        return np.where(ea, -self.ea_nom * np.exp(-np.where(ea, xi, 0.0)),
                        np.where(fr, np.where(xi < 0, -1.0, 1.0), 1.0))

    def xi_of(self, x):
        return np.where(self.ea, np.log(self.ea_nom / np.where(self.ea, np.maximum(x, 1e-9), 1.0)), x)


def _solve(resid, jac, coords: _Coordinates, xi0, shifts, loss, max_nfev, tol=1e-15):
    """Least squares from each start xi0 (+ a common log-compliance shift); the lowest cost
    wins. A robust ``loss`` (scipy's trust-region reflective, which supports it) then restarts
    from the least-squares solution."""
    sol, nfev = None, 0
    f = lambda xi: resid(coords.nat(xi))
    fj = lambda xi: jac(coords.nat(xi)) * coords.dnat(xi)[None, :]
    for shift in shifts:
        cand = least_squares(f, np.where(coords.ea, xi0 + shift, xi0), jac=fj,
                             x_scale=coords.scale, method="lm", ftol=tol, xtol=tol,
                             gtol=tol, max_nfev=max_nfev)
        nfev += int(cand.nfev)
        if sol is None or cand.cost < sol.cost - 1e-12 * max(1.0, sol.cost):
            sol = cand
    if loss != "linear":
        sol = least_squares(f, sol.x, jac=fj, x_scale=coords.scale, method="trf", loss=loss,
                            f_scale=ROBUST_F_SCALE, ftol=1e-12, xtol=1e-12, gtol=1e-12,
                            max_nfev=max_nfev)
        nfev += int(sol.nfev)
    return sol, nfev


def _identifiability(Jdata, x_sigma, pmap, mechanism, weak_threshold):
    """Singular values of the whitened data Jacobian in prior-scaled coordinates, the condition
    number and the named weak combinations."""
    k = Jdata.shape[1]
    Js = Jdata * x_sigma[None, :]
    _, sv, Vt = np.linalg.svd(Js, full_matrices=False)
    if sv.shape[0] < k:
        sv = np.concatenate([sv, np.zeros(k - sv.shape[0])])
        Vt = np.vstack([Vt, np.zeros((k - Vt.shape[0], k))])
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    weak = tuple(
        f"s = {sv[j]:.3g}: " + describe_combination(Vt[j], pmap, mechanism)
        for j in range(k) if sv[j] < weak_threshold
    )
    return sv, cond, weak


def identify_elastostatic(
    mechanism: Mechanism,
    commands,
    measured,
    *,
    prior="default",
    fit=DEFAULT_FIT,
    noise_sigma_mm: float = 0.16,
    pulley_radius_mm: float = 0.0,
    start_state: PlayState | None = None,
    initial: ElastostaticModel | None = None,
    max_nfev: int = 200,
    weak_threshold: float = WEAK_THRESHOLD,
    loss: str = "linear",
    multistart: bool = True,
    tol: float = 1e-15,
) -> ElastostaticIdentification:
    """Identify the elastostatic model from measured positions of commands executed in order.

    Parameters
    ----------
    mechanism : the nominal mechanism.
    commands : (N, m) drive lengths in execution order, from ``start_state`` (default home).
    measured : (N, 2) measured positions, mm; a row of NaN is a sensor dropout (no detection):
        left out of the fit (its command still moves the rig), counted in ``n_dropped``.
    prior : ``"default"`` (:class:`ElastostaticPrior`), an :class:`ElastostaticPrior`, or None (no
        prior rows: plain least squares, e.g. for noise-free data).
    fit : groups to fit, from ``GROUPS``; the others stay at the prior mean (or ``initial``).
    noise_sigma_mm : measurement noise per axis (whitening).
    pulley_radius_mm : fixed, known pulley radius.
    initial : start (and fixed values) of the fit; default the prior mean model.
    loss : ``"linear"`` (least squares) or a robust loss of ``scipy.optimize.least_squares``
        (``"huber"``, ``"soft_l1"``, ``"cauchy"``) against sensor outliers, on the whitened rows
        with the scale ``ROBUST_F_SCALE`` sigma.
    multistart : start from several common EA scales (``STIFFNESS_STARTS``); False: one start.
    tol : ftol = xtol = gtol of Levenberg-Marquardt (looser for the held-out folds).
    """
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    c, y, valid = _validated_data(mechanism, commands, measured, noise_sigma_mm)
    m = mechanism.m
    pri, use_prior = _resolve_prior(prior)
    pmap = ParameterMap.build(m, fit)
    k = pmap.G.shape[1]
    N = int(valid.sum())
    if not use_prior and 2 * N < k:
        raise ValueError(f"{N} measurements cannot identify {k} parameters without a prior")
    state = home_state(mechanism) if start_state is None else start_state
    mean_model = pri.mean_model(mechanism, pulley_radius_mm)
    start_model = mean_model if initial is None else initial
    x_prior = pmap.x_of(mean_model.theta)
    x_sigma = pmap.x_of(pri.sigma_theta(mechanism)) + pmap.x_of_extras(pri.sigma_extras(m))
    base = pmap.base(start_model.theta)
    x0 = pmap.x_of(start_model.theta) + pmap.x_of_extras(start_model.extras)
    G = pmap.G
    coords = _Coordinates(pmap, mechanism.cable_EA_N, x_sigma)
    yv = y[valid]

    def model_of(x):
        th = template.with_theta(base + G @ x)
        return th.with_extras(pmap.extras_of(x, start_model.extras))

    template = start_model

    def resid(x):
        P = model_of(x).predict(c, state)
        r = ((yv - P[valid]) / noise_sigma_mm).ravel()
        if use_prior:
            r = np.concatenate([r, (x - x_prior) / x_sigma])
        return r

    def jac(x):
        Jx = fitted_jacobian(model_of(x), pmap, c, state)[1][valid]
        Jd = -Jx.reshape(2 * N, k) / noise_sigma_mm
        if use_prior:
            Jd = np.vstack([Jd, np.diag(1.0 / x_sigma)])
        return Jd

    # The weakest direction is a common EA scale, along which the cost has a second basin at
    # low EA: start from several common stiffness scales and keep the lowest cost.
    shifts = STIFFNESS_STARTS if (coords.ea.any() and multistart) else (0.0,)
    sol, nfev = _solve(resid, jac, coords, coords.xi_of(x0), shifts, loss, max_nfev, tol)
    x = coords.nat(sol.x)
    model = model_of(x)
    Jw = jac(x)
    # covariance of x: (J^T J)^-1 of the whitened problem
    cov = np.linalg.pinv(Jw.T @ Jw, rcond=1e-14, hermitian=True)
    x_std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    sv, cond, weak = _identifiability(Jw[: 2 * N], x_sigma, pmap, mechanism, weak_threshold)
    theta_std = np.abs(G) @ x_std
    std = {
        "anchors_mm": theta_std[: 2 * m].reshape(m, 2),
        "zero_length_mm": theta_std[2 * m : 3 * m],
        "EA_N": theta_std[3 * m : 4 * m],
        "friction_half_width_mm": theta_std[4 * m :],
        "drive_scale": (np.abs(pmap.S) @ x_std)[:m] if pmap.S is not None else np.zeros(m),
        "series_compliance_mm_per_N": (np.abs(pmap.S) @ x_std)[m:] if pmap.S is not None
        else np.zeros(m),
    }
    r = yv - model.predict(c, state)[valid]
    rms = float(np.sqrt(np.mean(np.sum(r**2, axis=1)))) if N else float("nan")
    return ElastostaticIdentification(
        model=model, names=pmap.names, x=x, x_std=x_std, covariance=cov, std=std,
        singular_values=sv, condition_number=cond, weak=weak, rms_residual_mm=rms,
        n_measurements=N, nfev=nfev, success=bool(sol.success), fit=pmap.fit,
        noise_sigma_mm=float(noise_sigma_mm), parameter_map=pmap,
        chi2=float(np.sum(r**2) / noise_sigma_mm**2), n_dropped=int(c.shape[0] - N), loss=loss,
        cost=float(np.sum(resid(x) ** 2)),
    )


__all__ = [
    "COMPLIANT_FIT",
    "DEFAULT_FIT",
    "DEFAULT_MIN_TENSION_N",
    "GROUPS",
    "LOSSES",
    "WIDE_FIT",
    "ElastostaticIdentification",
    "ElastostaticModel",
    "ElastostaticPrior",
    "ParameterMap",
    "describe_combination",
    "fitted_jacobian",
    "home_command",
    "home_state",
    "identify_elastostatic",
    "invert_play",
]
