"""Single-env step throughput of the compensation envs, with Gymnasium's Pendulum-v1 as reference.

    python -m benchmarks.bench_envs [--steps 5000] [--repeats 3]

Each env is made with ``gymnasium.make`` (so through the TimeLimit, OrderEnforcing and
PassiveEnvChecker wrappers a user gets), on a fixed rig, and stepped with uniform random actions
drawn beforehand (``default_rng(0)``), resetting at every episode end; the reset time is included.
Reports the best of ``--repeats`` runs in steps per second, the CPU time per step
(``time.process_time``) and the ratio to Pendulum-v1 measured in the same run (on a shared
machine only the ratio means something; the load average is printed). Goals (issue #14):
Compensation-v0 >= 5,000 steps/s, CompensationDynamic-v0 >= 1,000 steps/s, i.e. 0.16 and 0.033
of Pendulum-v1's 30,471 steps/s in the issue's run.
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import numpy as np

import cdpm_env  # noqa: F401  (registers the ids)

CASES = (
    ("Pendulum-v1", {}),
    ("cdpm_env/Compensation-v0", {"rig_seed": 0}),
    ("cdpm_env/Compensation-v0", {"rig_seed": 0, "trajectory": "random"}),
    ("cdpm_env/CompensationDynamic-v0", {"rig_seed": 0}),
    ("cdpm_env/CompensationDynamic-v0", {"rig_seed": 0, "dynamic_mode": "run"}),
)


def steps_per_s(env_id: str, kwargs: dict, steps: int, repeats: int) -> tuple[float, float]:
    env = gym.make(env_id, **kwargs)
    actions = np.random.default_rng(0).uniform(
        env.action_space.low, env.action_space.high, size=(steps, *env.action_space.shape)
    ).astype(np.float32)
    best = 0.0
    cpu = float("inf")
    for _ in range(repeats):
        env.reset(seed=0)
        t0 = time.perf_counter()
        c0 = time.process_time()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()
        best = max(best, steps / (time.perf_counter() - t0))
        cpu = min(cpu, (time.process_time() - c0) / steps)
    return best, cpu


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    print(f"load average {os.getloadavg()[0]:.1f} (2 cores shared)")
    ref = None
    for env_id, kwargs in CASES:
        n = args.steps if "Dynamic" not in env_id else max(1, args.steps // 5)
        rate, cpu = steps_per_s(env_id, kwargs, n, args.repeats)
        ref = rate if ref is None else ref
        extra = "".join(f" {k}={v}" for k, v in kwargs.items())
        print(f"{env_id}{extra}: {rate:,.0f} steps/s ({rate / ref:.4f} x Pendulum-v1), "
              f"{cpu * 1e3:.3f} ms CPU per step")
    print(f"load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
