"""The one image reader: a depth image is judged by the same rules, with the same words,
whether its header is checked when a capture opens or its pixels are read for fusion."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from insitu.capture.imageio import (
    check_depth_header,
    image_limits,
    read_color,
    read_depth_u16,
    read_u8_map,
)
from insitu.errors import CaptureError

H, W = 12, 16


def _save(path, arr):
    Image.fromarray(arr).save(path)
    return path


@pytest.mark.parametrize(
    "make",
    [
        lambda p: _save(p / "d.png", np.full((H, W), 9, np.uint8)),  # 8-bit grey
        lambda p: _save(p / "d.png", np.zeros((H, W, 3), np.uint8)),  # colour
        lambda p: _save(p / "d.tif", np.ones((H, W), np.float32)),  # float
    ],
    ids=["8-bit", "rgb", "float"],
)
def test_a_depth_image_that_lost_its_units_is_refused_alike_at_open_and_read(tmp_path, make):
    path = make(tmp_path)
    with pytest.raises(CaptureError) as at_open:
        check_depth_header(path)
    with pytest.raises(CaptureError) as at_read:
        read_depth_u16(path)
    for err in (at_open, at_read):
        text = str(err.value)
        assert text.startswith(f"{path}: depth must be a single-channel 16-bit image")
        assert "lost its units" in text


def test_16_bit_depth_reads_as_stored(tmp_path):
    depth = (np.arange(H * W, dtype=np.uint16) * 200).reshape(H, W)
    path = _save(tmp_path / "d.png", depth)
    check_depth_header(path)
    out = read_depth_u16(path)
    assert out.dtype == np.uint16 and np.array_equal(out, depth)
    with pytest.raises(CaptureError, match="expected a colour image"):
        read_color(path)


def test_maps_and_colour_share_the_pixel_budget(tmp_path):
    """Every read counts against one upload's pixel budget, 8-bit maps included."""
    conf = _save(tmp_path / "c.png", np.ones((H, W), np.uint8))
    rgb = _save(tmp_path / "c.jpg", np.zeros((H, W, 3), np.uint8))
    with image_limits(max_total_pixels=H * W * 3 // 2), pytest.raises(CaptureError, match="in all"):
        read_u8_map(conf, max_value=2)
        read_color(rgb)
    with pytest.raises(CaptureError, match=r"values up to 1, expected 0\.\.0"):
        read_u8_map(conf, max_value=0)
