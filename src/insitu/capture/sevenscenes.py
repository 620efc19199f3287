"""7-Scenes / tsdf-fusion-python layout.

``frame-%06d.color.jpg|png``, ``frame-%06d.depth.png`` (uint16 mm; 0 and 65535 invalid),
``frame-%06d.pose.txt`` (4x4 camera-to-world, metres) and ``camera-intrinsics.txt`` (3x3 K
of the depth image). Optional ``color-intrinsics.txt`` (3x3 K of the colour image) and
``depth-to-color.txt`` (4x4) describe an unregistered colour camera; without them colour is
assumed registered to depth, with K scaled by the resolution ratio.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from insitu.capture.base import CaptureReader, check_pose
from insitu.capture.conventions import intrinsics_matrix, scale_intrinsics
from insitu.capture.frame import Frame
from insitu.capture.imageio import read_color, read_depth_u16, read_matrix
from insitu.errors import CaptureError

_DEPTH = re.compile(r"^frame-(\d+)\.depth\.png$")


class SevenScenesReader(CaptureReader):
    format_name = "7scenes"
    description = "7-Scenes / tsdf-fusion layout (frame-NNNNNN.{color.jpg,depth.png,pose.txt})"
    color_intrinsics_file = "color-intrinsics.txt"

    @classmethod
    def probe(cls, path: Path) -> bool:
        return (path / "camera-intrinsics.txt").is_file() and any(path.glob("frame-*.depth.png"))

    def _list(self) -> list[tuple[str, Path, Path, Path]]:
        self.K_depth = read_matrix(self.path / "camera-intrinsics.txt", (3, 3))
        kc = self.path / self.color_intrinsics_file
        self.K_color_file = read_matrix(kc, (3, 3)) if kc.is_file() else None
        d2c = self.path / "depth-to-color.txt"
        self.T_color_depth = (
            check_pose(read_matrix(d2c, (4, 4)), str(d2c)) if d2c.is_file() else np.eye(4)
        )
        entries = []
        for p in sorted(self.path.glob("frame-*.depth.png")):
            m = _DEPTH.match(p.name)
            if not m:
                continue
            stem = f"frame-{m.group(1)}"
            color = self.path / f"{stem}.color.jpg"
            if not color.is_file():
                color = self.path / f"{stem}.color.png"
            pose = self.path / f"{stem}.pose.txt"
            for needed in (color, pose):
                if not needed.is_file():
                    raise CaptureError(
                        f"{needed}: file is missing (its depth image {p.name} exists)"
                    )
            entries.append((stem, color, p, pose))
        return entries

    def _load(self, entry, index: int) -> Frame:
        stem, color_path, depth_path, pose_path = entry
        raw = read_depth_u16(depth_path)
        depth = np.where(raw == 65535, 0, raw).astype(np.float32) / 1000.0
        depth = self.postprocess_depth(depth, str(depth_path))
        rgb = read_color(color_path, self.options.color_scale)
        T = check_pose(read_matrix(pose_path, (4, 4)), str(pose_path))
        s = self.options.color_scale
        if self.options.color_intrinsics is not None:
            K_color = scale_intrinsics(intrinsics_matrix(*self.options.color_intrinsics), s, s)
        elif self.K_color_file is not None:
            K_color = scale_intrinsics(self.K_color_file, s, s)
        else:
            K_color = scale_intrinsics(
                self.K_depth, rgb.shape[1] / depth.shape[1], rgb.shape[0] / depth.shape[0]
            )
        return Frame(
            rgb=rgb,
            depth=depth,
            K_depth=self.K_depth,
            K_color=K_color,
            T_world_cam=T,
            timestamp=float(index),
            index=index,
            T_color_depth=self.T_color_depth,
            name=stem,
        )
