"""Files of the real-rig workflow: rig TOML, measured CSV, identified TOML, trajectory and
command CSVs. Reading validates everything and raises :class:`RigIOError` (a ``ValueError``)
naming the file, the line and the column; writing is atomic (a temporary file in the output's
directory, then ``os.replace``), so nothing is written on failure.

Formats (see ``docs/beyond_paper.md``):

* ``rig.toml``: a scenario-style TOML with at least ``[mechanism]`` (``anchors_mm``, ``mass_kg``,
  ``cable_EA_N``, ``pretension_N``, optionally ``pulley_radius_mm``). A full scenario file is
  accepted: ``[truth]`` is ignored (the design pulley radius is ``[mechanism] pulley_radius_mm``), the
  noise sigma is read from ``[sensor] noise_sigma_mm``; an ``[identified]`` file is accepted too.
* ``measured.csv``: header row; columns ``c1..cm`` (commanded drive lengths, mm, in execution
  order from the home pose) or ``x_cmd_mm,y_cmd_mm`` (commanded positions, converted to drive
  lengths with the nominal pretension rule), plus ``x_meas_mm,y_meas_mm``.
* ``trajectory.csv``: ``x_mm,y_mm`` in execution order.
* ``commands.csv``: ``x_mm,y_mm,c1..cm`` (written).

Numbers are written with ``repr`` (shortest round-trip), so a file read back gives the same
float64 values bit for bit.
"""

from __future__ import annotations

import csv
import io
import math
import re
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cdpm_env.fileio import atomic_write
from cdpm_env.identify.elastostatic import ElastostaticIdentification, ElastostaticModel
from cdpm_env.identify.planning import nominal_commands
from cdpm_env.model.mechanism import MECHANISM_KEYS, MECHANISM_OPTIONAL, Mechanism
from cdpm_env.sim.scenario import toml_value


class RigIOError(ValueError):
    """A malformed input file; the message names the file, the line (row) and the column."""


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------
def run_cli(name: str, parser, argv, work) -> int:
    """Run a command-line tool: parse ``argv``, call ``work(args) -> message``; a bad input
    (:class:`RigIOError`, ``ValueError``, ``OSError``) is printed on stderr with exit code 2."""
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    try:
        message = work(args)
    except (RigIOError, ValueError, OSError) as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    print(message)
    return 0


def atomic_write_text(path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (:func:`cdpm_env.fileio.atomic_write`)."""
    atomic_write(path, text)


def _table(name: str, items: dict) -> str:
    return f"\n[{name}]\n" + "".join(f"{k} = {toml_value(v)}\n" for k, v in items.items())


def _csv_text(header: list[str], rows: np.ndarray) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow([repr(float(x)) for x in r])
    return buf.getvalue()


def write_measured_csv(path, commands_mm, measured_mm) -> None:
    """``c1..cm,x_meas_mm,y_meas_mm`` (the simulator's or a rig log's measurements)."""
    c = np.atleast_2d(np.asarray(commands_mm, dtype=np.float64))
    y = np.atleast_2d(np.asarray(measured_mm, dtype=np.float64))
    header = [f"c{i + 1}" for i in range(c.shape[1])] + ["x_meas_mm", "y_meas_mm"]
    atomic_write_text(path, _csv_text(header, np.hstack([c, y])))


def write_commands_csv(path, targets_mm, commands_mm) -> None:
    """``x_mm,y_mm,c1..cm``."""
    P = np.atleast_2d(np.asarray(targets_mm, dtype=np.float64))
    c = np.atleast_2d(np.asarray(commands_mm, dtype=np.float64))
    header = ["x_mm", "y_mm"] + [f"c{i + 1}" for i in range(c.shape[1])]
    atomic_write_text(path, _csv_text(header, np.hstack([P, c])))


def identified_toml_text(rig: RigFile, ident: ElastostaticIdentification) -> str:
    """The identified TOML: [mechanism] as given, [identified], [uncertainty], [identifiability]."""
    mdl = ident.model
    out = "# written by python -m cdpm_env.calibrate (cdpm_env.cli.rigfiles)\n"
    out += f"name = {toml_value(rig.name)}\n"
    out += _table("mechanism", rig.mechanism.to_mapping())
    out += _table(
        "identified",
        {
            "anchors_mm": mdl.anchors_mm,
            "zero_length_mm": mdl.zero_length_mm,
            "EA_N": mdl.EA_N,
            "friction_half_width_mm": mdl.friction_half_width_mm,
            "pulley_radius_mm": mdl.pulley_radius_mm,
            "drive_scale": mdl.drive_scale,
            "series_compliance_mm_per_N": mdl.series_compliance_mm_per_N,
            "noise_sigma_mm": ident.noise_sigma_mm,
            "fit": list(ident.fit),
            "n_measurements": int(ident.n_measurements),
            "rms_residual_mm": ident.rms_residual_mm,
            "converged": bool(ident.success),
        },
    )
    out += _table("uncertainty", {k: np.asarray(v) for k, v in ident.std.items()})
    out += _table(
        "identifiability",
        {
            "singular_values": ident.singular_values,
            "condition_number": ident.condition_number,
            "weak": list(ident.weak),
            "note": "singular values of the whitened data Jacobian in prior-scaled coordinates; "
                    "weak = combinations the data determine less well than the prior",
        },
    )
    return out


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RigFile:
    """What ``rig.toml`` says: the nominal mechanism, the pulley radius, the noise (or None)."""

    name: str
    mechanism: Mechanism
    pulley_radius_mm: float
    noise_sigma_mm: float | None
    data: dict


def _load_toml(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise RigIOError(f"{path}: no such file")
    with open(path, "rb") as fh:
        try:
            return tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise RigIOError(f"{path}: invalid TOML: {exc}") from None


def _toml_number(path, where, key, v, *, positive=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise RigIOError(f"{path}: {where} {key} must be a number, got {v!r}")
    f = float(v)
    if not math.isfinite(f) or f < 0 or (positive and f == 0):
        raise RigIOError(f"{path}: {where} {key} must be finite and {'> 0' if positive else '>= 0'}"
                         f", got {f}")
    return f


def read_rig_toml(path) -> RigFile:
    """Read ``rig.toml`` (module docstring)."""
    data = _load_toml(path)
    if "mechanism" not in data or not isinstance(data["mechanism"], dict):
        raise RigIOError(f"{path}: no [mechanism] table")
    table = dict(data["mechanism"])
    radius = 0.0
    # the design radius only: a scenario's [truth] is the simulated rig's secret, never read here
    if "pulley_radius_mm" in table:
        radius = _toml_number(path, "[mechanism]", "pulley_radius_mm", table["pulley_radius_mm"])
    elif isinstance(data.get("identified"), dict) and "pulley_radius_mm" in data["identified"]:
        radius = _toml_number(path, "[identified]", "pulley_radius_mm",
                              data["identified"]["pulley_radius_mm"])
        table["pulley_radius_mm"] = radius
    allowed = list(MECHANISM_KEYS) + list(MECHANISM_OPTIONAL)
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise RigIOError(f"{path}: [mechanism] has unknown key(s) {unknown}; allowed: {allowed}")
    try:
        mech = Mechanism.from_mapping(table)
    except ValueError as exc:
        raise RigIOError(f"{path}: {exc}") from None
    noise = None
    if isinstance(data.get("sensor"), dict) and "noise_sigma_mm" in data["sensor"]:
        noise = _toml_number(path, "[sensor]", "noise_sigma_mm", data["sensor"]["noise_sigma_mm"])
    name = data.get("name", Path(path).stem)
    if not isinstance(name, str):
        raise RigIOError(f"{path}: name must be a string")
    if radius > 0 and np.any(np.hypot(*mech.anchors_mm.T) <= radius):
        raise RigIOError(f"{path}: pulley_radius_mm must be smaller than the anchors' distance "
                         "to the home pose")
    return RigFile(name, mech, radius, noise, data)


def _array(path, where, key, v, shape) -> np.ndarray:
    try:
        a = np.array(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise RigIOError(f"{path}: {where} {key} must be an array of numbers") from None
    if a.shape != shape:
        raise RigIOError(f"{path}: {where} {key} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise RigIOError(f"{path}: {where} {key} has non-finite entries")
    return a


def read_identified_toml(path) -> tuple[ElastostaticModel, RigFile]:
    """The identified model of an ``identified.toml`` and its rig description."""
    rig = read_rig_toml(path)
    data = rig.data
    if not isinstance(data.get("identified"), dict):
        raise RigIOError(f"{path}: no [identified] table (write it with python -m "
                         "cdpm_env.cli.calibrate)")
    t = data["identified"]
    m = rig.mechanism.m
    need = ("anchors_mm", "zero_length_mm", "EA_N", "friction_half_width_mm")
    missing = [k for k in need if k not in t]
    if missing:
        raise RigIOError(f"{path}: [identified] is missing key(s) {missing}")
    a = _array(path, "[identified]", "anchors_mm", t["anchors_mm"], (m, 2))
    dl = _array(path, "[identified]", "zero_length_mm", t["zero_length_mm"], (m,))
    ea = _array(path, "[identified]", "EA_N", t["EA_N"], (m,))
    b = _array(path, "[identified]", "friction_half_width_mm", t["friction_half_width_mm"], (m,))
    if np.any(ea <= 0) or np.any(b < 0):
        raise RigIOError(f"{path}: [identified] needs EA_N > 0 and friction_half_width_mm >= 0")
    extras = [_array(path, "[identified]", key, t.get(key, np.zeros(m)), (m,))
              for key in ("drive_scale", "series_compliance_mm_per_N")]
    try:
        model = ElastostaticModel(rig.mechanism, a, dl, ea, b, rig.pulley_radius_mm, *extras)
    except ValueError as exc:
        raise RigIOError(f"{path}: [identified] {exc}") from None
    return model, rig


_CABLE = re.compile(r"^c([0-9]+)$")


def _read_csv(path) -> tuple[list[str], list[tuple[int, list[str]]], int]:
    path = Path(path)
    if not path.is_file():
        raise RigIOError(f"{path}: no such file")
    with open(path, newline="") as fh:
        try:
            text = fh.read()
        except UnicodeDecodeError as exc:
            raise RigIOError(f"{path}: not a text file ({exc})") from None
    reader = csv.reader(io.StringIO(text))
    header = None
    rows = []
    for cells in reader:
        if not cells or all(not c.strip() for c in cells):
            continue
        if header is None:
            header = [c.strip() for c in cells]
            header_line = reader.line_num
            continue
        rows.append((reader.line_num, cells))
    if header is None:
        raise RigIOError(f"{path}: empty file (no header row)")
    seen = {}
    for j, h in enumerate(header):
        if not h:
            raise RigIOError(f"{path}: line {header_line}, column {j + 1}: empty column name")
        if h in seen:
            raise RigIOError(f"{path}: line {header_line}, column {j + 1}: duplicate column "
                             f"{h!r} (also column {seen[h] + 1})")
        seen[h] = j
    return header, rows, header_line


def _numbers(path, header, rows, cols: list[str]) -> np.ndarray:
    idx = [header.index(c) for c in cols]
    out = np.empty((len(rows), len(cols)))
    for r, (line, cells) in enumerate(rows):
        if len(cells) != len(header):
            raise RigIOError(f"{path}: line {line} (data row {r + 1}) has {len(cells)} cells, "
                             f"the header has {len(header)} columns")
        for k, j in enumerate(idx):
            cell = cells[j].strip()
            try:
                v = float(cell)
            except ValueError:
                raise RigIOError(f"{path}: line {line} (data row {r + 1}), column {j + 1} "
                                 f"{header[j]!r}: {cell!r} is not a number") from None
            if not math.isfinite(v):
                raise RigIOError(f"{path}: line {line} (data row {r + 1}), column {j + 1} "
                                 f"{header[j]!r}: {cell!r} is not finite")
            out[r, k] = v
    return out


def _check_columns(path, header, allowed: list[str], line: int = 1) -> None:
    for j, h in enumerate(header):
        if h not in allowed:
            raise RigIOError(f"{path}: line {line}, column {j + 1}: unknown column {h!r}; expected "
                             f"{allowed}")


@dataclass(frozen=True)
class MeasuredData:
    """``commands_mm`` (N, m) in execution order, ``measured_mm`` (N, 2), ``kind`` of input
    (``"lengths"`` for c1..cm, ``"positions"`` for x_cmd_mm,y_cmd_mm)."""

    commands_mm: np.ndarray
    measured_mm: np.ndarray
    kind: str


def read_measured_csv(path, mechanism: Mechanism, *, min_rows: int = 1) -> MeasuredData:
    """Read ``measured.csv`` (module docstring); ``min_rows``: fewest data rows accepted."""
    header, rows, hl = _read_csv(path)
    m = mechanism.m
    cable_cols = sorted((int(mt.group(1)), h) for h in header if (mt := _CABLE.match(h)))
    has_pos = [h for h in ("x_cmd_mm", "y_cmd_mm") if h in header]
    meas = ["x_meas_mm", "y_meas_mm"]
    if cable_cols and has_pos:
        raise RigIOError(f"{path}: line {hl}: give either cable columns c1..c{m} or x_cmd_mm,y_cmd_mm,"
                         " not both")
    if cable_cols:
        nums = [i for i, _ in cable_cols]
        if nums != list(range(1, len(nums) + 1)):
            raise RigIOError(f"{path}: line {hl}: cable columns must be c1..c{len(nums)} without gaps, "
                             f"got {[h for _, h in cable_cols]}")
        if len(nums) != m:
            raise RigIOError(f"{path}: line {hl}: {len(nums)} cable columns c1..c{len(nums)} but the rig "
                             f"has m = {m} cables (c1..c{m})")
        cmd_cols = [f"c{i}" for i in range(1, m + 1)]
        kind = "lengths"
    else:
        if len(has_pos) == 1:
            other = ({"x_cmd_mm", "y_cmd_mm"} - set(has_pos)).pop()
            raise RigIOError(f"{path}: line {hl}: missing column {other!r}")
        if not has_pos:
            raise RigIOError(f"{path}: line {hl}: missing the command columns: c1..c{m} (drive "
                             "lengths) or x_cmd_mm,y_cmd_mm (commanded positions)")
        cmd_cols = ["x_cmd_mm", "y_cmd_mm"]
        kind = "positions"
    for h in meas:
        if h not in header:
            raise RigIOError(f"{path}: line {hl}: missing column {h!r}")
    _check_columns(path, header, cmd_cols + meas, hl)
    if len(rows) < min_rows:
        raise RigIOError(f"{path}: {len(rows)} data row(s); at least {min_rows} are needed to "
                         "identify the model")
    cmd = _numbers(path, header, rows, cmd_cols)
    y = _numbers(path, header, rows, meas)
    if kind == "lengths":
        bad = np.argwhere(cmd <= 0)
        if bad.size:
            r, k = bad[0]
            j = header.index(cmd_cols[k])
            raise RigIOError(f"{path}: line {rows[r][0]} (data row {r + 1}), column {j + 1} "
                             f"{cmd_cols[k]!r}: drive length {cmd[r, k]!r} must be > 0")
    else:
        inside = mechanism.contains(cmd, margin_mm=1.0)
        if not np.all(inside):
            r = int(np.flatnonzero(~inside)[0])
            raise RigIOError(f"{path}: line {rows[r][0]} (data row {r + 1}), columns x_cmd_mm,"
                             f"y_cmd_mm: {cmd[r].tolist()} is outside the workspace")
        cmd = nominal_commands(mechanism, cmd)
    return MeasuredData(cmd, y, kind)


def read_trajectory_csv(path, mechanism: Mechanism | None = None) -> np.ndarray:
    """Read ``trajectory.csv`` (``x_mm,y_mm``), (n, 2); with ``mechanism`` the points must lie in
    its workspace (1 mm inside the exit points' convex hull)."""
    header, rows, hl = _read_csv(path)
    for h in ("x_mm", "y_mm"):
        if h not in header:
            raise RigIOError(f"{path}: line {hl}: missing column {h!r}")
    _check_columns(path, header, ["x_mm", "y_mm"], hl)
    if not rows:
        raise RigIOError(f"{path}: no data rows")
    P = _numbers(path, header, rows, ["x_mm", "y_mm"])
    if mechanism is not None:
        inside = mechanism.contains(P, margin_mm=1.0)
        if not np.all(inside):
            r = int(np.flatnonzero(~inside)[0])
            raise RigIOError(f"{path}: line {rows[r][0]} (data row {r + 1}), columns x_mm,y_mm: "
                             f"{P[r].tolist()} is outside the workspace")
    return P


__all__ = [
    "MeasuredData",
    "RigFile",
    "RigIOError",
    "atomic_write_text",
    "identified_toml_text",
    "read_identified_toml",
    "read_measured_csv",
    "read_rig_toml",
    "read_trajectory_csv",
    "write_commands_csv",
    "write_measured_csv",
]
