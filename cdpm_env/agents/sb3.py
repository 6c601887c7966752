"""Stable-Baselines3 agents (PPO, SAC, TD3) trained on the compensation env.

An RL method does not minimise a batch objective: it learns a policy on the env, one rig (fixed by
the env's ``rig_seed``), with a budget of **environment steps** (every step is one rig
measurement). The trained deterministic policy then gives the correction for each target::

    from cdpm_env.envs import CompensationEnv
    from cdpm_env.agents.sb3 import DEFAULT_STEPS, QUICK_CONFIG, RLAgent

    env = CompensationEnv(scenario="li2023", trajectory="line", rig_seed=0)
    agent = RLAgent("ppo", **QUICK_CONFIG["ppo"])
    result = agent.train(env, total_timesteps=DEFAULT_STEPS["ppo"], seed=0)
    actions, infos = agent.corrections(env, seed=0)   # (n_targets, m) float32 in [-1, 1]

The agents are not black-box optimisers and are not in ``optimizers``' registry; they have their
own, :func:`cdpm_env.agents.get` (an :class:`RLAgent` with the quick configuration) and
:func:`cdpm_env.agents.available`, with the same conventions: a caller-given int seed, a budget
(here env steps) and a result with a best-so-far history. ``import cdpm_env.agents`` does not
import stable_baselines3 or torch: they are imported when an agent is trained.

Seeds. ``train(..., seed=s)`` passes ``s`` to SB3 (``seed=s``), which seeds the env's first
``reset`` and the action space, and **seeds the global RNGs of ``random``, ``numpy.random`` and
``torch``** (``stable_baselines3.common.utils.set_random_seed``); SB3 then draws its exploration noise,
minibatch order and network initialisation from those global streams. Training is therefore
bit-identical for the same seed on the same machine and torch build, as long as nothing else in the
process draws from those global streams while ``train`` runs (no two trainings concurrently in
threads of one process). ``train`` saves the three global RNG states before and restores them
after, so code around it sees its own global streams unchanged. CPU only (``device="cpu"``).
"""

from __future__ import annotations

import contextlib
import random
import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

ALGOS = ("ppo", "sac", "td3")

#: Tiny configurations for tests: a few seconds per thousand steps.
TINY_CONFIG: dict[str, dict[str, Any]] = {
    "ppo": {"n_steps": 64, "batch_size": 32, "n_epochs": 4, "net_arch": [32, 32],
            "learning_rate": 1e-3, "gamma": 0.5, "log_std_init": -1.5},
    "sac": {"learning_starts": 50, "buffer_size": 2_000, "batch_size": 32, "train_freq": 1,
            "net_arch": [32, 32], "learning_rate": 1e-3, "gamma": 0.5},
    "td3": {"learning_starts": 50, "buffer_size": 2_000, "batch_size": 32, "train_freq": 1,
            "net_arch": [32, 32], "learning_rate": 1e-3, "gamma": 0.5,
            "action_noise_sigma": 0.1},
}

#: Configurations of ``experiments.compare``: ``RLAgent(algo, **QUICK_CONFIG[algo])`` trained for
#: ``DEFAULT_STEPS[algo]`` env steps takes <= ~20 s on the 2-core development machine (measured, see
#: docs/optimizers.md). The task is close to a contextual bandit (a correction acts on the step it is
#: given, apart from the friction hysteresis it leaves), hence the short horizon ``gamma``; a small
#: initial exploration (``log_std_init``, ``action_noise_sigma``) because the corrections needed are a
#: few mm, i.e. a few tenths of the action range.
QUICK_CONFIG: dict[str, dict[str, Any]] = {
    "ppo": {"n_steps": 500, "batch_size": 100, "n_epochs": 10, "learning_rate": 1e-3,
            "gamma": 0.5, "gae_lambda": 0.9, "net_arch": [64, 64], "log_std_init": -1.5},
    "sac": {"learning_starts": 200, "buffer_size": 20_000, "batch_size": 64, "train_freq": 1,
            "learning_rate": 1e-3, "gamma": 0.5, "net_arch": [64, 64]},
    "td3": {"learning_starts": 200, "buffer_size": 20_000, "batch_size": 64, "train_freq": 1,
            "learning_rate": 1e-3, "gamma": 0.5, "net_arch": [64, 64],
            "action_noise_sigma": 0.1},
}

#: Env steps of one quick training (``experiments.compare`` uses them unless told otherwise).
DEFAULT_STEPS: dict[str, int] = {"ppo": 12_000, "sac": 4_000, "td3": 5_000}

def _sb3_class(algo: str):
    import stable_baselines3

    return {"ppo": stable_baselines3.PPO, "sac": stable_baselines3.SAC,
            "td3": stable_baselines3.TD3}[algo]


def _check_algo(algo: str) -> str:
    if algo not in ALGOS:
        raise ValueError(f"algo: expected one of {', '.join(ALGOS)}, got {algo!r}")
    return algo


def _check_steps(total_timesteps) -> int:
    if isinstance(total_timesteps, (bool, np.bool_)) or not isinstance(
            total_timesteps, (int, np.integer)):
        raise TypeError(f"total_timesteps: expected an integer number of env steps, "
                         f"got {total_timesteps!r}")
    if total_timesteps < 1:
        raise ValueError(f"total_timesteps: must be >= 1, got {total_timesteps}")
    return int(total_timesteps)


def _check_seed(seed) -> int:
    if seed is None:
        raise ValueError("seed: pass an int (no time-based seeding)")
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed: expected an int (SB3 seeds with an int; no time-based seeding), "
                         f"got {seed!r}")
    if seed < 0:
        raise ValueError(f"seed: must be >= 0, got {seed}")
    return int(seed)


@contextlib.contextmanager
def _torch_session(threads: int):
    """Run with ``threads`` torch threads; restore the thread count and the global ``random``,
    ``numpy.random`` and ``torch`` RNG states (which SB3 reseeds) afterwards."""
    import torch

    states = random.getstate(), np.random.get_state(), torch.get_rng_state()
    old_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(old_threads)
        random.setstate(states[0])
        np.random.set_state(states[1])
        torch.set_rng_state(states[2])


# --------------------------------------------------------------------------------- results


@dataclass(frozen=True)
class TrainResult:
    """Outcome of :meth:`RLAgent.train`.

    Attributes
    ----------
    algo, seed : what was trained, with which seed.
    steps : env steps taken (== the budget ``total_timesteps``, exactly).
    episode_rewards : (E,) return (sum of rewards = minus the sum of measured errors, mm) of every
        *completed* training episode, in order; a last, partial episode is not included.
    episode_lengths : (E,) steps of those episodes.
    episode_mean_error_mm : (E,) mean measured error over each episode's steps (the learning curve).
    wall_s : wall time of the training (model construction + learning), s.
    """

    algo: str
    seed: int
    steps: int
    episode_rewards: np.ndarray = field(repr=False)
    episode_lengths: np.ndarray = field(repr=False)
    episode_mean_error_mm: np.ndarray = field(repr=False)
    wall_s: float

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.wall_s if self.wall_s > 0 else float("inf")


class Corrections(NamedTuple):
    """One deterministic-policy episode: ``actions, infos = agent.corrections(env)``.

    ``actions`` (n, m) float32 in [-1, 1] (the env's normalised cable-length corrections, one row per
    step taken: n = number of targets unless the rig faulted and ended the episode early);
    ``infos`` the env's ``info`` dict of each step.
    """

    actions: np.ndarray
    infos: tuple

    @property
    def error_mm(self) -> np.ndarray:
        """(n,) measured error of each step."""
        return np.array([i["error_mm"] for i in self.infos], dtype=np.float64)

    @property
    def true_error_mm(self) -> np.ndarray:
        """(n,) true error of each step."""
        return np.array([i["true_error_mm"] for i in self.infos], dtype=np.float64)


# --------------------------------------------------------------------------------- wrappers


def _recorder_class():
    import gymnasium as gym

    class _Recorder(gym.Wrapper):
        """Counts env steps and records per-episode returns, lengths and mean errors."""

        def __init__(self, env):
            super().__init__(env)
            self.steps = 0
            self.returns: list[float] = []
            self.lengths: list[int] = []
            self.mean_errors: list[float] = []
            self._ret = 0.0
            self._len = 0
            self._err = 0.0

        def reset(self, **kwargs):
            self._ret, self._len, self._err = 0.0, 0, 0.0
            return self.env.reset(**kwargs)

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            self.steps += 1
            self._ret += float(reward)
            self._len += 1
            self._err += float(info.get("error_mm", -float(reward)))
            if terminated or truncated:
                self.returns.append(self._ret)
                self.lengths.append(self._len)
                self.mean_errors.append(self._err / self._len)
            return obs, reward, terminated, truncated, info

    return _Recorder


def _stop_at_class():
    from stable_baselines3.common.callbacks import BaseCallback

    class _StopAt(BaseCallback):
        """Stops learning as soon as ``budget`` env steps have been taken."""

        def __init__(self, budget: int):
            super().__init__()
            self.budget = budget

        def _on_step(self) -> bool:
            return self.num_timesteps < self.budget

    return _StopAt


# ------------------------------------------------------------------------------------ agent


class RLAgent:
    """A Stable-Baselines3 ``algo`` ("ppo", "sac" or "td3") with its hyperparameters.

    ``hyper`` are SB3 constructor keywords (``n_steps``, ``batch_size``, ``learning_rate``,
    ``gamma``, ``buffer_size``, ``learning_starts``, ``train_freq``, ...), plus these shortcuts:
    ``net_arch`` (hidden layer sizes, into ``policy_kwargs``), ``log_std_init`` (PPO's initial
    log standard deviation, into ``policy_kwargs``), ``action_noise_sigma`` (SAC/TD3: Gaussian
    exploration noise of that standard deviation on every action coordinate), ``policy``
    (default ``"MlpPolicy"``), ``torch_threads`` (default 1: torch's intra-op threads during
    :meth:`train` and :meth:`corrections`, restored afterwards; these small networks run several times faster
    on one thread than on two, and much faster when other processes share the cores).
    ``device`` is always ``"cpu"``; ``seed`` is given to :meth:`train`.
    """

    def __init__(self, algo: str, **hyper: Any) -> None:
        self.algo = _check_algo(algo)
        for key in ("seed", "env"):
            if key in hyper:
                raise TypeError(f"{key}: pass it to train(), not to RLAgent()")
        device = hyper.pop("device", "cpu")
        if str(device) != "cpu":
            raise ValueError(f"device: only 'cpu' is supported, got {device!r}")
        if self.algo == "ppo" and "action_noise_sigma" in hyper:
            raise ValueError("action_noise_sigma: PPO explores with its own policy noise "
                             "(use log_std_init)")
        threads = hyper.pop("torch_threads", 1)
        if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
            raise ValueError(f"torch_threads: expected an int >= 1, got {threads!r}")
        self.torch_threads = int(threads)
        self.hyper = dict(hyper)
        self.model = None  # the SB3 model after train()
        self._env_config: dict[str, Any] | None = None

    def __repr__(self) -> str:
        return f"RLAgent({self.algo!r}, torch_threads={self.torch_threads}, **{self.hyper!r})"

    def _build(self, vec_env, seed: int):
        hyper = dict(self.hyper)
        policy = hyper.pop("policy", "MlpPolicy")
        policy_kwargs = dict(hyper.pop("policy_kwargs", None) or {})
        if "net_arch" in hyper:
            policy_kwargs["net_arch"] = list(hyper.pop("net_arch"))
        if "log_std_init" in hyper:
            policy_kwargs["log_std_init"] = float(hyper.pop("log_std_init"))
        sigma = hyper.pop("action_noise_sigma", None)
        if sigma is not None:
            from stable_baselines3.common.noise import NormalActionNoise

            m = vec_env.action_space.shape[0]
            hyper["action_noise"] = NormalActionNoise(np.zeros(m), np.full(m, float(sigma)))
        return _sb3_class(self.algo)(policy, vec_env, seed=seed, device="cpu", verbose=0,
                                     policy_kwargs=policy_kwargs or None, **hyper)

    def train(self, env, total_timesteps: int, seed: int) -> TrainResult:
        """Train a fresh model for exactly ``total_timesteps`` env steps, seeded by ``seed``.

        ``env`` is a Gymnasium env (used as is: training leaves it mid-episode, reset it before
        use) or a zero-argument callable returning one. PPO learns on full rollouts of ``n_steps``;
        if the budget is not a multiple of ``n_steps``, the remaining steps are taken (and counted)
        but not learnt from. SAC/TD3: the last step of the budget is taken but not stored.
        """
        import gymnasium as gym
        from stable_baselines3.common.vec_env import DummyVecEnv

        budget = _check_steps(total_timesteps)
        seed = _check_seed(seed)
        if not isinstance(env, gym.Env):
            if not callable(env):
                raise TypeError(f"env: expected a gymnasium.Env or a callable returning one, "
                                f"got {type(env).__name__}")
            env = env()
            if not isinstance(env, gym.Env):
                raise TypeError(f"env: the factory returned {type(env).__name__}, not a gymnasium.Env")
        self._env_config = _env_config(env)
        recorder = _recorder_class()(env)
        stop = _stop_at_class()(budget)
        t0 = time.perf_counter()
        with _torch_session(self.torch_threads):
            vec_env = DummyVecEnv([lambda: recorder])
            model = self._build(vec_env, seed)
            if self.algo == "ppo":
                full = budget - budget % model.n_steps
                if full:
                    model.learn(total_timesteps=full)
                if budget > full:
                    model.learn(total_timesteps=budget - full, callback=stop,
                                reset_num_timesteps=full == 0)
            else:
                model.learn(total_timesteps=budget, callback=stop)
        wall = time.perf_counter() - t0
        if recorder.steps != budget:  # pragma: no cover - guarded by the callback
            raise RuntimeError(f"took {recorder.steps} env steps for a budget of {budget}")
        self.model = model
        return TrainResult(
            algo=self.algo, seed=seed, steps=recorder.steps,
            episode_rewards=np.array(recorder.returns, dtype=np.float64),
            episode_lengths=np.array(recorder.lengths, dtype=np.int64),
            episode_mean_error_mm=np.array(recorder.mean_errors, dtype=np.float64),
            wall_s=wall,
        )

    def _require_model(self):
        if self.model is None:
            raise RuntimeError("train() the agent first")
        return self.model

    def act(self, obs) -> np.ndarray:
        """Deterministic action (m,) float32 in [-1, 1] for one observation."""
        action, _ = self._require_model().predict(np.asarray(obs, dtype=np.float32),
                                                  deterministic=True)
        return np.asarray(action, dtype=np.float32).reshape(-1)

    def corrections(self, env_or_targets, seed: int = 0) -> Corrections:
        """Run the deterministic policy over one fresh episode; return its actions and infos.

        ``env_or_targets``: an env (reset with ``seed``, then stepped with the policy's actions
        until it terminates or truncates), or an ``(n, 2)`` array of targets in mm, which is run on
        a plain :class:`~cdpm_env.envs.CompensationEnv` of the training env's scenario, rig seed,
        ``max_correction_mm`` and fidelity (compensator wrappers of the training env are not
        reproduced: pass the wrapped env for that).
        """
        self._require_model()
        seed = _check_seed(seed)
        env = env_or_targets
        import gymnasium as gym

        if not isinstance(env, gym.Env):
            env = self._env_for_targets(env)
        obs, _ = env.reset(seed=seed)
        actions, infos = [], []
        done = False
        with _torch_session(self.torch_threads):
            while not done:
                a = self.act(obs)
                obs, _, terminated, truncated, info = env.step(a)
                actions.append(a)
                infos.append(info)
                done = terminated or truncated
        return Corrections(np.array(actions, dtype=np.float32), tuple(infos))

    def _env_for_targets(self, targets):
        from cdpm_env.envs.compensation import CompensationEnv

        cfg = self._env_config
        if cfg is None:
            raise ValueError("targets: the training env was not a CompensationEnv; pass an env")
        if cfg["rig_seed"] is None:
            raise ValueError("targets: the training env had rig_seed=None (a new rig per reset); "
                             "pass an env")
        return CompensationEnv(trajectory=np.asarray(targets, dtype=np.float64), **cfg)


def _env_config(env) -> dict[str, Any] | None:
    from cdpm_env.envs.compensation import CompensationEnv

    base = env.unwrapped
    if not isinstance(base, CompensationEnv):
        return None
    return {"scenario": base.scenario, "rig_seed": base.rig_seed,
            "max_correction_mm": base.max_correction_mm, "fidelity": base.fidelity,
            "control_period_s": base.control_period_s}


__all__ = ["ALGOS", "DEFAULT_STEPS", "QUICK_CONFIG", "TINY_CONFIG", "Corrections", "RLAgent",
           "TrainResult"]
