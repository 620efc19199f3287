"""Per-vertex colourings of a scene's mesh: by class, by object, and chosen objects painted
over a faded mesh (shared by the CLI, the server and the diff view).

Colours come from a fixed palette indexed by class index or object id (golden-ratio hues, so
neighbouring ids look different and the same id always gets the same colour in every version
and every client). Vertices without a class or object are drawn grey.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from insitu.errors import ConfigError, ShapeError
from insitu.scene.scene import Scene

NONE_RGB = (128, 128, 128)
"""Colour of vertices with no class / no object."""

COLORINGS = ("rgb", "class", "object")
"""The colourings :func:`vertex_colors` knows (the heat map is :meth:`QueryResult.heat_colors`)."""


def palette(ids: np.ndarray) -> np.ndarray:
    """(N,) non-negative integers -> (N, 3) uint8 distinct, repeatable RGB colours.

    Example:
        >>> palette(np.array([0, 1])).tolist()
        [[242, 97, 97], [112, 139, 204]]
    """
    ids = np.asarray(ids)
    if ids.ndim != 1:
        raise ShapeError(f"palette: expected (N,) ids, got shape {ids.shape}")
    h = np.mod(ids.astype(np.float64) * 0.6180339887498949, 1.0)
    s = np.where(ids % 2 == 0, 0.6, 0.45)
    v = np.where(ids % 3 == 0, 0.95, 0.8)
    return _hsv_to_rgb(h, s, v)


def _hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    i = np.floor(h * 6).astype(np.int64) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    choices = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]
    rgb = np.zeros((len(h), 3))
    for k, (r, g, b) in enumerate(choices):
        sel = i == k
        rgb[sel] = np.stack([r[sel], g[sel], b[sel]], axis=1)
    return np.clip(np.rint(rgb * 255), 0, 255).astype(np.uint8)


def class_colors(scene: Scene) -> np.ndarray:
    """(V, 3) uint8: each vertex coloured by its class (grey where it has none)."""
    cls = np.asarray(scene.vertex_class).astype(np.int64)
    out = np.empty((len(cls), 3), dtype=np.uint8)
    out[:] = NONE_RGB
    ok = cls >= 0
    out[ok] = palette(cls[ok])
    return out


def object_colors(scene: Scene, *, merged: Mapping[int, int] | None = None) -> np.ndarray:
    """(V, 3) uint8: each vertex coloured by its object (grey where it has none).

    Args:
        scene: the scene.
        merged: object id -> object id it was merged into (user merges), so that every part
            of a merged object gets the colour of the object it now belongs to.
    """
    obj = np.asarray(scene.vertex_object).astype(np.int64)
    if merged:
        table = np.arange(max(int(obj.max(initial=0)), *merged.keys(), *merged.values()) + 1)
        for src, dst in merged.items():
            table[src] = dst
        obj = table[obj]
    out = np.empty((len(obj), 3), dtype=np.uint8)
    out[:] = NONE_RGB
    ok = obj > 0
    # Object ids start at 1; offset them so object 1 does not share class 0's colour.
    out[ok] = palette(obj[ok] + 7)
    return out


def vertex_colors(
    scene: Scene, coloring: str, *, merged: Mapping[int, int] | None = None
) -> np.ndarray:
    """(V, 3) uint8 vertex colours of ``coloring``: ``"rgb"`` (the fused colour), ``"class"``
    or ``"object"`` (``merged`` as in :func:`object_colors`).

    Raises:
        ConfigError: an unknown colouring.
    """
    if coloring == "rgb":
        return np.asarray(scene.mesh.colors)
    if coloring == "class":
        return class_colors(scene)
    if coloring == "object":
        return object_colors(scene, merged=merged)
    raise ConfigError(f"unknown colouring {coloring!r}; use one of {', '.join(COLORINGS)}")


FADE_RGB = 160.0
"""Grey that :func:`paint_objects` fades the rest of the mesh towards."""


def paint_objects(
    scene: Scene, colors: Mapping[int, tuple[int, int, int]], *, fade: float = 0.5
) -> np.ndarray:
    """(V, 3) uint8: the vertices of the objects ``colors`` names (object id -> RGB) in their
    colour, every other vertex its fused colour faded by ``fade`` (0..1) towards grey, so the
    painted objects stand out."""
    base = np.asarray(scene.mesh.colors, dtype=np.float32)
    out = base * (1 - fade) + FADE_RGB * fade
    vo = np.asarray(scene.vertex_object)
    for object_id, rgb in colors.items():
        out[vo == object_id] = rgb
    return np.clip(out, 0, 255).astype(np.uint8)
