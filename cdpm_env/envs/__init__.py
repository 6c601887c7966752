"""Gymnasium environments of the compensation task."""

from cdpm_env.envs.compensation import (
    CompensationEnv,
    EpisodeTimeLimit,
    make_compensation_env,
    make_dynamic_compensation_env,
)

__all__ = ["CompensationEnv", "EpisodeTimeLimit", "make_compensation_env",
           "make_dynamic_compensation_env"]
