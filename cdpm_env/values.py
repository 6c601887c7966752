"""The one strict value parser of the project: TOML values and command-line options.

Every number a user gives (a key of a scenario or rig TOML, a ``--option`` of a CLI) goes through
:func:`number` (a TOML value, already typed by ``tomllib``) or :func:`number_from_text` (a
command-line string). The rules (``docs/physics.md``, "Value rules"):

- a TOML number must be a TOML integer or float: a boolean (``true`` would be 1.0) or a string
  (``"0.3"``) is rejected, naming the key;
- NaN and +-inf are rejected unless a rule allows them (none does today);
- a range rule (``gt``, ``ge``, ``lt``, ``le``) is checked and named in the message;
- ``integer=True`` accepts only integral values (a TOML float ``2.0`` is rejected: say ``2``);
- messages show plain Python numbers (``-5.0``, never ``np.float64(-5.0)``).

Errors are :class:`ValueError` (bad input is a ``ValueError`` by the project's contract); for
argparse, :func:`cli_type` turns a rule into a ``type=`` callable whose errors argparse prints as
``argument --min-tension-N: must be >= 0, got -5.0``.
"""

from __future__ import annotations

import argparse
import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

#: standard gravity (the world frame's -y), m/s^2
GRAVITY_M_S2 = 9.81


def plain(value: Any) -> Any:
    """``value`` as a plain Python scalar for messages (numpy scalars lose their ``np.`` repr)."""
    if isinstance(value, np.generic):
        return value.item()
    return value


def show(value: Any) -> str:
    """The text of ``value`` in a message: numbers as Python prints them, strings quoted."""
    v = plain(value)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, np.ndarray):
        return repr(v.tolist())
    return repr(v)


@dataclass(frozen=True)
class Rule:
    """A range rule for one value: bounds (``None`` = unbounded) and integrality."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    integer: bool = False

    def bounds_text(self) -> str:
        def show(b):  # a bound as the user would write it: 0, not 0.0
            b = plain(b)
            return str(int(b)) if float(b).is_integer() else repr(float(b))

        parts = []
        if self.gt is not None:
            parts.append(f"> {show(self.gt)}")
        if self.ge is not None:
            parts.append(f">= {show(self.ge)}")
        if self.lt is not None:
            parts.append(f"< {show(self.lt)}")
        if self.le is not None:
            parts.append(f"<= {show(self.le)}")
        return " and ".join(parts)

    def check(self, v: float, name: str) -> None:
        ok = ((self.gt is None or v > self.gt) and (self.ge is None or v >= self.ge)
              and (self.lt is None or v < self.lt) and (self.le is None or v <= self.le))
        if not ok:
            raise ValueError(f"{name} must be {self.bounds_text()}, got {show(v)}")


def _name(where: str, key: str) -> str:
    return f"{where} {key}".strip()


def _is_number(value: Any) -> bool:
    return (isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_)))


def number(value: Any, key: str, where: str = "", *, gt=None, ge=None, lt=None, le=None,
           integer: bool = False) -> float | int:
    """A typed value (TOML, Python) checked against the rule; returns a float (an int with
    ``integer=True``). ``where`` is the table or file (``"[truth]"``), ``key`` the key."""
    name = _name(where, key)
    if not _is_number(value):
        kind = ("a boolean" if isinstance(value, (bool, np.bool_)) else
                "a string" if isinstance(value, str) else type(value).__name__)
        raise ValueError(f"{name} must be a number, got {show(value)} ({kind})")
    v = plain(value)
    if integer:
        if not isinstance(v, numbers.Integral):
            raise ValueError(f"{name} must be an integer, got {show(v)}")
        v = int(v)
    else:
        v = float(v)
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {show(v)}")
    Rule(gt, ge, lt, le, integer).check(v, name)
    return v


def number_from_text(text: str, key: str, where: str = "", *, gt=None, ge=None, lt=None,
                     le=None, integer: bool = False) -> float | int:
    """A command-line (or CSV-free text) number: parsed from ``text``, then :func:`number`."""
    name = _name(where, key)
    s = str(text).strip()
    try:
        v: float | int = int(s) if integer else float(s)
    except ValueError:
        what = "an integer" if integer else "a number"
        raise ValueError(f"{name} must be {what}, got {text!r}") from None
    return number(v, key, where, gt=gt, ge=ge, lt=lt, le=le, integer=integer)


def cli_type(**rule) -> Callable[[str], float | int]:
    """An argparse ``type=`` for a strict number option, e.g. ``cli_type(ge=0)``."""

    def parse(text: str):
        try:
            return number_from_text(text, "", "", **rule)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc).replace(" must", "must", 1)) from None

    parse.__name__ = "integer" if rule.get("integer") else "number"
    return parse


def array(value: Any, key: str, where: str = "", *, shape: tuple | None = None) -> np.ndarray:
    """A finite float64 array from a (nested) TOML list of numbers; booleans and strings are
    rejected, naming the key; ``shape`` (``None`` entries free) is checked."""
    name = _name(where, key)

    def walk(v):
        if isinstance(v, (list, tuple, np.ndarray)):
            for x in v:
                walk(x)
        elif not _is_number(v):
            raise ValueError(f"{name} must be an array of numbers, got the entry {show(v)}")

    walk(value)
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a rectangular array of numbers") from None
    if shape is not None and (a.ndim != len(shape) or any(
            s is not None and s != d for s, d in zip(shape, a.shape, strict=True))):
        want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + \
            ("," if len(shape) == 1 else "") + ")"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        raise ValueError(f"{name} has a non-finite entry at {_one_based(idx)}")
    return a


def _one_based(idx: tuple) -> str:
    if len(idx) == 1:
        return f"position {idx[0] + 1}"
    return f"row {idx[0] + 1}, column {idx[1] + 1}"


__all__ = ["Rule", "array", "cli_type", "number", "number_from_text", "plain", "show"]
