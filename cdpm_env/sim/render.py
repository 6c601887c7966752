"""Headless rendering of the rig: one RGB frame from plain arrays, and an atomic PNG writer.

:func:`render_rgb` draws, on a ``pygame.Surface`` (pygame-ce; no window, ``SDL_VIDEODRIVER=dummy``
is set if unset), the frame outline through the exit points, the pulleys, the cables coloured by
tension (blue at ``tension_range_N[0]`` to red at ``tension_range_N[1]``; slack cables thin, grey
and dashed), the commanded and the actual path as polylines, optional measured points and the
end-effector; it returns a ``uint8 (H, W, 3)`` array (what Gymnasium's ``rgb_array`` expects). It
takes arrays, not a rig object, so anything that has the numbers can draw them.

World -> pixel: the ``bounds_mm`` box ``(xmin, xmax, ymin, ymax)`` (default: the anchors' bounding
box plus 5 %) is scaled uniformly to fit the image less ``margin_px`` on every side, centred, y up
(:func:`world_to_pixel`).

:func:`save_png` writes a frame as PNG (a small zlib encoder, no extra dependency) to a temporary
file in the target directory and renames it into place with ``os.replace``: a reader never sees a
half-written file, and a failed write leaves nothing behind.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from cdpm_env.fileio import atomic_write

BACKGROUND = (255, 255, 255)
FRAME_COLOR = (60, 60, 60)
PULLEY_COLOR = (40, 40, 40)
SLACK_COLOR = (150, 150, 150)
COMMANDED_COLOR = (0, 150, 200)
ACTUAL_COLOR = (230, 120, 0)
MEASURED_COLOR = (170, 0, 170)
EFFECTOR_COLOR = (0, 160, 0)
LOW_TENSION_COLOR = (0, 60, 255)
HIGH_TENSION_COLOR = (255, 30, 0)
EFFECTOR_RADIUS_PX = 6


def _pygame():
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    import pygame

    return pygame


def default_bounds(anchors_mm: Any, pad: float = 0.05) -> tuple[float, float, float, float]:
    """``(xmin, xmax, ymin, ymax)``: the anchors' bounding box grown by ``pad`` of its size."""
    a = np.asarray(anchors_mm, dtype=np.float64).reshape(-1, 2)
    lo, hi = a.min(axis=0), a.max(axis=0)
    span = np.maximum(hi - lo, 1.0)
    lo, hi = lo - pad * span, hi + pad * span
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def world_to_pixel(
    points_mm: Any,
    bounds_mm: tuple[float, float, float, float],
    size: tuple[int, int],
    margin_px: int = 10,
) -> np.ndarray:
    """Pixel coordinates ``(k, 2)`` (column x, row y; float) of world points ``(k, 2)`` mm.

    ``size`` is ``(width, height)``. Uniform scale, centred, y axis up."""
    xmin, xmax, ymin, ymax = (float(v) for v in bounds_mm)
    w, h = int(size[0]), int(size[1])
    if not (xmax > xmin and ymax > ymin):
        raise ValueError(f"bounds_mm must have xmax > xmin and ymax > ymin, got {bounds_mm}")
    s = min((w - 2 * margin_px) / (xmax - xmin), (h - 2 * margin_px) / (ymax - ymin))
    if not s > 0:
        raise ValueError(f"image {size} too small for margin {margin_px}")
    cx, cy = 0.5 * (xmin + xmax), 0.5 * (ymin + ymax)
    p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 2)
    col = 0.5 * w + (p[:, 0] - cx) * s
    row = 0.5 * h - (p[:, 1] - cy) * s
    return np.stack([col, row], axis=1)


def tension_color(tension_N: float, tension_range_N: tuple[float, float]) -> tuple[int, int, int]:
    """Linear blend from :data:`LOW_TENSION_COLOR` to :data:`HIGH_TENSION_COLOR`."""
    lo, hi = tension_range_N
    f = 0.0 if hi <= lo else float(np.clip((tension_N - lo) / (hi - lo), 0.0, 1.0))
    return tuple(round(a + f * (b - a)) for a, b in zip(LOW_TENSION_COLOR, HIGH_TENSION_COLOR))


def _dashed(pygame, surf, color, p0, p1, dash_px: float = 8.0, width: int = 1) -> None:
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    length = float(np.hypot(*(p1 - p0)))
    if length < 1e-9:
        return
    n = max(1, int(length // dash_px))
    for k in range(0, n, 2):
        a = p0 + (p1 - p0) * (k / n)
        b = p0 + (p1 - p0) * (min(k + 1, n) / n)
        pygame.draw.line(surf, color, a.tolist(), b.tolist(), width)


def _polyline(pygame, surf, color, pts: np.ndarray, width: int) -> None:
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.shape[0] >= 2:
        pygame.draw.lines(surf, color, False, pts.tolist(), width)


def render_rgb(
    anchors_mm: Any,
    position_mm: Any,
    tensions_N: Any = None,
    slack: Any = None,
    commanded_path_mm: Any = None,
    actual_path_mm: Any = None,
    *,
    measured_mm: Any = None,
    bounds_mm: tuple[float, float, float, float] | None = None,
    size: tuple[int, int] = (480, 640),
    tension_range_N: tuple[float, float] | None = None,
    margin_px: int = 10,
) -> np.ndarray:
    """One frame, ``uint8 (H, W, 3)`` with ``(W, H) = size``.

    anchors_mm (m, 2) exit points; position_mm (2,) end-effector; tensions_N (m,) (None: all
    drawn at the low colour); slack (m,) bool (None: ``tensions_N <= 0``); commanded_path_mm
    (k, 2), actual_path_mm (j, 2), measured_mm (q, 2) optional; bounds_mm
    ``(xmin, xmax, ymin, ymax)`` (default :func:`default_bounds`); tension_range_N the tensions
    mapped to blue and red (default ``(0, max(tensions))``).
    """
    pygame = _pygame()
    a = np.asarray(anchors_mm, dtype=np.float64).reshape(-1, 2)
    m = a.shape[0]
    pos = np.asarray(position_mm, dtype=np.float64).reshape(2)
    T = np.zeros(m) if tensions_N is None else np.asarray(tensions_N, dtype=np.float64).reshape(m)
    sl = (T <= 0.0) if slack is None else np.asarray(slack, dtype=bool).reshape(m)
    if tension_range_N is None:
        top = float(np.max(T)) if np.all(np.isfinite(T)) and np.max(T) > 0 else 1.0
        tension_range_N = (0.0, top)
    bounds = default_bounds(a) if bounds_mm is None else tuple(bounds_mm)
    w, h = int(size[0]), int(size[1])

    def px(p):
        return world_to_pixel(p, bounds, (w, h), margin_px)

    surf = pygame.Surface((w, h))
    surf.fill(BACKGROUND)
    pa = px(a)
    pygame.draw.lines(surf, FRAME_COLOR, True, pa.tolist(), 1)
    if commanded_path_mm is not None:
        _polyline(pygame, surf, COMMANDED_COLOR, px(commanded_path_mm), 2)
    if actual_path_mm is not None:
        _polyline(pygame, surf, ACTUAL_COLOR, px(actual_path_mm), 2)
    pe = px(pos)[0]
    for i in range(m):
        if sl[i]:
            _dashed(pygame, surf, SLACK_COLOR, pa[i], pe, width=1)
        else:
            pygame.draw.line(surf, tension_color(T[i], tension_range_N), pa[i].tolist(),
                             pe.tolist(), 3)
    for i in range(m):
        pygame.draw.circle(surf, PULLEY_COLOR, pa[i].tolist(), 5, 2)
    if measured_mm is not None:
        for q in px(measured_mm):
            if np.all(np.isfinite(q)):
                x, y = q.tolist()
                pygame.draw.line(surf, MEASURED_COLOR, (x - 3, y - 3), (x + 3, y + 3), 1)
                pygame.draw.line(surf, MEASURED_COLOR, (x - 3, y + 3), (x + 3, y - 3), 1)
    if np.all(np.isfinite(pe)):
        pygame.draw.circle(surf, EFFECTOR_COLOR, pe.tolist(), EFFECTOR_RADIUS_PX)
    frame = pygame.surfarray.array3d(surf)  # (W, H, 3)
    return np.ascontiguousarray(frame.transpose(1, 0, 2), dtype=np.uint8)


def encode_png(frame: Any) -> bytes:
    """PNG bytes of an RGB ``uint8 (H, W, 3)`` frame (8-bit truecolour, no interlace)."""
    f = np.asarray(frame)
    if f.ndim != 3 or f.shape[2] != 3 or f.dtype != np.uint8:
        raise ValueError(f"frame must be uint8 (H, W, 3), got {f.dtype} {f.shape}")
    h, w, _ = f.shape
    raw = np.empty((h, 1 + 3 * w), dtype=np.uint8)
    raw[:, 0] = 0  # filter type None on every row
    raw[:, 1:] = f.reshape(h, 3 * w)

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        crc = zlib.crc32(body) & 0xFFFFFFFF
        return struct.pack(">I", len(data)) + body + struct.pack(">I", crc)

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6))
        + chunk(b"IEND", b"")
    )


def save_png(frame: Any, path: str | os.PathLike) -> Path:
    """Write ``frame`` (uint8 (H, W, 3)) to ``path`` as PNG, atomically; returns the path.

    The bytes go to a temporary file in the same directory, which is then renamed over ``path``
    (``os.replace``). On any failure (missing directory, bad frame, full disk) the temporary file
    is removed and ``path`` is left as it was."""
    return atomic_write(path, encode_png(frame))
