"""Marching cubes over the sparse blocks: closed, outward, where skimage puts the surface, and
cut where the volume saw nothing."""

from __future__ import annotations

import numpy as np
import pytest
from skimage.measure import marching_cubes

from insitu.fusion import FusionConfig, Volume
from insitu.scene import extract_mesh
from insitu.scene.marching import TABLE

VOXEL = 0.02
RADIUS = 0.3


def sdf_volume(sdf, observed=None) -> Volume:
    """A volume whose voxels hold the truncated ``sdf(points in metres)`` (weight 1, or 0 where
    ``observed(points)`` is False), over the blocks of a cube around the origin."""
    cfg = FusionConfig(voxel_size_m=VOXEL, trunc_voxels=3)
    B = cfg.block_voxels
    r = int(np.ceil(1.4 * RADIUS / cfg.block_m))
    blocks = np.stack(np.meshgrid(*[np.arange(-r, r)] * 3, indexing="ij"), -1).reshape(-1, 3)
    local = np.stack(np.meshgrid(*[np.arange(B)] * 3, indexing="ij"), -1).reshape(-1, 3)
    points = (blocks[:, None, :] * B + local[None]) * VOXEL
    weight = np.ones(points.shape[:2], np.float32)
    if observed is not None:
        weight[~observed(points)] = 0
    tsdf = np.clip(sdf(points) / cfg.trunc_m, -1, 1).astype(np.float32)
    header, _ = Volume(cfg, channels=(), device="cpu").to_arrays()
    arrays = {"block_coords": blocks.astype(np.int32), "tsdf_sum": tsdf * weight, "weight": weight}
    return Volume.from_arrays(header, arrays)


def sphere(points: np.ndarray) -> np.ndarray:
    return np.linalg.norm(points, axis=-1) - RADIUS


def test_table_has_at_most_five_triangles_per_cube_and_none_for_uniform_signs():
    assert TABLE.shape == (256, 16)
    assert np.all(TABLE[0] == -1) and np.all(TABLE[255] == -1)
    assert all(np.sum(TABLE[i] >= 0) % 3 == 0 for i in range(256))


def test_sphere_is_closed_and_faces_point_outwards():
    mesh = extract_mesh(sdf_volume(sphere))
    tm = mesh.to_trimesh()
    assert tm.is_watertight  # cells and blocks agree on every shared face
    assert tm.volume == pytest.approx(4 / 3 * np.pi * RADIUS**3, rel=0.01)  # > 0: outwards
    radii = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(radii - RADIUS).max() < 0.1 * VOXEL


def test_surface_is_where_skimage_puts_it():
    vol = sdf_volume(sphere)
    mesh = extract_mesh(vol)
    n = round(2 * 1.4 * RADIUS / VOXEL)
    grid = (np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1) - n // 2) * VOXEL
    v, f, _, _ = marching_cubes(np.clip(sphere(grid) / vol.config.trunc_m, -1, 1), level=0)
    theirs = (v - n // 2) * VOXEL
    # Both put a vertex at the same interpolated point on every crossing edge.
    ours = {tuple(p) for p in np.round(mesh.vertices / VOXEL * 1000).astype(int)}
    skimage = {tuple(p) for p in np.round(theirs / VOXEL * 1000).astype(int)}
    assert ours == skimage
    area = mesh.to_trimesh().area
    import trimesh

    assert area == pytest.approx(trimesh.Trimesh(theirs, f).area, rel=1e-3)


def test_no_surface_across_unobserved_voxels():
    vol = sdf_volume(sphere, observed=lambda p: p[..., 0] > 0)
    mesh = extract_mesh(vol)
    assert mesh.n_faces > 1000
    assert mesh.vertices[:, 0].min() >= 0  # every vertex's edge has both voxels observed
    # Nothing is invented at the cut (the unobserved side reads as free space, TSDF 1).
    whole = extract_mesh(sdf_volume(sphere))
    assert mesh.n_faces < 0.55 * whole.n_faces


def test_a_surface_through_voxel_centres_is_one_sheet_on_them():
    # z = 0 is a layer of voxel centres at level 0 exactly: each of them is one vertex shared
    # by the crossing edges of the cells around it (slot 3 of the voxel), with no collapsed
    # face and no vertex that no face uses (the sphere's test above has collapsed ones).
    mesh = extract_mesh(sdf_volume(lambda p: p[..., 2]))
    f = mesh.faces
    assert mesh.n_faces > 1000
    assert not np.any((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2]))
    assert np.array_equal(np.unique(f), np.arange(mesh.n_vertices))
    assert np.abs(mesh.vertices[:, 2]).max() < 1e-6
    on_grid = mesh.vertices[:, :2] / VOXEL
    assert np.allclose(on_grid, np.rint(on_grid), atol=1e-4)
    side = mesh.vertices[:, 0].max() - mesh.vertices[:, 0].min()
    assert mesh.to_trimesh().area == pytest.approx(side**2, rel=1e-3)
