"""Reader base class, options shared by every format, and format detection."""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from insitu.capture.frame import Frame
from insitu.errors import CaptureError, ConfigError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CaptureOptions:
    """Options every reader honours, with the same CLI flags everywhere."""

    stride: int = 1
    """Use every N-th frame (``--stride N``)."""
    max_frames: int | None = None
    """Stop after this many frames, counted after the stride (``--max-frames N``)."""
    max_depth_m: float | None = None
    """Depth beyond this many metres is marked invalid (``--max-depth M``)."""
    min_confidence: int = 1
    """Drop depth pixels whose confidence is below this (formats with confidence maps; ARKit
    uses 0 = low, 1 = medium, 2 = high)."""
    color_scale: float = 1.0
    """Resize the colour image by this factor (intrinsics follow). Depth keeps its own
    resolution: it is never interpolated, so no "flying pixels" are invented at edges."""
    intrinsics: tuple[float, float, float, float] | None = None
    """Explicit depth-camera (fx, fy, cx, cy), for formats whose files lack intrinsics (TUM)."""
    color_intrinsics: tuple[float, float, float, float] | None = None
    """Explicit colour-camera (fx, fy, cx, cy) at the colour image's stored resolution, for
    captures whose colour is not registered to depth (7-Scenes' Kinect: about 525, 525, 314,
    238 while its depth K is 585, 585, 320, 240)."""

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise ConfigError(f"stride must be >= 1, got {self.stride}")
        if self.max_frames is not None and self.max_frames < 1:
            raise ConfigError(f"max_frames must be >= 1, got {self.max_frames}")
        if self.max_depth_m is not None and not self.max_depth_m > 0:
            raise ConfigError(f"max_depth_m must be > 0, got {self.max_depth_m}")
        if not 0 < self.color_scale <= 4:
            raise ConfigError(f"color_scale must be in (0, 4], got {self.color_scale}")
        for name in ("intrinsics", "color_intrinsics"):
            value = getattr(self, name)
            if value is None:
                continue
            if len(value) != 4 or not all(math.isfinite(float(v)) for v in value):
                raise ConfigError(f"{name} must be four finite numbers fx, fy, cx, cy, got {value}")
            if not all(float(v) > 0 for v in value):
                raise ConfigError(f"{name}: fx, fy, cx and cy must be > 0, got {value}")

    def select(self, n: int) -> list[int]:
        """Indices kept out of ``n`` source frames."""
        idx = list(range(0, n, self.stride))
        return idx if self.max_frames is None else idx[: self.max_frames]


@dataclass
class SkipLog:
    """Frames a reader skipped on purpose (e.g. tracking lost), reported at the end."""

    reasons: dict[str, list[int]] = field(default_factory=dict)

    def add(self, reason: str, index: int) -> None:
        self.reasons.setdefault(reason, []).append(index)

    @property
    def count(self) -> int:
        return sum(len(v) for v in self.reasons.values())

    def summary(self) -> str:
        return ", ".join(f"{len(v)} {k}" for k, v in self.reasons.items()) or "none"


class CaptureReader(ABC):
    """One capture format.

    Subclasses implement :meth:`probe` (is this folder my format?), :meth:`_list` (the source
    frames, cheaply, validating structure) and :meth:`_load` (one frame, fully). Construction
    validates the folder's structure and raises :class:`CaptureError` naming the file and the
    problem; loading a frame does the same for that frame's files.
    """

    format_name: ClassVar[str]
    """Short identifier, e.g. ``"7scenes"``."""
    description: ClassVar[str]
    color_intrinsics_file: ClassVar[str | None] = None
    """The file (in the capture folder) whose 3x3 colour K the reader uses when present,
    where ``insitu calibrate`` writes fitted intrinsics; ``None``: the format has none."""

    def __init__(self, path: str | Path, options: CaptureOptions | None = None) -> None:
        self.path = Path(path)
        self.options = options or CaptureOptions()
        self.skipped = SkipLog()
        if not self.path.is_dir():
            raise CaptureError(f"{self.path}: not a folder")
        entries = self._list()
        if not entries:
            raise CaptureError(f"{self.path}: no frames found for format {self.format_name}")
        self._entries = entries
        self._selected = self.options.select(len(entries))

    @classmethod
    @abstractmethod
    def probe(cls, path: Path) -> bool:
        """True when ``path`` looks like this format (cheap: file names only)."""

    @abstractmethod
    def _list(self) -> list:
        """Per-source-frame descriptors (paths, timestamps), in capture order."""

    @abstractmethod
    def _load(self, entry, index: int) -> Frame | None:
        """Read one frame. Return ``None`` (after ``self.skipped.add``) to skip it."""

    def __len__(self) -> int:
        """Number of selected frames (after stride and max-frames), before skips."""
        return len(self._selected)

    def __iter__(self) -> Iterator[Frame]:
        for i in self._selected:
            frame = self._load(self._entries[i], i)
            if frame is not None:
                yield check_camera(frame, self._where(i))
            frame = None  # not held while the next one is decoded (large images)
        if self.skipped.count:
            log.warning("%s: skipped %s", self.path, self.skipped.summary())

    def frame(self, k: int) -> Frame | None:
        """The k-th selected frame (``None`` if the reader skips it)."""
        i = self._selected[k]
        frame = self._load(self._entries[i], i)
        return None if frame is None else check_camera(frame, self._where(i))

    def _where(self, index: int) -> str:
        return f"{self.path}: frame {index}"

    def source_index(self, k: int) -> int:
        """Index in the capture's own frame list of the k-th selected frame."""
        return self._selected[k]

    def postprocess_depth(
        self, depth: np.ndarray, where: str, confidence: np.ndarray | None = None
    ) -> np.ndarray:
        """Apply max depth and confidence options; non-finite and negative depth -> invalid."""
        # One new array (no astype copy): frames of large images are decoded one at a time.
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0))
        depth = depth.astype(np.float32, copy=False)
        if self.options.max_depth_m is not None:
            depth[depth > self.options.max_depth_m] = 0
        if confidence is not None:
            if confidence.shape != depth.shape:
                raise CaptureError(
                    f"{where}: confidence map {confidence.shape} does not match depth {depth.shape}"
                )
            depth[confidence < self.options.min_confidence] = 0
        return depth

    def info(self) -> dict:
        """What was detected, for ``insitu info``."""
        first = next((f for f in (self.frame(k) for k in range(min(len(self), 5))) if f), None)
        out = {
            "format": self.format_name,
            "path": str(self.path),
            "source_frames": len(self._entries),
            "selected_frames": len(self),
        }
        if first is not None:
            out |= {
                "color_resolution": f"{first.rgb.shape[1]}x{first.rgb.shape[0]}",
                "depth_resolution": f"{first.depth.shape[1]}x{first.depth.shape[0]}",
                "K_color": np.round(first.K_color, 3).tolist(),
                "K_depth": np.round(first.K_depth, 3).tolist(),
                # What the files say; whether the data agree is insitu.capture.calibration's.
                "depth_to_color": "identity"
                if np.allclose(first.T_color_depth, np.eye(4))
                else np.round(first.T_color_depth, 4).tolist(),
            }
        return out


PRINCIPAL_POINT_RANGE = (0.2, 0.8)
"""Where the principal point may lie, as a fraction of the image's width and height: real
cameras have it near the centre, so one outside means intrinsics that belong to another
resolution (a depth image at half size with the full-size K, a colour image scaled but not
its K)."""


def check_camera(frame: Frame, where: str, *, principal_point: bool = False) -> Frame:
    """Refuse intrinsics that fusion would turn into garbage: non-finite, a focal length
    <= 0 (all-zero K divides by zero), and with ``principal_point`` (the server's upload
    check) a principal point far from the image's centre.

    Raises:
        CaptureError: naming the frame, the camera and the problem.
    """
    lo, hi = PRINCIPAL_POINT_RANGE
    for what, K, (h, w) in (
        ("depth", frame.K_depth, frame.depth_hw),
        ("colour", frame.K_color, frame.color_hw),
    ):
        name = f" ({frame.name})" if frame.name else ""
        if not np.isfinite(K).all():
            raise CaptureError(f"{where}{name}: the {what} intrinsics contain NaN or inf")
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        if not (fx > 0 and fy > 0):
            raise CaptureError(
                f"{where}{name}: the {what} camera's focal length must be > 0, got fx={fx:g}, "
                f"fy={fy:g}"
            )
        if principal_point and not (lo * w <= cx <= hi * w and lo * h <= cy <= hi * h):
            raise CaptureError(
                f"{where}{name}: the {what} principal point ({cx:g}, {cy:g}) is far from the "
                f"centre of its {w} x {h} image: the intrinsics do not fit this resolution"
            )
    return frame


def check_pose(T: np.ndarray, where: str) -> np.ndarray:
    """Validate a parsed pose: shape (4, 4), finite, last row (0 0 0 1), rotation orthonormal."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise CaptureError(f"{where}: pose must be 4x4, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise CaptureError(f"{where}: pose contains NaN or inf")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise CaptureError(f"{where}: pose's last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or not math.isclose(
        float(np.linalg.det(R)), 1.0, abs_tol=1e-3
    ):
        raise CaptureError(f"{where}: pose's rotation part is not a rotation matrix")
    return T
