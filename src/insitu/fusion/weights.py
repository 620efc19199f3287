"""Per-view, per-pixel integration weights.

``uniform`` is the paper's weight of 1 per view. ``quality`` trusts a depth pixel less when
it sees the surface at a grazing angle (its depth and the features sampled there are smeared
over a long footprint), when it is far (depth noise grows about with z^2 on structured-light
and time-of-flight sensors) and when the device says its confidence is low.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from insitu.errors import ConfigError

WEIGHT_MODES = ("uniform", "quality")
_REF_DEPTH_M = 1.0
_MIN_COS = 0.1


def view_weights(
    depth: np.ndarray, K: np.ndarray, *, mode: str = "uniform", confidence: np.ndarray | None = None
) -> np.ndarray:
    """(h, w) float32 weights for a depth image (h, w) in metres; 0 where depth is invalid.

    Returns an empty (0, 0) array for ``uniform`` (the kernels then use weight 1).
    """
    if mode not in WEIGHT_MODES:
        raise ConfigError(f"weight mode must be one of {WEIGHT_MODES}, got {mode!r}")
    if mode == "uniform":
        return np.zeros((0, 0), dtype=np.float32)
    conf = (
        np.zeros((0, 0), np.uint8)
        if confidence is None
        else np.ascontiguousarray(confidence, np.uint8)
    )
    out = np.empty(depth.shape, dtype=np.float32)
    _quality_weights(
        np.ascontiguousarray(depth, np.float32),
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        conf,
        out,
    )
    return out


@nb.njit(parallel=True, cache=True, error_model="numpy")
def _quality_weights(depth, fx, fy, cx, cy, conf, out):
    """cos(incidence) x min(1, (1 m / z)^2) x (confidence + 1) / 3, per pixel.

    The normal comes from central differences of the back-projected neighbours; where a
    neighbour is missing or across a depth edge (> 10 % jump) no normal is trusted and the
    angle term is 1.
    """
    h, w = depth.shape
    has_conf = conf.shape[0] > 0
    for v in nb.prange(h):
        for u in range(w):
            z = depth[v, u]
            if z <= 0.0:
                out[v, u] = 0.0
                continue
            w_angle = 1.0
            if 0 < u < w - 1 and 0 < v < h - 1:
                zl, zr, zu, zd = depth[v, u - 1], depth[v, u + 1], depth[v - 1, u], depth[v + 1, u]
                smooth = (
                    zl > 0
                    and zr > 0
                    and zu > 0
                    and zd > 0
                    and abs(zr - zl) < 0.1 * z
                    and abs(zd - zu) < 0.1 * z
                )
                if smooth:
                    # Back-projected neighbours: p = ((u - cx) / fx * z, (v - cy) / fy * z, z).
                    ax = (u + 1 - cx) / fx * zr - (u - 1 - cx) / fx * zl
                    ay = (v - cy) / fy * (zr - zl)
                    az = zr - zl
                    bx = (u - cx) / fx * (zd - zu)
                    by = (v + 1 - cy) / fy * zd - (v - 1 - cy) / fy * zu
                    bz = zd - zu
                    nx = ay * bz - az * by
                    ny = az * bx - ax * bz
                    nz = ax * by - ay * bx
                    rx = (u - cx) / fx
                    ry = (v - cy) / fy
                    nn = math.sqrt(nx * nx + ny * ny + nz * nz) * math.sqrt(rx * rx + ry * ry + 1.0)
                    if nn > 0:
                        w_angle = max(abs(nx * rx + ny * ry + nz) / nn, _MIN_COS)
            wd = min(1.0, (_REF_DEPTH_M / max(z, 1e-3)) ** 2)
            wc = (conf[v, u] + 1.0) / 3.0 if has_conf else 1.0
            out[v, u] = w_angle * wd * wc


def cell_depths(depth: np.ndarray, frame, x, y) -> np.ndarray:
    """(h, w) float32 depth seen at a feature map's cell centres (0 where unknown).

    Cell centres are colour-image pixels; each is mapped to the depth image through the two
    cameras' intrinsics and rotation (the colour-depth baseline is ignored: a few cm at most),
    then read with nearest-neighbour lookup, never interpolated.
    """
    xs = np.asarray(x.detach().cpu() if hasattr(x, "detach") else x, dtype=np.float64)
    ys = np.asarray(y.detach().cpu() if hasattr(y, "detach") else y, dtype=np.float64)
    X, Y = np.meshgrid(xs, ys)
    rays_c = np.stack([X, Y, np.ones_like(X)], -1) @ np.linalg.inv(frame.K_color).T
    R_dc = np.linalg.inv(frame.T_color_depth)[:3, :3]
    rays_d = rays_c @ R_dc.T
    pix = rays_d @ frame.K_depth.T
    u = np.rint(pix[..., 0] / pix[..., 2]).astype(np.int64)
    v = np.rint(pix[..., 1] / pix[..., 2]).astype(np.int64)
    h, w = depth.shape
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (pix[..., 2] > 0)
    out = np.zeros(X.shape, dtype=np.float32)
    out[ok] = depth[v[ok], u[ok]]
    return out
