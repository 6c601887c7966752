"""Measurement planning for the elastostatic identification: which poses, in which order.

On a real rig measurements are the cost, so the poses are chosen for the information they carry
about the parameters of :class:`cdpm_env.identify.elastostatic.ElastostaticModel`.

Criterion (D-optimal). With J_k (2 x k) the sensitivity of measured pose k to the fitted
parameters at the nominal model (prior mean), whitened by the noise sigma and expressed in
prior-scaled coordinates (x / prior sigma), the Fisher information of a plan is

    M = I + sum_k J_k^T J_k        (I: the prior precision in these coordinates),

and the plan maximises log det M, i.e. minimises the volume of the posterior ellipsoid.

Greedy, sequential selection. Poses are added one at a time from a candidate grid (default: the
520 mm test square of the paper, 20 mm spacing, which covers the line P2P3 and the circle; the
candidates outside the mechanism's wrench-feasible workspace, 1 mm margin, are dropped);
each step adds the candidate with the largest gain ``log det(I_2 + J_c M^-1 J_c^T)`` (the
matrix determinant lemma). A candidate may be chosen again (a second measurement of a pose,
approached from elsewhere).

Order and friction. The friction shift of each cable depends on the direction it last moved
(delta = -b after paying out, +b after reeling in), so b_i is identifiable only if cable i moves
in both directions between measured poses; measured in a monotone order, b_i would be a second
zero-length error. The measuring order *is* the selection order, and each candidate's
sensitivity is computed with the friction state the sequence so far leaves (the play operator
run from the home state, exactly as the rig will run it). A candidate that makes a cable reverse
therefore carries information about its b and is preferred for it; no extra measurements (no
"twice from opposite sides") are spent. ``MeasurementPlan.reversals`` counts the direction
changes of every cable in the plan.

:func:`compare_with_random` compares a plan with the paper's 50 random static points (measured
in their random order) by log det M and by the predicted (posterior, first-order) position
standard deviation on the test line P2P3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpm_env import validation
from cdpm_env.identify.elastostatic import (
    DEFAULT_FIT,
    ElastostaticModel,
    ParameterMap,
    _resolve_prior,
    home_state,
)
from cdpm_env.model.friction import PlayState
from cdpm_env.model.mechanism import Mechanism
from cdpm_env.task import targets

SQUARE_HALF_MM = 260.0
DEFAULT_GRID_MM = 20.0


@dataclass(frozen=True, eq=False)
class MeasurementPlan:
    """A planned measurement sequence.

    points_mm (n, 2) the poses in measuring order; commands_mm (n, m) their nominal commands
    (executed in this order from the home state); logdet: log det of the information matrix
    (prior included, prior-scaled coordinates); gains (n,) the log det gain of each pose;
    reversals (m,) number of direction changes of each cable over the sequence.
    """

    points_mm: np.ndarray
    commands_mm: np.ndarray
    logdet: float
    gains: np.ndarray
    reversals: np.ndarray


def nominal_commands(mechanism: Mechanism, points_mm) -> np.ndarray:
    """The controller's nominal commands (inverse kinematics + pretension rule), (n, m)."""
    return mechanism.nominal_command(points_mm)


def candidate_grid(region_mm=None, grid_mm: float = DEFAULT_GRID_MM) -> np.ndarray:
    """Grid points (K, 2) in ``region_mm = (xmin, xmax, ymin, ymax)`` (default the 520 mm square)."""
    if region_mm is None:
        region_mm = (-SQUARE_HALF_MM, SQUARE_HALF_MM, -SQUARE_HALF_MM, SQUARE_HALF_MM)
    x0, x1, y0, y1 = (float(v) for v in region_mm)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"region_mm must be (xmin, xmax, ymin, ymax) with xmin < xmax and "
                         f"ymin < ymax, got {region_mm}")
    grid_mm = validation.grid_size(grid_mm)
    xs = np.arange(x0, x1 + 1e-9, grid_mm)
    ys = np.arange(y0, y1 + 1e-9, grid_mm)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    return np.stack([X.ravel(), Y.ravel()], axis=1)


def _setup(mechanism, prior, noise_sigma_mm, fit, pulley_radius_mm):
    pri, use_prior = _resolve_prior(prior)
    pmap = ParameterMap.build(mechanism.m, fit)
    model = pri.mean_model(mechanism, pulley_radius_mm)
    scale = pmap.x_of(pri.sigma_theta(mechanism))  # prior sigma of each fitted coordinate
    W = pmap.G * scale[None, :] / float(noise_sigma_mm)  # theta-Jacobian -> whitened, scaled
    M0 = np.eye(pmap.G.shape[1]) if use_prior else 1e-9 * np.eye(pmap.G.shape[1])
    return model, W, M0


def scaled_jacobian(model: ElastostaticModel, W: np.ndarray, commands, start_state=None):
    """Whitened, prior-scaled sensitivities (n, 2, k) of a command sequence."""
    _, J = model.sensitivity(commands, start_state)
    return J @ W


def information_matrix(
    mechanism: Mechanism,
    commands,
    *,
    prior="default",
    noise_sigma_mm: float = 0.16,
    fit=DEFAULT_FIT,
    pulley_radius_mm: float = 0.0,
    start_state: PlayState | None = None,
) -> np.ndarray:
    """M = prior precision + sum J_k^T J_k (k, k) of commands executed in order (prior-scaled)."""
    model, W, M0 = _setup(mechanism, prior, noise_sigma_mm, fit, pulley_radius_mm)
    Js = scaled_jacobian(model, W, commands, start_state)
    return M0 + np.einsum("nik,nil->kl", Js, Js)


def log_det(M: np.ndarray) -> float:
    sign, ld = np.linalg.slogdet(M)
    return float(ld) if sign > 0 else -np.inf


def _reversals(commands: np.ndarray, start: np.ndarray) -> np.ndarray:
    c = np.vstack([start[None, :], commands])
    s = np.sign(np.diff(c, axis=0))
    out = np.zeros(c.shape[1], dtype=int)
    for i in range(c.shape[1]):
        si = s[:, i][s[:, i] != 0]
        out[i] = int(np.count_nonzero(si[1:] != si[:-1]))
    return out


def plan_measurements(
    mechanism: Mechanism,
    n_points: int = 40,
    *,
    candidates_mm=None,
    region_mm=None,
    grid_mm: float = DEFAULT_GRID_MM,
    prior="default",
    noise_sigma_mm: float = 0.16,
    fit=DEFAULT_FIT,
    pulley_radius_mm: float = 0.0,
    start_state: PlayState | None = None,
) -> MeasurementPlan:
    """Greedy sequential D-optimal plan of ``n_points`` poses (module docstring). Deterministic."""
    n_points = int(n_points)
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    cand = candidate_grid(region_mm, grid_mm) if candidates_mm is None else np.asarray(
        candidates_mm, dtype=np.float64)
    if cand.ndim != 2 or cand.shape[1] != 2 or cand.shape[0] < 1:
        raise ValueError(f"candidates_mm must be (K, 2), got {cand.shape}")
    inside = mechanism.contains(cand, margin_mm=1.0)  # the wrench-feasible workspace
    if not inside.all():
        cand = cand[inside]
        if cand.shape[0] == 0:
            raise ValueError("no candidate pose lies in the wrench-feasible workspace; give "
                             "region_mm or candidates_mm inside it")
    model, W, M = _setup(mechanism, prior, noise_sigma_mm, fit, pulley_radius_mm)
    M = M.copy()
    C = nominal_commands(mechanism, cand)  # (K, m)
    b = model.friction_half_width_mm
    state = home_state(mechanism) if start_state is None else start_state
    g = state.last_command_mm + state.delta_mm
    d = np.zeros(mechanism.m)  # d g / d b along the sequence
    chosen, gains = [], []
    lo, hi = C - b, C + b
    for _ in range(n_points):
        gc = np.minimum(np.maximum(g[None, :], lo), hi)
        Dc = np.where(g[None, :] < lo, -1.0, np.where(g[None, :] > hi, 1.0, d[None, :]))
        l0 = gc + model.zero_length_mm
        _, J = model.sensitivity_at(l0, Dc)
        Js = J @ W  # (K, 2, k)
        Minv = np.linalg.inv(M)
        S = np.einsum("kia,ab,kjb->kij", Js, Minv, Js)
        det = (1 + S[:, 0, 0]) * (1 + S[:, 1, 1]) - S[:, 0, 1] * S[:, 1, 0]
        gain = np.log(np.maximum(det, 1e-300))
        j = int(np.argmax(gain))  # first maximum: deterministic
        chosen.append(j)
        gains.append(float(gain[j]))
        M += Js[j].T @ Js[j]
        g, d = gc[j], Dc[j]
    idx = np.array(chosen)
    commands = C[idx]
    return MeasurementPlan(
        points_mm=cand[idx].copy(),
        commands_mm=commands,
        logdet=log_det(M),
        gains=np.array(gains),
        reversals=_reversals(commands, state.last_command_mm),
    )


def line_prediction_std(
    mechanism: Mechanism,
    plan_commands,
    *,
    line_mm=None,
    prior="default",
    noise_sigma_mm: float = 0.16,
    fit=DEFAULT_FIT,
    pulley_radius_mm: float = 0.0,
) -> np.ndarray:
    """Radial posterior std (n,) mm of the model's position on the line (default P2P3, nominal
    commands from home) after measuring ``plan_commands`` (first order, at the nominal model)."""
    model, W, M0 = _setup(mechanism, prior, noise_sigma_mm, fit, pulley_radius_mm)
    Js = scaled_jacobian(model, W, plan_commands)
    cov = np.linalg.inv(M0 + np.einsum("nik,nil->kl", Js, Js))
    line = targets.line_p2p3() if line_mm is None else np.asarray(line_mm, dtype=np.float64)
    Jl = scaled_jacobian(model, W, nominal_commands(mechanism, line)) * float(noise_sigma_mm)
    C = np.einsum("nik,kl,njl->nij", Jl, cov, Jl)
    return np.sqrt(C[:, 0, 0] + C[:, 1, 1])


def compare_with_random(
    mechanism: Mechanism,
    n_points: int = 40,
    *,
    random_points_mm=None,
    plan: MeasurementPlan | None = None,
    **kwargs,
) -> dict:
    """The D-optimal plan against the paper's random static points (default: the 50 points of
    :func:`cdpm_env.task.targets.static_points` with seed 2023, as ``GeometricCompensation``
    measures them). Returns ``{name: {"n", "logdet", "line_std_max_mm", "line_std_mean_mm",
    "reversals"}}`` for ``"d_optimal"`` and ``"random"``."""
    if plan is None:
        plan = plan_measurements(mechanism, n_points, **kwargs)
    if random_points_mm is None:
        random_points_mm = targets.static_points(50, seed=2023)
    rc = nominal_commands(mechanism, random_points_mm)
    keys = ("prior", "noise_sigma_mm", "fit", "pulley_radius_mm")
    kw = {k: v for k, v in kwargs.items() if k in keys}
    out = {}
    for name, cmds in (("d_optimal", plan.commands_mm), ("random", rc)):
        std = line_prediction_std(mechanism, cmds, **kw)
        out[name] = {
            "n": int(cmds.shape[0]),
            "logdet": log_det(information_matrix(mechanism, cmds, **kw)),
            "line_std_max_mm": float(std.max()),
            "line_std_mean_mm": float(std.mean()),
            "reversals": _reversals(cmds, home_state(mechanism).last_command_mm).tolist(),
        }
    return out


__all__ = [
    "MeasurementPlan",
    "candidate_grid",
    "compare_with_random",
    "information_matrix",
    "line_prediction_std",
    "log_det",
    "nominal_commands",
    "plan_measurements",
]
