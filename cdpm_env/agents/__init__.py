"""Learning agents (Stable-Baselines3) trained on the compensation env.

``get(name)`` returns an :class:`~cdpm_env.agents.sb3.RLAgent` with the quick configuration of
``name`` (``"ppo"``, ``"sac"``, ``"td3"``, and sb3-contrib's ``"tqc"``, ``"crossq"``); its budget is env steps (``train(env,
total_timesteps, seed)``), each a rig measurement. Importing this package does not import torch.
"""

from __future__ import annotations

from typing import Any

from cdpm_env.agents.sb3 import ALGOS, DEFAULT_STEPS, QUICK_CONFIG, RLAgent


def available() -> list[str]:
    """Sorted names accepted by :func:`get`."""
    return sorted(ALGOS)


def get(name: str, **hyper: Any) -> RLAgent:
    """``RLAgent(name, **hyper)``; without ``hyper``, the quick configuration of ``name``."""
    if name not in ALGOS:
        raise KeyError(f"unknown agent {name!r}; available: {', '.join(available())}")
    return RLAgent(name, **(hyper or QUICK_CONFIG[name]))


__all__ = ["DEFAULT_STEPS", "QUICK_CONFIG", "RLAgent", "available", "get"]
