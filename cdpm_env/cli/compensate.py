"""``python -m cdpm_env.compensate identified.toml trajectory.csv --out commands.csv``

Direction-aware compensated drive lengths for a trajectory (``x_mm,y_mm`` in execution order,
executed from the home pose) on the model identified by ``python -m cdpm_env.calibrate``; the
output CSV is ``x_mm,y_mm,c1..cm``. The commands are those of
:func:`cdpm_env.compensation.elastostatic_layer.compensated_commands` (the same numbers as
:class:`cdpm_env.compensation.elastostatic_layer.ElastostaticCompensation`). Bad input: a message naming the file, line
and column on stderr, exit code 2, nothing written.
"""

from __future__ import annotations

import argparse
import sys

from cdpm_env.cli.rigfiles import (
    read_identified_toml,
    read_trajectory_csv,
    run_cli,
    write_commands_csv,
)
from cdpm_env.compensation.elastostatic_layer import TENSION_REFERENCES, compensated_commands
from cdpm_env.identify.elastostatic import DEFAULT_MIN_TENSION_N


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m cdpm_env.compensate",
                                description=__doc__.split("\n\n")[1])
    p.add_argument("identified_toml")
    p.add_argument("trajectory_csv")
    p.add_argument("--out", required=True, help="commands CSV to write")
    p.add_argument("--min-tension-N", type=float, default=DEFAULT_MIN_TENSION_N)
    p.add_argument("--tension-reference", choices=TENSION_REFERENCES, default="calibration")
    return p


def compensate_files(identified_toml, trajectory_csv, out, *, min_tension_N=DEFAULT_MIN_TENSION_N,
                     tension_reference="calibration"):
    """The CLI's work as a function: returns the commands (n, m)."""
    model, _ = read_identified_toml(identified_toml)
    targets = read_trajectory_csv(trajectory_csv, model.mechanism)
    commands = compensated_commands(model, targets, tension_reference=tension_reference,
                                    min_tension_N=min_tension_N)
    write_commands_csv(out, targets, commands)
    return commands


def main(argv=None) -> int:
    def work(args) -> str:
        cmds = compensate_files(args.identified_toml, args.trajectory_csv, args.out,
                                min_tension_N=args.min_tension_N,
                                tension_reference=args.tension_reference)
        return f"{cmds.shape[0]} compensated commands -> {args.out}"

    return run_cli("compensate", _parser(), argv, work)


if __name__ == "__main__":
    sys.exit(main())
