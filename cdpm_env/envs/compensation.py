"""The compensation task as a Gymnasium environment.

An episode walks the targets of a trajectory, one step per target. At each step the agent (or an
optimiser, or a compensator wrapper) adds a bounded correction to the cable lengths that the
controller computes from the nominal geometry (inverse kinematics, Eq. 1, plus the pretension
rule); the simulated rig executes the command and its vision sensor measures where the end-effector
went. The reward is minus the measured position error in mm.

Seeds. ``rig_seed`` fixes the hidden machine (exit-point and zero-length errors, ...) for the
life of the env, which is what optimisers and agents learn; the seed given to ``reset`` then only
seeds the sensor noise. With ``rig_seed=None`` a ``reset(seed=s)`` with an explicit seed draws a
new machine from ``s`` (truth and noise both derived from ``s``) and a ``reset()`` without a seed
keeps the machine and continues its noise stream.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from cdpm_env.model import kinematics
from cdpm_env.sim.rig import Rig
from cdpm_env.sim.scenario import load_scenario
from cdpm_env.task import targets

OBS_ERROR_SCALE_MM = 10.0
OBS_ERROR_BOUND = 100.0


def resolve_trajectory(trajectory: Any, static_seed: int = 0) -> np.ndarray:
    """Targets ``(n, 2)`` mm: ``"line"`` (ISO 9283 P2P3), ``"circle"`` (Section 3.2.2),
    ``"static"`` (50 seeded points in the 520 mm test square), ``"workspace"`` (50 seeded points in
    the workspace, as the paper's Section 4.3) or an ``(n, 2)`` array."""
    if isinstance(trajectory, str):
        if trajectory == "static":
            return targets.static_points(50, seed=static_seed)
        if trajectory == "workspace":
            return targets.workspace_points(50, seed=static_seed)
        return targets.named(trajectory)
    pts = np.array(trajectory, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 1:
        raise ValueError(f"trajectory must be a name or an (n, 2) array, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        row = int(np.argwhere(~np.isfinite(pts))[0, 0])
        raise ValueError(f"trajectory row {row} is not finite: {pts[row].tolist()}")
    return pts


class CompensationEnv(gym.Env):
    """Cable-length compensation on a simulated CDPM rig (quasi-static or pymunk fidelity).

    Observation (float32): [target / half frame size (2), nominal cable lengths / frame diagonal (m),
    last measured error / 10 mm (2), fraction of the episode done (1)].
    Action (float32, [-1, 1]^m): the correction of the geometric cable lengths, in units of
    ``max_correction_mm``. Out-of-range actions are clipped and ``info["action_clipped"]`` says so;
    NaN or inf actions raise ``ValueError``.
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        scenario: Any = "li2023",
        trajectory: Any = "line",
        max_correction_mm: float = 15.0,
        render_mode: str | None = None,
        rig_seed: int | None = None,
        fidelity: str = "quasi_static",
        static_seed: int = 0,
        control_period_s: float = 0.05,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        if not (np.isfinite(max_correction_mm) and max_correction_mm > 0):
            raise ValueError(f"max_correction_mm must be finite and > 0, got {max_correction_mm}")
        self.scenario = load_scenario(scenario)
        self.mechanism = self.scenario.mechanism
        self.targets_mm = resolve_trajectory(trajectory, static_seed)
        outside = ~self.mechanism.contains(self.targets_mm, margin_mm=1.0)
        if np.any(outside):
            row = int(np.flatnonzero(outside)[0])
            raise ValueError(
                f"trajectory row {row} {self.targets_mm[row].tolist()} lies outside the workspace "
                f"(the exit points' convex hull)"
            )
        self.max_correction_mm = float(max_correction_mm)
        self.render_mode = render_mode
        self.rig_seed = rig_seed
        self.fidelity = fidelity
        self.control_period_s = float(control_period_s)

        m = self.mechanism.m
        anchors = self.mechanism.anchors_mm
        lo, hi = anchors.min(axis=0), anchors.max(axis=0)
        self._centre_mm = (lo + hi) / 2
        self._half_size_mm = (hi - lo) / 2
        self._diagonal_mm = float(np.hypot(*(hi - lo)))
        self.nominal_lengths_mm = kinematics.inverse_kinematics(anchors, self.targets_mm)
        self.nominal_commands_mm = self.mechanism.command_from_geometric(self.nominal_lengths_mm)
        # corrections installed by compensator wrappers (GeometricCompensation, GridIDWCompensation)
        self.feedforward_mm = np.zeros_like(self.nominal_commands_mm)

        self.action_space = spaces.Box(-1.0, 1.0, shape=(m,), dtype=np.float32)
        n_obs = 2 + m + 2 + 1
        high = np.full(n_obs, OBS_ERROR_BOUND, dtype=np.float32)
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)

        self.rig: Rig | None = None
        if rig_seed is not None:
            self.rig = self._make_rig(rig_seed)
        self._k = 0
        self._last_error_xy = np.zeros(2)
        self._last_detected_error = 0.0
        self._path_true: list[np.ndarray] = []
        self._last_result = None

    # --- the controller's side -------------------------------------------------------------
    def nominal_command(self, points_mm: np.ndarray) -> np.ndarray:
        """Drive lengths the controller computes from the nominal model (Eq. 1 + pretension rule)."""
        return self.mechanism.nominal_command(points_mm)

    def command_for(self, points_mm: np.ndarray) -> np.ndarray:
        """The bottom of the compensator chain: the uncompensated command."""
        return self.nominal_command(points_mm)

    # --- gymnasium API ---------------------------------------------------------------------
    def _make_rig(self, seed: int) -> Rig:
        return Rig(self.scenario, truth_seed=seed, fidelity=self.fidelity,
                   control_period_s=self.control_period_s)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if self.rig_seed is None and (seed is not None or self.rig is None):
            rig_seed = int(self.np_random.integers(2**63 - 1)) if seed is None else seed
            self.rig = self._make_rig(rig_seed)
        else:
            self.rig.reseed_noise(int(self.np_random.integers(2**63 - 1)))
        self.rig.reset()
        self._k = 0
        self._last_error_xy = np.zeros(2)
        self._last_detected_error = 0.0
        self._path_true = []
        self._last_result = None
        return self._observation(), {"measurements": self.rig.measurements}

    def _observation(self) -> np.ndarray:
        k = min(self._k, len(self.targets_mm) - 1)
        target = (self.targets_mm[k] - self._centre_mm) / self._half_size_mm
        lengths = self.nominal_lengths_mm[k] / self._diagonal_mm
        err = np.clip(self._last_error_xy / OBS_ERROR_SCALE_MM, -OBS_ERROR_BOUND, OBS_ERROR_BOUND)
        progress = self._k / len(self.targets_mm)
        return np.concatenate([target, lengths, err, [progress]]).astype(np.float32)

    def step(self, action):
        if self.rig is None:
            raise RuntimeError("call reset() before step()")
        if self._k >= len(self.targets_mm):
            raise RuntimeError("the episode is over (all targets visited): call reset()")
        # check the shape before any reshape: a (2, 2) or (1, 4) action must not be silently
        # flattened into m cable corrections
        if np.shape(action) != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {np.shape(action)}")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action has non-finite entries at {np.flatnonzero(~np.isfinite(a)).tolist()}")
        clipped = bool(np.any(np.abs(a) > 1.0))
        a = np.clip(a, -1.0, 1.0)
        k = self._k
        target = self.targets_mm[k]
        correction_mm = self.mechanism.command_from_geometric(a * self.max_correction_mm)
        command = self.nominal_commands_mm[k] + self.feedforward_mm[k] + correction_mm
        res = self.rig.execute(command[None, :])
        self._last_result = res
        position = res.position_mm[0]
        measured = res.measured_mm[0]
        detected = bool(np.all(np.isfinite(measured)))
        err_xy = measured - target
        true_xy = position - target
        if detected:
            self._last_error_xy = err_xy
            self._last_detected_error = float(np.hypot(*err_xy))
        self._path_true.append(position.copy())
        self._k += 1
        # a camera dropout: the error is unknown (NaN in info); the observation keeps the last
        # detected error and the reward is minus that error (carried forward, never NaN)
        error = float(np.hypot(*err_xy)) if detected else float("nan")
        reward = -error if detected else -self._last_detected_error
        terminated = self._k >= len(self.targets_mm) or not bool(res.ok[0])
        info = {
            "target_mm": target.copy(),
            "command_mm": command.copy(),
            "position_mm": position.copy(),
            "measured_mm": measured.copy(),
            "error_mm": error,
            "true_error_mm": float(np.hypot(*true_xy)),
            "error_xy_mm": err_xy.copy(),
            "true_error_xy_mm": true_xy.copy(),
            "tensions_N": res.tensions_N[0].copy(),
            "slack": res.slack[0].copy(),
            "measurements": int(self.rig.measurements),
            "action_clipped": clipped,
            "step": k,
            "ok": bool(res.ok[0]),
            "detected": detected,
        }
        if not res.ok[0]:
            info["fault"] = res.messages[0]
        return self._observation(), reward, terminated, False, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from cdpm_env.sim import render

        res = self._last_result
        if res is None:
            position = np.zeros(2)
            tensions = np.zeros(self.mechanism.m)
            slack = np.zeros(self.mechanism.m, dtype=bool)
        else:
            position, tensions, slack = res.position_mm[0], res.tensions_N[0], res.slack[0]
        actual = np.array(self._path_true).reshape(-1, 2)
        return render.render_rgb(
            anchors_mm=self.mechanism.anchors_mm,
            position_mm=position,
            tensions_N=tensions,
            slack=slack,
            commanded_path_mm=self.targets_mm,
            actual_path_mm=actual,
        )

    def close(self):
        self._last_result = None


def make_compensation_env(**kwargs) -> gym.Env:
    """Registered entry point: the env under a TimeLimit of exactly its number of targets."""
    env = CompensationEnv(**kwargs)
    return gym.wrappers.TimeLimit(env, max_episode_steps=len(env.targets_mm))
