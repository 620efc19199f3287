"""The object catalogue: class table and one builder per class.

Every builder returns parts in the object's own frame: metres, origin at the centre of its
footprint on the surface it stands on (z = 0 is its bottom), front towards local +x.
Class names follow COCO-panoptic ("dining table", "potted plant", "tv", ...).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from insitu.synth.primitives import Box, Cylinder, Primitive, Sphere
from insitu.synth.textures import Material

CLASS_NAMES = (
    "floor",
    "wall",
    "ceiling",
    "dining table",
    "chair",
    "couch",
    "potted plant",
    "teddy bear",
    "cat",
    "suitcase",
    "vase",
    "tv",
    "laptop",
    "book",
    "cup",
    "bottle",
    "bowl",
    "clock",
)
"""All class names; a class's id is its position + 1 (0 = no surface)."""
CLASS_IDS = {name: i + 1 for i, name in enumerate(CLASS_NAMES)}
STRUCTURE_CLASSES = ("floor", "wall", "ceiling")
SUPPORT_CLASS = "dining table"
FLOOR_CLASSES = ("chair", "couch", "potted plant", "teddy bear", "cat", "suitcase", "vase")
"""Classes that stand on the floor (weights below), tables aside."""
TABLE_CLASSES = (
    "tv",
    "laptop",
    "book",
    "cup",
    "bottle",
    "bowl",
    "clock",
    "vase",
    "potted plant",
    "teddy bear",
)
"""Classes that stand on a table."""
FLOOR_WEIGHTS = (4, 1, 2, 1, 1, 1, 1)
TABLE_WEIGHTS = (1, 2, 3, 3, 2, 2, 1, 1, 1, 1)


@dataclass(frozen=True)
class Template:
    """An object before placement."""

    class_name: str
    parts: tuple[Primitive, ...]
    """Primitives in the object's frame."""
    top: tuple[float, float, float] | None = None
    """(height, half length x, half width y) of a table top others can stand on, metres."""


def _box(x, y, z0, sx, sy, sz, mat, faces=()) -> Box:
    """Box from its bottom-centre (x, y, z0) and full sizes."""
    return Box((x, y, z0 + sz / 2), (sx / 2, sy / 2, sz / 2), 0.0, mat, tuple(faces))


def _cyl(x, y, z0, r, h, mat, faces=()) -> Cylinder:
    return Cylinder((x, y, z0 + h / 2), r, h / 2, 0.0, mat, tuple(faces))


def _color(rng: np.random.Generator, lo: float = 0.15, hi: float = 0.9):
    return tuple(float(c) for c in rng.uniform(lo, hi, 3))


def _pick(rng: np.random.Generator, options: list):
    return options[int(rng.integers(len(options)))]


def _fabric(rng):
    c = np.asarray(_color(rng, 0.2, 0.8))
    return Material("noise", tuple(c), tuple(c * 0.6), 0.05, seed=int(rng.integers(1000)))


_WOOD = Material("planks", (0.55, 0.36, 0.2), (0.35, 0.2, 0.1), 0.12)
_DARK = Material("solid", (0.08, 0.08, 0.09))


def _table(rng, small):
    L, W, H = rng.uniform(1.0, 1.5), rng.uniform(0.7, 0.9), rng.uniform(0.70, 0.76)
    top = _box(0, 0, H - 0.04, L, W, 0.04, _WOOD)
    legs = [
        _box(
            sx * (L / 2 - 0.07),
            sy * (W / 2 - 0.07),
            0,
            0.05,
            0.05,
            H - 0.04,
            Material("solid", (0.3, 0.18, 0.1)),
        )
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    return (top, *legs), (H, L / 2, W / 2)


def _chair(rng, small):
    mat = _pick(rng, [_WOOD, Material("solid", _color(rng)), _fabric(rng)])
    s, h, leg = 0.44, 0.45, 0.035
    seat = _box(0, 0, h - 0.04, s, s, 0.04, mat)
    legs = [
        _box(sx * (s / 2 - leg), sy * (s / 2 - leg), 0, leg, leg, h - 0.04, mat)
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    back = _box(-s / 2 + 0.02, 0, h, 0.04, s, rng.uniform(0.35, 0.5), mat)
    return (seat, *legs, back), None


def _couch(rng, small):
    mat = _fabric(rng)
    W, D = rng.uniform(1.5, 1.9), rng.uniform(0.8, 0.9)
    base = _box(0.09, 0, 0, D - 0.18, W - 0.32, 0.42, mat)
    back = _box(-D / 2 + 0.09, 0, 0, 0.18, W, 0.85, mat)
    arms = [_box(0.09, sy * (W / 2 - 0.08), 0, D - 0.18, 0.16, 0.6, mat) for sy in (-1, 1)]
    return (base, back, *arms), None


def _plant(rng, small):
    k = 0.6 if small else 1.0
    r, h = k * rng.uniform(0.1, 0.14), k * rng.uniform(0.2, 0.3)
    pot = _cyl(0, 0, 0, r, h, Material("stripes", (0.7, 0.35, 0.2), (0.6, 0.3, 0.15), 0.05))
    rf = k * rng.uniform(0.2, 0.28)
    leaves = Sphere(
        (0.0, 0.0, h + rf * 0.85),
        rf,
        0.0,
        Material("image_tiled", (0.35, 0.8, 0.3), scale_m=0.15, image="grass"),
    )
    return (pot, leaves), None


def _teddy(rng, small):
    k = 0.7 if small else 1.0
    fur = Material(
        "noise", (0.55, 0.35, 0.18), (0.4, 0.24, 0.1), 0.03, seed=int(rng.integers(1000))
    )
    rb, rh = 0.13 * k, 0.085 * k
    body = Sphere((0.0, 0.0, rb), rb, 0.0, fur)
    head = Sphere((0.0, 0.0, 2 * rb + rh * 0.7), rh, 0.0, fur)
    ears = [Sphere((0.0, sy * rh * 0.8, 2 * rb + rh * 1.4), 0.3 * rh, 0.0, fur) for sy in (-1, 1)]
    return (body, head, *ears), None


def _cat(rng, small):
    fur = Material("image", (1.0, 1.0, 1.0), image="chelsea")
    legs = [_cyl(sx * 0.15, sy * 0.06, 0, 0.02, 0.1, fur) for sx in (-1, 1) for sy in (-1, 1)]
    body = _box(0, 0, 0.1, 0.42, 0.17, 0.17, fur)
    head = Sphere((0.27, 0.0, 0.3), 0.085, 0.0, fur)
    return (*legs, body, head), None


def _suitcase(rng, small):
    mat = Material("stripes", _color(rng, 0.1, 0.6), _color(rng, 0.1, 0.6), 0.08)
    case = _box(0, 0, 0, 0.26, rng.uniform(0.4, 0.5), rng.uniform(0.55, 0.7), mat)
    handle = _box(0, 0, case.center[2] * 2, 0.03, 0.14, 0.04, _DARK)
    return (case, handle), None


def _vase(rng, small):
    k = 0.7 if small else 1.0
    glaze = Material("image", (1.0, 1.0, 1.0), image="immunohistochemistry")
    rb = k * rng.uniform(0.07, 0.1)
    body = Sphere((0.0, 0.0, rb), rb, 0.0, glaze)
    neck = _cyl(0, 0, 1.8 * rb, 0.4 * rb, k * 0.12, glaze)
    return (body, neck), None


def _screen(rng, names):
    return Material("image", (1.0, 1.0, 1.0), image=_pick(rng, names))


def _tv(rng, small):
    W, H = rng.uniform(0.55, 0.8), rng.uniform(0.32, 0.45)
    stand = _box(0, 0, 0, 0.15, 0.22, 0.02, _DARK)
    neck = _box(0, 0, 0.02, 0.04, 0.05, 0.08, _DARK)
    screen = _box(
        0,
        0,
        0.1,
        0.05,
        W,
        H,
        _DARK,
        [(0, _screen(rng, ["astronaut", "rocket", "hubble_deep_field"]))],
    )
    return (stand, neck, screen), None


def _laptop(rng, small):
    shell = Material("solid", _color(rng, 0.5, 0.8))
    base = _box(0, 0, 0, 0.23, 0.32, 0.02, shell)
    lid = _box(
        -0.11,
        0,
        0.02,
        0.01,
        0.32,
        0.21,
        shell,
        [(0, _screen(rng, ["camera", "coins", "moon", "astronaut"]))],
    )
    return (base, lid), None


def _book(rng, small):
    pages = Material("stripes", (0.95, 0.93, 0.88), (0.8, 0.78, 0.74), 0.004)
    cover = _screen(rng, ["page", "text", "camera", "rocket", "colorwheel"])
    dims = rng.uniform(0.15, 0.2), rng.uniform(0.22, 0.26), rng.uniform(0.025, 0.05)
    return (_box(0, 0, 0, *dims, pages, [(4, cover)]),), None


def _cup(rng, small):
    r, h = rng.uniform(0.04, 0.05), rng.uniform(0.09, 0.11)
    side = Material("image", (1.0, 1.0, 1.0), image="coffee")
    return (_cyl(0, 0, 0, r, h, side, [(1, Material("solid", (0.25, 0.12, 0.05)))]),), None


def _bottle(rng, small):
    glass = Material("solid", _pick(rng, [(0.1, 0.4, 0.15), (0.35, 0.2, 0.08), (0.6, 0.75, 0.8)]))
    label = Material("image", (1.0, 1.0, 1.0), image="text")
    body = _cyl(0, 0, 0, 0.035, 0.2, glass, [(0, label)])
    neck = _cyl(0, 0, 0.2, 0.014, 0.08, glass)
    return (body, neck), None


def _bowl(rng, small):
    mat = Material("checker", _color(rng, 0.5, 0.95), _color(rng, 0.2, 0.6), 0.03)
    return (_cyl(0, 0, 0, rng.uniform(0.07, 0.1), rng.uniform(0.05, 0.07), mat),), None


def _clock(rng, small):
    face = Material("image", (1.0, 1.0, 1.0), image="clock")
    s = rng.uniform(0.2, 0.28)
    body = _box(0, 0, 0, 0.05, s * 4 / 3, s, Material("solid", _color(rng, 0.1, 0.5)), [(0, face)])
    return (body,), None


_BUILDERS: dict[str, Callable] = {
    "dining table": _table,
    "chair": _chair,
    "couch": _couch,
    "potted plant": _plant,
    "teddy bear": _teddy,
    "cat": _cat,
    "suitcase": _suitcase,
    "vase": _vase,
    "tv": _tv,
    "laptop": _laptop,
    "book": _book,
    "cup": _cup,
    "bottle": _bottle,
    "bowl": _bowl,
    "clock": _clock,
}


def build(class_name: str, rng: np.random.Generator, *, on_table: bool = False) -> Template:
    """A new random instance of ``class_name`` (smaller variants when ``on_table``)."""
    parts, top = _BUILDERS[class_name](rng, on_table)
    return Template(class_name, tuple(parts), top)


def footprint_half(parts: tuple[Primitive, ...]) -> tuple[float, float, float, float]:
    """(centre x, centre y, half x, half y) of the parts' local xy bounding rectangle."""
    b = np.stack([p.bounds() for p in parts])
    lo, hi = b[:, 0, :2].min(0), b[:, 1, :2].max(0)
    c, h = (lo + hi) / 2, (hi - lo) / 2
    return float(c[0]), float(c[1]), float(h[0]), float(h[1])
