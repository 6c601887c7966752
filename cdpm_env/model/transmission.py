"""The drive transmission: how much cable a drive really pays out for a commanded drive length.

The controller commands drive lengths ``c_i`` (mm of cable). What the drive delivers differs:

- **Length-scale error** ``eps_i`` (all drive types): the cable moves by ``(1 + eps_i)`` times the
  commanded displacement from the reference (home) command. On a linear motor module it is the
  cosine error of a guide or guide pulley misaligned by ``theta_i`` with the cable's run
  (``eps = cos(theta) - 1``, ISO 230-2's cosine error) plus the scale error of the position sensor;
  on a winch, the drum-radius error ``R_true / R_design - 1`` (the controller turns the drum by
  ``c / R_design``) plus the sensor's.
- **Drum eccentricity / winding error** (winches): a drum whose axis is off its geometric centre by
  ``e_i`` has the effective radius ``R + e cos(psi + phi_i)`` at the rotation angle psi, so the
  paid-out length gains ``e_i (sin(psi + phi_i) - sin(phi_i))``: periodic with one drum turn,
  i.e. with the drum circumference ``C = 2 pi R_design`` in command length (a ``[mechanism]`` design
  value). (Pott, *Cable-Driven Parallel Robots: Theory and Application*, Springer 2018, Sec. 7 on
  winch kinematics; a winding pitch error is periodic with the same period.)

Together, with ``s = c - c_ref``::

    g_i(c) = c + eps_i s + e_i (sin(2 pi s / C + phi_i) - sin(phi_i))

``g(c_ref) = c_ref``: the transmission changes lengths relative to the reference, whose absolute
error is the zero-length error of the truth. An ideal transmission returns ``c`` itself (bit for
bit; callers skip it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Transmission:
    """Per-cable drive transmission errors (see the module docstring).

    ``scale`` (m,) eps_i, ``reference_mm`` (m,) c_ref, ``eccentricity_mm`` (m,) e_i,
    ``phase_rad`` (m,) phi_i, ``circumference_mm`` the drum's design circumference (0: no drum).
    """

    scale: Any = 0.0
    reference_mm: Any = 0.0
    eccentricity_mm: Any = 0.0
    phase_rad: Any = 0.0
    circumference_mm: float = 0.0

    @property
    def ideal(self) -> bool:
        return not (np.any(np.asarray(self.scale) != 0) or np.any(np.asarray(self.eccentricity_mm) != 0))

    def paid_out_mm(self, commands_mm: np.ndarray) -> np.ndarray:
        """g(c), same shape as ``commands_mm`` ((n, m) or (m,))."""
        c = np.asarray(commands_mm, dtype=np.float64)
        s = c - self.reference_mm
        out = c + np.asarray(self.scale) * s
        e = np.asarray(self.eccentricity_mm)
        if np.any(e != 0):
            if not self.circumference_mm > 0:
                raise ValueError("a drum eccentricity needs a drum circumference > 0")
            phi = np.asarray(self.phase_rad)
            out = out + e * (np.sin(2.0 * np.pi * s / self.circumference_mm + phi) - np.sin(phi))
        return out

    def as_lists(self, m: int) -> tuple[list, list, list, list, float]:
        """(scale, reference, eccentricity, phase, circumference) as Python lists of m floats, for
        the scalar per-substep loop of the dynamic fidelity."""
        def lst(x):
            return [float(v) for v in np.broadcast_to(np.asarray(x, dtype=np.float64), (m,))]

        return (lst(self.scale), lst(self.reference_mm), lst(self.eccentricity_mm),
                lst(self.phase_rad), float(self.circumference_mm))


__all__ = ["Transmission"]
