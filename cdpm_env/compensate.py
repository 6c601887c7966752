"""``python -m cdpm_env.compensate``: the stable command of :mod:`cdpm_env.cli.compensate`."""

from cdpm_env.cli.compensate import main

if __name__ == "__main__":
    raise SystemExit(main())
