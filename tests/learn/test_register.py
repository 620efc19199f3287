"""Registration of one version to another: identity, known rigid motions, residual."""

from __future__ import annotations

import json

import numpy as np
import pytest

from insitu.errors import ShapeError
from insitu.learn.register import (
    invert,
    object_motion,
    register_points,
    register_scenes,
    rotation_angle,
    scene_points,
)


def rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    t = np.radians(deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def test_same_frame_versions_register_to_identity(days):
    reg = register_scenes(days["scene1"], days["scene2"], max_points=5000)
    np.testing.assert_allclose(reg.T_old_new, np.eye(4), atol=1e-3)
    assert reg.init == "identity"
    assert reg.residual_m < 0.5 * days["scene1"].voxel_size_m
    assert reg.inlier_fraction > 0.9
    json.dumps(reg.to_dict())


@pytest.mark.parametrize(
    ("axis", "deg", "shift"),
    [((0, 0, 1), 25.0, (0.4, -0.3, 0.1)), ((0.05, 0.1, 1), 170.0, (-1.0, 2.0, 0.5))],
)
def test_recovers_a_rigid_motion(days, axis, deg, shift):
    """Day 2 moved by a known motion (off the voxel grid) comes back onto day 1."""
    p2 = scene_points(days["scene2"])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot(axis, deg), shift
    moved = p2 @ T[:3, :3].T + T[:3, 3]
    things = [o.object_id for o in days["scene2"].objects if not o.stuff]
    salient = np.isin(days["scene2"].voxel_object, things)
    reg = register_points(
        moved, scene_points(days["scene1"]), voxel_size_m=0.03, max_points=5000,
        salient_new=salient,
    )  # fmt: skip
    err = reg.T_old_new @ T  # should be the identity
    angle = np.degrees(np.arccos(np.clip((np.trace(err[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 0.5 and np.linalg.norm(err[:3, 3]) < 0.01, (angle, err[:3, 3])
    assert reg.residual_m < 0.6 * 0.03
    np.testing.assert_allclose(reg.inverse_apply(reg.apply(p2[:10])), p2[:10], atol=1e-9)
    np.testing.assert_allclose(invert(invert(T)), T, atol=1e-12)


def test_box_symmetry_needs_the_furniture(days):
    """Walls and floor alone cannot tell a room from itself turned by 180 degrees."""
    p2 = scene_points(days["scene2"])
    T = np.eye(4)
    T[:3, :3] = rot((0, 0, 1), 180.0)
    moved = p2 @ T[:3, :3].T
    things = [o.object_id for o in days["scene2"].objects if not o.stuff]
    salient = np.isin(days["scene2"].voxel_object, things)
    reg = register_points(
        moved, scene_points(days["scene1"]), voxel_size_m=0.03, max_points=5000,
        salient_new=salient,
    )  # fmt: skip
    np.testing.assert_allclose(reg.T_old_new @ T, np.eye(4), atol=1e-3)


def test_shape_check():
    with pytest.raises(ShapeError):
        register_points(np.zeros((5, 2)), np.zeros((20, 3)), voxel_size_m=0.03)


def test_object_motion_recovers_a_turn_on_the_floor():
    """An L-shaped object (no symmetry) turned 95 degrees about "up" and shifted: the motion
    found from 12 starting turns takes its old voxels onto the new ones."""
    vs = 0.03
    g = np.mgrid[0:12, 0:4, 0:3].reshape(3, -1).T
    old = np.concatenate([g, g[:, [1, 0, 2]] + [0, 4, 0]]) * vs
    theta = np.radians(95.0)
    R = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]])
    new = old @ R.T + [0.5, -0.2, 0.0]
    T = object_motion(old, new, up=np.array([0.0, 0.0, 2.0]), voxel_size_m=vs)
    assert np.degrees(rotation_angle(T[:3, :3])) == pytest.approx(95.0, abs=0.5)
    moved = old @ T[:3, :3].T + T[:3, 3]
    assert np.abs(moved - new).max() < 0.1 * vs


def test_object_motion_of_a_large_object_from_thinned_starts():
    """A large object (3000 surface points, more than the starts are tried on): the turn
    found on thinned points and refined on all of them is the exact one."""
    rng = np.random.default_rng(0)
    arm = rng.uniform([0, 0, 0], [0.36, 0.12, 0.09], (1500, 3))
    foot = rng.uniform([0, 0.12, 0], [0.12, 0.36, 0.09], (1500, 3))
    old = np.concatenate([arm, foot])
    theta = np.radians(95.0)
    R = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]])
    new = old @ R.T + [0.5, -0.2, 0.0]
    T = object_motion(old, rng.permutation(new), up=np.array([0.0, 0.0, 1.0]), voxel_size_m=0.03)
    assert np.abs(old @ T[:3, :3].T + T[:3, 3] - new).max() < 1e-6
