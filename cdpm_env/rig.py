"""Stable import path of :mod:`cdpm_env.sim.rig` (DESIGN.md's public surface): the same module object."""

import importlib
import sys

sys.modules[__name__] = importlib.import_module("cdpm_env.sim.rig")
