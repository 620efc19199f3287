"""Renderer correctness on analytic cases with exact answers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull
from skimage.measure import points_in_poly

from insitu.errors import ShapeError
from insitu.synth import (
    CLASS_IDS,
    Box,
    Camera,
    Cylinder,
    Material,
    Rect,
    Room,
    SceneObject,
    Sphere,
    look_at,
    render_capture,
    render_frame,
)
from insitu.synth.primitives import PLAIN
from insitu.synth.textures import texture_image


def _room(*objects: SceneObject) -> Room:
    return Room((20.0, 20.0, 10.0), (), tuple(objects))


def _wall_facing_x(x: float, material: Material = PLAIN) -> Rect:
    """A 10 x 10 m rectangle in the plane x = ``x`` with normal -x, centred at y = 0, z = 1."""
    return Rect((x, 5.0, 6.0), (0.0, -10.0, 0.0), (0.0, 0.0, -10.0), material)


def _project(T: np.ndarray, cam: Camera, p: np.ndarray) -> np.ndarray:
    q = (p - T[:3, 3]) @ T[:3, :3]
    return np.stack([cam.fx * q[:, 0] / q[:, 2] + cam.cx, cam.fy * q[:, 1] / q[:, 2] + cam.cy], 1)


class TestDepth:
    def test_fronto_parallel_plane_has_its_distance_everywhere(self):
        cam = Camera.from_fov(40, 30, 70.0)
        T = look_at((0.0, 0.0, 1.0), (1.0, 0.0, 1.0))
        f = render_frame(_room(SceneObject(10, "wall", (_wall_facing_x(2.5),))), T, cam)
        np.testing.assert_allclose(f.depth, 2.5, atol=1e-6)
        assert f.depth.dtype == np.float32 and f.rgb.dtype == np.uint8
        assert np.all(f.instance == 10) and np.all(f.class_id == CLASS_IDS["wall"])

    def test_tilted_view_of_floor_matches_ray_plane_formula(self):
        cam = Camera.from_fov(32, 24, 60.0)
        h = 1.3
        T = look_at((0.2, -0.1, h), (2.0, 1.0, 0.0))
        floor = Rect((-10.0, 10.0, 0.0), (20.0, 0.0, 0.0), (0.0, -20.0, 0.0))
        f = render_frame(_room(SceneObject(1, "floor", (floor,))), T, cam)
        world_z = (cam.rays() @ T[:3, :3].T)[..., 2]  # ray has camera z = 1
        expected = np.where(world_z < 0, h / -np.minimum(world_z, -1e-12), 0.0)
        expected[expected > 50] = 0  # rays that leave the 20 m floor
        hit = f.depth > 0
        np.testing.assert_allclose(f.depth[hit], expected[hit], rtol=1e-6)
        assert hit.sum() > 0.5 * hit.size

    def test_sphere_and_cylinder_centre_pixels(self):
        cam = Camera.from_fov(41, 31, 60.0)  # odd sizes: a pixel sits on the optical axis
        T = look_at((0.0, 0.0, 1.0), (1.0, 0.0, 1.0))
        for prim, near in [
            (Sphere((3.0, 0.0, 1.0), 0.5), 2.5),
            (Cylinder((4.0, 0.0, 1.0), 0.25, 0.5), 3.75),
        ]:
            f = render_frame(_room(SceneObject(12, "vase", (prim,))), T, cam)
            assert f.depth[15, 20] == pytest.approx(near, abs=1e-6)
            assert f.instance[15, 20] == 12 and f.instance[0, 0] == 0 and f.depth[0, 0] == 0


class TestSilhouette:
    @pytest.mark.parametrize("yaw", [0.0, 0.5, 1.2])
    def test_box_silhouette_matches_projected_corners(self, yaw):
        cam = Camera.from_fov(64, 48, 60.0)
        T = look_at((-1.0, -1.5, 1.6), (2.0, 0.3, 0.4))
        box = Box((2.0, 0.3, 0.5), (0.4, 0.25, 0.5), yaw)
        f = render_frame(_room(SceneObject(20, "suitcase", (box,))), T, cam)
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)])
        corners = (signs * np.array(box.half_size)) @ R.T + np.array(box.center)
        uv = _project(T, cam, corners)
        hull = uv[ConvexHull(uv).vertices]
        vv, uu = np.mgrid[0 : cam.height, 0 : cam.width]
        px = np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float64)
        inside = points_in_poly(px, hull).reshape(cam.height, cam.width)
        mask = f.instance == 20
        assert mask.sum() > 100
        wrong = np.argwhere(mask != inside)[:, ::-1].astype(np.float64)  # (x, y)
        if len(wrong):
            edges = np.stack([hull, np.roll(hull, -1, axis=0)], 1)
            a, b = edges[:, 0], edges[:, 1]
            t = np.clip(
                np.einsum("pek,ek->pe", wrong[:, None] - a, b - a)
                / np.einsum("ek,ek->e", b - a, b - a),
                0,
                1,
            )
            d = np.linalg.norm(wrong[:, None] - (a + t[..., None] * (b - a)), axis=2).min(1)
            assert d.max() < 1.0

    def test_instance_ids_on_the_right_pixels(self):
        cam = Camera.from_fov(80, 60, 70.0)
        T = look_at((0.0, 0.0, 1.0), (1.0, 0.0, 1.0))
        left = SceneObject(30, "book", (Box((3.0, 0.8, 1.0), (0.2, 0.2, 0.2)),))
        right = SceneObject(31, "cup", (Cylinder((2.0, -0.5, 1.0), 0.15, 0.2),))
        wall = SceneObject(3, "wall", (_wall_facing_x(5.0),))
        f = render_frame(_room(left, right, wall), T, cam)
        for obj in (left, right):
            u, v = np.round(_project(T, cam, np.array([obj.parts[0].center]))[0]).astype(int)
            assert f.instance[v, u] == obj.instance_id
            assert f.class_id[v, u] == obj.class_id
        assert f.instance[2, 2] == 3 and f.depth[2, 2] > 0
        # the nearer cylinder occludes nothing of the box, and the wall is behind both
        assert set(np.unique(f.instance)) == {3, 30, 31}


class TestShading:
    def test_photo_texture_is_visible(self):
        cam = Camera.from_fov(64, 64, 40.0)
        T = look_at((0.0, 0.0, 1.0), (1.0, 0.0, 1.0))
        mat = Material("image", (1.0, 1.0, 1.0), image="astronaut")
        # a 1 x 1 m photo filling a 40 degree view from 1.3737 m
        d = 0.5 / np.tan(np.radians(20.0))
        rect = Rect((d, 0.5, 1.5), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0), mat)
        f = render_frame(_room(SceneObject(40, "tv", (rect,))), T, cam)
        tex = texture_image("astronaut")
        idx = np.linspace(0, tex.shape[0] - 1, 64).round().astype(int)
        ref = tex[idx][:, idx].mean(-1)
        got = f.rgb.astype(np.float64).mean(-1)
        assert np.corrcoef(ref.ravel(), got.ravel())[0, 1] > 0.9


def test_trajectory_shape_is_checked():
    cam = Camera.from_fov(8, 6)
    with pytest.raises(ShapeError):
        next(render_capture(_room(), np.eye(4), cam))
