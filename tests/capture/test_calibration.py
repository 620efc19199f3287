"""The colour camera checked against the depth edges: RedKitchen's unregistered Kinect
colour camera is found and fitted, registered captures are left alone."""

from __future__ import annotations

import json

import numpy as np
import pytest

from insitu.capture import open_capture
from insitu.capture.calibration import check_color_registration
from insitu.cli import main
from insitu.synth import make_room, write_capture

REDKITCHEN_COLOR = (525.0, 525.0, 314.0, 238.0)
"""What the data's README says RedKitchen's colour camera is (fitted on edges, "about")."""


@pytest.fixture
def kitchen_copy(redkitchen, tmp_path):
    """Six RedKitchen frames spread over the sequence, linked into a folder of our own (the
    shared data stay untouched when calibrate writes its file)."""
    out = tmp_path / "redkitchen"
    out.mkdir()
    (out / "camera-intrinsics.txt").symlink_to(redkitchen / "camera-intrinsics.txt")
    for i in (0, 180, 360, 540, 720, 900):
        for kind in ("color.jpg", "depth.png", "pose.txt"):
            name = f"frame-{i:06d}.{kind}"
            (out / name).symlink_to(redkitchen / name)
    return out


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """A rendered room: colour and depth from one exact pinhole camera."""
    root = tmp_path_factory.mktemp("synthetic-calibration")
    return write_capture(make_room(3, n_objects=8), root / "room", n_frames=6, seed=3)


def test_info_finds_redkitchen_unregistered_and_calibrate_fits_it(kitchen_copy, capsys):
    assert main(["info", str(kitchen_copy), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["K_color"] == info["K_depth"]  # what the files say ...
    assert info["registered"] is False  # ... and what the data say
    assert info["color_check"]["max_shift_px"] > 20
    assert "insitu calibrate" in info["color_fix"]

    assert main(["calibrate", str(kitchen_copy)]) == 0
    said = capsys.readouterr().out
    written = kitchen_copy / "color-intrinsics.txt"
    assert f"-> {written}" in said
    K = np.loadtxt(written)
    fitted = (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    # Measured: f 527-531, cx 313.3-313.9, cy 238.1-238.9 over 4-10 frames of the sequence.
    assert fitted == pytest.approx(REDKITCHEN_COLOR, abs=8)
    assert fitted[2:] == pytest.approx(REDKITCHEN_COLOR[2:], abs=2)

    # The reader uses the file from now on, and the check agrees with it.
    reader = open_capture(kitchen_copy)
    assert np.allclose(reader.frame(0).K_color, K)
    assert check_color_registration(reader).registered is True


def test_calibrate_does_not_replace_a_file_without_force(kitchen_copy, capsys):
    wrong = np.array([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]])
    np.savetxt(kitchen_copy / "color-intrinsics.txt", wrong)
    assert main(["calibrate", str(kitchen_copy), "--frames", "3"]) == 1
    assert "pass --force" in capsys.readouterr().err
    assert np.array_equal(np.loadtxt(kitchen_copy / "color-intrinsics.txt"), wrong)
    assert main(["calibrate", str(kitchen_copy), "--frames", "3", "--dry-run"]) == 0
    assert np.array_equal(np.loadtxt(kitchen_copy / "color-intrinsics.txt"), wrong)
    assert main(["calibrate", str(kitchen_copy), "--frames", "3", "--force"]) == 0
    assert np.loadtxt(kitchen_copy / "color-intrinsics.txt")[0, 0] < 540


def test_a_registered_synthetic_capture_is_reported_registered(synthetic, capsys):
    assert main(["info", str(synthetic)]) == 0
    out = capsys.readouterr().out
    assert "registered        True" in out and "color_check       registered: " in out
    assert main(["calibrate", str(synthetic)]) == 0
    assert "nothing to write" in capsys.readouterr().out
    assert not (synthetic / "color-intrinsics.txt").exists()


def test_a_wrong_colour_file_is_found_and_fitted_back(synthetic, tmp_path):
    true_K = open_capture(synthetic).frame(0).K_depth
    wrong = true_K.copy()
    wrong[0, 0] *= 0.9
    wrong[1, 1] *= 0.9
    wrong[0, 2] -= 5
    linked = tmp_path / "room"
    linked.mkdir()
    for f in synthetic.iterdir():
        (linked / f.name).symlink_to(f)
    np.savetxt(linked / "color-intrinsics.txt", wrong)
    fit = check_color_registration(open_capture(linked))
    assert fit.registered is False and fit.shift_px > 10
    assert fit.K_fit[[0, 1, 0, 1], [0, 1, 2, 2]] == pytest.approx(
        true_K[[0, 1, 0, 1], [0, 1, 2, 2]], abs=1.5
    )
