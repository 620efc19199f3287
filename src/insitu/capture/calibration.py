"""Is the colour camera registered to the depth camera? Checked on the data, and its
intrinsics fitted when it is not.

A depth discontinuity (the near side of an object's silhouette) is almost always a colour
edge too. Each such depth pixel is lifted to 3-D with the depth intrinsics, moved into the
colour camera (``T_color_depth``) and projected with candidate colour intrinsics; the cost is
the mean distance (px, truncated) from those points to the nearest colour edge (Canny, as a
distance transform). The reader's colour intrinsics are scored as they are, then
``(f, cx, cy)`` are searched (one focal length at the given aspect ratio: pixels stay as
square as they were): a coarse grid (a focal scale, a principal-point shift) and a
Nelder-Mead refinement (:func:`scipy.optimize.minimize`) on tighter truncations. When the fit moves the image by more than :data:`REGISTERED_SHIFT_PX` somewhere
and lowers the cost clearly, the colour camera is not what the reader assumes.

On RedKitchen (7-Scenes, whose depth K is 585, 585, 320, 240) 4-10 frames give f = 527-531,
cx = 313.3-313.9, cy = 238.1-238.9, against the about 525, 525, 314, 238 its README states
(the colour camera of a Kinect v1, which also sits 2.5 cm beside the depth camera: that
baseline is not modelled); a synthetic room whose colour K file is 10 % off is fitted back to
its true K within 1 px; registered captures (TUM fr1, synthetic rooms) are called registered.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from insitu.capture.base import CaptureReader
from insitu.capture.frame import Frame
from insitu.errors import CaptureError

REGISTERED_SHIFT_PX = 4.0
"""Largest displacement (px, anywhere in the colour image) between the given and the fitted
intrinsics that still counts as registered: about the noise of a fit, and below what fused
colour and features notice at 4 cm voxels."""
MIN_GAIN = 0.1
"""The fitted intrinsics must lower the edge distance by this fraction to overrule the
given ones (a flat cost means the frames cannot tell)."""
MIN_EDGE_POINTS = 500
"""Fewer depth-edge points than this over all frames: too little evidence to judge."""
_POINTS_PER_FRAME = 4000
_GRID_POINTS = 3000
_COARSE_CAP_PX, _FINE_CAP_PX = 20.0, 6.0


@dataclass(frozen=True)
class ColorFit:
    """The outcome of :func:`check_color_registration`.

    Attributes:
        K_given: (3, 3) the colour intrinsics the reader gives (its file, flag or default).
        K_fit: (3, 3) the intrinsics that best put depth edges on colour edges.
        frames: frames used.
        edge_points: depth-edge points scored.
        cost_given_px, cost_fit_px: mean distance (px, truncated at 6) from the projected
            depth edges to the nearest colour edge, with each K.
        shift_px: the largest displacement between the two K's projections over the colour
            image (at its corners).
        registered: ``True`` when the given K fits (shift within
            :data:`REGISTERED_SHIFT_PX` or no clear gain), ``False`` when the fit is clearly
            better, ``None`` when there were too few depth edges to tell.
    """

    K_given: np.ndarray
    K_fit: np.ndarray
    frames: int
    edge_points: int
    cost_given_px: float
    cost_fit_px: float
    shift_px: float
    registered: bool | None

    @property
    def fitted(self) -> tuple[float, float, float, float]:
        """``(fx, fy, cx, cy)`` of :attr:`K_fit`, rounded to 0.1 px."""
        K = self.K_fit
        return tuple(round(float(v), 1) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))  # type: ignore[return-value]

    def summary(self) -> str:
        """One line for ``insitu info``."""
        fx, fy, cx, cy = self.fitted
        if self.registered is None:
            return (
                f"undetermined: only {self.edge_points} depth-edge points in {self.frames} "
                "frames (too few to tell)"
            )
        edges = (
            f"depth edges lie {self.cost_given_px:.1f} px from colour edges with the given "
            f"colour intrinsics, {self.cost_fit_px:.1f} px with the fitted {fx:g},{fy:g},"
            f"{cx:g},{cy:g} ({self.frames} frames)"
        )
        if self.registered:
            return f"registered: {edges}"
        return (
            f"NOT registered: {edges}; the given ones misplace colour by up to "
            f"{self.shift_px:.0f} px"
        )

    def to_dict(self) -> dict:
        fx, fy, cx, cy = self.fitted
        return {
            "registered": self.registered,
            "fitted_color_intrinsics": [fx, fy, cx, cy],
            "frames": self.frames,
            "edge_points": self.edge_points,
            "edge_distance_given_px": round(self.cost_given_px, 2),
            "edge_distance_fitted_px": round(self.cost_fit_px, 2),
            "max_shift_px": round(self.shift_px, 1),
        }


def depth_edge_points(frame: Frame, *, max_points: int = _POINTS_PER_FRAME, seed: int = 0):
    """(N, 2) colour-camera normalised coordinates (x/z, y/z) of the near side of the
    frame's depth discontinuities (a neighbour 2 px away at least 10 cm and 5 %
    farther; pixels next to invalid depth are left out: they are no silhouette)."""
    d = frame.depth
    h, w = d.shape
    jump = np.zeros(d.shape, bool)
    for dv, du in ((0, 2), (2, 0), (0, -2), (-2, 0)):
        neighbour = np.zeros_like(d)  # neighbour[v, u] = d[v + dv, u + du], 0 outside
        neighbour[max(-dv, 0) : h + min(-dv, 0), max(-du, 0) : w + min(-du, 0)] = d[
            max(dv, 0) : h + min(dv, 0), max(du, 0) : w + min(du, 0)
        ]
        jump |= (d > 0) & (neighbour > 0) & (neighbour - d > np.maximum(0.1, 0.05 * d))
    vu = np.argwhere(jump)
    if len(vu) > max_points:
        vu = vu[np.random.default_rng(seed).choice(len(vu), max_points, replace=False)]
    z = d[vu[:, 0], vu[:, 1]].astype(np.float64)
    K = frame.K_depth
    x = (vu[:, 1] - K[0, 2]) / K[0, 0] * z
    y = (vu[:, 0] - K[1, 2]) / K[1, 1] * z
    cam = np.stack([x, y, z], axis=1) @ frame.T_color_depth[:3, :3].T + frame.T_color_depth[:3, 3]
    cam = cam[cam[:, 2] > 0.05]
    return cam[:, :2] / cam[:, 2:]


def color_edge_distance(rgb: np.ndarray) -> np.ndarray:
    """(H, W) float32 distance (px) from each pixel to the nearest colour edge (Canny on the
    grey image, sigma 2)."""
    from scipy.ndimage import distance_transform_edt
    from skimage.feature import canny

    grey = rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    edges = canny(grey, sigma=2.0, low_threshold=0.05 * 255, high_threshold=0.15 * 255)
    if not edges.any():
        return np.full(grey.shape, 1e3, np.float32)
    return distance_transform_edt(~edges).astype(np.float32)


class _Evidence:
    """Every frame's depth-edge points and colour-edge distance map, scored together."""

    def __init__(self, frames: Sequence[Frame]) -> None:
        self.maps = np.stack([color_edge_distance(f.rgb) for f in frames])
        xy = [depth_edge_points(f, seed=i) for i, f in enumerate(frames)]
        self.xy = np.concatenate(xy)
        self.frame = np.concatenate([np.full(len(p), i) for i, p in enumerate(xy)])
        self.h, self.w = self.maps.shape[1:]

    def cost(self, params, cap: float) -> float:
        """Mean truncated distance of the projected points (bilinear; outside counts ``cap``)."""
        fx, fy, cx, cy = params
        u = fx * self.xy[:, 0] + cx
        v = fy * self.xy[:, 1] + cy
        inside = (u >= 0) & (v >= 0) & (u <= self.w - 1.001) & (v <= self.h - 1.001)
        u, v, f = u[inside], v[inside], self.frame[inside]
        u0, v0 = u.astype(np.int64), v.astype(np.int64)
        a, b = u - u0, v - v0
        m = self.maps
        d = (
            m[f, v0, u0] * (1 - a) * (1 - b)
            + m[f, v0, u0 + 1] * a * (1 - b)
            + m[f, v0 + 1, u0] * (1 - a) * b
            + m[f, v0 + 1, u0 + 1] * a * b
        )
        total = np.minimum(d, cap).sum() + cap * (len(self.xy) - len(d))
        return float(total / max(1, len(self.xy)))

    def grid(self, K: np.ndarray) -> np.ndarray:
        """The best (fx, fy, cx, cy) on a coarse grid: one focal scale in [0.75, 1.25] and a
        principal-point shift of up to 24 px, nearest-pixel sampling."""
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        shifts = np.arange(-24, 25, 4, dtype=np.float64)
        best, best_cost = (fx, fy, cx, cy), np.inf
        maps = np.minimum(self.maps, _COARSE_CAP_PX)
        keep = np.random.default_rng(0).permutation(len(self.xy))[:_GRID_POINTS]
        xy, frame = self.xy[keep], self.frame[keep]
        for s in np.arange(0.75, 1.2501, 0.01):
            u = s * fx * xy[:, 0] + cx
            v = s * fy * xy[:, 1] + cy
            uu = np.rint(u[:, None, None] + shifts[None, :, None]).astype(np.int64)
            vv = np.rint(v[:, None, None] + shifts[None, None, :]).astype(np.int64)
            inside = (uu >= 0) & (uu < self.w) & (vv >= 0) & (vv < self.h)
            d = maps[frame[:, None, None], np.clip(vv, 0, self.h - 1), np.clip(uu, 0, self.w - 1)]
            cost = np.where(inside, d, _COARSE_CAP_PX).mean(0)
            i, j = np.unravel_index(np.argmin(cost), cost.shape)
            if cost[i, j] < best_cost:
                best_cost = cost[i, j]
                best = (s * fx, s * fy, cx + shifts[i], cy + shifts[j])
        return np.array(best)


def check_color_registration(reader: CaptureReader, *, frames: int = 6) -> ColorFit:
    """Check the reader's colour intrinsics against its data and fit better ones.

    Args:
        reader: an open capture (its options apply: stride, max frames, colour scale).
        frames: how many frames, evenly spread over the selection, to use.

    Raises:
        CaptureError: no frame could be read.
    """
    from scipy.optimize import minimize

    n = len(reader)
    picks = sorted({int(round(i)) for i in np.linspace(0, n - 1, min(n, frames))}) if n else []
    sample = [f for f in (reader.frame(k) for k in picks) if f is not None]
    if not sample:
        raise CaptureError(f"{reader.path}: no readable frame to check the colour camera on")
    sample = [f for f in sample if f.rgb.shape == sample[0].rgb.shape]  # one colour camera
    K_given = np.asarray(sample[0].K_color, dtype=np.float64)
    ev = _Evidence(sample)
    given = np.array([K_given[0, 0], K_given[1, 1], K_given[0, 2], K_given[1, 2]])
    cost_given = ev.cost(given, _FINE_CAP_PX)
    if len(ev.xy) < MIN_EDGE_POINTS:
        return ColorFit(
            K_given, K_given, len(sample), len(ev.xy), cost_given, cost_given, 0.0, None
        )
    start = ev.grid(K_given)
    if ev.cost(start, _FINE_CAP_PX) > cost_given:
        start = given
    aspect = given[1] / given[0]

    def square(p):  # one focal length, the given aspect ratio (square pixels stay square)
        return np.array([p[0], p[0] * aspect, p[1], p[2]])

    p3 = np.array([start[0], start[2], start[3]])
    for cap in (10.0, _FINE_CAP_PX):  # a wider basin first, then the tight one
        p3 = minimize(
            lambda p, cap=cap: ev.cost(square(p), cap),
            p3,
            method="Nelder-Mead",
            options={"xatol": 0.05, "fatol": 1e-4, "maxiter": 400},
        ).x
    fit = square(p3)
    cost_fit = ev.cost(fit, _FINE_CAP_PX)
    if cost_fit > cost_given:
        fit, cost_fit = given, cost_given
    shift = _max_shift(given, fit, ev.w, ev.h)
    registered = shift <= REGISTERED_SHIFT_PX or cost_fit > (1 - MIN_GAIN) * cost_given
    K_fit = np.array([[fit[0], 0, fit[2]], [0, fit[1], fit[3]], [0, 0, 1.0]])
    return ColorFit(
        K_given, K_fit, len(sample), len(ev.xy), cost_given, cost_fit, shift, bool(registered)
    )


def _max_shift(a, b, w: int, h: int) -> float:
    """Largest distance (px) between where intrinsics ``a`` and ``b`` put the same ray, over
    the rays of ``a``'s image border (the maximum of a linear map lies at a corner)."""
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], dtype=np.float64)
    x = (corners[:, 0] - a[2]) / a[0]
    y = (corners[:, 1] - a[3]) / a[1]
    du = b[0] * x + b[2] - corners[:, 0]
    dv = b[1] * y + b[3] - corners[:, 1]
    return float(np.hypot(du, dv).max())


def write_color_intrinsics(reader: CaptureReader, K: np.ndarray, *, overwrite: bool = False):
    """Write ``K`` (3, 3), at the colour images' stored resolution, as the capture's colour
    intrinsics file (:attr:`CaptureReader.color_intrinsics_file`), which its reader then
    uses. Atomic: a temporary file renamed over the target. Returns the file's path.

    Raises:
        CaptureError: the format has no such file, the file exists (without
            ``overwrite``), or the folder cannot be written.
    """
    name = reader.color_intrinsics_file
    if name is None:
        raise CaptureError(
            f"{reader.path}: the {reader.format_name} format has no colour intrinsics file; "
            "pass them with --color-intrinsics FX,FY,CX,CY"
        )
    path = reader.path / name
    if path.exists() and not overwrite:
        raise CaptureError(f"{path}: exists; pass --force to replace it")
    text = "\n".join(" ".join(f"{float(v):.6f}" for v in row) for row in np.asarray(K)) + "\n"
    tmp = path.with_name(f".{name}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise CaptureError(f"{path}: cannot write it ({exc.strerror})") from None
    return path
