"""Exact ray-cast rendering of a room: RGB, z-depth, instance and class id per pixel.

Every pixel's ray is intersected with the analytic primitives (numpy, CPU). Each primitive
only sees the rays inside its projected bounding box, so the cost follows screen coverage.
Shading: ambient plus diffuse from a point light under the ceiling's centre; no shadows.
Pixels look through their centres (no anti-aliasing), so labels are exact.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from insitu.errors import ShapeError
from insitu.synth.effects import SensorEffects, degrade_depth, degrade_rgb, jitter_pose
from insitu.synth.raycast import intersect, surface
from insitu.synth.room import Room
from insitu.synth.textures import albedo
from insitu.synth.trajectory import Camera

AMBIENT = 0.35
DIFFUSE = 0.75
_NEAR_M = 1e-3


@dataclass(frozen=True, eq=False)
class RenderedFrame:
    """One rendered view.

    Attributes:
        index: frame number in the trajectory.
        rgb: (H, W, 3) uint8 colour.
        depth: (H, W) float32 z-depth along the optical axis, metres; 0 = missing.
        instance: (H, W) uint16 instance id seen at each pixel (0 = nothing), regardless of
            missing depth.
        class_id: (H, W) uint16 class id (see ``catalog.CLASS_NAMES``; 0 = nothing).
        T_world_cam: (4, 4) camera-to-world pose as written (the planned pose).
        T_world_cam_true: (4, 4) pose the image was rendered from (differs with pose jitter).
        K: (3, 3) intrinsics of colour and depth.
    """

    index: int
    rgb: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    class_id: np.ndarray
    T_world_cam: np.ndarray
    T_world_cam_true: np.ndarray
    K: np.ndarray


class _Scene:
    """A room flattened for rendering: world primitives with their labels and box corners."""

    def __init__(self, room: Room) -> None:
        self.prims, inst, cls = [], [], []
        for obj in room.all_objects():
            for p in obj.world_parts:
                self.prims.append(p)
                inst.append(obj.instance_id)
                cls.append(obj.class_id)
        self.instance = np.array([0, *inst], dtype=np.uint16)  # index 0: no primitive
        self.class_id = np.array([0, *cls], dtype=np.uint16)
        lo_hi = np.stack([p.bounds() for p in self.prims]) if self.prims else np.zeros((0, 2, 3))
        sel = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        self.corners = lo_hi[:, sel, [0, 1, 2]] if self.prims else np.zeros((0, 8, 3))
        self.light = np.array([0.0, 0.0, room.size_m[2] - 0.2])


def _screen_box(corners_cam: np.ndarray, cam: Camera) -> tuple[int, int, int, int] | None:
    """Pixel rows/cols [r0, r1) x [c0, c1) that may see a box with these camera-frame corners."""
    z = corners_cam[:, 2]
    if np.all(z <= _NEAR_M):
        return None
    if np.any(z <= _NEAR_M):
        return 0, cam.height, 0, cam.width
    u = cam.fx * corners_cam[:, 0] / z + cam.cx
    v = cam.fy * corners_cam[:, 1] / z + cam.cy
    c0, c1 = max(0, math.floor(u.min()) - 1), min(cam.width, math.ceil(u.max()) + 2)
    r0, r1 = max(0, math.floor(v.min()) - 1), min(cam.height, math.ceil(v.max()) + 2)
    return (r0, r1, c0, c1) if r0 < r1 and c0 < c1 else None


def _trace(scene: _Scene, T: np.ndarray, cam: Camera):
    """Nearest hit per pixel: (t (H, W), primitive index + 1 (0 = miss), face, world dirs)."""
    R, o = T[:3, :3], T[:3, 3]
    dirs = cam.rays() @ R.T  # (H, W, 3) world directions, camera z = 1
    best_t = np.full((cam.height, cam.width), np.inf)
    best_p = np.zeros((cam.height, cam.width), dtype=np.int64)
    best_f = np.zeros((cam.height, cam.width), dtype=np.int64)
    corners_cam = (scene.corners - o) @ R
    for i, prim in enumerate(scene.prims):
        box = _screen_box(corners_cam[i], cam)
        if box is None:
            continue
        r0, r1, c0, c1 = box
        sub = dirs[r0:r1, c0:c1]
        t, f = intersect(prim, o, sub.reshape(-1, 3))
        t, f = t.reshape(sub.shape[:2]), f.reshape(sub.shape[:2])
        closer = t < best_t[r0:r1, c0:c1]
        best_t[r0:r1, c0:c1][closer] = t[closer]
        best_p[r0:r1, c0:c1][closer] = i + 1
        best_f[r0:r1, c0:c1][closer] = f[closer]
    return best_t, best_p, best_f, dirs


def _shade(scene: _Scene, T: np.ndarray, t, p_idx, face, dirs):
    """(H, W, 3) float colour in [0, 1] and (H, W) |cos| of the incidence angle."""
    H, W = t.shape
    color = np.zeros((H * W, 3))
    cos_inc = np.zeros(H * W)
    flat_p, flat_f = p_idx.ravel(), face.ravel()
    d = dirs.reshape(-1, 3)
    pts = T[:3, 3] + np.where(np.isfinite(t), t, 0.0).ravel()[:, None] * d
    order = np.argsort(flat_p, kind="stable")
    ids, starts = np.unique(flat_p[order], return_index=True)
    for k, pid in enumerate(ids):
        if pid == 0:
            continue
        pix = order[starts[k] : starts[k + 1] if k + 1 < len(ids) else len(order)]
        prim = scene.prims[pid - 1]
        normal, uv, size = surface(prim, pts[pix], flat_f[pix])
        dn = np.einsum("ij,ij->i", d[pix], normal)
        normal = np.where(dn[:, None] > 0, -normal, normal)  # face the camera
        cos_inc[pix] = np.abs(dn) / np.linalg.norm(d[pix], axis=1)
        to_light = scene.light - pts[pix]
        to_light /= np.linalg.norm(to_light, axis=1, keepdims=True) + 1e-12
        light = AMBIENT + DIFFUSE * np.clip(np.einsum("ij,ij->i", normal, to_light), 0, None)
        alb = np.empty((len(pix), 3))
        for f in np.unique(flat_f[pix]):
            sel = flat_f[pix] == f
            alb[sel] = albedo(prim.material_of(int(f)), uv[sel], size[sel])
        color[pix] = alb * light[:, None]
    return np.clip(color, 0, 1).reshape(H, W, 3), cos_inc.reshape(H, W)


def _render(scene: _Scene, T: np.ndarray, cam: Camera):
    t, p_idx, face, dirs = _trace(scene, T, cam)
    color, cos_inc = _shade(scene, T, t, p_idx, face, dirs)
    rgb = np.round(color * 255).astype(np.uint8)
    depth = np.where(np.isfinite(t), t, 0).astype(np.float32)
    return rgb, depth, scene.instance[p_idx], scene.class_id[p_idx], cos_inc


def render_frame(room: Room, T_world_cam: np.ndarray, camera: Camera) -> RenderedFrame:
    """Render one exact (effect-free) view from camera-to-world pose ``T_world_cam`` (4, 4)."""
    T = _check_pose(T_world_cam)
    rgb, depth, inst, cls, _ = _render(_Scene(room), T, camera)
    return RenderedFrame(0, rgb, depth, inst, cls, T, T, camera.K)


def render_capture(
    room: Room,
    trajectory: np.ndarray,
    camera: Camera,
    effects: SensorEffects | None = None,
    *,
    seed: int = 0,
) -> Iterator[RenderedFrame]:
    """Render every pose of ``trajectory`` (N, 4, 4), lazily, with optional sensor effects.

    Frame k draws its noise from ``numpy.random.default_rng([seed, k])``, so any frame can be
    re-rendered alone with the same result.
    """
    traj = np.asarray(trajectory, dtype=np.float64)
    if traj.ndim != 3 or traj.shape[1:] != (4, 4):
        raise ShapeError(f"trajectory: expected (N, 4, 4), got {traj.shape}")
    fx = effects or SensorEffects()
    scene = _Scene(room)
    for k, T in enumerate(traj):
        rng = np.random.default_rng([seed, k])
        T_true = jitter_pose(_check_pose(T), fx, rng)
        rgb, depth, inst, cls, cos_inc = _render(scene, T_true, camera)
        depth = degrade_depth(depth, cos_inc, fx, rng)
        yield RenderedFrame(
            k, degrade_rgb(rgb, fx, rng), depth, inst, cls, T.copy(), T_true, camera.K
        )


def _check_pose(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ShapeError(f"T_world_cam: expected a finite (4, 4) matrix, got {T.shape}")
    return T
