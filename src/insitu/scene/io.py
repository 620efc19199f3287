"""Scene files: mesh (PLY + GLB), memory-mappable ``.npy`` arrays, objects JSON. No pickle."""

from __future__ import annotations

import json
import weakref
from pathlib import Path

import numpy as np

from insitu import __version__
from insitu.errors import InsituError
from insitu.models.vocabulary import Vocabulary
from insitu.scene.export import scene_mesh
from insitu.scene.mesh import Mesh
from insitu.scene.scene import Scene, SceneObject, nonzero_cells

FORMAT = "insitu-scene"
FORMAT_VERSION = 2
"""2: features once per cell (``cell_features``, ``voxel_cell``, ``vertex_cell``); 1: one
feature row per surface voxel and per vertex (``voxel_features``, ``vertex_features``),
still read (see :func:`load_scene`)."""
ARRAYS = (
    "voxel_coords",
    "cell_features",
    "voxel_cell",
    "voxel_probs",
    "voxel_class",
    "voxel_object",
    "voxel_color",
    "vertex_cell",
    "vertex_class",
    "vertex_object",
    "face_object",
)


def save_scene(scene: Scene, folder: str | Path) -> Path:
    """Write the scene into ``folder`` (which the store makes atomic by renaming)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    exported = scene_mesh(scene)
    exported.save(folder / "mesh.ply", up=scene.up)
    exported.save(folder / "mesh.glb", up=scene.up)
    np.save(folder / "mesh_vertices.npy", scene.mesh.vertices)
    np.save(folder / "mesh_faces.npy", scene.mesh.faces)
    np.save(folder / "mesh_colors.npy", scene.mesh.colors)
    for name in ARRAYS:
        path = folder / f"{name}.npy"
        if not _mapped_from(getattr(scene, name), path):  # written already (spill_arrays)
            np.save(path, getattr(scene, name))
    if scene.object_features is not None:
        np.save(folder / "object_features.npy", np.asarray(scene.object_features, np.float16))
    if scene.object_sums is not None:
        np.save(folder / "object_sums.npy", np.asarray(scene.object_sums, np.float32))
    (folder / "objects.json").write_text(json.dumps([o.to_dict() for o in scene.objects], indent=1))
    header = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "software": f"insitu {__version__}",
        "encoder": scene.encoder_name,
        "feature_dim": scene.feature_dim,
        "voxel_size_m": scene.voxel_size_m,
        "vocabulary": list(scene.vocabulary.names),
        "stuff": list(scene.vocabulary.stuff),
        "up": None if scene.up is None else [round(float(v), 6) for v in scene.up],
        "counts": {
            "surface_voxels": len(scene.voxel_coords),
            "feature_cells": len(scene.cell_features),
            "vertices": scene.mesh.n_vertices,
            "faces": scene.mesh.n_faces,
            "objects": len(scene.objects),
        },
        "meta": scene.meta,
    }
    (folder / "scene.json").write_text(json.dumps(header, indent=2))
    return folder


def spill_arrays(scene: Scene, folder: str | Path, names: tuple[str, ...]) -> None:
    """Write the scene's arrays ``names`` (of :data:`ARRAYS`) into ``folder`` now and keep
    them memory-mapped from there: arrays that the steps before :func:`save_scene` neither
    read nor change then leave memory early (their pages are read back only if something
    reads them), and :func:`save_scene` into the same folder leaves their files as they are.
    Arrays of a scene are not changed in place (steps assign new ones), so a read-only map
    is safe."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        if name not in ARRAYS:
            raise ValueError(f"{name!r} is not one of a scene's arrays {ARRAYS}")
        path = folder / f"{name}.npy"
        if _mapped_from(getattr(scene, name), path):
            continue
        np.save(path, getattr(scene, name))
        mapped = np.load(path, mmap_mode="r", allow_pickle=False)
        _remember_spilled(mapped, path)
        setattr(scene, name, mapped)


def _mapped_from(array, path: Path) -> bool:
    """Whether ``array`` is the very map :func:`spill_arrays` made of the file ``path``
    (anything derived from it, a slice or a copy, is written as any other array)."""
    entry = _SPILLED.get(id(array))
    return entry is not None and entry[0]() is array and entry[1] == Path(path).resolve()


_SPILLED: dict[int, tuple[weakref.ref, Path]] = {}
"""The maps :func:`spill_arrays` made, by ``id``: (a weak reference, their file)."""


def _remember_spilled(array: np.ndarray, path: Path) -> None:
    for key in [k for k, (ref, _) in _SPILLED.items() if ref() is None]:
        del _SPILLED[key]
    _SPILLED[id(array)] = (weakref.ref(array), path.resolve())


def load_scene(folder: str | Path, *, mmap: bool = True) -> Scene:
    """Read a scene written by :func:`save_scene`; arrays are memory-mapped by default.

    A scene written per voxel and per vertex (format 1) is converted as it is read (see
    :func:`_cells_of_format1`); processing its capture again writes it per cell."""
    folder = Path(folder)
    hpath = folder / "scene.json"
    if not hpath.is_file():
        raise InsituError(f"{hpath}: file is missing (not a scene folder?)")
    try:
        header = json.loads(hpath.read_text())
        objects = [
            SceneObject.from_dict(d) for d in json.loads((folder / "objects.json").read_text())
        ]
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise InsituError(f"{folder}: unreadable scene metadata ({exc})") from None
    if header.get("format") != FORMAT:
        raise InsituError(f"{hpath}: not an insitu scene")
    mode = "r" if mmap else None

    def arr(name: str) -> np.ndarray:
        p = folder / f"{name}.npy"
        try:
            return np.load(p, mmap_mode=mode, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InsituError(f"{p}: unreadable array ({exc})") from None

    mesh = Mesh(arr("mesh_vertices"), arr("mesh_faces"), arr("mesh_colors"))
    vocab = Vocabulary(tuple(header["vocabulary"]), tuple(header["stuff"]))
    version = header.get("format_version", 1)
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise InsituError(
            f"{hpath}: scene format {version!r} is newer than this insitu reads "
            f"({FORMAT_VERSION}); upgrade insitu"
        )
    if version >= 2:
        arrays = {name: arr(name) for name in ARRAYS}
    else:
        arrays = {
            n: arr(n) for n in ARRAYS if n not in ("cell_features", "voxel_cell", "vertex_cell")
        }
        arrays |= _cells_of_format1(
            arr("voxel_features"), arrays["voxel_coords"], mesh.vertices, header["voxel_size_m"]
        )
    return Scene(
        mesh=mesh,
        voxel_size_m=float(header["voxel_size_m"]),
        **arrays,
        objects=objects,
        vocabulary=vocab,
        encoder_name=header["encoder"],
        object_features=arr("object_features")
        if (folder / "object_features.npy").is_file()
        else None,
        up=None if header.get("up") is None else np.asarray(header["up"], dtype=np.float64),
        meta=header.get("meta", {}),
        object_sums=arr("object_sums") if (folder / "object_sums.npy").is_file() else None,
    )


def _cells_of_format1(voxel_features, coords, vertices, voxel_size_m: float) -> dict:
    """The cell arrays of a format-1 scene: its per-voxel rows, still memory-mapped, are the
    table (each voxel its own row), and each vertex takes the row of the surface voxel that
    gave it its class and object (the nearest with a feature, as scenes are built now), not
    the interpolated row of its own the folder also holds (``vertex_features.npy``, not
    read): the 0.45 GB of a 2 cm room's vertex rows stay on disk. Voxels never sampled, and
    vertices without a source, point at one of the zero rows (an in-memory table with a zero
    row appended where every voxel was sampled)."""
    from insitu.memory import release_mapped_pages
    from insitu.scene.geometry import vertex_sources

    has = nonzero_cells(voxel_features)
    release_mapped_pages(voxel_features)  # read through once; search reads it again by cell
    zero = np.flatnonzero(~has)
    table = voxel_features
    if len(zero):
        none = int(zero[0])
    else:
        table = np.concatenate([voxel_features, np.zeros((1, voxel_features.shape[1]), np.float16)])
        none = len(voxel_features)
    voxel_cell = np.arange(len(has), dtype=np.int32)
    voxel_cell[~has] = none
    source = vertex_sources(np.asarray(vertices) / voxel_size_m, np.asarray(coords), has)
    vertex_cell = np.where(source >= 0, voxel_cell[np.maximum(source, 0)], none).astype(np.int32)
    return {"cell_features": table, "voxel_cell": voxel_cell, "vertex_cell": vertex_cell}


def read_up(folder: str | Path) -> np.ndarray | None:
    """The up direction recorded in a scene folder's header (None when not recorded or not
    readable: the caller falls back to its default)."""
    try:
        up = json.loads((Path(folder) / "scene.json").read_text()).get("up")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None
    return None if up is None else np.asarray(up, dtype=np.float64)
