"""pymunk dynamics of a 3-DOF platform on visco-elastic, tension-only cables.

The rotating counterpart of :mod:`cdpm_env.sim.dynamics`: one pymunk ``Body`` of the platform's
mass and moment of inertia; cable i pulls the attachment point p + R(phi) b_i towards the exit
point a_i with T_i = EA_i / l0_i max(0, lambda_i - l0_i) + c d(lambda_i)/dt while taut (clipped
at 0), giving the force T_i u_i and the moment T_i (r_i x u_i)_z about the body's origin, which is
the platform origin and its centre of mass. Units at the pymunk boundary are mm, kg, s, as in
:mod:`cdpm_env.sim.dynamics` (a force of 1 N is 1000 kg mm/s^2, a moment of 1 N mm is
1000 kg mm^2/s^2).

The forces are computed in the body's ``velocity_func`` from the state pymunk passes (symplectic
Euler, as for the point mass; setting ``body.force`` before ``step()`` would be explicit Euler).
At rest (v = 0, omega = 0) the damping vanishes, so the rest pose is the quasi-static equilibrium
of :mod:`cdpm_env.model.platform_statics` exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymunk

from cdpm_env.model import platform
from cdpm_env.sim.dynamics import GRAVITY_MM_S2, N_TO_PYMUNK


class PlatformCableForces:
    """The body's ``velocity_func`` (a picklable callable): cable wrench, then the default update."""

    def __init__(self, anchors_mm, attachments_mm, EA_N, damping_N_s_per_mm: float) -> None:
        a = np.asarray(anchors_mm, dtype=np.float64)
        self.m = int(a.shape[0])
        b = platform.validate_attachments(attachments_mm, self.m)
        self.a = a.tolist()
        self.b = b.tolist()
        self.EA = np.broadcast_to(np.asarray(EA_N, dtype=np.float64), (self.m,)).tolist()
        self.c = float(damping_N_s_per_mm)
        self.l0 = [1.0] * self.m
        self.tensions = [0.0] * self.m

    def __call__(self, body: pymunk.Body, gravity, damping: float, dt: float) -> None:
        p, v, w = body.position, body.velocity, body.angular_velocity
        cos_p, sin_p = math.cos(body.angle), math.sin(body.angle)
        fx = fy = tz = 0.0
        for i in range(self.m):
            bx, by = self.b[i]
            rx, ry = cos_p * bx - sin_p * by, sin_p * bx + cos_p * by
            ex, ey = self.a[i][0] - p.x - rx, self.a[i][1] - p.y - ry
            lam = math.hypot(ex, ey)
            ux, uy = ex / lam, ey / lam
            stretch = lam - self.l0[i]
            T = 0.0
            if stretch > 0.0:
                # d lambda / dt = -u . (v + omega x r)
                rate = -(ux * (v.x - w * ry) + uy * (v.y + w * rx))
                T = max(self.EA[i] / self.l0[i] * stretch + self.c * rate, 0.0)
            fx += T * ux
            fy += T * uy
            tz += T * (rx * uy - ry * ux)
            self.tensions[i] = T
        body.force = (fx * N_TO_PYMUNK, fy * N_TO_PYMUNK)
        body.torque = tz * N_TO_PYMUNK
        pymunk.Body.update_velocity(body, gravity, damping, dt)


@dataclass(frozen=True)
class PlatformSettleResult:
    """Per row: ``pose`` (n, 3), ``tensions_N`` (n, m), ``settled`` (n,), ``time_s`` (n,)."""

    pose: np.ndarray
    tensions_N: np.ndarray
    settled: np.ndarray
    time_s: np.ndarray


class PlatformSimulator:
    """A platform of ``mass_kg`` and ``inertia_kg_mm2`` on the cables; substeps of ``dt_s``."""

    def __init__(self, anchors_mm, attachments_mm, EA_N, mass_kg: float, inertia_kg_mm2: float,
                 *, damping_N_s_per_mm: float = 0.03, dt_s: float = 1e-3,
                 gravity: bool = True) -> None:
        for name, value in (("mass_kg", mass_kg), ("inertia_kg_mm2", inertia_kg_mm2),
                            ("dt_s", dt_s)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        self.dt_s = float(dt_s)
        self.forces = PlatformCableForces(anchors_mm, attachments_mm, EA_N, damping_N_s_per_mm)
        self.space = pymunk.Space()
        self.space.gravity = (0.0, -GRAVITY_MM_S2 if gravity else 0.0)
        self.body = pymunk.Body(float(mass_kg), float(inertia_kg_mm2))
        self.body.velocity_func = self.forces
        self.space.add(self.body)

    def reset(self, pose) -> None:
        x, y, phi = (float(v) for v in pose)
        self.body.position = (x, y)
        self.body.angle = phi
        self.body.velocity = (0.0, 0.0)
        self.body.angular_velocity = 0.0

    @property
    def pose(self) -> np.ndarray:
        return np.array([self.body.position.x, self.body.position.y, self.body.angle])

    def settle(self, free_lengths_mm, max_s: float = 5.0, *, tol_mm_s: float = 1e-6,
               tol_rad_s: float = 1e-8, check_every: int = 50) -> PlatformSettleResult:
        """Hold each row of free lengths ``(n, m)`` until the platform is at rest (|v| <= tol_mm_s
        and |omega| <= tol_rad_s, checked every ``check_every`` substeps) or ``max_s`` passed."""
        l0 = np.atleast_2d(np.asarray(free_lengths_mm, dtype=np.float64))
        if l0.shape[1] != self.forces.m or not np.all(np.isfinite(l0) & (l0 > 0)):
            raise ValueError(f"free_lengths_mm must be finite positive lengths of shape "
                             f"(n, {self.forces.m}), got {l0.shape}")
        max_steps = max(1, round(max_s / self.dt_s))
        poses, tensions, settled, times = [], [], [], []
        for row in l0:
            self.forces.l0 = row.tolist()
            steps, rest = 0, False
            while steps < max_steps and not rest:
                for _ in range(check_every):
                    self.space.step(self.dt_s)
                steps += check_every
                v = self.body.velocity
                rest = (math.hypot(v.x, v.y) <= tol_mm_s
                        and abs(self.body.angular_velocity) <= tol_rad_s)
            poses.append(self.pose)
            tensions.append(list(self.forces.tensions))
            settled.append(rest)
            times.append(steps * self.dt_s)
        return PlatformSettleResult(np.array(poses), np.array(tensions), np.array(settled),
                                    np.array(times))
