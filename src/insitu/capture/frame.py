"""The typed record every capture reader produces."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from insitu.errors import ShapeError

_IDENTITY = np.eye(4, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Frame:
    """One posed RGB-D frame.

    Conventions (applied once, by the reader): metres; OpenCV camera axes (x right, y down,
    z forward); ``T_world_cam`` maps points from the depth camera's frame to the world.

    Attributes:
        rgb: (H, W, 3) uint8 colour image.
        depth: (h, w) float32 depth in metres along the optical axis; 0 marks invalid pixels.
        K_depth: (3, 3) intrinsics of the depth image (pixel units of ``depth``).
        K_color: (3, 3) intrinsics of the colour image (pixel units of ``rgb``).
        T_world_cam: (4, 4) depth-camera-to-world pose.
        timestamp: seconds (capture clock), or the frame number when the format has no clock.
        index: position of the frame in its capture (before stride / max-frames selection).
        confidence: optional (h, w) uint8 per-depth-pixel confidence (ARKit: 0 low, 1, 2 high).
        T_color_depth: (4, 4) maps points from the depth camera to the colour camera; identity
            when the two are registered.
        name: a short label for messages (usually the source file stem).
    """

    rgb: np.ndarray
    depth: np.ndarray
    K_depth: np.ndarray
    K_color: np.ndarray
    T_world_cam: np.ndarray
    timestamp: float
    index: int
    confidence: np.ndarray | None = None
    T_color_depth: np.ndarray = field(default_factory=lambda: _IDENTITY.copy())
    name: str = ""

    def __post_init__(self) -> None:
        _check(self.rgb.ndim == 3 and self.rgb.shape[2] == 3, "rgb", "(H, W, 3)", self.rgb)
        _check(self.rgb.dtype == np.uint8, "rgb", "dtype uint8", self.rgb)
        _check(self.depth.ndim == 2, "depth", "(h, w)", self.depth)
        _check(self.depth.dtype == np.float32, "depth", "dtype float32", self.depth)
        for name in ("K_depth", "K_color"):
            _check(getattr(self, name).shape == (3, 3), name, "(3, 3)", getattr(self, name))
        for name in ("T_world_cam", "T_color_depth"):
            mat = getattr(self, name)
            _check(mat.shape == (4, 4), name, "(4, 4)", mat)
            if not np.isfinite(mat).all():
                raise ShapeError(f"{self._where()}: {name} contains NaN or inf")
        if self.confidence is not None:
            _check(
                self.confidence.shape == self.depth.shape,
                "confidence",
                "depth's shape",
                self.confidence,
            )

    def _where(self) -> str:
        return f"frame {self.index}" + (f" ({self.name})" if self.name else "")

    @property
    def depth_hw(self) -> tuple[int, int]:
        return int(self.depth.shape[0]), int(self.depth.shape[1])

    @property
    def color_hw(self) -> tuple[int, int]:
        return int(self.rgb.shape[0]), int(self.rgb.shape[1])


def _check(ok: bool, name: str, expected: str, arr: np.ndarray) -> None:
    if not ok:
        raise ShapeError(f"Frame.{name}: expected {expected}, got shape {arr.shape} {arr.dtype}")
