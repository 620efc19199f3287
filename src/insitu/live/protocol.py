"""The live-capture wire format: the session's setup and one frame, parsed and checked.

A frame travels as one binary message: a little-endian ``uint32`` length, that many bytes of
JSON header, then the colour, depth and (optional) confidence payloads back to back, each as
long as its header entry's ``size`` says. Everything else is a JSON text message. The
protocol is documented for device apps in ``docs/live-protocol.md``; this module is its one
implementation on the server side and in the reference client.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from insitu.capture.base import check_camera, check_pose
from insitu.capture.conventions import intrinsics_matrix, opengl_to_opencv, scale_intrinsics
from insitu.capture.frame import Frame
from insitu.capture.imageio import ImageBytes, image_limits, read_color, read_depth_u16
from insitu.errors import CaptureError, ShapeError

PROTOCOL = "insitu-live/1"
POSE_CONVENTIONS = ("opencv", "opengl")
"""``opencv``: camera x right, y down, z forward (insitu's own); ``opengl``: x right, y up,
z backwards (ARKit, ARCore, OpenXR / Quest). Either way the pose maps camera to world."""
COLOR_FORMATS = ("jpeg", "png")
DEPTH_FORMATS = ("png", "u16", "f32")
"""``png``: a 16-bit single-channel PNG; ``u16``: raw little-endian uint16, row-major;
``f32``: raw little-endian float32 metres. ``png`` and ``u16`` are divided by the scale."""
MAX_HEADER_BYTES = 64 * 1024


@dataclass(frozen=True)
class LiveSetup:
    """What a device declares once, when it opens a session (the ``open`` message)."""

    pose_convention: str = "opencv"
    K_depth: tuple[float, float, float, float] | None = None
    """Default depth intrinsics (fx, fy, cx, cy) in depth pixels; a frame may send its own."""
    K_color: tuple[float, float, float, float] | None = None
    """Default colour intrinsics in colour pixels (default: the depth camera's, scaled to
    the colour image's size: the two are registered)."""
    T_color_depth: tuple[float, ...] | None = None
    """16 numbers, row-major: depth camera to colour camera (default: identity)."""
    depth_scale: float = 1000.0
    """Units per metre of ``png`` and ``u16`` depth (1000: millimetres)."""
    max_depth_m: float | None = None
    min_confidence: int = 1
    """Depth pixels whose confidence is below this are ignored (ARKit: 0 low, 1, 2 high)."""
    feature_stride: int | None = None
    """Features on every k-th frame; None: chosen by the server from its encoder's speed."""
    keep_volume: bool = False
    """Keep the fused volume in the final version (to extend or re-extract it later)."""

    @classmethod
    def from_message(cls, msg: dict[str, Any]) -> LiveSetup:
        """Parse an ``open`` message. Raises CaptureError naming the field."""
        conv = msg.get("pose_convention", "opencv")
        if conv not in POSE_CONVENTIONS:
            raise CaptureError(
                f"open.pose_convention: {conv!r} is not one of {', '.join(POSE_CONVENTIONS)}"
            )
        intr = msg.get("intrinsics") or {}
        if not isinstance(intr, dict):
            raise CaptureError("open.intrinsics: expected an object {depth: [...], color: [...]}")
        T = msg.get("T_color_depth")
        if T is not None:
            _numbers(T, 16, "open.T_color_depth")
            check_pose(np.reshape(np.asarray(T, np.float64), (4, 4)), "open.T_color_depth")
        scale = _number(msg.get("depth_scale", 1000.0), "open.depth_scale")
        if not scale > 0:
            raise CaptureError(f"open.depth_scale: must be > 0, got {scale}")
        max_depth = msg.get("max_depth_m")
        if max_depth is not None and not _number(max_depth, "open.max_depth_m") > 0:
            raise CaptureError(f"open.max_depth_m: must be > 0, got {max_depth}")
        stride = msg.get("feature_stride", "auto")
        if stride != "auto" and (
            not isinstance(stride, int) or isinstance(stride, bool) or not 1 <= stride <= 64
        ):
            raise CaptureError(
                f"open.feature_stride: 'auto' or an integer in [1, 64], got {stride!r}"
            )
        min_conf = msg.get("min_confidence", 1)
        if not isinstance(min_conf, int) or not 0 <= min_conf <= 255:
            raise CaptureError(f"open.min_confidence: an integer in [0, 255], got {min_conf!r}")
        return cls(
            pose_convention=conv,
            K_depth=_intrinsics(intr.get("depth"), "open.intrinsics.depth"),
            K_color=_intrinsics(intr.get("color"), "open.intrinsics.color"),
            T_color_depth=None if T is None else tuple(float(x) for x in T),
            depth_scale=scale,
            max_depth_m=None if max_depth is None else float(max_depth),
            min_confidence=min_conf,
            feature_stride=None if stride == "auto" else stride,
            keep_volume=bool(msg.get("keep_volume", False)),
        )

    def to_message(self) -> dict[str, Any]:
        """The ``open`` message declaring this setup (the reference client sends it)."""
        intr = {k: list(v) for k, v in (("depth", self.K_depth), ("color", self.K_color)) if v}
        msg: dict[str, Any] = {
            "type": "open",
            "protocol": PROTOCOL,
            "pose_convention": self.pose_convention,
            "intrinsics": intr,
            "depth_scale": self.depth_scale,
            "min_confidence": self.min_confidence,
            "feature_stride": self.feature_stride or "auto",
            "keep_volume": self.keep_volume,
        }
        if self.T_color_depth is not None:
            msg["T_color_depth"] = list(self.T_color_depth)
        if self.max_depth_m is not None:
            msg["max_depth_m"] = self.max_depth_m
        return msg


@dataclass(frozen=True)
class FrameMessage:
    """A received frame, split but not yet decoded (decoding is the fusion worker's job)."""

    header: dict[str, Any]
    color: bytes
    depth: bytes
    confidence: bytes | None

    @property
    def index(self) -> int:
        return int(self.header["index"])

    def to_bytes(self) -> bytes:
        return pack_frame(self.header, self.color, self.depth, self.confidence)


def pack_frame(
    header: dict[str, Any], color: bytes, depth: bytes, confidence: bytes | None = None
) -> bytes:
    """One binary frame message; fills in the payload sizes of ``header``."""
    h = dict(header, type="frame")
    h["color"] = dict(h.get("color", {}), size=len(color))
    h["depth"] = dict(h.get("depth", {}), size=len(depth))
    if confidence is not None:
        h["confidence"] = dict(h.get("confidence", {}), size=len(confidence))
    raw = json.dumps(h, separators=(",", ":")).encode()
    return b"".join((struct.pack("<I", len(raw)), raw, color, depth, confidence or b""))


def unpack_frame(data: bytes) -> FrameMessage:
    """Split a binary frame message; checks the framing and the header's fields (not the
    images: see :func:`decode_frame`). Raises CaptureError naming what is wrong."""
    if len(data) < 4:
        raise CaptureError("frame: a binary message must start with a 4-byte header length")
    (n,) = struct.unpack_from("<I", data)
    if n > MAX_HEADER_BYTES or 4 + n > len(data):
        raise CaptureError(f"frame: header length {n} does not fit the {len(data)}-byte message")
    try:
        header = json.loads(data[4 : 4 + n])
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CaptureError(f"frame: the header is not JSON ({exc})") from None
    if not isinstance(header, dict) or header.get("type", "frame") != "frame":
        raise CaptureError("frame: the header must be a JSON object with type 'frame'")
    index = header.get("index")
    if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index < 2**53:
        raise CaptureError(f"frame: 'index' must be a non-negative integer, got {index!r}")
    where = f"frame {index}"
    parts, offset = [], 4 + n
    for name in ("color", "depth", "confidence"):
        entry = header.get(name)
        if entry is None and name == "confidence":
            parts.append(None)
            continue
        if not isinstance(entry, dict):
            raise CaptureError(f"{where}: '{name}' must be an object with 'format' and 'size'")
        size = entry.get("size")
        if not isinstance(size, int) or size < 0 or offset + size > len(data):
            raise CaptureError(
                f"{where}: {name}.size {size!r} does not fit the message ({len(data)} bytes)"
            )
        parts.append(data[offset : offset + size])
        offset += size
    if offset != len(data):
        raise CaptureError(f"{where}: {len(data) - offset} bytes after the payloads")
    return FrameMessage(header, parts[0], parts[1], parts[2])


def decode_frame(
    msg: FrameMessage, setup: LiveSetup, *, max_image_pixels: int | None = None
) -> Frame:
    """The frame in insitu's conventions (metres, OpenCV axes, camera-to-world), with the
    checks an upload gets (image sizes before decoding, pose, intrinsics near the centre).

    Raises:
        CaptureError: naming the frame and the field.
    """
    h, where = msg.header, f"frame {msg.index}"
    with image_limits(max_image_pixels):
        rgb = _color(msg.color, h["color"], where)
        depth = _depth(msg.depth, h["depth"], setup, where, max_image_pixels)
    confidence = None
    if msg.confidence is not None:
        confidence = _raw(msg.confidence, depth.shape, np.uint8, f"{where}: confidence")
        depth[confidence < setup.min_confidence] = 0
    if setup.max_depth_m is not None:
        depth[depth > setup.max_depth_m] = 0
    pose = h.get("pose")
    _numbers(pose, 16, f"{where}: pose")
    T = check_pose(np.reshape(np.asarray(pose, np.float64), (4, 4)), f"{where}: pose")
    if setup.pose_convention == "opengl":
        T = opengl_to_opencv(T)
    kd = _intrinsics(h.get("K_depth"), f"{where}: K_depth") or setup.K_depth
    if kd is None:
        raise CaptureError(f"{where}: no depth intrinsics (send K_depth, or declare them at open)")
    K_depth = intrinsics_matrix(*kd)
    kc = _intrinsics(h.get("K_color"), f"{where}: K_color") or setup.K_color
    if kc is not None:
        K_color = intrinsics_matrix(*kc)
    else:  # registered: the depth camera at the colour image's size
        sy, sx = rgb.shape[0] / depth.shape[0], rgb.shape[1] / depth.shape[1]
        K_color = scale_intrinsics(K_depth, sx, sy)
    T_cd = np.eye(4)
    if setup.T_color_depth is not None:
        T_cd = np.reshape(np.asarray(setup.T_color_depth, np.float64), (4, 4))
    timestamp = h.get("timestamp", float(msg.index))
    try:
        frame = Frame(
            rgb=rgb,
            depth=depth,
            K_depth=K_depth,
            K_color=K_color,
            T_world_cam=T,
            timestamp=_number(timestamp, f"{where}: timestamp"),
            index=msg.index,
            confidence=confidence,
            T_color_depth=T_cd,
            name=str(h.get("name", ""))[:64],
        )
    except ShapeError as exc:
        raise CaptureError(f"{where}: {exc}") from None
    return check_camera(frame, where, principal_point=True)


def _color(data: bytes, entry: dict, where: str) -> np.ndarray:
    fmt = entry.get("format", "jpeg")
    if fmt not in COLOR_FORMATS:
        raise CaptureError(
            f"{where}: color.format {fmt!r} is not one of {', '.join(COLOR_FORMATS)}"
        )
    return read_color(ImageBytes(data, f"{where}: color"))


def _depth(data: bytes, entry: dict, setup: LiveSetup, where: str, max_pixels) -> np.ndarray:
    fmt = entry.get("format", "png")
    if fmt not in DEPTH_FORMATS:
        raise CaptureError(
            f"{where}: depth.format {fmt!r} is not one of {', '.join(DEPTH_FORMATS)}"
        )
    scale = _number(entry.get("scale", setup.depth_scale), f"{where}: depth.scale")
    if not scale > 0:
        raise CaptureError(f"{where}: depth.scale must be > 0, got {scale}")
    if fmt == "png":
        raw = read_depth_u16(ImageBytes(data, f"{where}: depth"))
    else:
        w, h = entry.get("width"), entry.get("height")
        if not all(isinstance(v, int) and v > 0 for v in (w, h)):
            raise CaptureError(f"{where}: raw depth needs integer width and height > 0")
        if max_pixels is not None and w * h > max_pixels:
            raise CaptureError(
                f"{where}: depth is {w} x {h} pixels, over the limit of {max_pixels:,} per image"
            )
        dtype = np.dtype("<u2") if fmt == "u16" else np.dtype("<f4")
        raw = _raw(data, (h, w), dtype, f"{where}: depth")
    if fmt == "f32":
        depth = raw.astype(np.float32)
    else:  # as the 16-bit readers do: 65535 marks no reading
        depth = np.where(raw == 65535, 0, raw).astype(np.float32) / scale
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0)).astype(np.float32)


def _raw(data: bytes, shape: tuple[int, int], dtype, what: str) -> np.ndarray:
    dtype = np.dtype(dtype)
    expected = shape[0] * shape[1] * dtype.itemsize
    if len(data) != expected:
        raise CaptureError(
            f"{what}: {len(data)} bytes, expected {expected} ({shape[1]} x {shape[0]} of {dtype})"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise CaptureError(f"{what}: expected a finite number, got {value!r}")
    return float(value)


def _numbers(values: Any, n: int, what: str) -> list[float]:
    if not isinstance(values, list) or len(values) != n:
        raise CaptureError(f"{what}: expected a list of {n} numbers")
    return [_number(v, what) for v in values]


def _intrinsics(values: Any, what: str) -> tuple[float, float, float, float] | None:
    if values is None:
        return None
    fx, fy, cx, cy = _numbers(values, 4, f"{what} (fx, fy, cx, cy)")
    if not (fx > 0 and fy > 0):
        raise CaptureError(f"{what}: focal lengths must be > 0, got fx={fx:g}, fy={fy:g}")
    return fx, fy, cx, cy
