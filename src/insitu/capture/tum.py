"""TUM RGB-D benchmark layout (Sturm et al., IROS 2012).

``rgb.txt`` and ``depth.txt`` list ``timestamp filename`` (``#`` starts a comment);
``groundtruth.txt`` lists ``timestamp tx ty tz qx qy qz qw`` (camera-to-world, metres) at the
motion-capture rate. Depth is uint16 with metres = value / 5000 (0 invalid), registered to
colour, so one K serves both. The files carry no intrinsics: they come from
``CaptureOptions.intrinsics`` or, failing that, from the sequence name (``freiburg1`` / ``fr1``
... in the folder's name or in the ``# file:`` header of ``rgb.txt``). Lens distortion is not
modelled (fr1's is mild; the "validation" sequences are already undistorted).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import NamedTuple

import numpy as np

from insitu.capture.base import CaptureOptions, CaptureReader, check_pose
from insitu.capture.conventions import (
    intrinsics_matrix,
    pose_from_translation_quat,
    scale_intrinsics,
)
from insitu.capture.frame import Frame
from insitu.capture.imageio import (
    check_depth_header,
    image_size,
    read_color,
    read_depth_u16,
    read_text,
)
from insitu.errors import CaptureError, ConfigError

DEPTH_SCALE = 5000.0
"""Raw depth units per metre."""

# The benchmark's published colour-camera intrinsics (640x480), per Kinect.
FREIBURG_INTRINSICS: dict[int, tuple[float, float, float, float]] = {
    1: (517.3, 516.5, 318.6, 255.3),
    2: (520.9, 521.0, 325.1, 249.7),
    3: (535.4, 539.2, 320.1, 247.6),
}

_SEQUENCE = re.compile(r"(?<![a-z])(?:freiburg|fr)([123])(?!\d)", re.IGNORECASE)


class TumEntry(NamedTuple):
    """One colour frame and what it was associated with."""

    timestamp: float
    color: Path
    depth: Path | None
    pose_row: int | None
    """Row of the sorted ground truth, or ``None``."""
    skip_reason: str | None
    """Why the frame has no depth or pose, or ``None`` when it has both."""


def _read_list(path: Path, columns: int) -> list[tuple[int, list[str]]]:
    """Non-comment lines of a TUM text file as (line number, fields)."""
    if not path.is_file():
        raise CaptureError(f"{path}: file is missing")
    rows = []
    for n, line in enumerate(read_text(path).splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) < columns:
            raise CaptureError(f"{path} line {n}: expected {columns} fields, got {line!r}")
        rows.append((n, fields))
    return rows


def _float(text: str, path: Path, n: int) -> float:
    try:
        return float(text)
    except ValueError:
        raise CaptureError(f"{path} line {n}: {text!r} is not a number") from None


def _nearest(times: np.ndarray, t: float) -> int:
    """Index of the value in sorted ``times`` nearest to ``t``."""
    i = int(np.searchsorted(times, t))
    if i == 0:
        return 0
    if i == len(times):
        return len(times) - 1
    return i if times[i] - t < t - times[i - 1] else i - 1


class TumReader(CaptureReader):
    format_name = "tum"
    description = "TUM RGB-D benchmark (rgb.txt, depth.txt, groundtruth.txt)"

    def __init__(
        self,
        path: str | Path,
        options: CaptureOptions | None = None,
        *,
        max_depth_gap_s: float = 0.02,
        max_pose_gap_s: float = 0.01,
    ) -> None:
        """Args:
        max_depth_gap_s: largest colour-to-depth timestamp gap accepted. Both streams run at
            30 Hz, unsynchronised, so the nearest depth is up to ~17 ms away (18 ms seen in
            fr1/rpy); 0.02 s is also the benchmark's own ``associate.py`` default.
        max_pose_gap_s: largest colour-to-pose gap accepted. Ground truth runs at 100 Hz, so
            the nearest pose is normally within 5 ms (4.5 ms at most in fr1/rpy); 0.01 s
            tolerates one dropped sample and bounds the pose error (fr1/rpy turns at ~50°/s:
            0.5°, under 2 cm at 2 m) while frames in motion-capture gaps are skipped.
        """
        if not max_depth_gap_s > 0 or not max_pose_gap_s > 0:
            raise ConfigError("max_depth_gap_s and max_pose_gap_s must be > 0")
        self.max_depth_gap_s = max_depth_gap_s
        self.max_pose_gap_s = max_pose_gap_s
        super().__init__(path, options)

    @classmethod
    def probe(cls, path: Path) -> bool:
        return (path / "rgb.txt").is_file() and (path / "depth.txt").is_file()

    def _list(self) -> list[TumEntry]:
        rgb_txt, depth_txt = self.path / "rgb.txt", self.path / "depth.txt"
        rgb = [(_float(f[0], rgb_txt, n), self.path / f[1]) for n, f in _read_list(rgb_txt, 2)]
        depth = [
            (_float(f[0], depth_txt, n), self.path / f[1]) for n, f in _read_list(depth_txt, 2)
        ]
        if not depth:
            raise CaptureError(f"{depth_txt}: lists no depth images")
        self._read_groundtruth(self.path / "groundtruth.txt")
        self.K = self._intrinsics()

        d_times = np.array([t for t, _ in depth])
        d_order = np.argsort(d_times, kind="stable")
        d_times = d_times[d_order]
        entries = []
        for t, color in rgb:
            j = _nearest(d_times, t)
            depth_path = (
                depth[d_order[j]][1] if abs(d_times[j] - t) <= self.max_depth_gap_s else None
            )
            k = _nearest(self.pose_times, t)
            pose_row = k if abs(self.pose_times[k] - t) <= self.max_pose_gap_s else None
            if depth_path is None:
                reason = f"no depth within {self.max_depth_gap_s * 1000:.0f} ms"
            elif pose_row is None:
                reason = f"no pose within {self.max_pose_gap_s * 1000:.0f} ms"
            else:
                reason = None
                for needed in (color, depth_path):
                    if not needed.is_file():
                        raise CaptureError(f"{needed}: file is missing (listed in the .txt files)")
            entries.append(TumEntry(t, color, depth_path, pose_row, reason))
        if rgb and all(e.skip_reason is not None for e in entries):
            raise CaptureError(
                f"{self.path}: no colour frame has a depth image within "
                f"{self.max_depth_gap_s * 1000:.0f} ms and a pose within "
                f"{self.max_pose_gap_s * 1000:.0f} ms; are rgb.txt, depth.txt and "
                "groundtruth.txt from the same sequence?"
            )
        first = next((e.depth for e in entries if e.skip_reason is None), None)
        if first is not None:
            check_depth_header(first)
        return entries

    def _read_groundtruth(self, path: Path) -> None:
        if not path.is_file():
            raise CaptureError(f"{path}: file is missing (TUM poses come from groundtruth.txt)")
        rows = _read_list(path, 8)
        if not rows:
            raise CaptureError(f"{path}: lists no poses")
        values = np.array([[_float(v, path, n) for v in f[:8]] for n, f in rows])
        lines = np.array([n for n, _ in rows])
        bad = ~np.isfinite(values).all(axis=1)
        qnorm = np.linalg.norm(values[:, 4:8], axis=1)
        bad |= np.abs(qnorm - 1) > 0.01  # TUM writes unit quaternions to 4 decimals
        if bad.any():
            n = int(lines[np.argmax(bad)])
            raise CaptureError(f"{path} line {n}: pose has NaN/inf or a non-unit quaternion")
        order = np.argsort(values[:, 0], kind="stable")
        self.pose_times = values[order, 0]
        self._poses = values[order, 1:]
        self._pose_lines = lines[order]
        self._gt_path = path

    def _intrinsics(self) -> np.ndarray:
        if self.options.intrinsics is not None:
            return intrinsics_matrix(*self.options.intrinsics)
        names = [self.path.resolve().name]
        rgb_txt = self.path / "rgb.txt"
        names += [line for line in read_text(rgb_txt).splitlines() if line.startswith("#")]
        for name in names:
            m = _SEQUENCE.search(name)
            if m:
                return intrinsics_matrix(*FREIBURG_INTRINSICS[int(m.group(1))])
        raise CaptureError(
            f"{self.path}: TUM files carry no intrinsics and neither the folder name nor "
            f"{rgb_txt.name} names a freiburg1/2/3 sequence; pass --intrinsics FX,FY,CX,CY"
        )

    def _load(self, entry, index: int) -> Frame | None:
        t, color_path, depth_path, pose_row, reason = entry
        if reason is not None:
            self.skipped.add(reason, index)
            return None
        raw = read_depth_u16(depth_path)
        depth = self.postprocess_depth(raw.astype(np.float32) / DEPTH_SCALE, str(depth_path))
        rgb = read_color(color_path, self.options.color_scale)
        p = self._poses[pose_row]
        where = f"{self._gt_path} line {self._pose_lines[pose_row]}"
        T = check_pose(pose_from_translation_quat(p[:3], p[3:7]), where)
        if self.options.color_intrinsics is not None:
            W, H = image_size(color_path)
            K_color = scale_intrinsics(
                intrinsics_matrix(*self.options.color_intrinsics),
                rgb.shape[1] / W,
                rgb.shape[0] / H,
            )
        else:  # registered: the depth K, at the colour image's resolution
            K_color = scale_intrinsics(
                self.K, rgb.shape[1] / depth.shape[1], rgb.shape[0] / depth.shape[0]
            )
        return Frame(
            rgb=rgb,
            depth=depth,
            K_depth=self.K,
            K_color=K_color,
            T_world_cam=T,
            timestamp=t,
            index=index,
            name=color_path.stem,
        )
