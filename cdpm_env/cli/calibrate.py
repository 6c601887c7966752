"""``python -m cdpm_env.calibrate rig.toml measured.csv --out identified.toml``

Identify the elastostatic model (:func:`cdpm_env.identify.elastostatic.identify_elastostatic`) of a real
(or simulated) rig from measured positions. ``rig.toml`` describes the nominal mechanism,
``measured.csv`` the commands in execution order (from the home pose, as after a reset) and the
measured positions (formats: :mod:`cdpm_env.cli.rigfiles`, ``docs/beyond_paper.md``). The output TOML
holds ``[mechanism]`` as given, ``[identified]``, ``[uncertainty]`` (standard deviations) and
``[identifiability]``. Bad input: a message naming the file, line and column on stderr, exit
code 2, nothing written.
"""

from __future__ import annotations

import argparse
import sys

from cdpm_env.cli.rigfiles import (
    atomic_write_text,
    identified_toml_text,
    read_measured_csv,
    read_rig_toml,
    run_cli,
)
from cdpm_env.identify.elastostatic import DEFAULT_FIT, GROUPS, ParameterMap
from cdpm_env.identify.heldout import CANDIDATES, select_model

DEFAULT_NOISE_SIGMA_MM = 0.16


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m cdpm_env.calibrate", description=__doc__.split("\n\n")[1])
    p.add_argument("rig_toml")
    p.add_argument("measured_csv")
    p.add_argument("--out", required=True, help="identified TOML to write")
    p.add_argument("--noise-sigma-mm", type=float, default=None,
                   help="camera noise per axis (default: [sensor] of rig.toml, else 0.16)")
    p.add_argument("--fit", default=",".join(DEFAULT_FIT),
                   help=f"comma-separated groups from {list(GROUPS)}")
    return p


def calibrate_files(rig_toml, measured_csv, out, *, noise_sigma_mm=None, fit=DEFAULT_FIT):
    """The CLI's work as a function: returns the identification (raises RigIOError/ValueError)."""
    return calibrate_files_checked(rig_toml, measured_csv, out, noise_sigma_mm=noise_sigma_mm,
                                   fit=fit)[0]


def calibrate_files_checked(rig_toml, measured_csv, out, *, noise_sigma_mm=None, fit=DEFAULT_FIT):
    """:func:`calibrate_files` that also returns the held-out self-check
    (:class:`cdpm_env.identify.heldout.HeldoutCheck`)."""
    rig = read_rig_toml(rig_toml)
    fit = tuple(fit)
    k = ParameterMap.build(rig.mechanism.m, fit).G.shape[1]
    data = read_measured_csv(measured_csv, rig.mechanism, min_rows=(k + 1) // 2)
    sigma = noise_sigma_mm if noise_sigma_mm is not None else (
        rig.noise_sigma_mm if rig.noise_sigma_mm else DEFAULT_NOISE_SIGMA_MM)
    # the pipeline of `best`: model selection over the wider models, held-out self-check
    candidates = (fit,) + tuple(c for c in CANDIDATES[1:] if set(c) > set(fit))
    sel = select_model(rig.mechanism, data.commands_mm, data.measured_mm, candidates=candidates,
                       noise_sigma_mm=sigma, pulley_radius_mm=rig.pulley_radius_mm)
    ident = sel.identification
    atomic_write_text(out, identified_toml_text(rig, ident)
                      + f"\n# {sel.check.message}\n# selected fit: {','.join(ident.fit)}\n")
    return ident, sel.check


def main(argv=None) -> int:
    def work(args) -> str:
        fit = tuple(s.strip() for s in args.fit.split(",") if s.strip())
        ident, check = calibrate_files_checked(args.rig_toml, args.measured_csv, args.out,
                                               noise_sigma_mm=args.noise_sigma_mm, fit=fit)
        return (f"identified {len(ident.x)} parameters from {ident.n_measurements} measurements: "
                f"rms residual {ident.rms_residual_mm:.4f} mm, condition number "
                f"{ident.condition_number:.3g}, {len(ident.weak)} weak combination(s), fit "
                f"{','.join(ident.fit)}; {check.message} -> {args.out}")

    return run_cli("calibrate", _parser(), argv, work)


if __name__ == "__main__":
    sys.exit(main())
