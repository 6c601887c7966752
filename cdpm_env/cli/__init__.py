"""Tools for a real rig: rig files (TOML, CSV), ``calibrate`` and ``compensate``."""
