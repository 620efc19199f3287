"""Scene features kept once per cell of the fused volume: layout, files, old folders, search."""

from __future__ import annotations

import json

import numpy as np
import pytest

from insitu.capture import open_capture
from insitu.fusion import FusionConfig
from insitu.models.segment import ZeroShotSegmenter
from insitu.models.vocabulary import Vocabulary
from insitu.pipeline import process_frames
from insitu.query import SceneSearch
from insitu.scene.io import FORMAT_VERSION, load_scene, save_scene
from insitu.scene.scene import FEATURE, as_float32, cells_of_rows
from insitu.synth import CLASS_NAMES, make_room, write_capture
from insitu.synth.oracle import OracleEncoder

VOXEL = 0.03


@pytest.fixture(scope="module")
def cell_scene(tmp_path_factory):
    """The oracle room fused with pooled rows per 2^3 voxels (as at 2 cm by default)."""
    root = tmp_path_factory.mktemp("cell_scene")
    room = make_room(5, n_objects=6)
    cap = write_capture(room, root / "day1", n_frames=16, width=200, height=150, seed=5)
    encoder = OracleEncoder(cap, dim=32, cell_px=2)
    stuff = tuple(n in ("floor", "wall", "ceiling") for n in CLASS_NAMES)
    segmenter = ZeroShotSegmenter(encoder, Vocabulary(tuple(CLASS_NAMES), stuff))
    fusion = FusionConfig(voxel_size_m=VOXEL, channel_cell_m=2 * VOXEL)
    assert fusion.channel_cell_voxels == 2
    scene, volume, _ = process_frames(
        open_capture(cap), encoder, segmenter, fusion=fusion, progress=False
    )
    return {"scene": scene, "volume": volume, "encoder": encoder, "root": root}


def test_voxels_of_one_volume_cell_share_one_row_and_the_table_is_smaller(cell_scene):
    scene = cell_scene["scene"]
    table, vcell = np.asarray(scene.cell_features), np.asarray(scene.voxel_cell)
    assert table.dtype == np.float16 and vcell.dtype == np.int32
    assert not np.asarray(table[0], np.float32).any()  # row 0: never sampled
    sampled = vcell > 0
    assert sampled.mean() > 0.9
    # Far fewer rows than voxels (a 2^3 cell holds several surface voxels)...
    assert len(table) < 0.6 * len(vcell)
    # ... and each volume cell (the 2^3 voxels from an even corner) is one row.
    cell_of = np.asarray(scene.voxel_coords)[sampled] // 2
    keys = np.unique(cell_of, axis=0, return_inverse=True)[1].reshape(-1)
    rows = vcell[sampled]
    first = np.full(keys.max() + 1, -1)
    first[keys[::-1]] = rows[::-1]
    np.testing.assert_array_equal(rows, first[keys])
    # The rows are the fused means, normalised.
    import torch

    coords = torch.from_numpy(np.asarray(scene.voxel_coords)[sampled][:50])
    flat = cell_scene["volume"].flat_index(coords)
    fused = cell_scene["volume"].channels[FEATURE].mean(flat)[0].numpy()
    fused /= np.linalg.norm(fused, axis=1, keepdims=True)
    np.testing.assert_allclose(np.asarray(table[rows[:50]], np.float32), fused, atol=2e-3)


def test_each_vertex_takes_the_row_of_a_surface_voxel_beside_it(cell_scene):
    """A vertex's feature is its cell's row: the row of a surface voxel within reach (the one
    its class and object come from), not a blend of rows of its own."""
    from scipy.spatial import cKDTree

    scene = cell_scene["scene"]
    vcell, xcell = np.asarray(scene.voxel_cell), np.asarray(scene.vertex_cell)
    has = scene.has_feature(xcell)
    assert has.mean() > 0.99
    np.testing.assert_array_equal(
        scene.vertex_features_at(has), np.asarray(scene.cell_features)[xcell[has]]
    )
    verts = np.asarray(scene.mesh.vertices)[has] / scene.voxel_size_m
    coords = np.asarray(scene.voxel_coords)
    near = cKDTree(coords).query_ball_point(verts, r=2.0)
    rows = xcell[has]
    assert all((vcell[n] == r).any() for n, r in zip(near, rows, strict=True))
    # Mostly the nearest surface voxel's own (a corner of the vertex's voxel cell).
    nearest = cKDTree(coords).query(verts)[1]
    assert (vcell[nearest] == rows).mean() > 0.9


def test_the_scene_files_round_trip_per_cell(cell_scene, tmp_path):
    scene = cell_scene["scene"]
    save_scene(scene, tmp_path / "s")
    header = json.loads((tmp_path / "s" / "scene.json").read_text())
    assert header["format_version"] == FORMAT_VERSION == 2
    assert header["counts"]["feature_cells"] == len(scene.cell_features)
    assert not (tmp_path / "s" / "voxel_features.npy").exists()
    assert not (tmp_path / "s" / "vertex_features.npy").exists()
    back = load_scene(tmp_path / "s")
    assert isinstance(back.cell_features, np.memmap)
    for name in ("cell_features", "voxel_cell", "vertex_cell", "voxel_probs", "vertex_class"):
        np.testing.assert_array_equal(getattr(back, name), getattr(scene, name), err_msg=name)


def _old_folder(scene, folder, voxel_features=None):
    """``scene`` written as format 1 did: a feature row per voxel and per vertex."""
    save_scene(scene, folder)
    for name in ("cell_features", "voxel_cell", "vertex_cell"):
        (folder / f"{name}.npy").unlink()
    voxel = scene.voxel_features if voxel_features is None else voxel_features
    np.save(folder / "voxel_features.npy", voxel)
    # Format 1 interpolated the vertices' rows (rows of their own): not read any more.
    np.save(folder / "vertex_features.npy", np.full_like(scene.vertex_features, 0.5))
    header = json.loads((folder / "scene.json").read_text())
    header["format_version"] = 1
    del header["counts"]["feature_cells"]
    (folder / "scene.json").write_text(json.dumps(header))
    return voxel


def test_a_scene_folder_written_per_voxel_and_per_vertex_still_loads(cell_scene, tmp_path):
    scene = cell_scene["scene"]
    _old_folder(scene, tmp_path / "old")
    old = load_scene(tmp_path / "old")
    # Its voxel rows as they were, read in place; each vertex the row of the voxel that
    # gave it its class (the same as in a scene built per cell).
    assert isinstance(old.cell_features, np.memmap)
    np.testing.assert_array_equal(old.voxel_features, scene.voxel_features)
    np.testing.assert_array_equal(old.vertex_features, scene.vertex_features)
    np.testing.assert_array_equal(old.vertex_class, scene.vertex_class)
    a = SceneSearch(old, cell_scene["encoder"])("chair")
    b = SceneSearch(scene, cell_scene["encoder"])("chair")
    np.testing.assert_allclose(a.z, b.z, atol=1e-4, equal_nan=True)
    assert [o.key for o in a.objects] == [o.key for o in b.objects]
    # Saved again, it is per cell.
    save_scene(old, tmp_path / "again")
    assert json.loads((tmp_path / "again" / "scene.json").read_text())["format_version"] == 2
    np.testing.assert_array_equal(
        load_scene(tmp_path / "again").vertex_features, old.vertex_features
    )


def test_a_format_1_folder_with_every_voxel_sampled_gets_a_zero_row(cell_scene, tmp_path):
    scene = cell_scene["scene"]
    voxel = np.asarray(scene.voxel_features).copy()
    voxel[~scene.has_feature(scene.voxel_cell)] = np.float16(0.25)
    _old_folder(scene, tmp_path / "old", voxel)
    old = load_scene(tmp_path / "old")
    assert len(old.cell_features) == len(voxel) + 1
    assert not np.asarray(old.cell_features[-1], np.float32).any()
    np.testing.assert_array_equal(old.voxel_features, voxel)
    lonely = ~old.has_feature(old.vertex_cell)  # vertices with no voxel within reach
    assert (np.asarray(old.vertex_cell)[lonely] == len(voxel)).all()


def test_a_scene_folder_of_a_newer_format_is_refused(cell_scene, tmp_path):
    from insitu.errors import InsituError

    save_scene(cell_scene["scene"], tmp_path / "s")
    header = json.loads((tmp_path / "s" / "scene.json").read_text())
    header["format_version"] = FORMAT_VERSION + 1
    (tmp_path / "s" / "scene.json").write_text(json.dumps(header))
    with pytest.raises(InsituError, match="newer"):
        load_scene(tmp_path / "s")


def test_search_is_the_same_per_cell_and_a_row_per_vertex(cell_scene):
    """Scoring each cell once and gathering per vertex gives what scoring every vertex's own
    row gave: the same standardised map and the same ranking."""
    import dataclasses

    scene = cell_scene["scene"]
    table, (voxel_cell, vertex_cell) = cells_of_rows(scene.voxel_features, scene.vertex_features)
    rows = dataclasses.replace(
        scene, cell_features=table, voxel_cell=voxel_cell, vertex_cell=vertex_cell
    )
    assert len(rows.cell_features) > len(scene.cell_features)
    a, b = SceneSearch(scene, cell_scene["encoder"]), SceneSearch(rows, cell_scene["encoder"])
    for text in ("chair", "a table", "something to sit on"):
        ra, rb = a(text), b(text)
        np.testing.assert_allclose(ra.z, rb.z, atol=1e-4, equal_nan=True)
        assert [o.key for o in ra.objects] == [o.key for o in rb.objects]
        np.testing.assert_allclose(
            [o.score for o in ra.objects], [o.score for o in rb.objects], atol=1e-4
        )


def test_the_fp16_rows_read_as_float32_exactly():
    """Every finite half converts bit for bit as numpy's own cast (zeros, -0, subnormals and
    the largest halves included), in place into a reused buffer too."""
    halves = np.arange(65536, dtype=np.uint16).view(np.float16)
    finite = halves[np.isfinite(halves)].reshape(-1, 31)
    want = finite.astype(np.float32).view(np.uint32)
    assert np.array_equal(as_float32(finite).view(np.uint32), want)
    buf = np.empty(finite.shape, np.float32)
    assert np.array_equal(as_float32(finite, out=buf).view(np.uint32), want)
    assert as_float32(finite).dtype == np.float32
    assert as_float32(np.ones((2, 3))).dtype == np.float32  # other dtypes: a plain cast


def test_search_without_torch_ranks_as_with_torch(cell_scene):
    """The numpy product over the fp16 cells (a cold `insitu query`) and torch's fp16 kernels
    (a server) give the same map and ranking, to fp16's rounding."""
    scene, enc = cell_scene["scene"], cell_scene["encoder"]
    a, b = SceneSearch(scene, enc, use_torch=False), SceneSearch(scene, enc, use_torch=True)
    for text in ("chair", "a table", "something to sit on"):
        ra, rb = a(text), b(text)
        np.testing.assert_allclose(ra.z, rb.z, atol=1e-2, equal_nan=True)
        assert [o.key for o in ra.objects][:3] == [o.key for o in rb.objects][:3]
        np.testing.assert_allclose(
            [o.score for o in ra.objects], [o.score for o in rb.objects], atol=1e-2
        )
