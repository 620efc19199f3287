"""Exact ray casting of the analytic primitives, vectorised over rays.

All rays of a camera share one origin, so every function takes the origin ``o`` (3,) and the
directions ``d`` (N, 3) (any length: the returned ``t`` is in units of ``d``; with camera rays
whose camera-frame z is 1 it is the z-depth). Misses have ``t = inf``. Only hits with
``t > T_MIN`` count, so a camera never sees the inside of a surface it stands on.
"""

from __future__ import annotations

import numpy as np

from insitu.synth.primitives import Box, Cylinder, Primitive, Rect, Sphere, rot_z

T_MIN = 1e-6

# Box face -> (u axis, u sign, v axis, v sign); u = (sign * p[axis] + h) / 2h, likewise v.
_BOX_UV = np.array(
    [[1, 1, 2, -1], [1, -1, 2, -1], [0, -1, 2, -1], [0, 1, 2, -1], [0, 1, 1, -1], [0, 1, 1, 1]]
)


def _to_local(prim: Primitive, p: np.ndarray) -> np.ndarray:
    """World points or directions (..., 3), already relative to the centre, into the frame."""
    return p @ rot_z(prim.yaw_rad)  # row vectors: p @ R == (R^T p^T)^T


def intersect(prim: Primitive, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of each ray with ``prim``.

    Returns:
        t (N,) float64 ray parameter (inf on a miss) and face (N,) int64 face index.
    """
    if isinstance(prim, Box):
        return _box(prim, o, d)
    if isinstance(prim, Cylinder):
        return _cylinder(prim, o, d)
    if isinstance(prim, Sphere):
        return _sphere(prim, o, d)
    return _rect(prim, o, d)


def _box(b: Box, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ol = _to_local(b, o - np.asarray(b.center))
    dl = _to_local(b, d)
    h = np.asarray(b.half_size)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(dl == 0, 1e-300, dl)
        t1, t2 = (-h - ol) * inv, (h - ol) * inv
    near, far = np.minimum(t1, t2), np.maximum(t1, t2)
    axis = np.argmax(near, axis=1)
    t_near = np.take_along_axis(near, axis[:, None], 1)[:, 0]
    t_far = far.min(axis=1)
    hit = (t_far >= t_near) & (t_near > T_MIN)
    sign = np.take_along_axis(dl, axis[:, None], 1)[:, 0] > 0  # entering through the - face
    face = 2 * axis + sign.astype(np.int64)
    return np.where(hit, t_near, np.inf), face


def _cylinder(c: Cylinder, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ol = o - np.asarray(c.center)
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (ol[0] * d[:, 0] + ol[1] * d[:, 1])
    cc = ol[0] ** 2 + ol[1] ** 2 - c.radius**2
    disc = b * b - 4 * a * cc
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        z = ol[2] + t_side * d[:, 2]
        t_side = np.where(
            (disc >= 0) & (a > 0) & (np.abs(z) <= c.half_height) & (t_side > T_MIN), t_side, np.inf
        )
        caps = []
        for zc in (c.half_height, -c.half_height):
            t = (zc - ol[2]) / d[:, 2]
            x, y = ol[0] + t * d[:, 0], ol[1] + t * d[:, 1]
            caps.append(np.where((x * x + y * y <= c.radius**2) & (t > T_MIN), t, np.inf))
    ts = np.stack([t_side, *caps], axis=1)
    face = np.argmin(ts, axis=1)
    return np.take_along_axis(ts, face[:, None], 1)[:, 0], face


def _sphere(s: Sphere, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ol = o - np.asarray(s.center)
    a = np.einsum("ij,ij->i", d, d)
    b = 2 * d @ ol
    cc = float(ol @ ol) - s.radius**2
    disc = b * b - 4 * a * cc
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    t = np.where((disc >= 0) & (t > T_MIN), t, np.inf)
    return t, np.zeros(len(d), dtype=np.int64)


def _rect(r: Rect, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = r.normal
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (np.asarray(r.origin) - o) @ n / (d @ n)
        uv = _rect_uv(r, o + t[:, None] * d)
    ok = (t > T_MIN) & np.isfinite(t) & np.all((uv >= 0) & (uv <= 1), axis=1)
    return np.where(ok, t, np.inf), np.zeros(len(d), dtype=np.int64)


def _rect_uv(r: Rect, p: np.ndarray) -> np.ndarray:
    u, v = np.asarray(r.axis_u), np.asarray(r.axis_v)
    q = p - np.asarray(r.origin)
    return np.stack([q @ u / (u @ u), q @ v / (v @ v)], axis=1)


def surface(prim: Primitive, p: np.ndarray, face: np.ndarray) -> tuple[np.ndarray, ...]:
    """Outward normal and texture coordinates at points ``p`` (N, 3) on faces ``face`` (N,).

    Returns:
        normal (N, 3) unit world vectors, uv (N, 2) in [0, 1], size_m (N, 2) face size.
    """
    n = len(p)
    if isinstance(prim, Rect):
        size = np.array([np.linalg.norm(prim.axis_u), np.linalg.norm(prim.axis_v)])
        return np.broadcast_to(prim.normal, (n, 3)), _rect_uv(prim, p), np.tile(size, (n, 1))
    R = rot_z(prim.yaw_rad)
    q = _to_local(prim, p - np.asarray(prim.center))
    if isinstance(prim, Box):
        h = np.asarray(prim.half_size)
        tab = _BOX_UV[face]
        rows = np.arange(n)
        hu, hv = h[tab[:, 0]], h[tab[:, 2]]
        uv = np.stack(
            [
                (tab[:, 1] * q[rows, tab[:, 0]] + hu) / (2 * hu),
                (tab[:, 3] * q[rows, tab[:, 2]] + hv) / (2 * hv),
            ],
            axis=1,
        )
        nl = np.zeros((n, 3))
        nl[rows, face // 2] = np.where(face % 2 == 0, 1.0, -1.0)
        return nl @ R.T, np.clip(uv, 0, 1), np.stack([2 * hu, 2 * hv], axis=1)
    if isinstance(prim, Sphere):
        nl = q / prim.radius
        u = np.mod(np.arctan2(nl[:, 1], nl[:, 0]) + np.pi, 2 * np.pi) / (2 * np.pi)
        v = np.arccos(np.clip(nl[:, 2], -1, 1)) / np.pi  # 0 at the top pole
        size = np.tile([2 * np.pi * prim.radius, np.pi * prim.radius], (n, 1))
        return nl @ R.T, np.stack([u, v], axis=1), size
    r, hh = prim.radius, prim.half_height
    side = face == 0
    nl = np.zeros((n, 3))
    nl[side, :2] = q[side, :2] / r
    nl[~side, 2] = np.where(face[~side] == 1, 1.0, -1.0)
    u_side = np.mod(np.arctan2(q[:, 1], q[:, 0]) + np.pi, 2 * np.pi) / (2 * np.pi)
    v_side = (hh - q[:, 2]) / (2 * hh)
    u_cap = (q[:, 0] + r) / (2 * r)
    v_cap = np.where(face == 1, r - q[:, 1], q[:, 1] + r) / (2 * r)
    uv = np.where(side[:, None], np.stack([u_side, v_side], 1), np.stack([u_cap, v_cap], 1))
    size = np.where(side[:, None], [2 * np.pi * r, 2 * hh], [2 * r, 2 * r])
    return nl @ R.T, np.clip(uv, 0, 1), size
