"""Cells for the fault-injection tests of issue #11 (importable by spawned and Dask workers).

Each cell is a real, deterministic computation (a sum of a seeded random vector) that first
sleeps ``sleep_s`` and records the pid of the process that ran it in ``<pid_dir>/<pid>``.
``die_once``: the cell kills its own process (SIGKILL) the first time it runs (marker file), as a
worker killed mid-sweep.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import time
from pathlib import Path

import numpy as np


@dataclasses.dataclass(frozen=True)
class SleepSpec:
    i: int
    sleep_s: float
    pid_dir: str
    die_once: str = ""  # a marker path: kill the worker on the first run

    def key(self) -> str:
        return f"cell{self.i:04d}x{int(self.sleep_s * 1000)}" + ("d" if self.die_once else "")


def expected(i: int) -> float:
    return float(np.random.default_rng(i).standard_normal(100).sum())


def sleep_cell(spec: SleepSpec) -> dict:
    Path(spec.pid_dir, str(os.getpid())).touch()
    if spec.die_once and not os.path.exists(spec.die_once):
        Path(spec.die_once).touch()
        time.sleep(spec.sleep_s)  # the results of the cells before it reach the parent first
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(spec.sleep_s)
    return {"i": spec.i, "value": expected(spec.i)}
