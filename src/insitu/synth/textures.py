"""Materials: plain colours, procedural patterns, and the real photographs scikit-image ships.

Photographs (``skimage.data``: ``chelsea`` the cat, ``coffee``, ``astronaut``, ``rocket``,
``camera``, ...) are mapped onto faces so that a real image model sees real content. Grey
images are tinted by the material colour. Every pattern is a pure function of the texture
coordinates, so rendering is deterministic.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from PIL import Image

from insitu.errors import ConfigError

RGB = tuple[float, float, float]

PATTERNS = ("solid", "checker", "stripes", "planks", "noise", "image", "image_tiled")
"""``image`` stretches the photo over the face; ``image_tiled`` repeats it every ``scale_m``."""

TEXTURE_IMAGES = (
    "astronaut",
    "brick",
    "camera",
    "cat",
    "chelsea",
    "clock",
    "coffee",
    "coins",
    "colorwheel",
    "grass",
    "gravel",
    "hubble_deep_field",
    "immunohistochemistry",
    "moon",
    "page",
    "rocket",
    "text",
)
"""Names of the ``skimage.data`` images a material may use (all ship with scikit-image)."""

_MAX_TEXTURE_PX = 256


@dataclass(frozen=True)
class Material:
    """How a face looks: albedo from a pattern, lit later by the renderer.

    Texture coordinates are (u, v) in [0, 1] over a face, u to the right and v downwards as
    seen from outside, plus the face's size in metres for patterns with a metric period.
    """

    pattern: str = "solid"
    """One of :data:`PATTERNS`."""
    color: RGB = (0.7, 0.7, 0.7)
    """Main albedo in [0, 1]; multiplies photographs (tint), so use white for true colours."""
    color2: RGB = (0.35, 0.35, 0.35)
    """Second albedo of two-colour patterns (checker, stripes, planks, noise)."""
    scale_m: float = 0.2
    """Pattern period (checker square, stripe pair, plank width, noise cell, image tile), m."""
    image: str | None = None
    """A :data:`TEXTURE_IMAGES` name, for the image patterns."""
    seed: int = 0
    """Varies the noise and plank patterns."""

    def __post_init__(self) -> None:
        if self.pattern not in PATTERNS:
            raise ConfigError(f"unknown pattern {self.pattern!r}; known: {', '.join(PATTERNS)}")
        if self.pattern.startswith("image") and self.image not in TEXTURE_IMAGES:
            raise ConfigError(
                f"pattern {self.pattern!r} needs image= one of {', '.join(TEXTURE_IMAGES)}, "
                f"got {self.image!r}"
            )
        if not self.scale_m > 0:
            raise ConfigError(f"scale_m must be > 0, got {self.scale_m}")

    def to_dict(self) -> dict:
        return {
            "pattern": self.pattern,
            "color": list(self.color),
            "color2": list(self.color2),
            "scale_m": self.scale_m,
            "image": self.image,
            "seed": self.seed,
        }

    @staticmethod
    def from_dict(d: dict) -> Material:
        return Material(
            d["pattern"], tuple(d["color"]), tuple(d["color2"]), d["scale_m"], d["image"], d["seed"]
        )


@functools.cache
def texture_image(name: str) -> np.ndarray:
    """(h, w, 3) float32 RGB in [0, 1] of a ``skimage.data`` image, at most 256 px a side."""
    if name not in TEXTURE_IMAGES:
        raise ConfigError(f"unknown texture image {name!r}; known: {', '.join(TEXTURE_IMAGES)}")
    import skimage.data

    arr = np.asarray(getattr(skimage.data, name)())
    if arr.dtype == bool:
        arr = arr.astype(np.uint8) * 255
    if arr.ndim == 2:
        arr = np.stack([arr] * 3, axis=-1)
    img = Image.fromarray(np.ascontiguousarray(arr[..., :3]).astype(np.uint8))
    scale = _MAX_TEXTURE_PX / max(img.size)
    if scale < 1:
        size = (max(1, round(img.width * scale)), max(1, round(img.height * scale)))
        img = img.resize(size, Image.Resampling.BOX)
    out = np.asarray(img, dtype=np.float32) / 255.0
    out.setflags(write=False)
    return out


def albedo(material: Material, uv: np.ndarray, size_m: np.ndarray) -> np.ndarray:
    """Albedo of ``material`` at N surface points.

    Args:
        uv: (N, 2) texture coordinates in [0, 1] on each point's face.
        size_m: (N, 2) width and height of each point's face, metres.

    Returns:
        (N, 3) float64 RGB in [0, 1].
    """
    m = material
    c1, c2 = np.asarray(m.color), np.asarray(m.color2)
    xy = uv * size_m / m.scale_m  # pattern periods along u and v
    if m.pattern == "solid":
        return np.broadcast_to(c1, (len(uv), 3)).copy()
    if m.pattern in ("image", "image_tiled"):
        st = uv if m.pattern == "image" else np.mod(xy, 1.0)
        return _bilinear(texture_image(m.image), st) * c1
    if m.pattern == "checker":
        w = (np.floor(xy[:, 0]) + np.floor(xy[:, 1])) % 2
    elif m.pattern == "stripes":
        w = np.floor(2 * xy[:, 0]) % 2
    elif m.pattern == "noise":
        w = 0.65 * _value_noise(xy, m.seed) + 0.35 * _value_noise(4.0 * xy, m.seed + 1)
    else:  # planks: rows of boards along u, each with its own shade, plus wavy grain
        row = np.floor(xy[:, 1])
        board = np.floor(xy[:, 0] / 4.0 + 0.5 * _hash01(row, 0.0, m.seed))
        shade = _hash01(row, board, m.seed + 7)
        grain = 0.5 + 0.5 * np.sin(40.0 * xy[:, 1] + 3.0 * np.sin(2.0 * xy[:, 0]))
        seam = (np.mod(xy[:, 1], 1.0) < 0.03).astype(np.float64)
        w = np.clip(0.55 * shade + 0.3 * grain + seam, 0.0, 1.0)
    return c1 * (1.0 - w)[:, None] + c2 * w[:, None]


def _bilinear(img: np.ndarray, st: np.ndarray) -> np.ndarray:
    h, w, _ = img.shape
    x = np.clip(st[:, 0], 0.0, 1.0) * (w - 1)
    y = np.clip(st[:, 1], 0.0, 1.0) * (h - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2 if w > 1 else 0)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2 if h > 1 else 0)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bottom = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def _hash01(i: np.ndarray, j: np.ndarray | float, seed: int) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer lattice point (i, j)."""
    a = np.asarray(i, dtype=np.float64).astype(np.int64) & 0xFFFF
    b = np.asarray(j, dtype=np.float64).astype(np.int64) & 0xFFFF
    h = (a * 73856093) ^ (b * 19349663) ^ ((seed & 0xFFFF) * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float64) / 65536.0


def _value_noise(xy: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] with one lattice cell per unit of ``xy`` (N, 2)."""
    i, j = np.floor(xy[:, 0]), np.floor(xy[:, 1])
    fx, fy = xy[:, 0] - i, xy[:, 1] - j
    sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    v00, v10 = _hash01(i, j, seed), _hash01(i + 1, j, seed)
    v01, v11 = _hash01(i, j + 1, seed), _hash01(i + 1, j + 1, seed)
    return (v00 * (1 - sx) + v10 * sx) * (1 - sy) + (v01 * (1 - sx) + v11 * sx) * sy
