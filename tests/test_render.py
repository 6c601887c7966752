"""cdpm_env.sim.render: frame shape/dtype, pixel positions from the world->pixel transform, tension
colours, and the atomic PNG writer."""

from __future__ import annotations

import os
import zlib

import numpy as np
import pytest

from cdpm_env.sim import render
from cdpm_env.sim.render import render_rgb, save_png, world_to_pixel

ANCHORS = np.array([[-750.0, 1050.0], [750.0, 1050.0], [750.0, -1050.0], [-750.0, -1050.0]])
BOUNDS = (-800.0, 800.0, -1100.0, 1100.0)
SIZE = (400, 560)  # W, H


def _circle(r=200.0, n=51):
    t = np.linspace(0.0, 2.5, n)
    return np.column_stack([r * np.sin(0.8 * np.pi * t), r * np.cos(0.8 * np.pi * t)])


def test_shape_dtype_and_effector_pixel():
    pos = np.array([120.0, -80.0])
    frame = render_rgb(
        ANCHORS, pos, [20.0, 22.0, 18.0, 19.0], [False] * 4, _circle(), _circle() + 2.0,
        measured_mm=_circle()[::5], bounds_mm=BOUNDS, size=SIZE,
    )
    assert frame.shape == (SIZE[1], SIZE[0], 3) and frame.dtype == np.uint8
    # independent transform: scale = min((400-20)/1600, (560-20)/2200), centred, y up
    s = min(380.0 / 1600.0, 540.0 / 2200.0)
    col, row = 200.0 + pos[0] * s, 280.0 - pos[1] * s
    np.testing.assert_allclose(world_to_pixel(pos, BOUNDS, SIZE)[0], [col, row])
    r, c = round(float(row)), round(float(col))
    assert tuple(frame[r, c]) == render.EFFECTOR_COLOR
    assert tuple(frame[r + 2, c - 2]) == render.EFFECTOR_COLOR
    # background far from everything
    assert tuple(frame[5, SIZE[0] // 2]) == render.BACKGROUND
    # pulleys at the exit points are drawn (a dark ring around the exact pixel)
    pa = world_to_pixel(ANCHORS, BOUNDS, SIZE)
    for col_a, row_a in pa:
        patch = frame[int(row_a) - 6 : int(row_a) + 7, int(col_a) - 6 : int(col_a) + 7]
        assert np.any(np.all(patch == render.PULLEY_COLOR, axis=-1))


def _cable_pixel(frame, anchor, pos, frac=0.5):
    pa = world_to_pixel(anchor, BOUNDS, SIZE)[0]
    pe = world_to_pixel(pos, BOUNDS, SIZE)[0]
    col, row = pa + frac * (pe - pa)
    return frame[round(float(row)), round(float(col))].astype(int)


def test_high_tension_cable_redder_than_low_and_slack_grey():
    pos = np.array([0.0, 0.0])
    T = np.array([40.0, 2.0, 10.0, 0.0])
    frame = render_rgb(ANCHORS, pos, T, [False, False, False, True], bounds_mm=BOUNDS, size=SIZE,
                       tension_range_N=(0.0, 40.0))
    hi = _cable_pixel(frame, ANCHORS[0], pos)
    lo = _cable_pixel(frame, ANCHORS[1], pos)
    assert hi[0] - hi[2] > 150  # red
    assert lo[2] - lo[0] > 150  # blue
    assert hi[0] > lo[0] and hi[2] < lo[2]
    np.testing.assert_array_equal(hi, render.tension_color(40.0, (0.0, 40.0)))
    # the slack cable: grey dashes, no tension colour anywhere along it
    samples = np.array([_cable_pixel(frame, ANCHORS[3], pos, f) for f in np.linspace(0.1, 0.9, 60)])
    grey = np.all(samples == render.SLACK_COLOR, axis=1)
    white = np.all(samples == render.BACKGROUND, axis=1)
    assert grey.any() and white.any() and np.all(grey | white)


def test_paths_are_drawn():
    cmd = _circle(300.0)
    frame = render_rgb(ANCHORS, [0.0, 600.0], [20.0] * 4, None, cmd, None, bounds_mm=BOUNDS,
                       size=SIZE)
    # the commanded path passes the point (0, -300) of the circle (t = 1.25 s)
    c, r = world_to_pixel([0.0, -300.0], BOUNDS, SIZE)[0]
    patch = frame[int(r) - 2 : int(r) + 3, int(c) - 2 : int(c) + 3]
    assert np.any(np.all(patch == render.COMMANDED_COLOR, axis=-1))


def _read_png(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, hdr = 8, b"", None
    while pos < len(data):
        n = int.from_bytes(data[pos : pos + 4], "big")
        kind = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + n]
        crc = int.from_bytes(data[pos + 8 + n : pos + 12 + n], "big")
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF
        if kind == b"IHDR":
            hdr = body
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    w, h = int.from_bytes(hdr[:4], "big"), int.from_bytes(hdr[4:8], "big")
    raw = np.frombuffer(zlib.decompress(idat), dtype=np.uint8).reshape(h, 1 + 3 * w)
    assert np.all(raw[:, 0] == 0)
    return raw[:, 1:].reshape(h, w, 3)


def test_save_png_roundtrip(tmp_path):
    frame = render_rgb(ANCHORS, [50.0, 50.0], [10.0, 30.0, 20.0, 5.0], None, _circle(),
                       _circle() * 1.01, size=SIZE)
    out = save_png(frame, tmp_path / "frame.png")
    assert out == tmp_path / "frame.png"
    np.testing.assert_array_equal(_read_png(out), frame)
    # an independent reader agrees
    import matplotlib.image as mpimg

    img = mpimg.imread(str(out))
    np.testing.assert_array_equal(np.round(img[..., :3] * 255).astype(np.uint8), frame)
    assert os.listdir(tmp_path) == ["frame.png"]  # no temporary left behind


def test_save_png_failure_leaves_nothing(tmp_path):
    frame = np.zeros((4, 5, 3), dtype=np.uint8)
    with pytest.raises(FileNotFoundError):
        save_png(frame, tmp_path / "missing" / "frame.png")
    assert not (tmp_path / "missing").exists()
    # a bad frame fails before anything is written, and an existing file is left untouched
    target = tmp_path / "keep.png"
    save_png(frame, target)
    before = target.read_bytes()
    with pytest.raises(ValueError):
        save_png(np.zeros((4, 5, 3), dtype=np.float64), target)
    assert target.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["keep.png"]


def test_save_png_failed_rename_removes_temporary(tmp_path, monkeypatch):
    def boom(src, dst):
        raise OSError("disk on fire")

    monkeypatch.setattr(render.os, "replace", boom)
    with pytest.raises(OSError):
        save_png(np.zeros((3, 3, 3), dtype=np.uint8), tmp_path / "f.png")
    assert os.listdir(tmp_path) == []
