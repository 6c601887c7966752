"""Method names of ``experiments.compare`` and what each one builds.

A method name is a base compensator optionally followed by ``+idw<grid mm>``, e.g. ``issa+idw10``
is geometric identification, per-point ISSA correction, then grid-IDW on a 10 mm grid: the paper's
comprehensive method.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

OPTIMISER_METHODS = ("issa", "ssa", "de", "cmaes", "random", "pso", "lsq")
RL_METHODS = ("ppo", "sac", "td3")
BASE_METHODS = ("none", "geometric", *OPTIMISER_METHODS, *RL_METHODS, "best")
GRID_SIZES_MM = (40, 20, 10)

METHOD_HELP = {
    "none": "no compensation: the nominal inverse-kinematics command (Eq. 1) with the pretension rule",
    "geometric": "identify exit-point and zero-length errors from 50 static measurements (Eq. 18-20, "
    "truncated SVD), then command inverse kinematics of the identified model (the analytic reference)",
    "issa": "identification as 'geometric', then per-point cable-length correction dl'' by the "
    "Improved Sparrow Search Algorithm (Eq. 21-25), the paper's method",
    "ssa": "as 'issa' with the original sparrow search (Xue & Shen 2020)",
    "de": "as 'issa' with SciPy differential evolution",
    "cmaes": "as 'issa' with CMA-ES (pycma ask/tell)",
    "random": "as 'issa' with uniform random search",
    "pso": "as 'issa' with particle swarm optimisation",
    "lsq": "as 'issa' with scipy.optimize.least_squares on the residual vector",
    "ppo": "Stable-Baselines3 PPO trained on the rig (every training step is a measurement); its "
    "policy gives the correction per target",
    "sac": "Stable-Baselines3 SAC, as 'ppo'",
    "td3": "Stable-Baselines3 TD3, as 'ppo'",
    "best": "the project's strongest pipeline: elastostatic identification (stretch, gravity, "
    "pretension, friction direction) from planned measurements, direction-aware compensation",
    "X+idwG": "method X, then grid-IDW in cable-length space (Eq. 26-29) on a G mm grid "
    "(G = 40, 20, 10 as in Section 4.4); the grid vertices are measured with X's commands",
}

DEFAULT_METHODS = (
    "none",
    "geometric",
    "issa",
    "ssa",
    "de",
    "cmaes",
    "random",
    "pso",
    "lsq",
    "ppo",
    "sac",
    "geometric+idw40",
    "geometric+idw20",
    "geometric+idw10",
    "issa+idw40",
    "issa+idw20",
    "issa+idw10",
    "best",
)
QUICK_METHODS = ("none", "geometric", "issa", "ssa", "issa+idw40", "issa+idw20", "issa+idw10",
                 "best")
DEFAULT_SEEDS = tuple(range(10))
DEFAULT_SCENARIO = "li2023"
TRAJECTORIES = ("line", "circle")
QUICK_TRAJECTORIES = ("line",)
QUICK_SEEDS = (0, 1, 2)

_NAME = re.compile(r"^(?P<base>[a-z0-9]+)(\+idw(?P<grid>\d+(\.\d+)?))?$")


@dataclass(frozen=True)
class MethodSpec:
    """A parsed method name: the base compensator and the grid size of the IDW layer (or None)."""

    name: str
    base: str
    grid_mm: float | None

    @property
    def kind(self) -> str:
        if self.base in OPTIMISER_METHODS:
            return "optimiser"
        if self.base in RL_METHODS:
            return "rl"
        return self.base


def parse_method(name: str) -> MethodSpec:
    """Parse ``name`` (e.g. ``"issa+idw10"``); unknown names raise ``ValueError`` listing the valid ones."""
    m = _NAME.match(name.strip())
    if not m or m.group("base") not in BASE_METHODS:
        raise ValueError(
            f"unknown method {name!r}; valid: {', '.join(BASE_METHODS)}, each optionally +idw<grid mm>"
        )
    grid = m.group("grid")
    grid_mm = float(grid) if grid is not None else None
    if grid_mm is not None and grid_mm <= 0:
        raise ValueError(f"method {name!r}: the grid size must be > 0")
    return MethodSpec(name=name.strip(), base=m.group("base"), grid_mm=grid_mm)
