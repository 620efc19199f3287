"""Write a rendered room as a 7-Scenes capture folder, plus labels and ground truth.

Per frame: ``frame-%06d.color.png`` (RGB), ``frame-%06d.depth.png`` (uint16 millimetres,
0 = missing), ``frame-%06d.pose.txt`` (4x4 camera-to-world, written with 17 significant
digits so it reads back exactly), ``frame-%06d.instance.png`` and ``frame-%06d.class.png``
(uint16 labels). Once: ``camera-intrinsics.txt`` (3x3 K) and ``ground_truth.json``.
The output is a pure function of the arguments: the same seed gives byte-identical files.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
from PIL import Image

from insitu.errors import ConfigError
from insitu.synth.catalog import CLASS_IDS
from insitu.synth.day2 import ObjectChange
from insitu.synth.effects import SensorEffects
from insitu.synth.render import RenderedFrame, render_capture
from insitu.synth.room import Room
from insitu.synth.serialize import room_to_dict
from insitu.synth.trajectory import Camera, orbit_trajectory

GT_FORMAT = "insitu-synth/1"


def rgb_digest(rgb: np.ndarray) -> str:
    """SHA-1 of an (H, W, 3) uint8 image's shape and bytes (identifies a frame by content)."""
    h = hashlib.sha1(repr(tuple(rgb.shape)).encode())
    h.update(np.ascontiguousarray(rgb, dtype=np.uint8).tobytes())
    return h.hexdigest()


def write_frame(out_dir: Path, frame: RenderedFrame) -> None:
    """Write one frame's five files into ``out_dir``."""
    stem = out_dir / f"frame-{frame.index:06d}"
    _png(frame.rgb, f"{stem}.color.png")
    mm = np.round(frame.depth.astype(np.float64) * 1000.0)
    _png(np.where((mm > 0) & (mm < 65535), mm, 0).astype(np.uint16), f"{stem}.depth.png")
    _png(frame.instance.astype(np.uint16), f"{stem}.instance.png")
    _png(frame.class_id.astype(np.uint16), f"{stem}.class.png")
    _matrix(frame.T_world_cam, f"{stem}.pose.txt")


def _png(arr: np.ndarray, path: str) -> None:
    Image.fromarray(arr).save(path, format="PNG", compress_level=1)


def _matrix(M: np.ndarray, path: str | Path) -> None:
    Path(path).write_text("\n".join(" ".join(f"{x:.17g}" for x in row) for row in M) + "\n")


def write_capture(
    room: Room,
    out_dir: str | Path,
    *,
    n_frames: int = 60,
    width: int = 320,
    height: int = 240,
    hfov_deg: float = 60.0,
    seed: int = 0,
    effects: SensorEffects | None = None,
    trajectory: np.ndarray | None = None,
    changes: tuple[ObjectChange, ...] | None = None,
    overwrite: bool = False,
) -> Path:
    """Render ``room`` along a trajectory and write it as a capture folder.

    Args:
        room: the room (day 1, or a day-2 variant with its ``changes``).
        out_dir: folder to create; it must be empty or absent unless ``overwrite``.
        n_frames, width, height, hfov_deg: the default orbit and camera.
        seed: seed of the sensor effects.
        effects: sensor effects (default: none, exact images).
        trajectory: (N, 4, 4) camera-to-world poses instead of the default orbit.
        changes: day-2 change records to store in ``ground_truth.json``.

    Returns:
        The folder, readable by ``insitu.capture.open_capture``.
    """
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ConfigError(f"{out}: folder exists and is not empty (pass overwrite=True)")
    out.mkdir(parents=True, exist_ok=True)
    camera = Camera.from_fov(width, height, hfov_deg)
    traj = orbit_trajectory(room, n_frames) if trajectory is None else np.asarray(trajectory)
    fx = effects or SensorEffects()
    _matrix(camera.K, out / "camera-intrinsics.txt")
    frames = []
    for frame in render_capture(room, traj, camera, fx, seed=seed):
        write_frame(out, frame)
        frames.append(
            {
                "index": frame.index,
                "name": f"frame-{frame.index:06d}",
                "rgb_sha1": rgb_digest(frame.rgb),
                "T_world_cam_true": frame.T_world_cam_true.tolist(),
            }
        )
    gt = {
        "format": GT_FORMAT,
        "generator": {
            "room_seed": room.seed,
            "day2_seed": room.day2_seed,
            "render_seed": seed,
            "n_frames": len(traj),
            "effects": fx.to_dict(),
            "camera": {
                "width": width,
                "height": height,
                "hfov_deg": hfov_deg,
                "K": camera.K.tolist(),
            },
            "pose_convention": "pose.txt = planned pose; images rendered from "
            "T_world_cam_true (differs only with pose jitter)",
            "depth_convention": "z-depth along the optical axis, uint16 mm, 0 = "
            "missing; labels are given for every pixel",
        },
        "classes": [{"id": 0, "name": "none"}]
        + [{"id": i, "name": name} for name, i in CLASS_IDS.items()],
        "room": room_to_dict(room),
        "changes": None if changes is None else [c.to_dict() for c in changes],
        "frames": frames,
    }
    (out / "ground_truth.json").write_text(json.dumps(gt, indent=1) + "\n")
    return out
