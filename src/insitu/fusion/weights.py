"""Per-view, per-pixel integration weights.

``uniform`` is the paper's weight of 1 per view. ``quality`` trusts a depth pixel less when
it sees the surface at a grazing angle (its depth and the features sampled there are smeared
over a long footprint), when it is far (depth noise grows about with z^2 on structured-light
and time-of-flight sensors) and when the device says its confidence is low.
"""

from __future__ import annotations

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
    h, w = depth.shape
    u = (np.arange(w, dtype=np.float32) - K[0, 2]) / K[0, 0]
    v = (np.arange(h, dtype=np.float32) - K[1, 2]) / K[1, 1]
    rays = np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((1, 1), np.float32)), -1)
    pts = rays * depth[..., None]
    # Central differences; invalid neighbours give no normal (weight falls back to 1).
    dx = np.zeros_like(pts)
    dy = np.zeros_like(pts)
    dx[:, 1:-1] = pts[:, 2:] - pts[:, :-2]
    dy[1:-1] = pts[2:] - pts[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1)
    ray_norm = np.linalg.norm(rays, axis=-1)
    cos = np.abs(np.einsum("hwc,hwc->hw", n, rays)) / np.maximum(norm * ray_norm, 1e-12)
    valid_n = norm > 0
    valid_n[:, [0, -1]] = False
    valid_n[[0, -1], :] = False
    # A neighbour across a depth edge makes a bogus normal: trust only smooth neighbourhoods.
    z = depth
    smooth = np.ones_like(valid_n)
    smooth[1:-1, 1:-1] = (np.abs(z[1:-1, 2:] - z[1:-1, :-2]) < 0.1 * z[1:-1, 1:-1]) & (
        np.abs(z[2:, 1:-1] - z[:-2, 1:-1]) < 0.1 * z[1:-1, 1:-1]
    )
    w_angle = np.where(valid_n & smooth, np.maximum(cos, _MIN_COS), 1.0)
    w_depth = np.minimum(1.0, (_REF_DEPTH_M / np.maximum(z, 1e-3)) ** 2)
    out = w_angle * w_depth
    if confidence is not None:
        out = out * (confidence.astype(np.float32) + 1.0) / 3.0
    return np.where(depth > 0, out, 0).astype(np.float32)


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
