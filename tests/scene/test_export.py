"""Exports on real RedKitchen frames: gravity-aligned GLB (+Y up) and PLY (+Z up) that agree
with the capture's measured gravity, upright object boxes, and per-vertex class, object and
relevance that trimesh reads back; objects as GLBs with an index; the voxel point cloud."""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from insitu.capture import CaptureOptions, open_capture
from insitu.fusion import FusionConfig
from insitu.models.segment import ZeroShotSegmenter
from insitu.models.vocabulary import Vocabulary
from insitu.pipeline import process_frames
from insitu.scene.export import export_objects, export_points, scene_mesh
from insitu.scene.geometry import box_corners, upright_box

sys.path.insert(0, str(Path(__file__).parents[1] / "models"))
from encoder_fakes import FakeEncoder

MAX_DEG = 3.0


def degrees(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(
        np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))
    )


@pytest.fixture(scope="module")
def kitchen(redkitchen):
    """Four RedKitchen frames at 5 cm, and the capture's measured up (against gravity)."""
    encoder = FakeEncoder()
    vocab = Vocabulary(("floor", "wall", "chair", "table"), (True, True, False, False))
    frames = open_capture(redkitchen, CaptureOptions(max_frames=4, stride=50))
    scene, _, _ = process_frames(
        frames,
        encoder,
        ZeroShotSegmenter(encoder, vocab),
        fusion=FusionConfig(voxel_size_m=0.05),
        progress=False,
    )
    up = -np.loadtxt(redkitchen / "gravity-direction.txt")
    return scene, up / np.linalg.norm(up)


def kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The rotation R (about the origin) that best maps src rows onto dst rows."""
    u, _, vt = np.linalg.svd(src.T @ dst)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    return vt.T @ np.diag([1, 1, d]) @ u.T


def test_up_is_the_captures_gravity(kitchen):
    scene, up = kitchen
    # The world frame is pitched ~27 degrees from gravity; the estimate is not.
    assert degrees(up, [0, 1, 0]) > 20 or degrees(up, [0, -1, 0]) > 20
    assert degrees(scene.up, up) < MAX_DEG


def test_glb_is_plus_y_up_and_ply_plus_z_up(kitchen, tmp_path):
    scene, up = kitchen
    mesh = scene_mesh(scene)
    world = np.asarray(scene.mesh.vertices, np.float64)
    glb = trimesh.load(io.BytesIO(mesh.encode("glb", up=scene.up)), file_type="glb")
    transform, _ = glb.graph[glb.graph.nodes_geometry[0]]
    assert degrees(transform[:3, :3] @ up, [0, 1, 0]) < MAX_DEG
    shown = glb.to_geometry()  # what a glTF viewer draws: the node's rotation applied
    np.testing.assert_allclose(shown.vertices, world @ transform[:3, :3].T, atol=1e-4)
    ply = trimesh.load(io.BytesIO(mesh.encode("ply", up=scene.up)), file_type="ply", process=False)
    R = kabsch(world, np.asarray(ply.vertices, np.float64))
    np.testing.assert_allclose(ply.vertices, world @ R.T, atol=1e-4)
    assert degrees(R @ up, [0, 0, 1]) < MAX_DEG
    header = mesh.encode("ply", up=scene.up)[:1000].decode(errors="ignore")
    written = np.array(header.split("R_ply_world ")[1].split("\n")[0].split(), float)
    np.testing.assert_allclose(written.reshape(3, 3), R, atol=1e-5)


def test_object_boxes_stand_on_gravity(kitchen):
    scene, up = kitchen
    coords = np.asarray(scene.voxel_coords) * scene.voxel_size_m
    assert scene.objects and all(o.box is not None for o in scene.objects)
    for o in scene.objects:
        axes = np.asarray(o.box["axes"])
        assert degrees(axes[2], up) < MAX_DEG
        np.testing.assert_allclose(axes @ axes.T, np.eye(3), atol=1e-4)
        assert np.linalg.det(axes) > 0 and o.box["size"][0] >= o.box["size"][1]
        local = (coords[np.asarray(scene.voxel_object) == o.object_id] - o.box["center"]) @ axes.T
        assert (np.abs(local) <= np.asarray(o.box["size"]) / 2 + 1e-3).all(), o.key


def test_upright_box_finds_a_turned_box():
    rng = np.random.default_rng(0)
    up = np.array([0.1, 0.9, 0.4]) / np.linalg.norm([0.1, 0.9, 0.4])
    e1 = np.cross(up, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    yaw = np.radians(30)
    side = np.cos(yaw) * e1 + np.sin(yaw) * e2
    across = np.cross(up, side)
    local = rng.uniform(-0.5, 0.5, (3000, 3)) * [0.8, 0.3, 0.5]
    pts = local @ np.stack([side, across, up]) + [1.0, 2.0, 3.0]
    box = upright_box(pts, up)
    np.testing.assert_allclose(box["size"], [0.8, 0.3, 0.5], atol=0.01)
    np.testing.assert_allclose(box["center"], [1, 2, 3], atol=0.01)
    assert abs(abs(np.asarray(box["axes"][0]) @ side) - 1) < 1e-3
    # The corners are a box: the box of its own corners is itself.
    again = upright_box(box_corners(box), up)
    np.testing.assert_allclose(again["size"], box["size"], atol=1e-4)


def test_mesh_attributes_read_back(kitchen, tmp_path):
    scene, _ = kitchen
    relevance = np.linspace(0, 1, scene.mesh.n_vertices, dtype=np.float32)
    mesh = scene_mesh(scene, relevance=relevance)
    mesh.save(tmp_path / "m.ply", up=scene.up)
    mesh.save(tmp_path / "m.glb", up=scene.up)
    ply = trimesh.load(tmp_path / "m.ply", process=False)
    props = ply.metadata["_ply_raw"]["vertex"]["data"]
    np.testing.assert_array_equal(props["class_id"], scene.vertex_class)
    np.testing.assert_array_equal(props["object_id"], scene.vertex_object)
    np.testing.assert_allclose(props["relevance"], relevance)
    glb = trimesh.load(tmp_path / "m.glb")
    (geometry,) = glb.geometry.values()
    attrs = geometry.vertex_attributes
    np.testing.assert_array_equal(attrs["_class_id"].ravel(), scene.vertex_class)
    np.testing.assert_array_equal(attrs["_object_id"].ravel(), scene.vertex_object)
    np.testing.assert_allclose(attrs["_relevance"].ravel(), relevance)


def test_objects_as_glbs_with_an_index(kitchen, tmp_path):
    scene, up = kitchen
    index = json.loads(export_objects(scene, tmp_path / "objects").read_text())
    assert degrees(index["up"], up) < MAX_DEG
    assert [e["key"] for e in index["objects"]] == [o.key for o in scene.objects]
    written = [e for e in index["objects"] if e["file"]]
    assert written
    for e in written:
        o = scene.object(e["key"])
        assert e["class_name"] == o.class_name and e["box"] == o.box and "name" in e
        np.testing.assert_allclose(e["centroid"], o.centroid, atol=1e-4)
        glb = trimesh.load(tmp_path / "objects" / e["file"])
        (part,) = glb.geometry.values()
        # A face is the object's when two of its vertices are (else by its first): border
        # vertices may be a neighbour's, and every face keeps the object's majority.
        own = part.vertex_attributes["_object_id"].ravel()[part.faces] == o.object_id
        assert np.all((own.sum(1) >= 2) | own[:, 0])
        assert len(part.faces) == int((np.asarray(scene.face_object) == o.object_id).sum())


def test_point_cloud_with_and_without_features(kitchen, tmp_path):
    scene, up = kitchen
    plain = trimesh.load(export_points(scene, tmp_path / "p.ply"))
    props = plain.metadata["_ply_raw"]["vertex"]["data"]
    assert len(plain.vertices) == len(scene.voxel_coords)
    np.testing.assert_array_equal(props["object_id"], scene.voxel_object)
    assert "f0" not in props.dtype.names
    world = np.asarray(scene.voxel_coords, np.float64) * scene.voxel_size_m
    R = kabsch(world, np.asarray(plain.vertices, np.float64))
    assert degrees(R @ up, [0, 0, 1]) < MAX_DEG
    rich = trimesh.load(export_points(scene, tmp_path / "f.ply", features=True))
    data = rich.metadata["_ply_raw"]["vertex"]["data"]
    feats = np.stack([data[f"f{i}"] for i in range(scene.feature_dim)], axis=1)
    np.testing.assert_allclose(feats, np.asarray(scene.voxel_features, np.float32))


def test_open3d_reads_the_exports(kitchen, tmp_path):
    # ImportError too: open3d-cpu installed without its system library (libusb-1.0) fails to
    # load, which is the machine's state, not the exports'.
    o3d = pytest.importorskip("open3d", exc_type=ImportError)
    scene, _ = kitchen
    scene_mesh(scene).save(tmp_path / "m.ply", up=scene.up)
    m = o3d.io.read_triangle_mesh(str(tmp_path / "m.ply"))
    assert len(m.vertices) == scene.mesh.n_vertices and m.has_vertex_colors()
    pc = o3d.io.read_point_cloud(str(export_points(scene, tmp_path / "p.ply")))
    assert len(pc.points) == len(scene.voxel_coords)
