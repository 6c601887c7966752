"""``python -m cdpm_env.calibrate``: the stable command of :mod:`cdpm_env.cli.calibrate`."""

from cdpm_env.cli.calibrate import main

if __name__ == "__main__":
    raise SystemExit(main())
