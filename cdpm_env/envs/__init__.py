"""Gymnasium environments of the compensation task."""

from cdpm_env.envs.compensation import CompensationEnv, make_compensation_env

__all__ = ["CompensationEnv", "make_compensation_env"]
