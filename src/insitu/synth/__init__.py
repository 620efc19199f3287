"""Procedural rooms with exact ground truth, rendered to real capture formats.

For demos, tests and evaluation: a room of analytic primitives (floor, walls, ceiling,
furniture and small objects with COCO-panoptic class names, some textured with the photos
scikit-image ships), an exact CPU ray caster with switchable sensor effects, "day 2"
variants with recorded changes, and a writer of 7-Scenes capture folders that
:func:`insitu.capture.open_capture` reads, plus per-pixel labels and ``ground_truth.json``.

Example:
    >>> from insitu.synth import make_room, make_day2, write_capture
    >>> room = make_room(seed=0, n_objects=12)
    >>> day2, changes = make_day2(room, seed=1, n_moved=2, n_removed=1, n_added=1)
    >>> write_capture(room, "/tmp/day1", n_frames=60)  # doctest: +SKIP
"""

from insitu.synth.catalog import CLASS_IDS, CLASS_NAMES
from insitu.synth.day2 import ObjectChange, make_day2
from insitu.synth.effects import SensorEffects
from insitu.synth.generate import make_room
from insitu.synth.groundtruth import (
    GroundTruth,
    label_points,
    load_ground_truth,
    sample_surface,
    surface_distance,
)
from insitu.synth.primitives import Box, Cylinder, Rect, Sphere
from insitu.synth.render import RenderedFrame, render_capture, render_frame
from insitu.synth.room import Room, SceneObject
from insitu.synth.textures import Material
from insitu.synth.trajectory import Camera, look_at, orbit_trajectory
from insitu.synth.writer import write_capture

__all__ = [
    "CLASS_IDS",
    "CLASS_NAMES",
    "Box",
    "Camera",
    "Cylinder",
    "GroundTruth",
    "Material",
    "ObjectChange",
    "Rect",
    "RenderedFrame",
    "Room",
    "SceneObject",
    "SensorEffects",
    "Sphere",
    "label_points",
    "load_ground_truth",
    "look_at",
    "make_day2",
    "make_room",
    "orbit_trajectory",
    "render_capture",
    "render_frame",
    "sample_surface",
    "surface_distance",
    "write_capture",
]
