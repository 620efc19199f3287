"""ScanNet frames as exported by ScanNet's SensReader.

``color/N.jpg`` (1296x968), ``depth/N.png`` (uint16 mm, 640x480, 0 invalid), ``pose/N.txt``
(4x4 camera-to-world, metres; rows of ``-inf`` where tracking was lost: skipped and counted),
``intrinsic/intrinsic_color.txt`` and ``intrinsic/intrinsic_depth.txt`` (4x4, K is the 3x3
top-left). Optional ``intrinsic/extrinsic_color.txt`` / ``extrinsic_depth.txt`` are each
sensor's rig-to-camera ("world-to-camera" in ScanNet's sensorData.h) transform, giving
T_color_depth = E_color @ inv(E_depth); the poses are taken as the depth camera's. Both are
identity in released scans.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from insitu.capture.base import CaptureOptions, CaptureReader, check_pose
from insitu.capture.conventions import scale_intrinsics
from insitu.capture.frame import Frame
from insitu.capture.imageio import (
    check_depth_header,
    image_size,
    read_color,
    read_depth_u16,
    read_matrix,
)
from insitu.errors import CaptureError

log = logging.getLogger(__name__)


def _numbered(folder: Path, suffixes: tuple[str, ...]) -> dict[int, Path]:
    """``{N: path}`` for files named ``N.<suffix>`` in ``folder``."""
    if not folder.is_dir():
        raise CaptureError(f"{folder}: folder is missing")
    out: dict[int, Path] = {}
    for p in folder.iterdir():
        if p.suffix.lower() in suffixes and p.stem.isdigit():
            out[int(p.stem)] = p
    return out


def _intrinsics(path: Path) -> np.ndarray:
    K = read_matrix(path, (4, 4))[:3, :3]
    if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0):
        raise CaptureError(f"{path}: not a valid camera matrix")
    return K


class ScanNetReader(CaptureReader):
    format_name = "scannet"
    description = "ScanNet SensReader export (color/, depth/, pose/, intrinsic/)"

    def __init__(self, path: str | Path, options: CaptureOptions | None = None) -> None:
        super().__init__(path, options)
        if self.options.intrinsics or self.options.color_intrinsics:
            log.warning("%s: intrinsics options ignored: intrinsic/ has the K", self.path)

    @classmethod
    def probe(cls, path: Path) -> bool:
        return (path / "intrinsic" / "intrinsic_depth.txt").is_file() and all(
            (path / d).is_dir() for d in ("color", "depth", "pose")
        )

    def _list(self) -> list[tuple[int, Path, Path, Path]]:
        intr = self.path / "intrinsic"
        self.K_depth = _intrinsics(intr / "intrinsic_depth.txt")
        self.K_color = _intrinsics(intr / "intrinsic_color.txt")
        E = {}
        for name in ("color", "depth"):
            p = intr / f"extrinsic_{name}.txt"
            E[name] = check_pose(read_matrix(p, (4, 4)), str(p)) if p.is_file() else np.eye(4)
        self.T_color_depth = E["color"] @ np.linalg.inv(E["depth"])

        color = _numbered(self.path / "color", (".jpg", ".png"))
        depth = _numbered(self.path / "depth", (".png",))
        pose = _numbered(self.path / "pose", (".txt",))
        folders = {"color": color, "depth": depth, "pose": pose}
        numbers = set(color) | set(depth) | set(pose)
        for name, files in folders.items():
            missing = sorted(numbers - set(files))
            if missing:
                n = missing[0]
                have = " and ".join(f"{k}/{v[n].name}" for k, v in folders.items() if n in v)
                counts = ", ".join(f"{k}/ {len(v)}" for k, v in folders.items())
                ext = ".txt" if name == "pose" else ".png" if name == "depth" else ".jpg"
                raise CaptureError(
                    f"{self.path / name / f'{n}{ext}'}: file is missing ({have} exist; "
                    f"{len(missing)} missing in {name}/; files: {counts})"
                )
        if numbers:
            check_depth_header(depth[min(numbers)])
        return [(n, color[n], depth[n], pose[n]) for n in sorted(numbers)]

    def _load(self, entry, index: int) -> Frame | None:
        n, color_path, depth_path, pose_path = entry
        T = read_matrix(pose_path, (4, 4))
        if not np.isfinite(T).all():
            self.skipped.add("tracking lost (pose has inf/NaN)", index)
            return None
        T = check_pose(T, str(pose_path))
        raw = read_depth_u16(depth_path)
        depth = self.postprocess_depth(raw.astype(np.float32) / 1000.0, str(depth_path))
        rgb = read_color(color_path, self.options.color_scale)
        W, H = image_size(color_path)
        return Frame(
            rgb=rgb,
            depth=depth,
            K_depth=self.K_depth,
            K_color=scale_intrinsics(self.K_color, rgb.shape[1] / W, rgb.shape[0] / H),
            T_world_cam=T,
            timestamp=float(n),
            index=index,
            T_color_depth=self.T_color_depth,
            name=str(n),
        )
