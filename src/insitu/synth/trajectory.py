"""Pinhole camera and camera paths through a room.

Poses are camera-to-world (4, 4) matrices in OpenCV camera axes (x right, y down,
z forward), the convention every capture reader produces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from insitu.capture.conventions import intrinsics_matrix
from insitu.errors import ConfigError
from insitu.synth.layout import WALKWAY_POWER
from insitu.synth.room import Room


@dataclass(frozen=True)
class Camera:
    """A pinhole camera; colour and depth are registered (one K for both)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1 or not (self.fx > 0 and self.fy > 0):
            raise ConfigError(f"invalid camera {self}")

    @staticmethod
    def from_fov(width: int, height: int, hfov_deg: float = 60.0) -> Camera:
        """Square pixels, principal point at the image centre, horizontal FOV in degrees."""
        if not 1 < hfov_deg < 170:
            raise ConfigError(f"hfov_deg must be in (1, 170), got {hfov_deg}")
        f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
        return Camera(width, height, f, f, (width - 1) / 2, (height - 1) / 2)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsics, pixel-centre convention (0 = centre of the first pixel)."""
        return intrinsics_matrix(self.fx, self.fy, self.cx, self.cy)

    def rays(self) -> np.ndarray:
        """(H, W, 3) camera-frame ray directions with z = 1 (t along them is the z-depth)."""
        u = (np.arange(self.width) - self.cx) / self.fx
        v = (np.arange(self.height) - self.cy) / self.fy
        uu, vv = np.meshgrid(u, v)
        return np.stack([uu, vv, np.ones_like(uu)], axis=-1)


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) camera-to-world pose of a camera at ``eye`` looking at ``target`` (OpenCV axes).

    Raises:
        ConfigError: eye and target coincide, or the view direction is parallel to ``up``.
    """
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    f = target - eye
    if np.linalg.norm(f) < 1e-9:
        raise ConfigError("look_at: eye and target coincide")
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-9:
        raise ConfigError("look_at: view direction is parallel to up")
    r /= np.linalg.norm(r)
    d = np.cross(f, r)  # camera y (down)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, d, f, eye
    return T


def orbit_trajectory(
    room: Room,
    n_frames: int,
    *,
    height_m: float = 1.5,
    look_height_m: float = 0.8,
    turns: float = 1.0,
    start_deg: float = 0.0,
    wobble_m: float = 0.35,
) -> np.ndarray:
    """A walk around the room's walkway (a rounded rectangle), looking towards the middle.

    The camera goes ``turns`` times round (counter-clockwise seen from above) at eye height
    ``height_m`` with a slight bob, looking at a point near the room centre at
    ``look_height_m`` that wanders by up to ``wobble_m`` so views do not all cross at one point.

    Returns:
        (n_frames, 4, 4) camera-to-world poses.
    """
    if n_frames < 1:
        raise ConfigError(f"n_frames must be >= 1, got {n_frames}")
    if not 0 < height_m < room.size_m[2]:
        raise ConfigError(f"height_m must be inside the room (0, {room.size_m[2]}), got {height_m}")
    a, b = room.walkway_m
    phi = math.radians(start_deg) + 2 * math.pi * turns * np.arange(n_frames) / n_frames
    poses = np.empty((n_frames, 4, 4))
    for k, p in enumerate(phi):
        c, s = math.cos(p), math.sin(p)
        x = a * math.copysign(abs(c) ** (2 / WALKWAY_POWER), c)
        y = b * math.copysign(abs(s) ** (2 / WALKWAY_POWER), s)
        eye = (x, y, height_m + 0.04 * math.sin(3 * p))
        target = (wobble_m * math.cos(2 * p + 0.5), wobble_m * math.sin(3 * p), look_height_m)
        poses[k] = look_at(eye, target)
    return poses
