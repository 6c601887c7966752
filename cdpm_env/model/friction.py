"""Pulley friction as a play (backlash) operator on the drive command.

Coulomb friction F_i at pulley i in series with the elastic drive-side segment (length L_d,
stiffness EA_i / L_d) lets the tension differ across the pulley by up to F_i before the cable
slides. Linearised, the effector-side material is shifted by delta_i with
``|delta_i| <= b_i = F_i * L_d / EA_i`` (the half width). While ``|delta_i| < b_i`` the cable
sticks (delta follows -c), at the bound it slides:

    delta_i[k] = clip(delta_i[k-1] - (c_i[k] - c_i[k-1]), -b_i, +b_i)

Paying out (c increasing) drives delta to -b, reeling in drives it to +b. The free length the
statics see is ``l0 = c + dl + delta``.

Why there is a Python loop (in :func:`play_operator` and :func:`play_operator_with_derivative`): the recurrence is a clipped running sum; the clip at step k depends on
the clipped state of step k - 1, so it is not an associative scan that numpy could vectorise over
k (a cumulative sum followed by one clip is wrong as soon as the bound is hit twice). The loop over
the n commands is the only Python loop; each step is a handful of numpy operations on (m,) arrays,
O(n) tiny operations (about 1 microsecond each), negligible beside the equilibrium solve.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PlayState:
    """State of every pulley: ``delta_mm`` (m,) the current shift, ``last_command_mm`` (m,)."""

    delta_mm: np.ndarray
    last_command_mm: np.ndarray

    def __post_init__(self) -> None:
        d = np.array(self.delta_mm, dtype=np.float64).reshape(-1)
        c = np.array(self.last_command_mm, dtype=np.float64).reshape(-1)
        if d.shape != c.shape:
            raise ValueError(f"delta_mm {d.shape} and last_command_mm {c.shape} differ in shape")
        d.setflags(write=False)
        c.setflags(write=False)
        object.__setattr__(self, "delta_mm", d)
        object.__setattr__(self, "last_command_mm", c)

    @classmethod
    def at(cls, command_mm: np.ndarray) -> PlayState:
        """The relaxed state (delta = 0) at ``command_mm`` (m,), e.g. the home command."""
        c = np.asarray(command_mm, dtype=np.float64).reshape(-1)
        return cls(np.zeros_like(c), c)


def half_width_mm(friction_N: np.ndarray, drive_segment_mm: float, EA_N: np.ndarray) -> np.ndarray:
    """b_i = F_i * L_d / EA_i, (m,) mm."""
    return np.asarray(friction_N, dtype=np.float64) * float(drive_segment_mm) / np.asarray(
        EA_N, dtype=np.float64
    )


def play_operator(
    commands: np.ndarray, half_width: np.ndarray, state: PlayState
) -> tuple[np.ndarray, PlayState]:
    """Run the play operator over the commands ``(n, m)`` in execution order.

    Parameters
    ----------
    commands : (n, m) drive commands c_i[k], mm.
    half_width : (m,) b_i >= 0, mm.
    state : the state before the first command (delta and the previous command).

    Returns
    -------
    delta : (n, m) the shift after each command, mm.
    state : the state after the last command (a new object; ``state`` is not modified).
    """
    c, b = _validated(commands, half_width, state)
    n, m = c.shape
    out = np.empty((n, m))
    if n == 0:
        return out, state
    # delta[k] = clip(delta[k-1] + c[k-1] - c[k], -b, b); written as a running "anchor"
    # g = c + delta (the effector-side material reference), clipped to [c - b, c + b].
    g = state.last_command_mm + state.delta_mm
    lo = c - b
    hi = c + b
    for k in range(n):
        g = np.minimum(np.maximum(g, lo[k]), hi[k])
        out[k] = g
    out -= c
    np.clip(out, -b, b, out=out)  # guard the last ulp of g - c
    return out, PlayState(out[-1].copy(), c[-1].copy())


def play_operator_with_derivative(
    commands: np.ndarray, half_width: np.ndarray, state: PlayState
) -> tuple[np.ndarray, np.ndarray, PlayState]:
    """:func:`play_operator` (the same numbers) and d delta / d b ``(n, m)`` in one pass.

    d delta_i / d b_i is -1 where cable i last slid paying out (clipped at -b), +1 where it last
    slid reeling in, and 0 until it first slides; the start state is taken as independent of b
    (true for the home state, delta = 0). Used by the identification's analytic Jacobian."""
    c, b = _validated(commands, half_width, state)
    n, m = c.shape
    out = np.empty((n, m))
    D = np.empty((n, m))
    if n == 0:
        return out, D, state
    g = state.last_command_mm + state.delta_mm
    d = np.zeros(m)
    lo = c - b
    hi = c + b
    for k in range(n):
        d = np.where(g < lo[k], -1.0, np.where(g > hi[k], 1.0, d))
        g = np.minimum(np.maximum(g, lo[k]), hi[k])
        out[k] = g
        D[k] = d
    out -= c
    np.clip(out, -b, b, out=out)
    return out, D, PlayState(out[-1].copy(), c[-1].copy())


def _validated(commands, half_width, state: PlayState) -> tuple[np.ndarray, np.ndarray]:
    """Commands as (n, m) float64 and the half widths as (m,), or ValueError."""
    c = np.asarray(commands, dtype=np.float64)
    if c.ndim == 1:
        c = c[None, :]
    b = np.asarray(half_width, dtype=np.float64).reshape(-1)
    m = b.shape[0]
    if c.ndim != 2 or c.shape[1] != m:
        raise ValueError(f"commands must have shape (n, {m}), got {c.shape}")
    if state.delta_mm.shape != (m,):
        raise ValueError(f"state has {state.delta_mm.shape[0]} pulleys, half_width has {m}")
    if np.any(b < 0) or not np.all(np.isfinite(b)):
        raise ValueError("half_width must be finite and >= 0")
    return c, b
