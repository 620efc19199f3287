"""Signed distances to, and area-uniform samples on, the analytic primitives.

Distances are in metres, negative inside a solid. A :class:`Rect` (floor, wall, ceiling) is
the face of a slab of solid behind it, so points behind a wall count as inside the wall.
"""

from __future__ import annotations

import numpy as np

from insitu.synth.primitives import Box, Primitive, Rect, Sphere, rot_z

_SLAB_M = 0.25
"""Half thickness of the solid slab behind a :class:`Rect`."""


def _box_sdf(q: np.ndarray, h: np.ndarray) -> np.ndarray:
    """SDF of an axis-aligned box with half sizes ``h`` centred at 0, at local points (N, 3)."""
    e = np.abs(q) - h
    outside = np.linalg.norm(np.maximum(e, 0.0), axis=1)
    return outside + np.minimum(e.max(axis=1), 0.0)


def sdf(prim: Primitive, p: np.ndarray) -> np.ndarray:
    """(N,) signed distance in metres from world points ``p`` (N, 3) to ``prim``."""
    if isinstance(prim, Rect):
        u, v = np.asarray(prim.axis_u), np.asarray(prim.axis_v)
        wu, wv = np.linalg.norm(u), np.linalg.norm(v)
        q = p - np.asarray(prim.origin)
        local = np.stack(
            [q @ u / wu - wu / 2, q @ v / wv - wv / 2, q @ prim.normal + _SLAB_M], axis=1
        )
        return _box_sdf(local, np.array([wu / 2, wv / 2, _SLAB_M]))
    q = (p - np.asarray(prim.center)) @ rot_z(prim.yaw_rad)
    if isinstance(prim, Box):
        return _box_sdf(q, np.asarray(prim.half_size))
    if isinstance(prim, Sphere):
        return np.linalg.norm(q, axis=1) - prim.radius
    e = np.stack(
        [np.hypot(q[:, 0], q[:, 1]) - prim.radius, np.abs(q[:, 2]) - prim.half_height], axis=1
    )
    return np.minimum(e.max(axis=1), 0.0) + np.linalg.norm(np.maximum(e, 0.0), axis=1)


def sample_primitive(
    prim: Primitive, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniformly distributed over the surface area of ``prim``.

    Returns:
        points (n, 3) and outward unit normals (n, 3), world frame, metres.
    """
    areas = prim.face_areas()
    counts = rng.multinomial(n, areas / areas.sum())
    pts, nrm = [], []
    for face, k in enumerate(counts):
        if k:
            p, nl = _sample_face(prim, face, int(k), rng)
            pts.append(p)
            nrm.append(nl)
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(pts), np.concatenate(nrm)


def _sample_face(prim: Primitive, face: int, k: int, rng: np.random.Generator):
    if isinstance(prim, Rect):
        a, b = rng.random((2, k))
        p = (
            np.asarray(prim.origin)
            + a[:, None] * np.asarray(prim.axis_u)
            + b[:, None] * np.asarray(prim.axis_v)
        )
        return p, np.broadcast_to(prim.normal, (k, 3)).copy()
    if isinstance(prim, Box):
        h = np.asarray(prim.half_size)
        q = (rng.random((k, 3)) * 2 - 1) * h
        axis, sign = face // 2, (1.0 if face % 2 == 0 else -1.0)
        q[:, axis] = sign * h[axis]
        nl = np.zeros((k, 3))
        nl[:, axis] = sign
    elif isinstance(prim, Sphere):
        nl = rng.standard_normal((k, 3))
        nl /= np.linalg.norm(nl, axis=1, keepdims=True)
        q = nl * prim.radius
    else:
        r, hh = prim.radius, prim.half_height
        theta = rng.random(k) * 2 * np.pi
        if face == 0:
            nl = np.stack([np.cos(theta), np.sin(theta), np.zeros(k)], axis=1)
            q = nl * r
            q[:, 2] = (rng.random(k) * 2 - 1) * hh
        else:
            rad = r * np.sqrt(rng.random(k))
            z = hh if face == 1 else -hh
            q = np.stack([rad * np.cos(theta), rad * np.sin(theta), np.full(k, z)], axis=1)
            nl = np.zeros((k, 3))
            nl[:, 2] = 1.0 if face == 1 else -1.0
    R = rot_z(prim.yaw_rad)
    return q @ R.T + np.asarray(prim.center), nl @ R.T
