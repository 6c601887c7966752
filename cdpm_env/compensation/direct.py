"""Tuning directly on the rig: every objective evaluation is a measurement of the machine.

:class:`DirectTuning` is a compensator layer that identifies no model. For each target of the
trajectory, in path order, a black-box optimiser of :mod:`optimizers` searches the command that
puts the *measured* end-effector on the target, with a budget counted in rig measurements
(``measurements_per_point``, default 20: 1000 for the 50 points of P2P3).

- What is searched: a 2-D offset u of the commanded position, the command being the layer
  below's command for ``target + u`` (nominal inverse kinematics at the bottom of the chain). That
  is a cable-length correction dl'' = l(target + u) - l(target) restricted to consistent lengths:
  on the redundant 4-cable rig the other two directions of dl'' only stretch the cables against
  each other (``CorrectionProblem``), which a position measurement does not see.
- The box: target k's offset is searched in +-``box_mm`` around the previous target's result
  (the error changes slowly along a path), the first targets in the wider boxes
  ``start_boxes_mm`` (the first around u = 0, the nominal command). The first targets are
  special on a rig with pulley friction: the first move leaves the home pose, where the friction
  state is reset, and the second is the first to come from a target. On ``li2023`` (seeds 0-5)
  the offsets that zero the error reach 10.9 mm at the first target, jump by 2.4-2.7 mm to the
  second and by at most 0.66 mm (one seed: 1.6 mm) between later neighbours, hence the defaults
  (12, 4) mm and 1.5 mm (chosen on those seeds). The optimiser works in y = u - centre.
- The objective: ``||measured - target||`` (mm) of one measurement: sensor noise, friction
  hysteresis and everything else the rig has are in it.
- The approach: the final run executes the targets in order from the home pose, so the friction
  state at target k depends on the whole way there: a pulley whose cable changes by less than
  the friction play from target to target keeps its state over many targets. Each candidate is
  therefore executed after the final run's commands before it (the home command, then the tuned
  commands of the previous targets; ``approach`` limits that to the last few), unmeasured, then
  measured: one rig call per batch (:meth:`cdpm_env.sim.rig.Rig.execute` with a measure mask),
  so that a population or a BO batch costs one round trip. Replaying only the last 2 or 8
  commands left the tuned and the final true errors of a target apart by up to 1.4 mm on
  ``li2023`` seed 0; the whole way agrees to ~0.1 mm.
- The result per target: the optimiser's ``x`` (the best measured point; BO: best posterior mean).

``optimizer_options`` go to ``minimize``; :func:`small_budget_options` sizes the populations for
budgets of tens of measurements. Every result is kept: ``optimization_results`` (one
:class:`optimizers.OptimizeResult` per target) and ``traces`` (per target: measured and true error
of every evaluation, for the report's ECDFs; the true error is the rig's ``position_mm``, which
the layer never reads for its decisions).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from cdpm_env.compensation.layers import CommandLayer

#: Rig measurements per target of the direct methods (CLI: ``--direct-budget``).
DEFAULT_MEASUREMENTS_PER_POINT = 20


def small_budget_options(optimizer: str, budget: int, d: int = 2) -> dict:
    """Population sizes of each optimiser for a budget of ``budget`` evaluations in ``d``-D.

    The library defaults (population 30 for SSA, 15 d for DE, 40 particles) exceed a budget of 20
    before the first update; here every population method gets about a fifth of its budget per
    generation (at least 4), CMA-ES keeps pycma's 4 + 3 ln d, starts at the centre of the box
    (the previous target's result) with sigma0 = 0.25 of the box and gets its noise handling,
    random search draws everything at once, BO proposes batches of 4 after a Latin hypercube of
    max(4, 2 d) points (4 restarts of the acquisition optimisation, 128 raw samples, 64 QMC
    samples: about 2.3 s of CPU per target of 20 measurements).
    """
    pop = max(4, int(budget) // 5)
    if optimizer in ("issa", "ssa"):
        return {"pop_size": pop}
    if optimizer == "de":
        return {"popsize": max(1, pop // d)}
    if optimizer == "pso":
        return {"swarm_size": pop}
    if optimizer == "cmaes":
        return {"noise_handling": True, "x0": np.zeros(d), "sigma0": 0.25}
    if optimizer == "random":
        return {"batch_size": int(budget)}
    if optimizer == "bo":
        return {"batch_size": 4, "num_restarts": 4, "raw_samples": 128, "mc_samples": 64}
    return {}


class DirectTuning(CommandLayer):
    """Per-target command offsets tuned on the rig by ``optimizer`` (see the module docstring)."""

    def __init__(
        self,
        env: gym.Env,
        optimizer: str = "cmaes",
        measurements_per_point: int = DEFAULT_MEASUREMENTS_PER_POINT,
        seed: int = 0,
        box_mm: float = 1.5,
        start_boxes_mm: tuple[float, ...] = (12.0, 4.0),
        approach: int | None = None,
        optimizer_options: dict | None = None,
    ) -> None:
        super().__init__(env)
        import optimizers

        if optimizer not in optimizers.available():
            raise ValueError(f"optimizer: unknown {optimizer!r}; available: "
                             f"{', '.join(optimizers.available())}")
        if int(measurements_per_point) < 1:
            raise ValueError(f"measurements_per_point must be >= 1, got {measurements_per_point}")
        start_boxes_mm = tuple(float(b) for b in start_boxes_mm)
        if not (box_mm > 0 and all(b > 0 for b in start_boxes_mm)):
            raise ValueError(f"box_mm and start_boxes_mm must be > 0, got {box_mm}, "
                             f"{start_boxes_mm}")
        if approach is not None and int(approach) < 1:
            raise ValueError(f"approach must be None (the whole way) or >= 1, got {approach}")
        self.optimizer = optimizer
        self.budget = int(measurements_per_point)
        self.seed = seed
        self.box_mm = float(box_mm)
        self.start_boxes_mm = start_boxes_mm
        self.approach = None if approach is None else int(approach)
        opts = small_budget_options(optimizer, self.budget)
        opts.update(optimizer_options or {})
        self.optimizer_options = opts
        self.offsets_mm: np.ndarray | None = None
        self.optimization_results: list = []
        self.traces: list[dict] = []
        self._targets: np.ndarray | None = None
        self._commands: np.ndarray | None = None

    def command_for(self, points_mm: np.ndarray) -> np.ndarray:
        if self._commands is None:
            raise RuntimeError("DirectTuning: call reset() first (it tunes on the rig)")
        pts = np.atleast_2d(np.asarray(points_mm, dtype=np.float64))
        if pts.shape != self._targets.shape or not np.array_equal(pts, self._targets):
            raise ValueError(f"DirectTuning: tuned for the env's {len(self._targets)} targets; "
                             f"command_for got other points, shape {pts.shape}")
        return self._commands.copy()

    def _measure(self, rig, target, centre, prefix):
        """The batched objective of one target: ``Y (q, 2) -> (q,)`` measured errors (mm)."""
        trace = {"measured_mm": [], "true_mm": []}

        def objective(Y):
            C = self.inner_command_for(target + centre + Y)
            q, p = C.shape[0], prefix.shape[0]
            seq = np.concatenate([np.broadcast_to(prefix, (q, p, C.shape[1])), C[:, None, :]],
                                 axis=1).reshape(q * (p + 1), C.shape[1])
            mask = np.zeros(q * (p + 1), dtype=bool)
            mask[p::p + 1] = True
            res = rig.execute(seq, measure=mask)
            err = np.linalg.norm(res.measured_mm[mask] - target, axis=1)
            trace["measured_mm"].append(err)
            trace["true_mm"].append(np.linalg.norm(res.position_mm[mask] - target, axis=1))
            return err

        return objective, trace

    def calibrate(self, rig) -> None:
        import optimizers

        targets = self.env.unwrapped.targets_mm
        n = targets.shape[0]
        opt = optimizers.get(self.optimizer)
        seeds = np.random.default_rng(self.seed).integers(2**63 - 1, size=n)
        offsets = np.zeros((n, 2))
        commands = np.empty((n, self.env.unwrapped.mechanism.m))
        self.optimization_results, self.traces = [], []
        for k in range(n):
            centre = offsets[k - 1] if k else np.zeros(2)
            half = self.start_boxes_mm[k] if k < len(self.start_boxes_mm) else self.box_mm
            prefix = np.vstack([rig.home_command_mm[None, :], commands[:k]])
            if self.approach is not None:
                prefix = prefix[-self.approach:]
            objective, trace = self._measure(rig, targets[k], centre, prefix)
            res = opt.minimize(objective, np.tile([-half, half], (2, 1)), self.budget,
                               int(seeds[k]), **self.optimizer_options)
            offsets[k] = centre + res.x
            commands[k] = self.inner_command_for(targets[k] + offsets[k])[0]
            self.optimization_results.append(res)
            self.traces.append({key: np.concatenate(v)[: res.nfev] for key, v in trace.items()})
        self.offsets_mm = offsets
        self._targets = targets.copy()
        self._commands = commands
