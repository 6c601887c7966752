"""Compensators as Gymnasium wrappers: layers of a command chain.

Every layer answers ``command_for(points_mm) -> (n, m)`` drive lengths. The bare env answers with
the nominal command (inverse kinematics on the design + pretension rule). A layer calibrates itself
on the rig the first time it sees it (its measurements are counted by the rig, so they show in
``info["measurements"]``), builds its own ``command_for`` on top of the layer below, and installs
the difference from the nominal command as the env's feed-forward, so that a zero action executes
the compensated command.

``GridIDWCompensation(GeometricCompensation(env))`` is the paper's comprehensive method:
the geometric layer sees the nominal commands and measures the rig with them; the grid layer sees
the geometrically compensated commands, measures its vertices with those, and adds its
interpolated correction on top.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from cdpm_env.compensation.idw import CableSpaceIDW
from cdpm_env.identify import rigid
from cdpm_env.model import kinematics
from cdpm_env.task import targets

#: Objective evaluations per target of the per-point problem (``solver=<optimizer name>``).
DEFAULT_PER_POINT_BUDGET = 3000


class CommandLayer(gym.Wrapper):
    """Base class of the compensators: calibrates on a new rig, then installs its commands."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._calibrated_rig = None
        self.calibration_measurements = 0

    def inner_command_for(self, points_mm: np.ndarray) -> np.ndarray:
        """The command of the layer below (the nominal command at the bottom of the chain)."""
        return self.env.get_wrapper_attr("command_for")(points_mm)

    def command_for(self, points_mm: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def calibrate(self, rig) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def reset(self, **kwargs) -> tuple[Any, dict]:
        obs, info = self.env.reset(**kwargs)
        base = self.env.unwrapped
        if self._calibrated_rig is not base.rig:
            before = base.rig.measurements
            self.calibrate(base.rig)
            self.calibration_measurements = base.rig.measurements - before
            base.rig.reset()
            self._calibrated_rig = base.rig
        base.feedforward_mm = self.command_for(base.targets_mm) - base.nominal_commands_mm
        info["measurements"] = int(base.rig.measurements)
        return obs, info


#: how often a grid vertex the camera missed is measured again before giving up
MAX_REMEASURE = 5


def detected_rows(res) -> np.ndarray:
    """(n,) bool: the rows of a :class:`cdpm_env.sim.rig.RigResult` the camera detected (a
    dropout is NaN with ``detected`` False; every consumer drops or re-measures those rows)."""
    if getattr(res, "detected", None) is not None:
        return np.asarray(res.detected, dtype=bool)
    return np.all(np.isfinite(res.measured_mm), axis=1)


def _has_command_layer(env: gym.Env) -> bool:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, CommandLayer):
            return True
        env = env.env
    return False


class GeometricCompensation(CommandLayer):
    """Geometric identification (Eq. 18-20) and per-point cable-length correction (Eq. 21-25).

    At the first reset on a rig it measures ``n_points`` static points in the workspace (the
    paper's 50, :func:`cdpm_env.task.targets.workspace_points` seeded by ``points_seed``, or the
    given ``points_mm``) with the nominal commands, identifies the exit-point and zero-length errors of
    a rigid model (:func:`cdpm_env.identify.rigid.identify_rigid`), and from then on commands

    - ``solver="analytic"`` (the reference): the exact solution of the same per-point problem the
      optimisers solve: the consistent correction dl'' = J delta (no internal stretch) that puts
      the identified model's forward kinematics on the target (:func:`consistent_lengths`);
    - ``solver="ik"``: plain inverse kinematics of the identified model. On a redundant elastic
      rig this is worse than it looks: the model's weak directions (an exit point sliding along
      its cable against its zero length, see ``docs/foundation.md``) and the elastic effects it
      absorbed make its lengths mutually inconsistent on the real machine by millimetres, which
      the cables answer with tension changes and position errors;
    - ``solver=<optimizer name>`` (``"issa"`` is the paper's): for every target, the correction
      dl'' minimising Phi (Eq. 25 with the first-order model of Eq. 22 plus the cables'
      internal-stretch inconsistency, see :class:`CorrectionProblem`), searched in [-max_correction, max_correction]^m
      with ``budget`` objective evaluations per target. With ``shift_fraction`` > 0 the optimiser
      works in shifted coordinates y = dl'' - o, o uniform in +-shift_fraction * max_correction
      per coordinate (drawn from ``optimizer_seed``): the optimum moves away from the origin, which
      exposes the centre bias of sparrow-type searches (see ``../shared/notes/ssa.md``).
      ``objective="paper"`` drops the internal-stretch term: Eq. 22/25 exactly as published.

    This layer sees the nominal commands, so it must be the innermost compensator.
    """

    def __init__(
        self,
        env: gym.Env,
        n_points: int = 50,
        points_mm: np.ndarray | None = None,
        points_seed: int = 2023,
        solver: str = "analytic",
        budget: int = DEFAULT_PER_POINT_BUDGET,
        optimizer_seed: int = 0,
        shift_fraction: float = 0.0,
        objective: str = "consistent",
        identify_kwargs: dict | None = None,
    ) -> None:
        if _has_command_layer(env):
            raise ValueError("GeometricCompensation must be the innermost compensator layer")
        super().__init__(env)
        if points_mm is None:
            if n_points < 1:
                raise ValueError(f"n_points must be >= 1, got {n_points}")
            points_mm = targets.workspace_points(
                n_points, seed=points_seed, anchors_mm=env.unwrapped.mechanism.anchors_mm
            )
        self.points_mm = np.asarray(points_mm, dtype=np.float64)
        self.solver = solver
        self.budget = int(budget)
        self.optimizer_seed = optimizer_seed
        self.shift_fraction = float(shift_fraction)
        if objective not in ("consistent", "paper"):
            raise ValueError(f"objective must be 'consistent' or 'paper', got {objective!r}")
        self.objective = objective
        self.identify_kwargs = dict(identify_kwargs or {})
        self.identification = None
        self.model = None
        self.optimization_results: list = []
        self._cache: dict = {}

    def calibrate(self, rig) -> None:
        base = self.env.unwrapped
        commands = base.nominal_command(self.points_mm)
        res = rig.execute(commands)
        lengths = base.mechanism.geometric_from_command(commands)
        seen = detected_rows(res)  # a camera dropout: the identification drops the row
        self.identification = rigid.identify_rigid(
            base.mechanism, lengths[seen], res.measured_mm[seen], **self.identify_kwargs
        )
        self.model = self.identification.model
        self._cache = {}

    def command_for(self, points_mm: np.ndarray) -> np.ndarray:
        if self.model is None:
            raise RuntimeError("GeometricCompensation: call reset() first (it calibrates on the rig)")
        mech = self.env.unwrapped.mechanism
        pts = np.atleast_2d(np.asarray(points_mm, dtype=np.float64))
        if self.solver == "analytic":
            return mech.command_from_geometric(consistent_lengths(self.model, mech.anchors_mm, pts))
        if self.solver == "ik":
            return mech.command_from_geometric(self.model.lengths_for(pts))
        key = pts.tobytes()
        if key not in self._cache:
            self._cache[key] = self._optimised_lengths(pts)
        return mech.command_from_geometric(self._cache[key])

    def per_point_problems(self, points_mm: np.ndarray) -> list[CorrectionProblem]:
        """The per-point problems of Eq. 21-25 on the identified model, one per target."""
        base = self.env.unwrapped
        weight = 1.0 if self.objective == "consistent" else 0.0
        return correction_problems(
            self.model, base.mechanism.anchors_mm, points_mm, base.max_correction_mm, weight
        )

    def _optimised_lengths(self, pts: np.ndarray) -> np.ndarray:
        import optimizers

        opt = optimizers.get(self.solver)
        problems = self.per_point_problems(pts)
        rng = np.random.default_rng(self.optimizer_seed)
        seeds = rng.integers(2**63 - 1, size=len(problems))
        out = np.empty((len(pts), self.env.unwrapped.mechanism.m))
        self.optimization_results = []
        bound = self.env.unwrapped.max_correction_mm
        shifts = rng.uniform(-1, 1, size=out.shape) * self.shift_fraction * bound
        for i, (prob, s) in enumerate(zip(problems, seeds)):
            shifted = prob.shifted(shifts[i])
            res = opt.minimize(shifted, shifted.bounds, self.budget, int(s))
            self.optimization_results.append(res)
            out[i] = prob.lengths_mm + res.x + shifts[i]
        return out


class CorrectionProblem:
    """Phi(dl'') for one target (Eq. 22, 25), batched over candidate corrections ``(k, m)``.

    Eq. 22 predicts the position error after a cable-length correction dl'' as e0 - J^+ dl''
    (``e0``: the identified model's predicted error of the uncorrected command, J^+ its
    pseudo-inverse at the target). On a redundant mechanism (m > 2) that leaves an (m - 2)-D null
    space of J^+: corrections that no rigid model sees but that stretch the cables against each
    other, so a real (elastic) machine answers them with tension changes, slack and position
    errors. Phi therefore adds that inconsistency, (I - J J^+) dl'' (mm of internal stretch), to
    Eq. 25's position error:

        Phi(dl'') = sqrt(||e0 - J^+ dl''||^2 + ||(I - J J^+) dl''||^2)

    whose unique minimiser is dl'' = J e0 with Phi = 0 (so optimisers are scored against a known
    optimum). ``residuals`` returns the (2 + m)-vector for least-squares solvers.
    ``consistency_weight=0`` gives the paper's objective exactly (Eq. 22, 25), minimised by the
    whole affine (m - 2)-D set J e0 + null(J^+).
    """

    def __init__(
        self,
        lengths_mm: np.ndarray,
        e0_mm: np.ndarray,
        J: np.ndarray,
        bound_mm: float,
        consistency_weight: float = 1.0,
    ):
        self.lengths_mm = lengths_mm
        self.e0_mm = e0_mm
        self.J = J
        self.Jp = kinematics.pseudo_inverse(J[None])[0]
        self.consistency_weight = float(consistency_weight)
        self.inconsistency = consistency_weight * (np.eye(J.shape[0]) - J @ self.Jp)
        m = lengths_mm.shape[0]
        self.bounds = np.tile([-bound_mm, bound_mm], (m, 1))

    @property
    def solution(self) -> np.ndarray:
        """The exact minimiser J e0."""
        return self.J @ self.e0_mm

    def residuals(self, X: np.ndarray) -> np.ndarray:
        X = np.atleast_2d(X)
        return np.concatenate([self.e0_mm[None, :] - X @ self.Jp.T, X @ self.inconsistency.T], axis=1)

    def __call__(self, X: np.ndarray) -> np.ndarray:
        r = self.residuals(X)
        return np.sqrt(np.einsum("ki,ki->k", r, r))

    def shifted(self, offset_mm: np.ndarray) -> CorrectionProblem:
        """The same problem in coordinates y = dl'' - o: Phi_o(y) = Phi(y + o), bounds moved by -o."""
        offset_mm = np.asarray(offset_mm, dtype=np.float64)
        if not np.any(offset_mm):
            return self
        return _ShiftedProblem(self, offset_mm)


class _ShiftedProblem(CorrectionProblem):
    def __init__(self, inner: CorrectionProblem, offset_mm: np.ndarray):
        self.__dict__.update(inner.__dict__)
        self.offset_mm = offset_mm
        self.bounds = inner.bounds - offset_mm[:, None]
        self._inner = inner

    @property
    def solution(self) -> np.ndarray:
        return self._inner.solution - self.offset_mm

    def residuals(self, X: np.ndarray) -> np.ndarray:
        return self._inner.residuals(np.atleast_2d(X) + self.offset_mm)


def consistent_lengths(model, anchors_mm, points_mm, tol_mm: float = 1e-10, max_iter: int = 30):
    """Geometric lengths l + J delta that put ``model``'s forward kinematics on the targets.

    l is the nominal inverse kinematics (``anchors_mm``), J the model's Jacobian at the target;
    the correction lies in the range of J (mutually consistent cable-length changes), the exact
    minimiser of :class:`CorrectionProblem`'s Phi without Eq. 22's linearisation. Solved for all
    points at once by the fixed-point iteration delta <- delta + (P_model - P), which converges
    because d P_model / d delta = -J_model^+ J ~ -I.
    """
    pts = np.atleast_2d(np.asarray(points_mm, dtype=np.float64))
    lengths = kinematics.inverse_kinematics(anchors_mm, pts)
    J = kinematics.jacobian(model.anchors_mm, pts)
    delta = np.zeros_like(pts)
    for _ in range(max_iter):
        corrected = lengths + np.einsum("nmi,ni->nm", J, delta)
        r = model.predict(corrected, P0_mm=pts) - pts
        delta += r
        if np.max(np.abs(r)) < tol_mm:
            return lengths + np.einsum("nmi,ni->nm", J, delta)
    raise RuntimeError(f"consistent_lengths: no convergence in {max_iter} iterations "
                       f"(residual {np.max(np.abs(r)):.3g} mm)")


def correction_problems(
    model, anchors_mm, points_mm, bound_mm, consistency_weight: float = 1.0
) -> list[CorrectionProblem]:
    """Build the per-target problems: nominal lengths, predicted error and J^+ of the model."""
    pts = np.atleast_2d(np.asarray(points_mm, dtype=np.float64))
    lengths = kinematics.inverse_kinematics(anchors_mm, pts)
    e0 = model.predict(lengths) - pts
    J = kinematics.jacobian(model.anchors_mm, pts)
    return [
        CorrectionProblem(lengths[i], e0[i], J[i], bound_mm, consistency_weight)
        for i in range(len(pts))
    ]


def path_order(targets_mm: np.ndarray, vertices_mm: np.ndarray, index: np.ndarray) -> np.ndarray:
    """A measuring order of grid vertices that walks the cells in the order the path visits them.

    Each vertex is keyed by the first target whose cell uses it, then by its projection on the
    path's direction of travel at that target, so the rig approaches the vertices moving roughly
    as it will along the trajectory (which matters when pulley friction makes it path-dependent).
    """
    n = len(targets_mm)
    first = np.full(len(vertices_mm), n, dtype=np.int64)
    np.minimum.at(first, index.reshape(-1), np.repeat(np.arange(n), index.shape[1]))
    travel = np.gradient(targets_mm, axis=0) if n > 1 else np.zeros_like(targets_mm)
    projection = np.einsum("ki,ki->k", vertices_mm, travel[first])
    return np.lexsort((projection, first))


class GridIDWCompensation(CommandLayer):
    """Cable-length-space grid interpolation compensation (Eq. 26-29) on top of the layer below.

    At the first reset on a rig it measures the vertices of the ``grid_mm`` square cells that
    contain the env's targets, commanded with the layer below's commands, and from then on adds the
    inverse-distance-weighted correction (Eq. 27-28, d_K = ||l_tK - l||^2, r = ``power``) to the
    layer below's command (Eq. 29). ``order="path"`` (default) measures the vertices cell by cell
    along the trajectory (:func:`path_order`), ``"raster"`` row by row; with pulley friction the
    order changes the friction state each vertex is measured in.
    """

    def __init__(
        self, env: gym.Env, grid_mm: float = 10.0, power: float = 1.0, order: str = "path"
    ) -> None:
        if not (np.isfinite(grid_mm) and grid_mm > 0):
            raise ValueError(f"grid_mm must be finite and > 0, got {grid_mm}")
        if order not in ("path", "raster"):
            raise ValueError(f"order must be 'path' or 'raster', got {order!r}")
        super().__init__(env)
        self.grid_mm = float(grid_mm)
        self.power = float(power)
        self.order = order
        self.interpolator: CableSpaceIDW | None = None

    def calibrate(self, rig) -> None:
        base = self.env.unwrapped
        vertices, index = targets.unique_vertices(base.targets_mm, self.grid_mm)
        if self.order == "path":
            vertices = vertices[path_order(base.targets_mm, vertices, index)]
        commands = self.inner_command_for(vertices)
        measured = rig.execute(commands).measured_mm
        # camera dropouts: re-measure the vertices it missed (a second pass in the same order,
        # so each is approached from the vertex measured before it), up to MAX_REMEASURE passes
        for _ in range(MAX_REMEASURE):
            missing = np.flatnonzero(~np.all(np.isfinite(measured), axis=1))
            if missing.size == 0:
                break
            measured[missing] = rig.execute(commands[missing]).measured_mm
        missing = np.flatnonzero(~np.all(np.isfinite(measured), axis=1))
        if missing.size:
            raise RuntimeError(f"GridIDWCompensation: the camera missed grid vertex "
                               f"{vertices[missing[0]].tolist()} {MAX_REMEASURE + 1} times")
        self.interpolator = CableSpaceIDW(
            base.mechanism.anchors_mm, self.grid_mm, vertices, measured, self.power
        )

    def command_for(self, points_mm: np.ndarray) -> np.ndarray:
        if self.interpolator is None:
            raise RuntimeError("GridIDWCompensation: call reset() first (it measures the grid)")
        mech = self.env.unwrapped.mechanism
        correction = mech.command_from_geometric(self.interpolator.correction_mm(points_mm))
        return self.inner_command_for(points_mm) + correction


__all__: Sequence[str] = [
    "CommandLayer",
    "CorrectionProblem",
    "GeometricCompensation",
    "GridIDWCompensation",
    "consistent_lengths",
    "correction_problems",
    "detected_rows",
]
