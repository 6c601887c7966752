"""Cable creep: a standard linear solid (Zener) law for the free length under a load history.

A polymer-fibre cable under tension creeps: its unstretched length grows towards a delayed
elastic extension and recovers when unloaded. The standard linear solid (an elastic spring
``EA`` in series with a Kelvin-Voigt unit of stiffness ``EA / phi`` and relaxation time ``tau``)
is the usual first model of this for CDPR cables (Miermeister, Kraus, Lan, Pott, "An elastic
cable model for cable-driven parallel robots including hysteresis effects", in *Cable-Driven
Parallel Robots*, Springer 2015, pp. 17-28; Piao et al., "Open-loop position control of a polymer
cable-driven parallel robot via a viscoelastic cable model", *Advances in Mechanical Engineering*
9(12), 2017). The Kelvin-Voigt unit's extension ``x_i`` (added to the free length) obeys

    tau dx_i/dt = phi T_i l0_i / EA_i - x_i,

so a step of tension T applied at t = 0 gives ``x(t) = phi T l0 / EA (1 - exp(-t / tau))``: the
creep ratio ``phi`` is the delayed extension relative to the elastic one. With the tension held
over a move of duration dt the update is exact:

    x <- x_ss + (x - x_ss) exp(-dt / tau),   x_ss = phi T l0 / EA.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class CreepLaw:
    """``ratio`` phi (>= 0), ``time_s`` tau (> 0), ``EA_N`` (m,)."""

    ratio: float
    time_s: float
    EA_N: Any

    def steady_mm(self, tensions_N: np.ndarray, free_length_mm: np.ndarray) -> np.ndarray:
        """x_ss = phi T l0 / EA (same shape as ``tensions_N``)."""
        return self.ratio * np.asarray(tensions_N) * np.asarray(free_length_mm) / self.EA_N

    def step(self, x_mm: np.ndarray, tensions_N: np.ndarray, free_length_mm: np.ndarray,
             dt_s: float) -> np.ndarray:
        """The creep extension after holding ``tensions_N`` for ``dt_s`` from ``x_mm``."""
        xs = self.steady_mm(tensions_N, free_length_mm)
        return xs + (np.asarray(x_mm) - xs) * np.exp(-float(dt_s) / self.time_s)

    def history(self, x0_mm: np.ndarray, tensions_N: np.ndarray, free_length_mm: np.ndarray,
                dt_s: float) -> np.ndarray:
        """(n, m) creep extension at the end of each of n moves of ``dt_s``, from ``x0_mm`` (m,),
        with the tension of move k held during it (a linear recurrence along the
        rows, run by ``scipy.signal.lfilter``)."""
        from scipy.signal import lfilter

        T = np.asarray(tensions_N, dtype=np.float64)
        xs = self.steady_mm(T, free_length_mm)
        if xs.shape[0] == 0:
            return xs
        a = np.exp(-float(dt_s) / self.time_s)
        x0 = np.asarray(x0_mm, dtype=np.float64)
        # x_k = a x_{k-1} + (1 - a) xs_k: a first-order recursive filter run along the rows
        return lfilter([1.0 - a], [1.0, -a], xs, axis=0, zi=(a * x0)[None, :])[0]


__all__ = ["CreepLaw"]
