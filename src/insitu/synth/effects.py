"""Sensor effects, switchable one by one: depth noise, missing depth, pose error, colour noise.

Pose jitter convention: the images are rendered from the *jittered* pose and the pose file
holds the *planned* (unjittered) one, so the written poses carry an error the way a tracker's
estimates do. The true render poses are kept in ``RenderedFrame.T_world_cam_true`` and in
``ground_truth.json``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from insitu.errors import ConfigError


@dataclass(frozen=True)
class SensorEffects:
    """Which sensor imperfections to simulate. The defaults turn every effect off."""

    depth_noise_k: float = 0.0
    """Depth noise: Gaussian with sigma = k * z^2 (k in 1/m; Kinect v1 is about 0.0015)."""
    max_incidence_deg: float | None = None
    """Depth is missing where the angle between the ray and the surface normal exceeds this."""
    dropout_prob: float = 0.0
    """Probability that any depth pixel is missing, independently."""
    depth_range_m: tuple[float, float] | None = None
    """(min, max) measurable depth; depth outside is missing."""
    pose_jitter_m: float = 0.0
    """Per-axis sigma of the error between the written and the true camera position, metres."""
    pose_jitter_deg: float = 0.0
    """Per-axis sigma of the rotation error (axis-angle components), degrees."""
    rgb_noise: float = 0.0
    """Sigma of Gaussian colour noise, in 8-bit levels."""

    def __post_init__(self) -> None:
        for name in (
            "depth_noise_k",
            "dropout_prob",
            "pose_jitter_m",
            "pose_jitter_deg",
            "rgb_noise",
        ):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.dropout_prob > 1:
            raise ConfigError(f"dropout_prob must be <= 1, got {self.dropout_prob}")
        if self.max_incidence_deg is not None and not 0 < self.max_incidence_deg <= 90:
            raise ConfigError(f"max_incidence_deg must be in (0, 90], got {self.max_incidence_deg}")
        r = self.depth_range_m
        if r is not None and not 0 <= r[0] < r[1]:
            raise ConfigError(
                f"depth_range_m must be (min, max) with 0 <= min < max, got {self.depth_range_m}"
            )

    @staticmethod
    def realistic() -> SensorEffects:
        """Values of a Kinect-class sensor with a decent tracker."""
        return SensorEffects(
            depth_noise_k=0.0015,
            max_incidence_deg=80.0,
            dropout_prob=0.01,
            depth_range_m=(0.3, 6.0),
            pose_jitter_m=0.003,
            pose_jitter_deg=0.2,
            rgb_noise=2.0,
        )

    @property
    def enabled(self) -> bool:
        return self != SensorEffects()

    def to_dict(self) -> dict:
        d = asdict(self)
        d["depth_range_m"] = list(self.depth_range_m) if self.depth_range_m else None
        return d


def jitter_pose(T: np.ndarray, fx: SensorEffects, rng: np.random.Generator) -> np.ndarray:
    """(4, 4) true pose: ``T`` (planned camera-to-world) composed with a small random motion."""
    if fx.pose_jitter_m == 0 and fx.pose_jitter_deg == 0:
        return T.copy()
    w = rng.normal(0.0, math.radians(fx.pose_jitter_deg), 3)
    t = rng.normal(0.0, fx.pose_jitter_m, 3)
    delta = np.eye(4)
    delta[:3, :3], delta[:3, 3] = _rodrigues(w), t
    return T @ delta


def _rodrigues(w: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3)
    k = w / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * Kx + (1 - math.cos(theta)) * Kx @ Kx


def degrade_depth(
    depth: np.ndarray, cos_incidence: np.ndarray, fx: SensorEffects, rng: np.random.Generator
) -> np.ndarray:
    """Apply the depth effects.

    Args:
        depth: (H, W) float32 exact z-depth, metres (0 = no surface).
        cos_incidence: (H, W) cosine of the angle between each pixel's ray and its normal.

    Returns:
        (H, W) float32 depth, metres, 0 where missing.
    """
    out = depth.astype(np.float64)
    if fx.depth_noise_k > 0:
        out = out + rng.standard_normal(out.shape) * fx.depth_noise_k * out**2
    valid = depth > 0
    if fx.max_incidence_deg is not None:
        valid &= cos_incidence >= math.cos(math.radians(fx.max_incidence_deg))
    if fx.dropout_prob > 0:
        valid &= rng.random(out.shape) >= fx.dropout_prob
    if fx.depth_range_m is not None:
        valid &= (out >= fx.depth_range_m[0]) & (out <= fx.depth_range_m[1])
    return np.where(valid & (out > 0), out, 0.0).astype(np.float32)


def degrade_rgb(rgb: np.ndarray, fx: SensorEffects, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 colour with Gaussian noise of ``fx.rgb_noise`` levels added."""
    if fx.rgb_noise == 0:
        return rgb
    noisy = rgb.astype(np.float64) + rng.standard_normal(rgb.shape) * fx.rgb_noise
    return np.clip(np.round(noisy), 0, 255).astype(np.uint8)
