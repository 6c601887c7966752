"""The method registry of ``experiments.compare``: every name, its kind, default budget and help, once.

A method name is a base method followed by zero or more layers, each ``+<layer><parameter>``:
``issa+idw10`` is geometric identification, per-point ISSA correction, then grid-IDW on a 10 mm
grid, the paper's comprehensive method. :func:`parse_method` reads a name against the registry;
``experiments.cells`` builds the compensator chain from the parsed spec.

Kinds of base method:

- ``reference``: no compensation;
- ``identification``: a compensator that identifies a model from rig measurements and inverts it;
- ``optimiser``: identification as ``geometric``, then a per-point correction found by a black-box
  optimiser of :mod:`optimizers` (budget: objective evaluations per target);
- ``learning``: learns the repeated trajectory itself from runs of it (iterative learning control);
- ``agent``: a Stable-Baselines3 agent of :mod:`cdpm_env.agents` trained on the rig (budget: env
  steps, each a rig measurement).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import optimizers
from cdpm_env.agents.sb3 import DEFAULT_STEPS as AGENT_STEPS
from cdpm_env.compensation.layers import DEFAULT_PER_POINT_BUDGET

#: Objective evaluations per target of the per-point problems (full and ``--quick`` runs).
PER_POINT_BUDGET = DEFAULT_PER_POINT_BUDGET
QUICK_PER_POINT_BUDGET = 1000
#: ISSA's settings in the paper (Section 3.2.2): population 30, 500 iterations.
PAPER_BUDGET = optimizers.DEFAULT_BUDGET


@dataclass(frozen=True)
class BaseMethod:
    """A registry entry: ``name``, ``kind`` (see the module docstring), help text, default budget."""

    name: str
    kind: str
    help: str
    budget: int = 0
    budget_unit: str = ""


@dataclass(frozen=True)
class Layer:
    """A compensator layer that goes on top of a base method: ``+<prefix><parameter>``."""

    prefix: str
    help: str
    parameter: str  # what the number after the prefix is, with its unit


def _optimiser(name: str, text: str) -> BaseMethod:
    return BaseMethod(name, "optimiser", text, PER_POINT_BUDGET, "objective evaluations per target")


def _agent(name: str, text: str) -> BaseMethod:
    return BaseMethod(name, "agent", text, AGENT_STEPS[name], "env steps (rig measurements)")


_BASES = (
    BaseMethod("none", "reference", "no compensation: the nominal inverse-kinematics command "
               "(Eq. 1) with the pretension rule"),
    BaseMethod("geometric", "identification", "identify exit-point and zero-length errors from 50 "
               "static measurements (Eq. 18-20, truncated SVD), then command inverse kinematics of "
               "the identified model (the analytic reference)"),
    _optimiser("issa", "identification as 'geometric', then per-point cable-length correction dl'' "
               "by the Improved Sparrow Search Algorithm (Eq. 21-25), the paper's method"),
    _optimiser("ssa", "as 'issa' with the original sparrow search (Xue & Shen 2020)"),
    _optimiser("de", "as 'issa' with SciPy differential evolution"),
    _optimiser("cmaes", "as 'issa' with CMA-ES (pycma ask/tell)"),
    _optimiser("random", "as 'issa' with uniform random search"),
    _optimiser("pso", "as 'issa' with particle swarm optimisation"),
    _optimiser("lsq", "as 'issa' with scipy.optimize.least_squares on the residual vector"),
    _agent("ppo", "Stable-Baselines3 PPO trained on the rig (every training step is a "
           "measurement); its policy gives the correction per target"),
    _agent("sac", "Stable-Baselines3 SAC, as 'ppo'"),
    _agent("td3", "Stable-Baselines3 TD3, as 'ppo'"),
    BaseMethod("best", "identification", "the project's strongest pipeline: elastostatic "
               "identification (stretch, gravity, pretension, friction direction) from planned "
               "measurements, direction-aware compensation", 40, "planned poses"),
    BaseMethod("ilc", "learning", "iterative learning control of the repeated trajectory from the "
               "nominal command: 3 runs, every point measured, u += L e / k with L the design's "
               "cable-length Jacobian (cdpm_env.compensation.ilc)", 3, "trajectory runs"),
)
REGISTRY: dict[str, BaseMethod] = {m.name: m for m in _BASES}
LAYERS: dict[str, Layer] = {
    "idw": Layer("idw", "grid-IDW in cable-length space (Eq. 26-29) on a G mm grid (G = 40, 20, 10 "
                 "as in Section 4.4); the grid vertices are measured with the commands below it",
                 "grid size G in mm"),
    "gp": Layer("gp", "Gaussian-process residual of the method below over the workspace, from its "
                "calibration residuals plus active measurements along the trajectory where the "
                "predicted std is largest, until the predicted 95 % AT_p bound is <= 0.3 mm; "
                "with a chi-square self-check (cdpm_env.compensation.gp_residual)",
                "at most N active measurements (default 20)"),
    "ilc": Layer("ilc", "iterative learning control: N runs of the trajectory, every point "
                 "measured, feed-forward u += L e with L the identified Jacobian "
                 "(cdpm_env.compensation.ilc)", "N runs (default 3)"),
}
assert {m.name for m in _BASES if m.kind == "optimiser"} == set(optimizers.available())

OPTIMISER_METHODS = tuple(m.name for m in _BASES if m.kind == "optimiser")
RL_METHODS = tuple(m.name for m in _BASES if m.kind == "agent")
BASE_METHODS = tuple(REGISTRY)
GRID_SIZES_MM = (40, 20, 10)


def method_help() -> dict[str, str]:
    """``name -> help`` for the CLI: every base method, then each layer as ``X+<prefix>G``."""
    out = {m.name: m.help + (f" (default budget {m.budget} {m.budget_unit})" if m.budget else "")
           for m in _BASES}
    for layer in LAYERS.values():
        out[f"X+{layer.prefix}G"] = f"method X, then {layer.help}; G: {layer.parameter}"
    return out


METHOD_HELP = method_help()

DEFAULT_METHODS = (
    "none", "geometric", "issa", "ssa", "de", "cmaes", "random", "pso", "lsq", "ppo", "sac",
    *(f"geometric+idw{g}" for g in GRID_SIZES_MM), *(f"issa+idw{g}" for g in GRID_SIZES_MM),
    "best",
)
QUICK_METHODS = ("none", "geometric", "issa", "ssa", *(f"issa+idw{g}" for g in GRID_SIZES_MM),
                 "best")
DEFAULT_SEEDS = tuple(range(10))
DEFAULT_SCENARIO = "li2023"
#: The default run reports the calibrated rig with its unmodelled effects and, side by side, the
#: same rig without them (the world consistent with the elastostatic model); --quick: the first.
DEFAULT_SCENARIOS = ("li2023", "li2023_rigid")
QUICK_SCENARIOS = (DEFAULT_SCENARIO,)
TRAJECTORIES = ("line", "circle")
QUICK_TRAJECTORIES = ("line",)
QUICK_SEEDS = (0, 1, 2)

_LAYER = re.compile(r"\+(?P<prefix>[a-z]+)(?P<param>\d+(\.\d+)?)?")


@dataclass(frozen=True)
class MethodSpec:
    """A parsed method name: its base method and its layers ``((prefix, parameter or None), ...)``."""

    name: str
    base: str
    layers: tuple[tuple[str, float | None], ...] = ()

    @property
    def kind(self) -> str:
        return REGISTRY[self.base].kind

    @property
    def grid_mm(self) -> float | None:
        """The grid size of the IDW layer, or None without one."""
        return next((p for prefix, p in self.layers if prefix == "idw"), None)


def _unknown(name: str) -> ValueError:
    layers = ", ".join(f"+{p}<{layer.parameter}>" for p, layer in LAYERS.items())
    return ValueError(f"unknown method {name!r}; valid: {', '.join(BASE_METHODS)}, "
                      f"each optionally followed by {layers}")


def parse_method(name: str) -> MethodSpec:
    """Parse ``name`` (e.g. ``"issa+idw10"``); an unknown name raises ``ValueError`` listing the valid ones."""
    text = name.strip()
    base, _, rest = text.partition("+")
    if base not in REGISTRY:
        raise _unknown(name)
    layers, pos, rest = [], 0, "+" + rest if rest else ""
    while pos < len(rest):
        m = _LAYER.match(rest, pos)
        if not m or m.group("prefix") not in LAYERS:
            raise _unknown(name)
        param = float(m.group("param")) if m.group("param") is not None else None
        if m.group("prefix") in ("gp", "ilc") and param is not None and param != int(param):
            raise ValueError(f"method {name!r}: +{m.group('prefix')} takes a whole number")
        if m.group("prefix") == "idw" and (param is None or param <= 0):
            raise ValueError(f"method {name!r}: the grid size must be > 0")
        layers.append((m.group("prefix"), param))
        pos = m.end()
    return MethodSpec(name=text, base=base, layers=tuple(layers))
