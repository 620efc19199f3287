"""iPhone / iPad "3d Scanner App" "All Data" export.

Per frame number N (any zero padding): ``frame_N.jpg`` (colour, 1920x1440), ``frame_N.json``
(``intrinsics``: 9 numbers, 3x3 row-major K of the jpg; ``cameraPoseARFrame``: 16 numbers,
row-major 4x4 camera-to-world in ARKit camera axes; optional ``time`` in seconds),
``depth_N.png`` (uint16 mm, 256x192) and ``conf_N.png`` (ARKit confidence 0/1/2). Some exports
keep depth for every k-th frame only: frames are paired by number and colour-only frames are
left out. Poses with inf/NaN (ARKit lost tracking) are skipped and counted.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from insitu.capture._files import json_numbers, load_json
from insitu.capture.base import CaptureOptions, CaptureReader, check_pose
from insitu.capture.conventions import opengl_to_opencv, scale_intrinsics
from insitu.capture.frame import Frame
from insitu.capture.imageio import (
    aspect_matches,
    check_depth_header,
    image_size,
    read_color,
    read_depth_u16,
    read_u8_map,
)
from insitu.errors import CaptureError

log = logging.getLogger(__name__)

_NAME = re.compile(r"^(frame|depth|conf)_(\d+)\.(jpg|json|png)$")
_KINDS = {("frame", "jpg"), ("frame", "json"), ("depth", "png"), ("conf", "png")}


def _by_number(path: Path) -> dict[tuple[str, str], dict[int, Path]]:
    files: dict[tuple[str, str], dict[int, Path]] = {k: {} for k in _KINDS}
    for p in path.iterdir():
        m = _NAME.match(p.name)
        if m and (m.group(1), m.group(3)) in _KINDS:
            files[m.group(1), m.group(3)][int(m.group(2))] = p
    return files


class Scanner3DReader(CaptureReader):
    format_name = "scanner3d"
    description = '3d Scanner App "All Data" export (frame_N.jpg/.json, depth_N.png, conf_N.png)'

    def __init__(self, path: str | Path, options: CaptureOptions | None = None) -> None:
        super().__init__(path, options)
        if self.options.intrinsics or self.options.color_intrinsics:
            log.warning("%s: intrinsics options ignored: each frame's JSON has its K", self.path)

    @classmethod
    def probe(cls, path: Path) -> bool:
        return any(path.glob("frame_*.json")) and any(path.glob("depth_*.png"))

    def _list(self) -> list[tuple[int, Path, Path, Path | None, np.ndarray, np.ndarray, float]]:
        files = _by_number(self.path)
        depth, jpg, meta = files["depth", "png"], files["frame", "jpg"], files["frame", "json"]
        conf = files["conf", "png"]
        entries = []
        for n in sorted(depth):
            digits = _NAME.match(depth[n].name).group(2)
            for kind, ext in (("frame", "jpg"), ("frame", "json")) + (
                (("conf", "png"),) if conf else ()
            ):
                if n not in files[kind, ext]:
                    raise CaptureError(
                        f"{self.path / f'{kind}_{digits}.{ext}'}: file is missing "
                        f"(its depth image {depth[n].name} exists)"
                    )
            data = load_json(meta[n])
            where = str(meta[n])
            K = json_numbers(data, "intrinsics", 9, where).reshape(3, 3)
            if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0):
                raise CaptureError(f"{where}: key 'intrinsics' is not a valid camera matrix")
            T = json_numbers(data, "cameraPoseARFrame", 16, where).reshape(4, 4)
            if np.isfinite(T).all():  # non-finite = tracking lost: skipped at load, counted
                T = check_pose(opengl_to_opencv(T), f"{where} key 'cameraPoseARFrame'")
            t = data.get("time")
            t = float(t) if isinstance(t, int | float) and not isinstance(t, bool) else float(n)
            entries.append((n, jpg[n], depth[n], conf.get(n), K, T, t))
        if entries:
            check_depth_header(entries[0][2])
        color_only = len(set(jpg) - set(depth))
        if color_only:
            log.info("%s: %d colour frames have no depth and are left out", self.path, color_only)
        if not conf and entries:
            log.info("%s: no conf_N.png files: depth confidence not filtered", self.path)
        return entries

    def _load(self, entry, index: int) -> Frame | None:
        _, color_path, depth_path, conf_path, K, T, t = entry
        if not np.isfinite(T).all():
            self.skipped.add("tracking lost (pose has inf/NaN)", index)
            return None
        raw = read_depth_u16(depth_path)
        conf = read_u8_map(conf_path, max_value=2) if conf_path is not None else None
        depth = self.postprocess_depth(raw.astype(np.float32) / 1000.0, str(depth_path), conf)
        rgb = read_color(color_path, self.options.color_scale)
        W, H = image_size(color_path)
        h, w = depth.shape
        if not aspect_matches((W, H), (w, h)):
            raise CaptureError(
                f"{depth_path}: depth {w}x{h} and colour {W}x{H} ({color_path.name}) differ in "
                "aspect ratio, so the depth intrinsics cannot be derived"
            )
        return Frame(
            rgb=rgb,
            depth=depth,
            K_depth=scale_intrinsics(K, w / W, h / H),
            K_color=scale_intrinsics(K, rgb.shape[1] / W, rgb.shape[0] / H),
            T_world_cam=T,
            timestamp=t,
            index=index,
            confidence=conf,
            name=color_path.stem,
        )
