"""nerfstudio ``transforms.json`` with depth (Polycam, Record3D, ... after ns-process-data).

Intrinsics ``fl_x, fl_y, cx, cy, w, h`` are global or per frame (per frame wins) and describe
the colour image at ``w`` x ``h``. Each frame has ``file_path``, ``depth_file_path`` (relative
to the json's folder) and ``transform_matrix`` (4x4 camera-to-world, OpenGL camera axes).
Depth is a 16-bit image (or a ``.npy`` array) times ``depth_unit_scale_factor`` (default 1e-3,
i.e. millimetres), registered to colour but possibly at another resolution: K is scaled to it,
depth is never resampled. ``applied_transform`` (the world re-orientation ns-process-data
applied) is ignored: poses are used as written. Distortion coefficients are ignored.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from insitu.capture._files import json_number, json_numbers, load_json
from insitu.capture.base import CaptureOptions, CaptureReader, check_pose
from insitu.capture.conventions import intrinsics_matrix, opengl_to_opencv, scale_intrinsics
from insitu.capture.frame import Frame
from insitu.capture.imageio import (
    aspect_matches,
    check_depth_header,
    image_size,
    read_color,
    read_depth_u16,
)
from insitu.errors import CaptureError

log = logging.getLogger(__name__)

_UNSUPPORTED_MODELS = {"OPENCV_FISHEYE", "EQUIRECTANGULAR", "FISHEYE624"}
_CAMERA_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h")


def _natural_key(text: str) -> list:
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", text)]


class NerfstudioReader(CaptureReader):
    format_name = "nerfstudio"
    description = "nerfstudio transforms.json with depth_file_path (Polycam, Record3D, ...)"

    def __init__(self, path: str | Path, options: CaptureOptions | None = None) -> None:
        super().__init__(path, options)
        if self.options.intrinsics or self.options.color_intrinsics:
            log.warning("%s: intrinsics options ignored: transforms.json has the K", self.path)

    @classmethod
    def probe(cls, path: Path) -> bool:
        return (path / "transforms.json").is_file()

    def _list(self) -> list[tuple[str, Path, Path, np.ndarray, np.ndarray, tuple[int, int]]]:
        json_path = self.path / "transforms.json"
        meta = load_json(json_path)
        frames = meta.get("frames")
        if not isinstance(frames, list) or not frames:
            raise CaptureError(f"{json_path}: key 'frames' is missing or empty")
        model = meta.get("camera_model")
        if model in _UNSUPPORTED_MODELS:
            raise CaptureError(f"{json_path}: camera_model {model} is not a pinhole camera")
        self.depth_scale = json_number(
            meta, "depth_unit_scale_factor", str(json_path), default=1e-3
        )
        if not self.depth_scale > 0:
            raise CaptureError(f"{json_path}: depth_unit_scale_factor must be > 0")
        if not any(isinstance(f, dict) and "depth_file_path" in f for f in frames):
            raise CaptureError(
                f"{json_path}: no frame has a 'depth_file_path'; insitu needs depth (export "
                "with depth, e.g. ns-process-data polycam/record3d on a capture that has it)"
            )
        entries = []
        for i, f in enumerate(frames):
            where = f"{json_path} frames[{i}]"
            if not isinstance(f, dict):
                raise CaptureError(f"{where}: expected an object")
            paths = []
            for key in ("file_path", "depth_file_path"):
                if not isinstance(f.get(key), str):
                    raise CaptureError(f"{where}: key {key!r} is missing or not a string")
                p = self.path / f[key]
                if not p.is_file():
                    raise CaptureError(f"{p}: file is missing ({where} {key})")
                paths.append(p)
            cam = {k: f[k] if k in f else meta[k] for k in _CAMERA_KEYS if k in f or k in meta}
            cam = {k: json_number(cam, k, f"{where} (or the top level)") for k in _CAMERA_KEYS}
            if min(cam["fl_x"], cam["fl_y"], cam["w"], cam["h"]) <= 0:
                raise CaptureError(f"{where}: fl_x, fl_y, w, h must be > 0")
            K = intrinsics_matrix(cam["fl_x"], cam["fl_y"], cam["cx"], cam["cy"])
            T = json_numbers(f, "transform_matrix", 16, where).reshape(4, 4)
            T = check_pose(opengl_to_opencv(T), f"{where} key 'transform_matrix'")
            entries.append((f["file_path"], *paths, K, T, (int(cam["w"]), int(cam["h"]))))
        entries.sort(key=lambda e: _natural_key(e[0]))
        if entries[0][2].suffix.lower() != ".npy":
            check_depth_header(entries[0][2])
        return entries

    def _read_depth(self, path: Path) -> np.ndarray:
        if path.suffix.lower() == ".npy":
            try:
                arr = np.load(path, allow_pickle=False)
            except (OSError, ValueError) as exc:
                raise CaptureError(f"{path}: unreadable .npy ({exc})") from None
            if arr.ndim != 2 or arr.dtype.kind not in "fiu":
                raise CaptureError(f"{path}: depth must be a 2-D numeric array, got {arr.shape}")
            return arr.astype(np.float32) * np.float32(self.depth_scale)
        return read_depth_u16(path).astype(np.float32) * np.float32(self.depth_scale)

    def _load(self, entry, index: int) -> Frame:
        _, color_path, depth_path, K, T, (w, h) = entry
        depth = self.postprocess_depth(self._read_depth(depth_path), str(depth_path))
        rgb = read_color(color_path, self.options.color_scale)
        dh, dw = depth.shape
        for what, size in (("depth", (dw, dh)), ("colour", image_size(color_path))):
            if not aspect_matches((w, h), size):
                bad = depth_path if what == "depth" else color_path
                raise CaptureError(
                    f"{bad}: {what} is {size[0]}x{size[1]}, not the aspect ratio of the "
                    f"{w}x{h} camera in transforms.json"
                )
        return Frame(
            rgb=rgb,
            depth=depth,
            K_depth=scale_intrinsics(K, dw / w, dh / h),
            K_color=scale_intrinsics(K, rgb.shape[1] / w, rgb.shape[0] / h),
            T_world_cam=T,
            timestamp=float(index),
            index=index,
            name=color_path.stem,
        )
