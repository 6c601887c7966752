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
- ``direct``: ``direct-<optimizer>``, no model: per-target commands tuned on the rig itself by an
  optimiser of :mod:`optimizers`, every evaluation a rig measurement
  (:class:`cdpm_env.compensation.direct.DirectTuning`; budget: measurements per target);
- ``agent``: a Stable-Baselines3 (or sb3-contrib) agent of :mod:`cdpm_env.agents` trained on the
  rig of the cell, on the random trajectory family (:mod:`cdpm_env.task.families`, a new line, arc
  or spline per episode), and scored on the cell's held-out trajectory (budget: env steps, each a
  rig measurement).

Layers: ``+idw<G>`` (grid IDW) and the agent layers ``+ppo``, ``+sac``, ``+td3``, ``+tqc``,
``+crossq``: a residual agent that learns on top of the compensator below it (``geometric+ppo``,
``best+sac``), trained and scored as an ``agent`` method, with actions of at most
``RESIDUAL_MAX_CORRECTION_MM``. An agent layer is the last layer, and does not go on top of
``+idw`` (the grid is measured around one trajectory; the training paths change every episode).
``+gp<N>`` (a Gaussian-process residual with at most N active measurements) and ``+ilc<N>`` (N
runs of iterative learning control) go on top of any compensator.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import optimizers
from cdpm_env.agents.sb3 import ALGOS as AGENT_ALGOS
from cdpm_env.agents.sb3 import DEFAULT_STEPS as AGENT_STEPS
from cdpm_env.compensation.direct import DEFAULT_MEASUREMENTS_PER_POINT, RESIDUAL_METHODS
from cdpm_env.compensation.layers import DEFAULT_PER_POINT_BUDGET

#: Objective evaluations per target of the per-point problems (full and ``--quick`` runs).
PER_POINT_BUDGET = DEFAULT_PER_POINT_BUDGET
QUICK_PER_POINT_BUDGET = 1000
#: ``max_correction_mm`` of a residual agent's env (an action of 1): the compensators below it
#: leave errors of a few tenths of a mm to about 2.5 mm (measured: ``geometric`` AT_p 2.4-2.6 mm,
#: ``best`` 0.3 mm on rig 0), so a finer action scale than the bare agents' 15 mm.
RESIDUAL_MAX_CORRECTION_MM = 5.0
#: ISSA's settings in the paper (Section 3.2.2): population 30, 500 iterations.
PAPER_BUDGET = optimizers.DEFAULT_BUDGET
#: Rig measurements per target of the ``direct-*`` methods (CLI ``--direct-budget``: 10, 20, 50).
DIRECT_BUDGET = DEFAULT_MEASUREMENTS_PER_POINT
DIRECT_BUDGETS = (10, 20, 50)
#: The optimisers tuned directly on the rig (``direct-<name>``); lsq needs residuals, the rig
#: gives a measured position only.
DIRECT_OPTIMIZERS = ("issa", "ssa", "cmaes", "de", "pso", "random", "bo")
#: The direct methods that use the measured error vector (``direct-secant``), not an optimiser.
DIRECT_RESIDUAL = RESIDUAL_METHODS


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


def _direct(name: str) -> BaseMethod:
    if name == "secant":
        return BaseMethod("direct-secant", "direct", "no model: each target's command offset "
                          "found on the rig by a regression secant iteration on the measured "
                          "error vector (the affine fit of all the target's measurements, its "
                          "Jacobian carried from the previous target; its root is the next "
                          "command), in path order, approached as in the final run; every "
                          "evaluation is a measurement", DIRECT_BUDGET,
                          "rig measurements per target")
    extra = {"cmaes": " with pycma's noise handling (UH-CMA-ES)",
             "bo": " (BoTorch batch Bayesian optimisation, qLogNEI, CPU)"}.get(name, "")
    return BaseMethod(f"direct-{name}", "direct", f"no model: each target's command offset tuned "
                      f"on the rig by '{name}'{extra}, in path order, each candidate approached "
                      f"from the previous targets as in the final run; every evaluation is a "
                      f"measurement", DIRECT_BUDGET, "rig measurements per target")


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
    _agent("ppo", "Stable-Baselines3 PPO trained on the rig on random lines, arcs and splines "
           "(every training step is a measurement), scored on the held-out trajectory; its "
           "policy gives the correction per target"),
    _agent("sac", "Stable-Baselines3 SAC, as 'ppo'"),
    _agent("td3", "Stable-Baselines3 TD3, as 'ppo'"),
    _agent("tqc", "sb3-contrib TQC (truncated quantile critics), as 'ppo'"),
    _agent("crossq", "sb3-contrib CrossQ (batch-normalised critics, no target network), as 'ppo'"),
    BaseMethod("best", "identification", "the project's strongest pipeline: elastostatic "
               "identification (stretch, gravity, pretension, friction direction) from planned "
               "measurements, direction-aware compensation", 40, "planned poses"),
    *(_direct(name) for name in (*DIRECT_OPTIMIZERS, *DIRECT_RESIDUAL)),
    BaseMethod("ilc", "learning", "iterative learning control of the repeated trajectory from the "
               "nominal command: 3 runs, every point measured, u += L e / k with L the design's "
               "cable-length Jacobian (cdpm_env.compensation.ilc)", 3, "trajectory runs"),

)
REGISTRY: dict[str, BaseMethod] = {m.name: m for m in _BASES}
LAYERS: dict[str, Layer] = {
    "idw": Layer("idw", "grid-IDW in cable-length space (Eq. 26-29) on a G mm grid (G = 40, 20, 10 "
                 "as in Section 4.4); the grid vertices are measured with the commands below it",
                 "grid size G in mm"),
    **{algo: Layer(algo, f"a residual {algo.upper()} agent learning on top of X's commands, "
                   f"actions of at most {RESIDUAL_MAX_CORRECTION_MM:g} mm (trained as the "
                   f"'{algo}' method)", "")
       for algo in AGENT_ALGOS},
    "gp": Layer("gp", "Gaussian-process residual of the method below over the workspace, from its "
                "calibration residuals plus active measurements along the trajectory where the "
                "predicted std is largest, until the predicted 95 % AT_p bound is <= 0.3 mm; "
                "with a chi-square self-check (cdpm_env.compensation.gp_residual)",
                "at most N active measurements (default 20)"),
    "ilc": Layer("ilc", "iterative learning control: N runs of the trajectory, every point "
                 "measured, feed-forward u += L e with L the identified Jacobian "
                 "(cdpm_env.compensation.ilc)", "N runs (default 3)"),

}
# every optimiser is a method; bo only as direct-bo (a GP on 3000 model evaluations per target
# would cost minutes per target for a problem the others solve exactly)
assert {m.name for m in _BASES if m.kind == "optimiser"} == set(optimizers.available()) - {"bo"}
assert set(DIRECT_OPTIMIZERS) <= set(optimizers.available())

OPTIMISER_METHODS = tuple(m.name for m in _BASES if m.kind == "optimiser")
RL_METHODS = tuple(m.name for m in _BASES if m.kind == "agent")
DIRECT_METHODS = tuple(m.name for m in _BASES if m.kind == "direct")
BASE_METHODS = tuple(REGISTRY)
GRID_SIZES_MM = (40, 20, 10)


def method_help() -> dict[str, str]:
    """``name -> help`` for the CLI: every base method, then each layer as ``X+<prefix>G``."""
    out = {m.name: m.help + (f" (default budget {m.budget} {m.budget_unit})" if m.budget else "")
           for m in _BASES}
    for layer in LAYERS.values():
        if layer.parameter:
            out[f"X+{layer.prefix}G"] = f"method X, then {layer.help}; G: {layer.parameter}"
        else:
            out[f"X+{layer.prefix}"] = f"method X, then {layer.help}"
    return out


METHOD_HELP = method_help()

DEFAULT_METHODS = (
    "none", "geometric", "issa", "ssa", "de", "cmaes", "random", "pso", "lsq", "ppo", "sac",
    "geometric+ppo",
    *(f"geometric+idw{g}" for g in GRID_SIZES_MM), *(f"issa+idw{g}" for g in GRID_SIZES_MM),
    "best", *DIRECT_METHODS,
)
QUICK_METHODS = ("none", "geometric", "issa", "ssa", *(f"issa+idw{g}" for g in GRID_SIZES_MM),
                 "best", "direct-issa", "direct-ssa", "direct-cmaes", "direct-secant")
DEFAULT_SEEDS = tuple(range(10))
DEFAULT_SCENARIO = "li2023"
#: The default run reports the calibrated rig with its unmodelled effects and, side by side, the
#: same rig without them (the world consistent with the elastostatic model); --quick: the first.
DEFAULT_SCENARIOS = ("li2023", "li2023_rigid")
QUICK_SCENARIOS = (DEFAULT_SCENARIO,)
TRAJECTORIES = ("line", "circle")
QUICK_TRAJECTORIES = ("line",)
QUICK_SEEDS = (0, 1, 2)

# the layer prefixes spelt out (longest first), since an agent's name may end in a digit ("td3")
_LAYER = re.compile(r"\+(?P<prefix>" + "|".join(sorted(LAYERS, key=len, reverse=True))
                    + r")(?P<param>\d+(\.\d+)?)?")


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
    def agent(self) -> str | None:
        """The learning agent of the method: the base (``"ppo"``), an agent layer
        (``"geometric+ppo"``: ``"ppo"``), or None."""
        if self.kind == "agent":
            return self.base
        return next((p for p, _ in self.layers if p in AGENT_ALGOS), None)

    @property
    def residual(self) -> bool:
        """True for an agent layer on top of a compensator (``geometric+ppo``)."""
        return self.agent is not None and self.kind != "agent"

    @property
    def grid_mm(self) -> float | None:
        """The grid size of the IDW layer, or None without one."""
        return next((p for prefix, p in self.layers if prefix == "idw"), None)


def _unknown(name: str) -> ValueError:
    layers = ", ".join(f"+{p}<{layer.parameter}>" if layer.parameter else f"+{p}"
                       for p, layer in LAYERS.items())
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
        prefix = m.group("prefix")
        if prefix in ("gp", "ilc") and param is not None and param != int(param):
            raise ValueError(f"method {name!r}: +{prefix} takes a whole number")
        if prefix == "idw" and (param is None or param <= 0):
            raise ValueError(f"method {name!r}: the grid size must be > 0")
        if prefix in AGENT_ALGOS:
            if param is not None:
                raise ValueError(f"method {name!r}: the agent layer +{prefix} takes no number")
            if REGISTRY[base].kind == "agent" or any(p in AGENT_ALGOS for p, _ in layers):
                raise ValueError(f"method {name!r}: one learning agent per method")
            if any(p == "idw" for p, _ in layers):
                raise ValueError(f"method {name!r}: an agent layer does not go on top of +idw "
                                 f"(its grid is measured around one trajectory)")
        elif any(p in AGENT_ALGOS for p, _ in layers):
            raise ValueError(f"method {name!r}: the agent layer must be the last layer")
        layers.append((prefix, param))
        pos = m.end()
    return MethodSpec(name=text, base=base, layers=tuple(layers))
