"""The dynamic fidelity of the rig: the same cable physics, integrated in time with pymunk 7.

One pymunk ``Body`` of the end-effector's mass hangs from m tension-only visco-elastic cables
(docs/rig_contract.md). Everything the quasi-static fidelity has is here, unchanged at rest:

- cable i: ``T_i = EA_i / l0_i * max(0, lambda_i(P) - l0_i) + c * d(lambda_i - l0_i)/dt`` while
  taut, clipped at 0 (a cable never pushes), along u_i (from G towards the exit/tangent point);
- free length ``l0_i = c_i + dl_i + delta_i`` with the pulley friction ``delta_i`` the play operator
  of the rig contract, applied to the *commanded* drive length at every 1 ms substep, so that l0
  follows a ramped command continuously;
- the pulley radius through the layout of :mod:`cdpm_env.model.cables` (``PulleyLayout``), evaluated by a
  scalar transcription of :func:`cdpm_env.model.cables.cable_geometry` (tested equal to it), for speed;
- gravity on the body.

Units at the pymunk boundary: pymunk has none. This module uses **mm, kg, s** there, so a pymunk
force is kg*mm/s^2 = 1e-3 N (cable forces in N are multiplied by :data:`N_TO_PYMUNK` = 1000),
gravity is ``(0, -9810)`` mm/s^2, positions are mm and velocities mm/s; everything that leaves the
module is mm, N, s again.

Integration: the cable forces are computed inside the body's ``velocity_func`` from the state that
pymunk passes (pymunk first advances the position with the old velocity, then calls the velocity
function: semi-implicit/symplectic Euler), then the default update
``pymunk.Body.update_velocity`` adds them together with gravity. Setting ``body.force`` before
``step()`` instead would be explicit Euler and diverges. The body's moment of inertia is infinite
(``float("inf")``): the cable model attaches every cable at the point G, so rotation carries no
physics and is kept out entirely.

Damping: the cable damping ``c = truth.damping_N_s_per_mm`` acts on the stretch rate
d(lambda - l0)/dt (a Kelvin-Voigt cable). When the command is held -- settling, every static
measurement -- dl0/dt = 0 and this is exactly the contract's ``c * d lambda/dt``; while a ramped
command moves the free length, the stretch rate is the physical one (damping the *length* rate
instead would drag a 500 mm/s circle by several newtons per cable). ``damping_rate="length"``
selects the literal d(lambda)/dt. A viscous body damping ``-c_b v`` (``body_damping_N_s_per_mm``,
default 0) is available. Both act only on velocities, so the rest positions are the quasi-static
equilibria exactly: the fixed point of the integrator with v = 0 requires the force balance.

Everything is instance state (no module-level mutable state); the simulator pickles (the velocity
function is the module-level callable :class:`CableForces`, and pymunk spaces pickle), and it is
deterministic bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pymunk

from cdpm_env import validation
from cdpm_env.model.mechanism import GRAVITY_M_S2, weight_of

#: newtons to pymunk force units (kg*mm/s^2)
N_TO_PYMUNK = 1000.0
#: gravity at the pymunk boundary, mm/s^2
GRAVITY_MM_S2 = GRAVITY_M_S2 * 1000.0
#: cable creep is advanced every this many control substeps (10 ms; creep times are minutes)
CREEP_EVERY = 10
#: default cable damping if the truth carries none, N*s/mm (zeta ~ 0.5 on the li2023 rig)
DEFAULT_DAMPING_N_S_PER_MM = 0.03


@dataclass(frozen=True)
class DynamicResult:
    """What a :meth:`DynamicSimulator.run` or :meth:`DynamicSimulator.settle` call produced, one row
    per command (n rows).

    position_mm (n, 2), velocity_mm_s (n, 2), tensions_N (n, m) (spring + damping, >= 0),
    slack (n, m) bool (lambda <= l0), free_length_mm (n, m), command_mm (n, m), time_s (n,)
    simulated time at the end of the row, settled (n,) bool (always True for ``run``),
    settle_time_s (n,) time spent on the row, rest_error_mm (n,) the estimated distance from the
    rest position when the row ended (see :meth:`DynamicSimulator.rest_error_mm`).
    """

    position_mm: np.ndarray
    velocity_mm_s: np.ndarray
    tensions_N: np.ndarray
    slack: np.ndarray
    free_length_mm: np.ndarray
    command_mm: np.ndarray
    time_s: np.ndarray
    settled: np.ndarray
    settle_time_s: np.ndarray
    rest_error_mm: np.ndarray


class CableForces:
    """The body's ``velocity_func``: cable forces from the state pymunk passes, then the default
    velocity update. A module-level callable object (picklable), holding its parameters and the
    free lengths that the simulator updates before every substep.

    Attributes set by the simulator: ``l0`` (list of m free lengths, mm), ``l0_rate`` (their rate,
    mm/s, used by the stretch-rate damping). After every call ``tensions`` and ``slack`` hold the
    cable tensions (N) and slack flags of that substep.
    """

    def __init__(
        self,
        anchors_mm: np.ndarray,
        EA_N: np.ndarray,
        damping_N_s_per_mm: float,
        body_damping_N_s_per_mm: float = 0.0,
        pulley_radius_mm: float = 0.0,
        damping_rate: str = "stretch",
        series_compliance_mm_per_N: Any = 0.0,
    ) -> None:
        a = np.asarray(anchors_mm, dtype=np.float64)
        self.m = int(a.shape[0])
        self.ax = [float(v) for v in a[:, 0]]
        self.ay = [float(v) for v in a[:, 1]]
        self.EA = [float(v) for v in np.broadcast_to(np.asarray(EA_N, dtype=np.float64), (self.m,))]
        #: compliance in series with each cable (routing, frame), mm/N: k = 1 / (l0 / EA + c)
        self.compliance = [float(v) for v in np.broadcast_to(
            np.asarray(series_compliance_mm_per_N, dtype=np.float64), (self.m,))]
        self.plain = not any(self.compliance)
        self.c = float(damping_N_s_per_mm)
        self.cb = float(body_damping_N_s_per_mm)
        self.radius = float(pulley_radius_mm)
        if self.radius != 0.0:
            from cdpm_env.model.cables import PulleyLayout

            lay = PulleyLayout.build(a, self.radius)
            self.cx = [float(v) for v in lay.centres_mm[:, 0]]
            self.cy = [float(v) for v in lay.centres_mm[:, 1]]
            self.side = [float(v) for v in lay.side]
            self.beta_home = [float(v) for v in lay.beta_home]
        if damping_rate not in ("stretch", "length"):
            raise ValueError(f"damping_rate must be 'stretch' or 'length', got {damping_rate!r}")
        self.stretch_rate = damping_rate == "stretch"
        self.l0 = [0.0] * self.m
        self.l0_rate = [0.0] * self.m
        self.tensions = [0.0] * self.m
        self.spring = [0.0] * self.m
        self.slack = [True] * self.m

    # -- geometry --------------------------------------------------------------------------
    def geometry(self, px: float, py: float) -> tuple[list, list, list, list]:
        """lambda_i, u_i (x and y components) and tangent length t_i at P, as Python lists.

        The scalar form of :func:`cdpm_env.model.cables.cable_geometry` (same formulas, same pulley
        layout; tests check the agreement), written out per cable because a numpy call per 1 ms
        substep would cost more than the whole pymunk step."""
        lam, ux, uy = [], [], []
        if self.radius == 0.0:
            for ax, ay in zip(self.ax, self.ay):
                dx = ax - px
                dy = ay - py
                d = math.hypot(dx, dy)
                lam.append(d)
                ux.append(dx / d)
                uy.append(dy / d)
            return lam, ux, uy, lam
        r = self.radius
        tl = []
        for i in range(self.m):
            ex = px - self.cx[i]
            ey = py - self.cy[i]
            d = math.hypot(ex, ey)
            if d <= r:
                raise ValueError("the end-effector is inside a pulley (distance to centre <= r)")
            ex /= d
            ey /= d
            t = math.sqrt((d - r) * (d + r))
            s = self.side[i]
            cos_a = r / d
            sin_a = s * t / d
            cx = cos_a * ex - sin_a * ey
            cy = cos_a * ey + sin_a * ex
            dbeta = (math.atan2(cy, cx) - self.beta_home[i] + math.pi) % (2.0 * math.pi) - math.pi
            lam.append(t - s * r * dbeta)
            ux.append((r * cx - d * ex) / t)
            uy.append((r * cy - d * ey) / t)
            tl.append(t)
        return lam, ux, uy, tl

    def spring_tension(self, i: int) -> float:
        """The spring part of cable i's tension at the last evaluated state (no damping), N."""
        return self.spring[i]

    # -- the forces ------------------------------------------------------------------------
    def force_N(self, px: float, py: float, vx: float, vy: float) -> tuple[float, float]:
        """Net cable force (N, x and y) on the body at position P and velocity v; sets
        ``tensions``, ``spring`` and ``slack`` of this evaluation."""
        lam, ux, uy, _ = self.geometry(px, py)
        fx = -self.cb * vx
        fy = -self.cb * vy
        c = self.c
        tens = self.tensions
        spring = self.spring
        slack = self.slack
        l0s = self.l0
        for i in range(self.m):
            l0 = l0s[i]
            stretch = lam[i] - l0
            if stretch > 0.0:
                rate = -(ux[i] * vx + uy[i] * vy)  # d lambda / dt = -u . v
                if self.stretch_rate:
                    rate -= self.l0_rate[i]
                k = self.EA[i] / l0 if self.plain else 1.0 / (l0 / self.EA[i] + self.compliance[i])
                Ts = k * stretch
                T = Ts + c * rate
                T = max(T, 0.0)
                fx += T * ux[i]
                fy += T * uy[i]
                tens[i] = T
                spring[i] = Ts
                slack[i] = False
            else:
                tens[i] = 0.0
                spring[i] = 0.0
                slack[i] = True
        return fx, fy

    # -- the velocity function ---------------------------------------------------------------
    def __call__(self, body: pymunk.Body, gravity, damping: float, dt: float) -> None:
        p = body.position
        v = body.velocity
        fx, fy = self.force_N(p.x, p.y, v.x, v.y)
        body.force = (fx * N_TO_PYMUNK, fy * N_TO_PYMUNK)
        pymunk.Body.update_velocity(body, gravity, damping, dt)

    # -- statics at a point (numpy, for rest checks and reports) -----------------------------
    def static_state(self, px: float, py: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Spring-only tensions (m,) N, net cable force (2,) N and stiffness -dF/dP (2, 2) N/mm
        at P with the current free lengths (gravity not included)."""
        lam, ux, uy, t = (np.asarray(x) for x in self.geometry(px, py))
        l0 = np.asarray(self.l0)
        EA = np.asarray(self.EA)
        stretch = lam - l0
        taut = stretch > 0.0
        kc = EA / l0 if self.plain else 1.0 / (l0 / EA + np.asarray(self.compliance))
        k = np.where(taut, kc, 0.0)
        T = k * np.maximum(stretch, 0.0)
        u = np.stack([ux, uy], axis=1)
        F = T @ u
        uu = u[:, :, None] * u[:, None, :]
        K = np.einsum("i,ijk->jk", k, uu) + np.einsum("i,ijk->jk", T / t, np.eye(2)[None] - uu)
        return T, F, K


    def static_scalar(self, px: float, py: float) -> tuple:
        """:meth:`static_state` in scalars (the 2 x 2 case written out, ~10x faster than the
        numpy form at this size): ``(Fx, Fy, Kxx, Kxy, Kyy, T, k, ux, uy, stretch)`` with the
        net spring force (N), the stiffness -dF/dP (N/mm), and per cable (lists) the spring
        tension T, the axial stiffness k (0 when slack), u and the stretch lambda - l0 (mm)."""
        lam, ux, uy, tl = self.geometry(px, py)
        Fx = Fy = Kxx = Kxy = Kyy = 0.0
        T = [0.0] * self.m
        k = [0.0] * self.m
        stretch = [0.0] * self.m
        for i in range(self.m):
            l0 = self.l0[i]
            s = lam[i] - l0
            stretch[i] = s
            if s > 0.0:
                ki = self.EA[i] / l0 if self.plain else 1.0 / (l0 / self.EA[i] + self.compliance[i])
                Ti = ki * s
                k[i] = ki
                T[i] = Ti
                x, y = ux[i], uy[i]
                Fx += Ti * x
                Fy += Ti * y
                g = Ti / tl[i]
                Kxx += ki * x * x + g * (1.0 - x * x)
                Kxy += (ki - g) * x * y
                Kyy += ki * y * y + g * (1.0 - y * y)
        return Fx, Fy, Kxx, Kxy, Kyy, T, k, ux, uy, stretch


def _play_step(delta: list, last: list, command: list, half_width: list) -> None:
    """In place: delta_i = clip(delta_i - (c_i - last_i), -b_i, b_i); last = c (rig contract)."""
    for i in range(len(delta)):
        d = delta[i] - (command[i] - last[i])
        b = half_width[i]
        if d > b:
            d = b
        elif d < -b:
            d = -b
        delta[i] = d
        last[i] = command[i]


class DynamicSimulator:
    """pymunk rig: one body of ``mass_kg`` on the cables of ``truth``, substeps of ``dt_s``.

    ``truth`` is a :class:`cdpm_env.sim.scenario.RigTruth` or any object with ``anchors_mm (m, 2)``,
    ``zero_length_mm (m,)``, ``EA_N (m,)``, ``friction_N (m,)``, ``drive_segment_mm``,
    ``pulley_radius_mm`` and ``damping_N_s_per_mm`` (the last three optional: 0, 0 and
    :data:`DEFAULT_DAMPING_N_S_PER_MM`). ``damping_N_s_per_mm`` overrides the truth's cable
    damping, ``gravity=False`` switches gravity off (tests), ``body_damping_N_s_per_mm`` adds a
    viscous damping of the body, ``damping_rate`` is ``"stretch"`` (default) or ``"length"``.

    Commands and the friction operator advance every ``dt_s`` (a control substep). Very stiff
    cables (e.g. EA = 1e9 N in the ``ideal`` scenario) would make the explicit integrator
    unstable at 1 ms, so each control substep is split into ``n_inner`` pymunk steps such that
    omega_max * dt_s / n_inner <= ``omega_dt_max`` (omega_max the highest natural frequency at the
    home pose); for the li2023 rig (omega_max ~ 185 rad/s) ``n_inner`` = 1.
    """

    def __init__(
        self,
        truth: Any,
        mass_kg: float,
        dt_s: float = 1e-3,
        *,
        damping_N_s_per_mm: float | None = None,
        body_damping_N_s_per_mm: float = 0.0,
        gravity: bool = True,
        damping_rate: str = "stretch",
        omega_dt_max: float = 0.25,
        chain_segments: int = 8,
        chain_damping_per_s: float = 20.0,
        chain_omega_dt_max: float = 1.5,
    ) -> None:
        self.truth = truth
        anchors = np.asarray(truth.anchors_mm, dtype=np.float64)
        if anchors.ndim != 2 or anchors.shape[1] != 2:
            raise ValueError(f"truth.anchors_mm must be (m, 2), got {anchors.shape}")
        self.m = m = int(anchors.shape[0])
        self.anchors_mm = anchors
        self.mass_kg = float(mass_kg)
        if not (self.mass_kg > 0 and math.isfinite(self.mass_kg)):
            raise ValueError(f"mass_kg must be > 0, got {mass_kg}")
        self.dt_s = float(dt_s)
        if not (self.dt_s > 0):
            raise ValueError(f"dt_s must be > 0, got {dt_s}")

        def vec(name: str, default: float | None = None) -> np.ndarray:
            val = getattr(truth, name, default)
            if val is None:
                raise ValueError(f"truth has no {name}")
            return np.broadcast_to(np.asarray(val, dtype=np.float64), (m,)).copy()

        self.zero_length_mm = vec("zero_length_mm", 0.0)
        self.EA_N = vec("EA_N")
        friction = vec("friction_N", 0.0)
        drive = vec("drive_segment_mm", 0.0)
        #: half width of the play operator, b_i = F_i * L_d / EA_i (mm)
        self.half_width_mm = friction * drive / self.EA_N
        radius = float(getattr(truth, "pulley_radius_mm", 0.0) or 0.0)
        if damping_N_s_per_mm is None:
            damping_N_s_per_mm = getattr(truth, "damping_N_s_per_mm", None)
            if damping_N_s_per_mm is None:
                damping_N_s_per_mm = DEFAULT_DAMPING_N_S_PER_MM
        self.damping_N_s_per_mm = float(damping_N_s_per_mm)
        self.gravity = bool(gravity)
        self.weight_N = weight_of(self.mass_kg) if gravity else np.zeros(2)
        self._weight = [float(w) for w in self.weight_N]

        self.space = pymunk.Space()
        self.space.gravity = (0.0, -GRAVITY_MM_S2 if gravity else 0.0)
        self.space.damping = 1.0
        self.body = pymunk.Body(self.mass_kg, float("inf"))
        compliance = getattr(truth, "series_compliance_mm_per_N", 0.0)
        self.forces = CableForces(
            anchors,
            self.EA_N,
            self.damping_N_s_per_mm,
            body_damping_N_s_per_mm,
            radius,
            damping_rate,
            compliance,
        )
        tr = getattr(truth, "transmission", None)
        #: the drive transmission (scalar lists), None when ideal (l0 = c + dl + delta exactly)
        self._tr = None if tr is None or tr.ideal else tr.as_lists(m)
        creep = getattr(truth, "creep", None)
        #: creep (Kelvin-Voigt unit of the standard linear solid), None when off
        self._creep_law = creep
        #: the creep advances every CREEP_EVERY control substeps, exactly over that interval
        self._creep_decay = (1.0 if creep is None
                             else math.exp(-CREEP_EVERY * self.dt_s / creep.time_s))
        self._creep_ratio = 0.0 if creep is None else float(creep.ratio)
        self._creep = [0.0] * m
        self.body.velocity_func = self.forces
        self.space.add(self.body)
        #: the integrator's constants: pymunk's symplectic Euler with these exact operations
        self._m_inv = 1.0 / self.mass_kg
        self._gravity_mm_s2 = (0.0, -GRAVITY_MM_S2 if gravity else 0.0)
        #: the body's state (px, py, vx, vy) in mm, mm/s while the cables are straight (the
        #: integrator of :meth:`_integrate` holds it; the pymunk body is synchronised at the
        #: end of every call); with chains the pymunk body holds it
        self._pv = [0.0, 0.0, 0.0, 0.0]
        self._b = self.half_width_mm.tolist()
        # stability of the (symplectic Euler) integrator needs omega * h < 2; keep omega * h
        # <= omega_dt_max with omega the highest natural frequency at the home pose
        lam, ux, uy, _ = self.forces.geometry(0.0, 0.0)
        u = np.stack([ux, uy], axis=1)
        K = np.einsum("i,ij,ik->jk", self.EA_N / np.asarray(lam), u, u)  # N/mm
        omega2 = np.linalg.eigvalsh(K)[-1] * N_TO_PYMUNK / self.mass_kg
        self.omega_max_rad_s = float(math.sqrt(omega2))
        self.n_inner = max(1, math.ceil(self.omega_max_rad_s * self.dt_s / float(omega_dt_max)))
        self._dt_inner = self.dt_s / self.n_inner
        #: heavy cables (``truth.cable_mass_kg_per_m`` > 0): chains of point masses
        #: (:mod:`cdpm_env.sim.cable_chain`), else None (straight massless cables, unchanged)
        self.chains = None
        mu = float(getattr(truth, "cable_mass_kg_per_m", 0.0) or 0.0)
        if mu > 0.0:
            self._build_chains(mu, chain_segments, chain_damping_per_s, chain_omega_dt_max,
                               body_damping_N_s_per_mm, omega_dt_max)
        self._dl = self.zero_length_mm.tolist()
        self.reset()

    def _build_chains(self, mu, n_segments, node_damping, chain_omega_dt_max, body_damping,
                      omega_dt_max) -> None:
        from cdpm_env.sim.cable_chain import CableChains

        if self.forces.radius != 0.0 or not self.forces.plain or self._creep_law is not None:
            raise ValueError("cable_mass_kg_per_m > 0 needs pulley radius 0, no series "
                             "compliance and no creep in the dynamic fidelity")
        self.chains = CableChains(
            self.space, self.body, self.anchors_mm, self.EA_N, mu, n_segments=n_segments,
            node_damping_per_s=node_damping, damping_N_s_per_mm=self.damping_N_s_per_mm,
            body_damping_N_s_per_mm=body_damping, platform_mass_kg=self.mass_kg,
        )
        # the cable forces reach the end-effector through the chains: default velocity update
        self.body.velocity_func = pymunk.Body.update_velocity
        self._chain_omega_dt_max = float(chain_omega_dt_max)
        self._platform_inner = self.n_inner
        self._chain_ref = None

    def _chain_lengths(self, l0: list, exact: bool) -> None:
        """Free lengths into the chains: re-discretised (equal segments, stiffness, masses, and
        the number of pymunk steps per substep from the chains' axial frequency) when ``exact``
        or when a length moved by more than 0.5 % since; otherwise (ramps) the drive pays the
        change out into the segment at the exit point (:meth:`CableChains.pay_out`)."""
        ch = self.chains
        ref = self._chain_ref
        if exact or ref is None or any(abs(l0[i] - ref[i]) > 5e-3 * ref[i] for i in range(self.m)):
            ch.set_free_lengths(l0)
            self._chain_ref = list(l0)
            om = ch.omega_max_rad_s(l0)
            self.n_inner = max(self._platform_inner,
                               math.ceil(om * self.dt_s / self._chain_omega_dt_max))
            self._dt_inner = self.dt_s / self.n_inner
        else:
            ch.pay_out(l0)

    # -- state ---------------------------------------------------------------------------------
    def reset(
        self,
        position_mm: Any = (0.0, 0.0),
        velocity_mm_s: Any = (0.0, 0.0),
        friction_state: Any = None,
        command_mm: Any = None,
        creep_mm: Any = None,
    ) -> None:
        """Place the body at ``position_mm`` with ``velocity_mm_s``; set the pulley friction
        and (with creep) the cables' creep extensions ``creep_mm`` (m,) (default: unchanged).

        ``friction_state``: None (delta = 0), a :class:`cdpm_env.model.friction.PlayState`, a mapping
        with ``delta_mm`` and ``last_command_mm``, a ``(delta, last_command)`` pair, or a bare
        delta (m,).
        ``command_mm`` (m,): the drive lengths held now (their free lengths act at once). Without
        any last command the first command the simulator receives sets it without moving delta.
        """
        p = np.asarray(position_mm, dtype=np.float64).reshape(2)
        v = np.asarray(velocity_mm_s, dtype=np.float64).reshape(2)
        self.body.position = (float(p[0]), float(p[1]))
        self.body.velocity = (float(v[0]), float(v[1]))
        self.body.force = (0.0, 0.0)
        self._pv = [float(p[0]), float(p[1]), float(v[0]), float(v[1])]
        if creep_mm is not None:
            self._creep = np.broadcast_to(np.asarray(creep_mm, dtype=np.float64), (self.m,)).tolist()
        delta, last = _parse_friction_state(friction_state, self.m)
        self._delta = delta
        self._last = last  # last command seen by the play operator (None: none yet)
        self._command: list | None = None
        self.substeps = 0  # control substeps since reset; time_s = substeps * dt_s
        if command_mm is not None:
            c = np.asarray(command_mm, dtype=np.float64).reshape(self.m).tolist()
            self._apply_command(c, continuous=False)
            if self.chains is not None:
                self.chains.place(p)  # the nodes on the catenary, at rest
        else:
            self.forces.l0 = [float("inf")] * self.m  # no command yet: cables slack
            self.forces.l0_rate = [0.0] * self.m

    @property
    def time_s(self) -> float:
        """Simulated time since :meth:`reset`, s."""
        return self.substeps * self.dt_s

    def _state(self) -> tuple[float, float, float, float]:
        """(px, py, vx, vy) of the end-effector now, mm and mm/s."""
        if self.chains is None:
            return tuple(self._pv)
        p = self.body.position
        v = self.body.velocity
        return p.x, p.y, v.x, v.y

    def _sync_body(self) -> None:
        """Straight cables: the integrator's state into the pymunk body (which then holds the
        same numbers as if pymunk had stepped it)."""
        if self.chains is None:
            px, py, vx, vy = self._pv
            self.body.position = (px, py)
            self.body.velocity = (vx, vy)

    @property
    def position_mm(self) -> np.ndarray:
        return np.array(self._state()[:2])

    @property
    def velocity_mm_s(self) -> np.ndarray:
        return np.array(self._state()[2:])

    @property
    def command_mm(self) -> np.ndarray | None:
        return None if self._command is None else np.array(self._command)

    @property
    def free_length_mm(self) -> np.ndarray:
        return np.array(self.forces.l0)

    @property
    def creep_mm(self) -> np.ndarray:
        """The cables' creep extensions (m,), mm."""
        return np.array(self._creep)

    @property
    def friction_state(self):
        """The pulley state as a :class:`cdpm_env.model.friction.PlayState` (delta_mm, last_command_mm;
        the last command is NaN before the first command), accepted back by :meth:`reset`."""
        from cdpm_env.model.friction import PlayState

        last = [math.nan] * self.m if self._last is None else self._last
        return PlayState(np.array(self._delta), np.array(last))

    def _apply_command(self, c: list, continuous: bool) -> None:
        """Hold drive lengths ``c`` from now on: play operator, then the free lengths.

        ``continuous``: the command moved by a ramp substep, so l0_rate = dl0 / dt feeds the
        stretch-rate damping; a jump (step command) contributes no rate."""
        if self._last is None:
            self._last = list(c)
        _play_step(self._delta, self._last, c, self._b)
        f = self.forces
        old = f.l0
        g = c if self._tr is None else self._paid_out(c)
        if self._creep_law is None:
            new = [g[i] + self._dl[i] + self._delta[i] for i in range(self.m)]
        else:
            new = [g[i] + self._dl[i] + self._delta[i] + self._creep[i] for i in range(self.m)]
        if continuous:
            inv = 1.0 / self.dt_s
            f.l0_rate = [(new[i] - old[i]) * inv for i in range(self.m)]
        else:
            f.l0_rate = [0.0] * self.m
        f.l0 = new
        if self.chains is not None:
            self._chain_lengths(new, exact=not continuous)
        self._command = list(c)

    def _paid_out(self, c: list) -> list:
        """The transmission g(c) of :mod:`cdpm_env.model.transmission`, per cable (scalars)."""
        scale, ref, ecc, phase, circ = self._tr
        out = []
        for i in range(self.m):
            s = c[i] - ref[i]
            v = c[i] + scale[i] * s
            if ecc[i] != 0.0:
                v += ecc[i] * (math.sin(2.0 * math.pi * s / circ + phase[i]) - math.sin(phase[i]))
            out.append(v)
        return out

    def _creep_step(self) -> None:
        """Advance the creep extensions over CREEP_EVERY substeps with the spring tensions of the
        last one (exact exponential update of :class:`cdpm_env.model.creep.CreepLaw` with the
        tension held), and move the free lengths with them."""
        f = self.forces
        a = self._creep_decay
        phi = self._creep_ratio
        for i in range(self.m):
            base = f.l0[i] - self._creep[i]
            if base == math.inf:  # no command yet
                continue
            T = f.spring_tension(i)
            xs = phi * T * base / self.EA_N[i]
            x = xs + (self._creep[i] - xs) * a
            f.l0[i] = base + x
            self._creep[i] = x

    def _integrate(self, n_steps: int, h: float) -> None:
        """``n_steps`` steps of ``h`` seconds of the straight-cable body with the free lengths
        held: exactly the arithmetic of a pymunk step with :class:`CableForces` as the body's
        velocity function (Chipmunk's ``cpBodyUpdatePosition`` then ``cpBodyUpdateVelocity``:
        p += v h; v = v + (g + f / m) h with f the force at the new position and the old
        velocity; tested bit for bit), without the Python callback and the wrapper calls that
        cost ~4x the arithmetic."""
        force = self.forces.force_N
        px, py, vx, vy = self._pv
        gx, gy = self._gravity_mm_s2
        minv = self._m_inv
        for _ in range(n_steps):
            px = px + vx * h
            py = py + vy * h
            fx, fy = force(px, py, vx, vy)
            vx = vx + (gx + fx * N_TO_PYMUNK * minv) * h
            vy = vy + (gy + fy * N_TO_PYMUNK * minv) * h
        self._pv = [px, py, vx, vy]

    def _step(self) -> None:
        """One control substep of ``dt_s``: ``n_inner`` integrator (or, with chains, pymunk)
        steps with the command held."""
        if self.chains is not None:
            self.chains.hold(self.forces.l0_rate, self.forces.stretch_rate)
            if self.n_inner == 1:
                self.space.step(self.dt_s)
            else:
                for _ in range(self.n_inner):
                    self.space.step(self._dt_inner)
        elif self.n_inner == 1:
            self._integrate(1, self.dt_s)
        else:
            self._integrate(self.n_inner, self._dt_inner)
        self.substeps += 1
        if self._creep_law is not None and self.substeps % CREEP_EVERY == 0:
            self._creep_step()

    def rest_error_mm(self) -> float:
        """Estimated distance (mm) of the body from its rest position with the current free
        lengths: the Newton step |K^-1 F| of the static force balance plus the amplitude
        |v| / omega_min that the kinetic energy can still carry. inf if the stiffness is singular
        (slack cables). With heavy cables: :meth:`cdpm_env.sim.cable_chain.CableChains.rest_error_mm`."""
        if self.chains is not None:
            return self.chains.rest_error_mm(self.weight_N)
        px, py, vx, vy = self._pv
        Fx, Fy, a, b, d = self.forces.static_scalar(px, py)[:5]
        Fx += self._weight[0]
        Fy += self._weight[1]
        det = a * d - b * b
        ev_min = 0.5 * (a + d) - math.hypot(0.5 * (a - d), b)  # of the symmetric K
        if not (ev_min > 0.0 and det > 0.0):
            return float("inf")
        sx = (d * Fx - b * Fy) / det  # K^-1 F
        sy = (a * Fy - b * Fx) / det
        omega = math.sqrt(ev_min * N_TO_PYMUNK / self.mass_kg)  # K in N/mm = 1e3 kg/s^2
        return math.hypot(sx, sy) + math.hypot(vx, vy) / omega

    # -- running -------------------------------------------------------------------------------
    def _commands(self, commands_mm: Any) -> np.ndarray:
        return validation.as_commands(commands_mm, self.m, "commands_mm")

    def _substeps(self, seconds: float, name: str) -> int:
        k = round(seconds / self.dt_s)
        if k < 1 or abs(k * self.dt_s - seconds) > 1e-9 * max(1.0, seconds):
            raise ValueError(
                f"{name} = {seconds} s must be a positive multiple of dt = {self.dt_s} s"
            )
        return k

    def _ramp_to(self, target: list, nsub: int, ramp: bool) -> None:
        start = self._command if self._command is not None else target
        if not ramp or start == target:
            self._apply_command(list(target), continuous=False)
            for _ in range(nsub):
                self._step()
            return
        m = self.m
        dc = [target[i] - start[i] for i in range(m)]
        for j in range(1, nsub + 1):
            if j == nsub:
                c = list(target)
            else:
                s = j / nsub
                c = [start[i] + dc[i] * s for i in range(m)]
            self._apply_command(c, continuous=True)
            self._step()

    def _record(self, rows: dict, settled: bool, t_row: float, rest: float) -> None:
        px, py, vx, vy = self._state()
        rows["position_mm"].append((px, py))
        rows["velocity_mm_s"].append((vx, vy))
        if self.chains is None:
            rows["tensions_N"].append(list(self.forces.tensions))
            rows["slack"].append(list(self.forces.slack))
        else:
            rows["tensions_N"].append(self.chains.tensions_N())
            rows["slack"].append(self.chains.slack())
        rows["free_length_mm"].append(list(self.forces.l0))
        rows["command_mm"].append(list(self._command))
        rows["time_s"].append(self.time_s)
        rows["settled"].append(settled)
        rows["settle_time_s"].append(t_row)
        rows["rest_error_mm"].append(rest)

    @staticmethod
    def _result(rows: dict, m: int) -> DynamicResult:
        n = len(rows["time_s"])
        out = {}
        for k, v in rows.items():
            dtype = bool if k in ("slack", "settled") else np.float64
            a = np.array(v, dtype=dtype)
            if k in ("position_mm", "velocity_mm_s"):
                a = a.reshape(n, 2)
            elif k in ("tensions_N", "slack", "free_length_mm", "command_mm"):
                a = a.reshape(n, m)
            out[k] = a
        return DynamicResult(**out)

    @staticmethod
    def _rows() -> dict:
        keys = DynamicResult.__dataclass_fields__.keys()
        return {k: [] for k in keys}

    def run(self, commands_mm: Any, period_s: float, ramp: bool = True) -> DynamicResult:
        """Execute a command sequence sampled every ``period_s``.

        Row k: during period k the command moves from the previous one (the held command, for
        k = 0) to ``commands_mm[k]`` -- linearly over the period if ``ramp``, else in one step at
        its start -- and the row records the state at the end of the period. The friction
        operator sees every 1 ms substep of the ramp. Positions (n, 2) are those at the ends of
        the periods; ``settled`` is True and ``rest_error_mm`` NaN (not evaluated) in every row.
        """
        c = self._commands(commands_mm)
        nsub = self._substeps(float(period_s), "period_s")
        rows = self._rows()
        for k in range(c.shape[0]):
            k0 = self.substeps
            self._ramp_to(c[k].tolist(), nsub, ramp)
            self._record(rows, True, (self.substeps - k0) * self.dt_s, float("nan"))
        self._sync_body()
        return self._result(rows, self.m)

    def settle(
        self,
        commands_mm: Any,
        max_s: float = 2.0,
        tol_mm: float = 1e-4,
        *,
        ramp_s: float = 0.0,
        check_every: int = 10,
    ) -> DynamicResult:
        """Hold each command until the body is at rest (static measurements).

        For each row the command is ramped over ``ramp_s`` (0: a step), then held until
        :meth:`rest_error_mm` <= ``tol_mm`` (checked every ``check_every`` substeps) or ``max_s``
        has passed since the row began; ``settled`` says which. At rest the position is the
        quasi-static equilibrium of the free lengths ``free_length_mm``.
        """
        c = self._commands(commands_mm)
        max_steps = self._substeps(float(max_s), "max_s")
        nramp = 0 if ramp_s == 0 else self._substeps(float(ramp_s), "ramp_s")
        check_every = max(1, int(check_every))
        rows = self._rows()
        for k in range(c.shape[0]):
            k0 = self.substeps
            target = c[k].tolist()
            if nramp:
                self._ramp_to(target, nramp, True)
            # hold: the command no longer moves (l0_rate = 0 from here on)
            self._apply_command(target, continuous=False)
            steps = nramp
            rest = self.rest_error_mm()
            while rest > tol_mm and steps < max_steps:
                n_sub = min(check_every, max_steps - steps)
                for _ in range(n_sub):
                    self._step()
                steps += n_sub
                rest = self.rest_error_mm()
            self._record(rows, bool(rest <= tol_mm), (self.substeps - k0) * self.dt_s, rest)
        self._sync_body()
        return self._result(rows, self.m)


def _parse_friction_state(state: Any, m: int) -> tuple[list, list | None]:
    """(delta, last command or None) from None, a :class:`cdpm_env.model.friction.PlayState`, a mapping,
    a ``(delta, last_command)`` pair or a bare delta array. A NaN last command means none yet."""
    if state is None:
        return [0.0] * m, None
    if hasattr(state, "delta_mm"):
        delta, last = state.delta_mm, getattr(state, "last_command_mm", None)
    elif isinstance(state, dict):
        delta = state.get("delta_mm", state.get("delta", 0.0))
        last = state.get("last_command_mm", state.get("last_command"))
    elif isinstance(state, tuple) and len(state) == 2:
        delta, last = state
    else:
        delta, last = state, None
    d = np.broadcast_to(np.asarray(delta, dtype=np.float64).reshape(-1), (m,)).tolist()
    if last is not None:
        last_a = np.asarray(last, dtype=np.float64).reshape(-1)
        if last_a.shape != (m,):
            raise ValueError(f"friction state last command must have {m} entries")
        last = None if np.any(np.isnan(last_a)) else last_a.tolist()
    return d, last
