"""Capture readers: tiny fabricated folders with exact answers, plus a few real frames."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from insitu.capture import READERS, CaptureOptions, detect_format, open_capture
from insitu.capture.conventions import scale_intrinsics
from insitu.capture.tum import FREIBURG_INTRINSICS, TumReader
from insitu.errors import CaptureError

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
RZ90 = np.array([[0.0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


# ---------------------------------------------------------------- fabrication helpers


def save_rgb(path: Path, w: int = 32, h: int = 24, value: int = 100) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (w, h), (value, value + 10, value + 20)).save(path)


def save_u16(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(arr, dtype=np.uint16)).save(path)


def save_u8(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(arr, dtype=np.uint8)).save(path)


def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def depth_mm(h: int, w: int, value: int, far: int = 3000) -> np.ndarray:
    """Constant depth, with pixel (0, 0) invalid and pixel (1, 1) at ``far``."""
    d = np.full((h, w), value, dtype=np.uint16)
    d[0, 0], d[1, 1] = 0, far
    return d


def translation(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = x, y, z
    return T


def write_matrix(path: Path, M: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(" ".join(f"{v:.6g}" for v in row) for row in M) + "\n")


def read(path: Path, **options) -> list:
    return list(open_capture(path, CaptureOptions(**options)))


def assert_rotation(T: np.ndarray) -> None:
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-3)
    assert math.isclose(np.linalg.det(R), 1.0, abs_tol=1e-3)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


# ------------------------------------------------------------------------ 7-Scenes

K7 = np.array([[30.0, 0, 15.5], [0, 30, 11.5], [0, 0, 1]])


def make_7scenes(root: Path, n: int = 3) -> Path:
    root.mkdir(parents=True)
    write_matrix(root / "camera-intrinsics.txt", K7)
    for i in range(n):
        stem = f"frame-{i:06d}"
        save_rgb(root / f"{stem}.color.png", value=10 * i)
        d = depth_mm(24, 32, 1000 + 500 * i)
        d[2, 2] = 65535
        save_u16(root / f"{stem}.depth.png", d)
        write_matrix(root / f"{stem}.pose.txt", translation(i, 0, 0))
    return root


class TestSevenScenes:
    def test_reads_exact(self, tmp_path):
        frames = read(make_7scenes(tmp_path / "s"))
        assert [f.index for f in frames] == [0, 1, 2]
        f = frames[1]
        assert f.depth[5, 5] == pytest.approx(1.5)
        assert f.depth[0, 0] == 0 and f.depth[2, 2] == 0  # 0 and 65535 are invalid
        assert f.depth[1, 1] == pytest.approx(3.0)
        np.testing.assert_array_equal(f.T_world_cam, translation(1, 0, 0))
        np.testing.assert_allclose(f.K_depth, K7)
        np.testing.assert_allclose(f.K_color, K7)
        assert f.rgb[0, 0].tolist() == [10, 20, 30]

    def test_options(self, tmp_path):
        root = make_7scenes(tmp_path / "s")
        assert [f.index for f in read(root, stride=2)] == [0, 2]
        assert [f.index for f in read(root, max_frames=2)] == [0, 1]
        assert read(root, max_depth_m=2.0)[0].depth[1, 1] == 0
        f = read(root, color_scale=0.5, max_frames=1)[0]
        assert f.rgb.shape == (12, 16, 3) and f.depth.shape == (24, 32)
        np.testing.assert_allclose(f.K_color, scale_intrinsics(K7, 0.5, 0.5))

    def test_missing_pose_names_file(self, tmp_path):
        root = make_7scenes(tmp_path / "s")
        (root / "frame-000001.pose.txt").unlink()
        with pytest.raises(CaptureError, match=r"frame-000001\.pose\.txt"):
            open_capture(root)

    def test_garbled_pose_names_file(self, tmp_path):
        root = make_7scenes(tmp_path / "s")
        (root / "frame-000002.pose.txt").write_text("1 0 0\nnot a pose\n")
        with pytest.raises(CaptureError, match=r"frame-000002\.pose\.txt"):
            read(root)


# ----------------------------------------------------------------------------- TUM

K_TUM = (40.0, 41.0, 15.5, 11.5)


def make_tum(root: Path) -> Path:
    """Colour at 1.0, 1.1, 1.2, 1.3 s; 1.2 has no depth within 20 ms, 1.3 no pose."""
    root.mkdir(parents=True)
    rgb_t = [1.0, 1.1, 1.2, 1.3]
    depth_t = [1.004, 1.103, 1.26, 1.302]
    lines = ["# color images", "# timestamp filename"]
    for i, t in enumerate(rgb_t):
        save_rgb(root / "rgb" / f"{t:.6f}.png", value=10 * i)
        lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    lines = ["# depth maps"]
    for i, t in enumerate(depth_t):
        save_u16(root / "depth" / f"{t:.6f}.png", depth_mm(24, 32, 5000 * (i + 1), far=15000))
        lines.append(f"{t:.6f} depth/{t:.6f}.png")
    (root / "depth.txt").write_text("\n".join(lines) + "\n")
    lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    for k in range(31):  # 0.95 .. 1.25 s at 100 Hz
        t = 0.95 + 0.01 * k
        q = "0 0 0.7071068 0.7071068" if abs(t - 1.0) < 1e-9 else "0 0 0 1"
        lines.append(f"{t:.4f} {t:.4f} 2 3 {q}")
    (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return root


class TestTum:
    def test_reads_and_associates(self, tmp_path):
        root = make_tum(tmp_path / "t")
        reader = open_capture(root, CaptureOptions(intrinsics=K_TUM))
        assert isinstance(reader, TumReader)
        frames = list(reader)
        assert [f.index for f in frames] == [0, 1]
        assert reader.skipped.reasons == {"no depth within 20 ms": [2], "no pose within 10 ms": [3]}
        f0, f1 = frames
        assert f0.timestamp == pytest.approx(1.0)
        assert f0.depth[5, 5] == pytest.approx(1.0) and f0.depth[1, 1] == pytest.approx(3.0)
        assert f0.depth[0, 0] == 0 and f1.depth[5, 5] == pytest.approx(2.0)
        expected = RZ90.copy()
        expected[:3, 3] = 1.0, 2, 3
        np.testing.assert_allclose(f0.T_world_cam, expected, atol=1e-6)
        np.testing.assert_allclose(f1.T_world_cam, translation(1.1, 2, 3), atol=1e-9)
        K = np.array([[40.0, 0, 15.5], [0, 41, 11.5], [0, 0, 1]])
        np.testing.assert_allclose(f0.K_depth, K)
        np.testing.assert_allclose(f0.K_color, K)
        np.testing.assert_array_equal(f0.T_color_depth, np.eye(4))

    def test_gaps_are_options(self, tmp_path):
        root = make_tum(tmp_path / "t")
        opts = CaptureOptions(intrinsics=K_TUM)
        reader = TumReader(root, opts, max_depth_gap_s=0.1, max_pose_gap_s=0.1)
        assert [f.index for f in reader] == [0, 1, 2, 3]

    def test_options(self, tmp_path):
        root = make_tum(tmp_path / "t")
        assert [f.index for f in read(root, intrinsics=K_TUM, stride=3)] == [0]
        assert [f.index for f in read(root, intrinsics=K_TUM, max_frames=1)] == [0]
        assert read(root, intrinsics=K_TUM, max_depth_m=2.5)[0].depth[1, 1] == 0
        f = read(root, intrinsics=K_TUM, color_scale=0.5)[0]
        assert f.rgb.shape == (12, 16, 3)
        np.testing.assert_allclose(f.K_color, scale_intrinsics(f.K_depth, 0.5, 0.5))

    @pytest.mark.parametrize(("name", "fr"), [("rgbd_dataset_freiburg2_desk", 2), ("tum-fr3-x", 3)])
    def test_intrinsics_from_folder_name(self, tmp_path, name, fr):
        f = read(make_tum(tmp_path / name), max_frames=1)[0]
        fx, fy, cx, cy = FREIBURG_INTRINSICS[fr]
        np.testing.assert_allclose(f.K_depth, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])

    def test_intrinsics_from_rgb_header(self, tmp_path):
        root = make_tum(tmp_path / "t")
        txt = root / "rgb.txt"
        txt.write_text("# file: 'rgbd_dataset_freiburg1_rpy.bag'\n" + txt.read_text())
        assert read(root, max_frames=1)[0].K_depth[0, 0] == pytest.approx(517.3)

    def test_no_intrinsics_says_how(self, tmp_path):
        with pytest.raises(CaptureError, match=r"--intrinsics FX,FY,CX,CY"):
            open_capture(make_tum(tmp_path / "t"))

    def test_missing_groundtruth(self, tmp_path):
        root = make_tum(tmp_path / "t")
        (root / "groundtruth.txt").unlink()
        with pytest.raises(CaptureError, match=r"groundtruth\.txt"):
            open_capture(root, CaptureOptions(intrinsics=K_TUM))

    @pytest.mark.parametrize("bad", ["1.0000 1 2 3 nan 0 0 1", "1.0000 1 2 3 0 0 0 0", "1.0 x"])
    def test_bad_pose_names_file_and_line(self, tmp_path, bad):
        root = make_tum(tmp_path / "t")
        gt = root / "groundtruth.txt"
        gt.write_text(gt.read_text() + bad + "\n")
        with pytest.raises(CaptureError, match=r"groundtruth\.txt line 34"):
            open_capture(root, CaptureOptions(intrinsics=K_TUM))

    def test_missing_depth_file(self, tmp_path):
        root = make_tum(tmp_path / "t")
        (root / "depth" / "1.103000.png").unlink()
        with pytest.raises(CaptureError, match=r"1\.103000\.png: file is missing"):
            open_capture(root, CaptureOptions(intrinsics=K_TUM))

    def test_8bit_depth_at_open(self, tmp_path):
        root = make_tum(tmp_path / "t")
        save_u8(root / "depth" / "1.004000.png", np.full((24, 32), 5))
        with pytest.raises(CaptureError, match=r"1\.004000\.png: depth must be .*16-bit"):
            open_capture(root, CaptureOptions(intrinsics=K_TUM))

    def test_rgb_depth_and_corrupt_colour_at_load(self, tmp_path):
        root = make_tum(tmp_path / "t")
        save_rgb(root / "depth" / "1.103000.png")
        with pytest.raises(CaptureError, match=r"1\.103000\.png: depth must be"):
            read(root, intrinsics=K_TUM)
        root = make_tum(tmp_path / "u")
        truncate(root / "rgb" / "1.000000.png")
        with pytest.raises(CaptureError, match=r"1\.000000\.png: unreadable"):
            read(root, intrinsics=K_TUM)

    def test_nothing_associates(self, tmp_path):
        root = make_tum(tmp_path / "t")
        (root / "groundtruth.txt").write_text("5.0 0 0 0 0 0 0 1\n")
        with pytest.raises(CaptureError, match=r"same sequence"):
            open_capture(root, CaptureOptions(intrinsics=K_TUM))


# ----------------------------------------------------------------- 3d Scanner App

K_IPHONE = np.array([[30.0, 0, 15.5], [0, 30, 11.5], [0, 0, 1]])  # for the 32x24 jpg
K_IPHONE_DEPTH = np.array([[15.0, 0, 7.5], [0, 15, 5.5], [0, 0, 1]])  # at 16x12


def conf_map() -> np.ndarray:
    c = np.full((12, 16), 2, dtype=np.uint8)
    c[0], c[1] = 0, 1
    return c


def make_scanner3d(root: Path, poses: list[np.ndarray] | None = None) -> Path:
    """Frames 0..3 with depth (frame 2 lost tracking), frame 4 colour only."""
    root.mkdir(parents=True)
    if poses is None:
        inf = np.full((4, 4), np.inf)
        poses = [np.eye(4), translation(1, 2, 3), inf, RZ90, np.eye(4)]
    for i, pose in enumerate(poses):
        stem = f"{i:05d}"
        save_rgb(root / f"frame_{stem}.jpg", value=40 * i)
        meta = {
            "intrinsics": K_IPHONE.reshape(-1).tolist(),
            # JSON has no inf: write it quoted, as some writers do; NaN goes out as the NaN token.
            "cameraPoseARFrame": ["inf" if np.isinf(v) else float(v) for v in pose.reshape(-1)],
            "time": 100.0 + i / 10,
        }
        (root / f"frame_{stem}.json").write_text(json.dumps(meta))
        if i < 4:
            save_u16(root / f"depth_{stem}.png", depth_mm(12, 16, 1000 + 250 * i))
            save_u8(root / f"conf_{stem}.png", conf_map())
    (root / "info.json").write_text("{}")
    return root


class TestScanner3D:
    def test_reads_exact(self, tmp_path):
        reader = open_capture(make_scanner3d(tmp_path / "scan"))
        assert reader.format_name == "scanner3d" and len(reader) == 4  # colour-only left out
        frames = list(reader)
        assert [f.index for f in frames] == [0, 1, 3]
        assert reader.skipped.reasons == {"tracking lost (pose has inf/NaN)": [2]}
        f0, f1, f3 = frames
        np.testing.assert_array_equal(f0.T_world_cam, GL_TO_CV)  # ARKit identity
        np.testing.assert_array_equal(f1.T_world_cam, translation(1, 2, 3) @ GL_TO_CV)
        np.testing.assert_array_equal(f3.T_world_cam, RZ90 @ GL_TO_CV)
        np.testing.assert_allclose(f0.K_color, K_IPHONE)
        np.testing.assert_allclose(f0.K_depth, K_IPHONE_DEPTH)
        assert f0.rgb.shape == (24, 32, 3) and f0.depth.shape == (12, 16)
        assert f1.depth[5, 5] == pytest.approx(1.25) and f1.depth[1, 1] == pytest.approx(3.0)
        assert (f1.depth[0] == 0).all()  # confidence 0 < default min_confidence 1
        assert f1.timestamp == pytest.approx(100.1)
        np.testing.assert_array_equal(f1.confidence, conf_map())

    def test_options(self, tmp_path):
        root = make_scanner3d(tmp_path / "scan")
        assert [f.index for f in read(root, stride=2)] == [0]  # 2 is skipped
        assert [f.index for f in read(root, max_frames=2)] == [0, 1]
        assert read(root, max_depth_m=2.0)[0].depth[1, 1] == 0
        f = read(root, min_confidence=2, max_frames=1)[0]
        assert (f.depth[:2] == 0).all() and (f.depth[2:3, 2:] > 0).all()
        f = read(root, min_confidence=0, max_frames=1)[0]
        assert f.depth[0, 5] == pytest.approx(1.0)
        f = read(root, color_scale=0.5, max_frames=1)[0]
        assert f.rgb.shape == (12, 16, 3)
        np.testing.assert_allclose(f.K_color, K_IPHONE_DEPTH)
        np.testing.assert_allclose(f.K_depth, K_IPHONE_DEPTH)

    def test_unparsable_json_names_file(self, tmp_path):
        root = make_scanner3d(tmp_path / "scan")
        (root / "frame_00001.json").write_text('{"intrinsics": [1, 2')
        with pytest.raises(CaptureError, match=r"frame_00001\.json: not valid JSON"):
            open_capture(root)

    def test_missing_key_names_file_and_key(self, tmp_path):
        root = make_scanner3d(tmp_path / "scan")
        (root / "frame_00003.json").write_text(json.dumps({"intrinsics": [1] * 9}))
        with pytest.raises(CaptureError, match=r"frame_00003\.json: key 'cameraPoseARFrame'"):
            open_capture(root)

    def test_garbled_pose_names_file(self, tmp_path):
        root = make_scanner3d(tmp_path / "scan", poses=[np.eye(4), np.full((4, 4), 2.0)])
        with pytest.raises(CaptureError, match=r"frame_00001\.json key 'cameraPoseARFrame'"):
            open_capture(root)

    def test_nan_pose_is_skipped(self, tmp_path):
        root = make_scanner3d(tmp_path / "scan", poses=[np.full((4, 4), np.nan), np.eye(4)])
        reader = open_capture(root)
        assert [f.index for f in reader] == [1] and reader.skipped.count == 1

    def test_missing_jpg_names_file(self, tmp_path):
        root = make_scanner3d(tmp_path / "scan")
        (root / "frame_00001.jpg").unlink()
        with pytest.raises(CaptureError, match=r"frame_00001\.jpg: file is missing"):
            open_capture(root)

    def test_bad_depth_and_confidence(self, tmp_path):
        root = make_scanner3d(tmp_path / "a")
        save_u8(root / "depth_00000.png", np.full((12, 16), 1))
        with pytest.raises(CaptureError, match=r"depth_00000\.png: depth must be"):
            open_capture(root)
        root = make_scanner3d(tmp_path / "b")
        save_u8(root / "conf_00001.png", np.full((12, 16), 255))
        with pytest.raises(CaptureError, match=r"conf_00001\.png: values up to 255"):
            read(root)
        root = make_scanner3d(tmp_path / "c")
        truncate(root / "depth_00001.png")
        with pytest.raises(CaptureError, match=r"depth_00001\.png: unreadable"):
            read(root)


# ------------------------------------------------------------------------- ScanNet

K_SN_COLOR = np.array([[60.0, 0, 31.5], [0, 60, 23.5], [0, 0, 1]])  # for 64x48 colour
K_SN_DEPTH = np.array([[29.0, 0, 15.0], [0, 29.5, 11.0], [0, 0, 1]])  # for 32x24 depth


def make_scannet(root: Path, numbers=(0, 1, 2, 10)) -> Path:
    """Frames 0, 1, 2, 10; frame 2 lost tracking (-inf pose)."""
    for name, K in (("color", K_SN_COLOR), ("depth", K_SN_DEPTH)):
        M = np.eye(4)
        M[:3, :3] = K
        write_matrix(root / "intrinsic" / f"intrinsic_{name}.txt", M)
    for n in numbers:
        save_rgb(root / "color" / f"{n}.jpg", 64, 48)
        save_u16(root / "depth" / f"{n}.png", depth_mm(24, 32, 800 + n))
        pose = np.full((4, 4), -np.inf) if n == 2 else translation(n, 0, 0)
        write_matrix(root / "pose" / f"{n}.txt", pose)
    return root


class TestScanNet:
    def test_reads_exact(self, tmp_path):
        reader = open_capture(make_scannet(tmp_path / "scene0000_00"))
        assert reader.format_name == "scannet" and len(reader) == 4
        frames = list(reader)
        assert [f.name for f in frames] == ["0", "1", "10"]  # numeric order
        assert reader.skipped.reasons == {"tracking lost (pose has inf/NaN)": [2]}
        f = frames[2]
        np.testing.assert_array_equal(f.T_world_cam, translation(10, 0, 0))
        assert f.depth[5, 5] == pytest.approx(0.81) and f.depth[0, 0] == 0
        np.testing.assert_allclose(f.K_color, K_SN_COLOR)
        np.testing.assert_allclose(f.K_depth, K_SN_DEPTH)
        np.testing.assert_array_equal(f.T_color_depth, np.eye(4))

    def test_extrinsics(self, tmp_path):
        root = make_scannet(tmp_path / "s")
        write_matrix(root / "intrinsic" / "extrinsic_depth.txt", translation(0.05, 0, 0))
        write_matrix(root / "intrinsic" / "extrinsic_color.txt", np.eye(4))
        f = read(root, max_frames=1)[0]
        np.testing.assert_allclose(f.T_color_depth, translation(-0.05, 0, 0))

    def test_options(self, tmp_path):
        root = make_scannet(tmp_path / "s")
        assert [f.name for f in read(root, stride=2)] == ["0"]  # "2" is skipped
        assert [f.name for f in read(root, max_frames=2)] == ["0", "1"]
        assert read(root, max_depth_m=2.0)[0].depth[1, 1] == 0
        f = read(root, color_scale=0.5, max_frames=1)[0]
        assert f.rgb.shape == (24, 32, 3)
        np.testing.assert_allclose(f.K_color, scale_intrinsics(K_SN_COLOR, 0.5, 0.5))

    def test_missing_pose_names_file(self, tmp_path):
        root = make_scannet(tmp_path / "s")
        (root / "pose" / "1.txt").unlink()
        with pytest.raises(CaptureError, match=r"pose/1\.txt: file is missing"):
            open_capture(root)

    def test_extra_colour_frame_is_a_mismatch(self, tmp_path):
        root = make_scannet(tmp_path / "s")
        save_rgb(root / "color" / "11.jpg")
        with pytest.raises(CaptureError, match=r"depth/11\.png: file is missing"):
            open_capture(root)

    def test_garbled_pose_names_file(self, tmp_path):
        root = make_scannet(tmp_path / "s")
        (root / "pose" / "1.txt").write_text("1 0 0 0\n0 1 0 0\n")
        with pytest.raises(CaptureError, match=r"pose/1\.txt: expected 4x4"):
            read(root)

    def test_8bit_depth_and_corrupt_colour(self, tmp_path):
        root = make_scannet(tmp_path / "a")
        save_u8(root / "depth" / "0.png", np.full((24, 32), 9))
        with pytest.raises(CaptureError, match=r"depth/0\.png: depth must be"):
            open_capture(root)
        root = make_scannet(tmp_path / "b")
        truncate(root / "color" / "1.jpg")
        with pytest.raises(CaptureError, match=r"color/1\.jpg: unreadable"):
            read(root)

    def test_missing_intrinsics(self, tmp_path):
        root = make_scannet(tmp_path / "s")
        (root / "intrinsic" / "intrinsic_color.txt").unlink()
        with pytest.raises(CaptureError, match=r"intrinsic_color\.txt: file is missing"):
            open_capture(root)


# ---------------------------------------------------------------------- nerfstudio

K_NS = np.array([[30.0, 0, 16.0], [0, 31, 12.0], [0, 0, 1]])  # for 32x24 colour


def make_nerfstudio(root: Path, edit=None) -> Path:
    """Three frames, colour 32x24, depth 16x12 (mm); frame 2 has its own fl_x."""
    meta = {
        "camera_model": "OPENCV",
        "fl_x": 30.0, "fl_y": 31.0, "cx": 16.0, "cy": 12.0, "w": 32, "h": 24,
        "k1": 0.0,
        "applied_transform": [[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0]],
        "frames": [],
    }  # fmt: skip
    for i in (1, 2, 10):
        save_rgb(root / "images" / f"frame_{i:05d}.png", value=10 * i)
        save_u16(root / "depth" / f"frame_{i:05d}.png", depth_mm(12, 16, 1000 * i, far=500))
        frame = {
            "file_path": f"images/frame_{i:05d}.png",
            "depth_file_path": f"depth/frame_{i:05d}.png",
            "transform_matrix": (translation(i, 0, 0) if i > 1 else np.eye(4)).tolist(),
        }
        if i == 2:
            frame["fl_x"] = 20.0
        meta["frames"].append(frame)
    meta["frames"].reverse()  # sorted by file name on reading
    if edit is not None:
        edit(meta)
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


class TestNerfstudio:
    def test_reads_exact(self, tmp_path):
        reader = open_capture(make_nerfstudio(tmp_path / "ns"))
        assert reader.format_name == "nerfstudio"
        f1, f2, f10 = list(reader)
        assert [f.name for f in (f1, f2, f10)] == ["frame_00001", "frame_00002", "frame_00010"]
        np.testing.assert_array_equal(f1.T_world_cam, GL_TO_CV)
        np.testing.assert_array_equal(f10.T_world_cam, translation(10, 0, 0) @ GL_TO_CV)
        assert f1.depth[5, 5] == pytest.approx(1.0) and f1.depth[1, 1] == pytest.approx(0.5)
        assert f10.depth[5, 5] == pytest.approx(10.0) and f1.depth[0, 0] == 0
        np.testing.assert_allclose(f1.K_color, K_NS)
        np.testing.assert_allclose(f1.K_depth, [[15, 0, 7.75], [0, 15.5, 5.75], [0, 0, 1]])
        assert f2.K_color[0, 0] == 20.0 and f2.K_depth[0, 0] == 10.0  # per-frame fl_x

    def test_depth_scale_key(self, tmp_path):
        root = make_nerfstudio(tmp_path / "ns", lambda m: m.update(depth_unit_scale_factor=1e-4))
        assert read(root)[0].depth[5, 5] == pytest.approx(0.1)

    def test_options(self, tmp_path):
        root = make_nerfstudio(tmp_path / "ns")
        assert [f.name for f in read(root, stride=2)] == ["frame_00001", "frame_00010"]
        assert len(read(root, max_frames=1)) == 1
        assert read(root, max_depth_m=5.0)[2].depth[5, 5] == 0
        f = read(root, color_scale=0.5)[0]
        assert f.rgb.shape == (12, 16, 3)
        np.testing.assert_allclose(f.K_color, f.K_depth)

    def test_needs_depth(self, tmp_path):
        def drop(meta):
            for f in meta["frames"]:
                del f["depth_file_path"]

        with pytest.raises(
            CaptureError, match=r"transforms\.json: no frame has a 'depth_file_path'"
        ):
            open_capture(make_nerfstudio(tmp_path / "ns", drop))

    def test_unparsable_json(self, tmp_path):
        root = make_nerfstudio(tmp_path / "ns")
        truncate(root / "transforms.json")
        with pytest.raises(CaptureError, match=r"transforms\.json: not valid JSON"):
            open_capture(root)

    def test_missing_key_and_nan_pose(self, tmp_path):
        root = make_nerfstudio(tmp_path / "a", lambda m: m["frames"][1].pop("transform_matrix"))
        with pytest.raises(CaptureError, match=r"frames\[1\]: key 'transform_matrix'"):
            open_capture(root)
        nan = np.full((4, 4), np.nan).tolist()
        root = make_nerfstudio(
            tmp_path / "b", lambda m: m["frames"][0].update(transform_matrix=nan)
        )
        with pytest.raises(CaptureError, match=r"frames\[0\] key 'transform_matrix'.*NaN"):
            open_capture(root)
        root = make_nerfstudio(tmp_path / "c", lambda m: m.pop("fl_y"))
        with pytest.raises(CaptureError, match=r"key 'fl_y' is missing"):
            open_capture(root)

    def test_missing_and_bad_files(self, tmp_path):
        root = make_nerfstudio(tmp_path / "a")
        (root / "depth" / "frame_00002.png").unlink()
        with pytest.raises(CaptureError, match=r"depth/frame_00002\.png: file is missing"):
            open_capture(root)
        root = make_nerfstudio(tmp_path / "b")
        save_rgb(root / "depth" / "frame_00001.png", 16, 12)
        with pytest.raises(CaptureError, match=r"depth/frame_00001\.png: depth must be"):
            open_capture(root)
        root = make_nerfstudio(tmp_path / "c")
        save_u16(root / "depth" / "frame_00002.png", np.ones((10, 16)))
        with pytest.raises(CaptureError, match=r"depth/frame_00002\.png: depth is 16x10"):
            read(root)


# ----------------------------------------------------------------------- detection

BUILDERS = {
    "7scenes": make_7scenes,
    "tum": make_tum,
    "scanner3d": make_scanner3d,
    "scannet": make_scannet,
    "nerfstudio": make_nerfstudio,
}


class TestDetection:
    def test_every_format_is_registered_and_tested(self):
        assert set(READERS) == set(BUILDERS)

    @pytest.mark.parametrize("name", sorted(BUILDERS))
    def test_each_folder_claimed_by_exactly_its_reader(self, tmp_path, name):
        root = BUILDERS[name](tmp_path / "capture")
        assert [n for n, r in READERS.items() if r.probe(root)] == [name]
        assert detect_format(root) == name

    def test_unknown_folder_names_supported_formats(self, tmp_path):
        (tmp_path / "notes.txt").write_text("hello")
        with pytest.raises(CaptureError, match=r"not a known capture format") as err:
            open_capture(tmp_path)
        for name in READERS:
            assert name in str(err.value)

    def test_not_a_folder_and_unknown_format(self, tmp_path):
        with pytest.raises(CaptureError, match=r"not a folder"):
            open_capture(tmp_path / "absent")
        with pytest.raises(CaptureError, match=r"unknown capture format 'polycam'"):
            open_capture(tmp_path, format="polycam")


# ----------------------------------------------------------------------- real data


def real(name: str) -> Path:
    path = DATA / name
    if not path.is_dir():
        pytest.skip(f"real data not present: {path}")
    return path


def check_real_frames(frames, *, far_m: float) -> None:
    assert len(frames) == 3
    for f in frames:
        valid = f.depth[f.depth > 0]
        assert valid.size > 0.5 * f.depth.size
        assert 0.3 < float(np.median(valid)) < far_m and float(valid.max()) < 10
        assert_rotation(f.T_world_cam)
        assert f.rgb.shape == (480, 640, 3) and f.depth.shape == (480, 640)


class TestRealData:
    def test_7scenes_redkitchen(self):
        root = real("7scenes-redkitchen")
        assert detect_format(root) == "7scenes"
        frames = read(root, max_frames=3)
        check_real_frames(frames, far_m=4)
        np.testing.assert_allclose(frames[0].K_depth, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])

    def test_tum_fr1_rpy(self):
        root = real("tum-fr1-rpy")
        assert detect_format(root) == "tum"
        reader = open_capture(root, CaptureOptions(max_frames=3))
        matched = [e for e in reader._entries if e.skip_reason is None]
        assert len(reader._entries) == 61 and len(matched) >= 58
        frames = list(reader)
        check_real_frames(frames, far_m=4)
        assert frames[0].K_depth[0, 0] == pytest.approx(517.3)  # freiburg1, from "fr1"
        assert all(abs(e.timestamp - float(e.depth.stem)) < 0.02 for e in matched)
        # Ground truth puts the Kinect about 1.3 m off the origin, looking at the desk.
        assert 1.0 < np.linalg.norm(frames[0].T_world_cam[:3, 3]) < 3.0
