"""Axis conventions and pose parsing, in one place.

Every reader converts its format's pose to a camera-to-world matrix in OpenCV camera axes
(x right, y down, z forward) here, so no other module ever flips an axis.
"""

from __future__ import annotations

import numpy as np

# OpenGL / ARKit / nerfstudio camera axes are x right, y up, z backwards. Negating the 2nd and
# 3rd columns of a camera-to-world matrix turns them into OpenCV axes.
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def opengl_to_opencv(T_world_cam_gl: np.ndarray) -> np.ndarray:
    """(4, 4) camera-to-world in OpenGL/ARKit camera axes -> the same pose in OpenCV axes."""
    return np.asarray(T_world_cam_gl, dtype=np.float64) @ _GL_TO_CV


def quat_to_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """Unit quaternion (Hamilton, x y z w order as TUM writes it) -> (3, 3) rotation."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    n = float(np.dot(q, q))
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError("quaternion has zero or non-finite norm")
    w, x, y, z = q / np.sqrt(n)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_from_translation_quat(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """Translation (3,) and quaternion (x, y, z, w) -> (4, 4) pose."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(*q_xyzw)
    T[:3, 3] = t
    return T


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of the same camera after resizing the image by (sx, sy).

    Uses the pixel-centre convention: a pixel's centre at u maps to (u + 0.5) * s - 0.5.
    """
    K2 = np.array(K, dtype=np.float64)
    K2[0, 0] *= sx
    K2[0, 2] = (K2[0, 2] + 0.5) * sx - 0.5
    K2[1, 1] *= sy
    K2[1, 2] = (K2[1, 2] + 0.5) * sy - 0.5
    return K2
