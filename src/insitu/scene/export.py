"""Exports that other tools open: the mesh with per-vertex class, object and relevance, one
GLB per object with an index, and the surface voxels as a point cloud.

All of them are gravity-aligned when the scene knows its up direction: GLB +Y up (the
rotation on the mesh's node, vertices in world metres), PLY +Z up (rotated vertices, the
rotation in the header); see :meth:`insitu.scene.mesh.Mesh.encode`. Class ids index the
scene's vocabulary (-1: none); object ids are the objects' ``object_id`` (0: none).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from insitu.errors import InsituError
from insitu.scene.geometry import gravity_rotation
from insitu.scene.mesh import PLY_UP, Mesh, ply_up_comments
from insitu.scene.scene import Scene, SceneObject

CLASS_ID = "class_id"
"""Per-vertex attribute: index into the scene's vocabulary (-1 where unlabelled)."""
OBJECT_ID = "object_id"
"""Per-vertex attribute: the object's ``object_id`` (0 where none)."""
RELEVANCE = "relevance"
"""Per-vertex attribute of a search's mesh: relevance to the query, in [0, 1]."""


def scene_mesh(scene: Scene, *, relevance: np.ndarray | None = None) -> Mesh:
    """The scene's mesh with its per-vertex class and object ids (and ``relevance`` (V,)
    of a search, if given) as attributes."""
    m = scene.mesh
    attributes = {
        CLASS_ID: np.asarray(scene.vertex_class, dtype=np.int16),
        OBJECT_ID: np.asarray(scene.vertex_object, dtype=np.int32),
    }
    if relevance is not None:
        relevance = np.asarray(relevance, dtype=np.float32)
        if relevance.shape != (m.n_vertices,):
            raise InsituError(
                f"relevance has shape {relevance.shape}, the mesh {m.n_vertices} vertices"
            )
        attributes[RELEVANCE] = relevance
    return Mesh(m.vertices, m.faces, m.colors, attributes)


def faces_of(mesh: Mesh, face_mask: np.ndarray, colors: np.ndarray | None = None) -> Mesh:
    """The faces ``face_mask`` (F,) bool of ``mesh`` as a standalone mesh, with its
    attributes (and ``colors`` (V, 3|4) of the whole mesh instead of its own, if given)."""
    faces = np.asarray(mesh.faces)[face_mask]
    used, inverse = np.unique(faces, return_inverse=True)
    base = np.asarray(mesh.colors) if colors is None else np.asarray(colors)
    attrs = {k: np.asarray(v)[used] for k, v in mesh.attributes.items()}
    return Mesh(np.asarray(mesh.vertices)[used], inverse.reshape(-1, 3), base[used], attrs)


def export_objects(
    scene: Scene, folder: str | Path, *, objects: list[SceneObject] | None = None
) -> Path:
    """One GLB per object (``<key>.glb``, ':' written '_') and ``index.json``: for each object
    its key, name, class, file, upright box, centroid and axis-aligned bounds (world metres),
    plus the scene's ``up``; ``objects`` (default all) picks which. Objects too small to mesh
    get no file (``"file": null``). Returns the index's path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    mesh = scene_mesh(scene)
    face_object = np.asarray(scene.face_object)
    entries = []
    for o in scene.objects if objects is None else objects:
        part = faces_of(mesh, face_object == o.object_id)
        file = None
        if part.n_faces:
            file = f"{o.key.replace(':', '_')}.glb"
            part.save(folder / file, up=scene.up)
        entries.append(
            {
                "key": o.key,
                "name": o.name,
                "class_name": o.class_name,
                "object_id": o.object_id,
                "stuff": o.stuff,
                "file": file,
                "n_voxels": o.n_voxels,
                "box": o.box,
                "centroid": [round(float(v), 5) for v in o.centroid],
                "bbox_min": [round(float(v), 5) for v in o.bbox_min],
                "bbox_max": [round(float(v), 5) for v in o.bbox_max],
            }
        )
    index = {
        "up": None if scene.up is None else [round(float(v), 6) for v in scene.up],
        "frame": "world metres; each GLB's node rotates them so +Y is up",
        "objects": entries,
    }
    path = folder / "index.json"
    path.write_text(json.dumps(index, indent=1))
    return path


def export_points(scene: Scene, path: str | Path, *, features: bool = False) -> Path:
    """The surface voxels as a binary PLY point cloud: voxel centres (+Z up when the scene
    knows its up, as for meshes), colour, ``class_id``, ``object_id`` and, with
    ``features``, the feature vector as float properties ``f0 .. f{D-1}``."""
    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise InsituError(f"{path}: point clouds are written as .ply")
    pts = np.asarray(scene.voxel_coords, np.float64) * scene.voxel_size_m
    R = gravity_rotation(scene.up, PLY_UP)
    columns: list[tuple[str, np.ndarray]] = [
        *((axis, (pts @ R.T)[:, i].astype(np.float32)) for i, axis in enumerate("xyz")),
        *((c, np.asarray(scene.voxel_color)[:, i]) for i, c in enumerate(("red", "green", "blue"))),
        (CLASS_ID, np.asarray(scene.voxel_class, np.int16)),
        (OBJECT_ID, np.asarray(scene.voxel_object, np.int32)),
    ]
    if features:
        f = np.asarray(scene.voxel_features, np.float32)
        columns += [(f"f{i}", f[:, i]) for i in range(f.shape[1])]
    table = np.empty(len(pts), dtype=[(n, a.dtype.newbyteorder("<")) for n, a in columns])
    for name, values in columns:
        table[name] = values
    header = ["ply", "format binary_little_endian 1.0"]
    if scene.up is not None:
        header += ply_up_comments(scene.up, R)
    header += [f"element vertex {len(pts)}"]
    header += [f"property {_PLY_TYPES[a.dtype.str[1:]]} {n}" for n, a in columns]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(("\n".join([*header, "end_header"]) + "\n").encode() + table.tobytes())
    return path


_PLY_TYPES = {"f4": "float", "u1": "uchar", "i2": "short", "i4": "int"}
