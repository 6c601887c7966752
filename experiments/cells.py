"""One cell of the benchmark: a method on a scenario, a rig seed and a trajectory.

A cell is pure: :func:`run_cell` builds the env on the rig of ``seed``, stacks the method's
compensator layers, lets them calibrate (their rig measurements are counted), then scores the
result with the same protocol for every method: ``n_runs`` repeated runs of the trajectory from
the home pose, measured by the rig's vision sensor, and ISO 9283 AT_p on the barycentres
(``cdpm_env.metrics.path_accuracy``). The evaluation runs are not counted as measurements.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from cdpm_env import metrics
from cdpm_env.envs.compensation import CompensationEnv
from cdpm_env.scenario import load_scenario
from cdpm_env.wrappers import GeometricCompensation, GridIDWCompensation
from experiments.methods import parse_method

_SOURCE_DIRS = ("cdpm_env", "optimizers", "experiments")


def source_hash() -> str:
    """sha256 over the project's Python sources and shipped scenarios (so code changes miss the cache)."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for d in _SOURCE_DIRS:
        for p in sorted((root / d).rglob("*")):
            if p.suffix in (".py", ".toml") and "__pycache__" not in p.parts:
                h.update(str(p.relative_to(root)).encode())
                h.update(p.read_bytes())
    return h.hexdigest()


@dataclass(frozen=True)
class CellSpec:
    """Everything that determines a cell's result."""

    method: str
    scenario: str = "li2023"
    seed: int = 0
    trajectory: str = "line"
    budget: int = 3000  # objective evaluations per target (optimiser methods)
    rl_steps: int = 0  # environment steps for RL methods (0: the method's quick default)
    n_runs: int = 10  # repeated evaluation runs (ISO 9283)
    n_ident_points: int = 50  # static points measured for the geometric identification
    fidelity: str = "quasi_static"
    shift_fraction: float = 0.0  # > 0: per-point problems in shifted coordinates
    best_points: int = 40  # planned poses for the 'best' pipeline

    def to_dict(self) -> dict:
        return asdict(self)

    def key(self, code_hash: str | None = None) -> str:
        """sha256 of the spec, the scenario's content and the code hash."""
        spec = self.to_dict()
        spec["scenario_content"] = _scenario_fingerprint(self.scenario)
        spec["code"] = code_hash if code_hash is not None else source_hash()
        return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()


def _scenario_fingerprint(scenario: str) -> str:
    sc = load_scenario(scenario)
    return json.dumps(
        {"name": sc.name, "mechanism": sc.mechanism.to_mapping(), "truth": repr(sc.truth), "sensor": repr(sc.sensor)},
        sort_keys=True,
    )


def build_env(spec: CellSpec):
    """The env of the cell with the method's compensator layers (not yet reset)."""
    method = parse_method(spec.method)
    env = CompensationEnv(
        scenario=spec.scenario, trajectory=spec.trajectory, rig_seed=spec.seed, fidelity=spec.fidelity
    )
    layered = env
    if method.base in ("geometric",) or method.kind == "optimiser":
        solver = "analytic" if method.base == "geometric" else method.base
        layered = GeometricCompensation(
            env,
            n_points=spec.n_ident_points,
            solver=solver,
            budget=spec.budget,
            optimizer_seed=spec.seed,
            shift_fraction=spec.shift_fraction,
        )
    elif method.base == "best":
        from cdpm_env.best import ElastostaticCompensation

        layered = ElastostaticCompensation(env, n_points=spec.best_points)
    if method.grid_mm is not None:
        layered = GridIDWCompensation(layered, grid_mm=method.grid_mm)
    return env, layered


def _evaluations(layered) -> int:
    total = 0
    e = layered
    while hasattr(e, "env"):
        for res in getattr(e, "optimization_results", []) or []:
            total += int(res.nfev)
        e = e.env
    return total


def _first_layer_history(layered) -> list[float] | None:
    e = layered
    while hasattr(e, "env"):
        results = getattr(e, "optimization_results", None)
        if results:
            n = min(len(r.history) for r in results)
            return np.mean([np.asarray(r.history[:n]) for r in results], axis=0).tolist()
        e = e.env
    return None


def run_cell(spec: CellSpec) -> dict:
    """Run one cell; returns the record of ``docs/compare_contract.md``."""
    method = parse_method(spec.method)
    t0 = time.perf_counter()
    env, layered = build_env(spec)
    policy = None
    evaluations = 0
    if method.kind == "rl":
        from optimizers.rl import DEFAULT_STEPS, QUICK_CONFIG, RLAgent

        steps = spec.rl_steps or DEFAULT_STEPS[method.base]
        agent = RLAgent(method.base, **QUICK_CONFIG[method.base])
        agent.train(layered, total_timesteps=steps, seed=spec.seed)
        policy = agent
        evaluations = steps
    layered.reset(seed=spec.seed)
    measurements = int(env.rig.measurements)
    if method.kind != "rl":
        evaluations = _evaluations(layered)
    wall_s = time.perf_counter() - t0

    n, m = env.targets_mm.shape[0], env.mechanism.m
    measured = np.empty((spec.n_runs, n, 2))
    true = np.empty((spec.n_runs, n, 2))
    for r in range(spec.n_runs):
        obs, _ = layered.reset()
        for k in range(n):
            action = np.zeros(m, np.float32) if policy is None else policy.act(obs)
            obs, _, terminated, _, info = layered.step(action)
            measured[r, k] = info["measured_mm"]
            true[r, k] = info["position_mm"]
    targets = env.targets_mm
    bary = measured.mean(axis=0)
    errors = bary - targets
    stats = metrics.error_statistics(errors)
    record = {
        **{k: v for k, v in spec.to_dict().items()},
        "atp_mm": float(metrics.path_accuracy(targets, measured)),
        "atp_true_mm": float(metrics.path_accuracy(targets, true)),
        "rtp_mm": float(metrics.path_repeatability(measured)) if spec.n_runs > 1 else float("nan"),
        "mean_error_mm": float(metrics.mean_error(errors)),
        "max_error_mm": float(stats.max_mm),
        "variance_mm2": float(stats.variance_mm2),
        "measurements": measurements,
        "evaluations": int(evaluations),
        "wall_s": wall_s,
        "targets_mm": targets.tolist(),
        "barycentre_mm": bary.tolist(),
        "errors_xy_mm": errors.tolist(),
    }
    history = _first_layer_history(layered)
    if history is not None:
        record["history"] = history
    return record
