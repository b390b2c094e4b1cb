"""Forward kinematics, clip sampling and linear blend skinning (the numpy reference).

Synthetic cases here; the sample models of ../shared are exercised in test_skinning_models.py.
"""

import numpy as np
import pytest

from crowd.motion.animation import sample_channel, sample_clip
from crowd.motion.skinning import global_matrices, linear_blend_skin, local_matrices, pose_template
from crowd.template import Channel
from crowd.transforms import quat_from_axis_angle, quat_to_matrix, transform_points
from helpers import cylinder_chain


def test_bind_pose_reproduces_rest_positions():
    tpl = cylinder_chain()
    posed = pose_template(tpl, None, [0.0, 1.0])
    assert posed.positions.shape == (2, tpl.num_vertices, 3)
    assert posed.normals.shape == (2, tpl.num_vertices, 3)
    np.testing.assert_allclose(posed.positions[0], tpl.positions, atol=1e-6)
    np.testing.assert_allclose(posed.normals[1], tpl.normals, atol=1e-6)


def test_bend_by_hand():
    """At t = 2 s both joints are turned 90° about +Z: the root bone lies along -X, and the
    second bone (its own 90° on top) points along -Y from the first joint at (-0.5, 0, 0)."""
    tpl = cylinder_chain(radius=0.1, lengths=(0.5, 0.5))
    p = pose_template(tpl, "bend", [2.0], loop=False).positions[0]
    ring = tpl.positions
    y = ring[:, 1]
    only0 = (tpl.weights[:, 0] == 1.0) & (tpl.joints[:, 0] == 0)
    only1 = (tpl.weights[:, 0] == 1.0) & (tpl.joints[:, 0] == 1)
    # Bone 0 vertex (x, y, z) -> (-y, x, z) after +90° about Z.
    np.testing.assert_allclose(p[only0, 0], -y[only0], atol=1e-6)
    np.testing.assert_allclose(p[only0, 1], ring[only0, 0], atol=1e-6)
    # Bone 1 vertex at height y (0.5 <= y <= 1): total 180° about Z at the joint (-0.5, 0, 0):
    # local offset (x, y - 0.5) turns to (-x, -(y - 0.5)).
    np.testing.assert_allclose(p[only1, 0], -0.5 - ring[only1, 0], atol=1e-6)
    np.testing.assert_allclose(p[only1, 1], -(y[only1] - 0.5), atol=1e-6)
    np.testing.assert_allclose(p[:, 2], ring[:, 2], atol=1e-6)


def test_second_formulation_transform_then_blend():
    """Blend-the-matrices (ours) equals blend-the-transformed-points, with FK done by
    composing each joint's chain from the root explicitly (no parents loop)."""
    tpl = cylinder_chain(lengths=(0.3, 0.4, 0.5))
    rng = np.random.default_rng(3)
    t = rng.uniform(0, 2, size=5)
    posed = pose_template(tpl, "bend", t)
    local = local_matrices(sample_clip(tpl, tpl.clip("bend"), t))
    ref = np.zeros_like(posed.positions)
    for j in range(tpl.num_joints):
        chain = []
        k = j
        while k >= 0:
            chain.append(k)
            k = tpl.node_parents[k]
        m = np.tile(np.eye(4), (len(t), 1, 1))
        for k in reversed(chain):
            m = m @ local[:, k]
        pj = m @ tpl.inverse_bind[j].astype(np.float64)
        moved = transform_points(pj[:, None], tpl.positions.astype(np.float64)[None])
        w = np.where(tpl.joints == j, tpl.weights, 0).sum(axis=1)
        ref += w[None, :, None] * moved
    np.testing.assert_allclose(posed.positions, ref, atol=1e-9)


def test_normals_follow_the_surface_under_scale():
    """With a non-uniform scale in the palette, cofactor-transformed normals stay
    perpendicular to transformed tangents (a plain rotation part would not)."""
    tpl = cylinder_chain(lengths=(1.0,))
    pal = np.eye(4)[None, None].repeat(1, 1)
    pal[0, 0, :3, :3] = np.diag([2.0, 1.0, 0.5])
    p, n = linear_blend_skin(tpl.positions, tpl.normals, tpl.joints, tpl.weights, pal)
    # The ring tangent at angle a is (-sin a, 0, cos a); after scaling it is S @ tangent.
    tangent = np.stack([-tpl.normals[:, 2], 0 * tpl.normals[:, 0], tpl.normals[:, 0]], -1)
    st = tangent * np.array([2.0, 1.0, 0.5])
    assert np.abs(np.sum(n[0] * st, axis=-1)).max() < 1e-12
    np.testing.assert_allclose(np.linalg.norm(n[0], axis=-1), 1.0, atol=1e-12)


def test_animation_is_continuous_in_time():
    tpl = cylinder_chain()
    t = np.linspace(0, 2, 201)
    p = pose_template(tpl, "bend", t, loop=False).positions
    step = np.linalg.norm(np.diff(p, axis=0), axis=-1).max()
    # 90°/s at up to 1 m from the root: at most ~pi/2 * 1 m * 0.01 s per step, twice that for
    # the compounded second bone.
    assert step < 2 * np.pi / 2 * 1.0 * 0.01 + 1e-6


def test_sampling_rules():
    times = np.array([1.0, 2.0, 4.0], np.float32)
    vals = np.array([[0, 0, 0], [1, 2, 3], [3, 2, 1]], np.float32)
    lin = Channel(0, "translation", "LINEAR", times, vals)
    step = Channel(0, "translation", "STEP", times, vals)
    t = np.array([0.0, 1.5, 2.0, 3.0, 4.0, 9.0])
    np.testing.assert_allclose(sample_channel(lin, t),
                               [[0, 0, 0], [.5, 1, 1.5], [1, 2, 3], [2, 2, 2], [3, 2, 1],
                                [3, 2, 1]])
    np.testing.assert_allclose(sample_channel(step, t),
                               [[0, 0, 0], [0, 0, 0], [1, 2, 3], [1, 2, 3], [3, 2, 1],
                                [3, 2, 1]])


def test_cubic_spline_hermite():
    """A cubic spline with tangents of a known cubic reproduces it exactly: x(t) = t^3."""
    times = np.array([0.0, 1.0, 2.0], np.float32)
    x = times ** 3
    dx = 3 * times ** 2
    vals = np.zeros((3, 3, 3), np.float32)
    vals[:, 0, 0] = dx  # in-tangent
    vals[:, 1, 0] = x
    vals[:, 2, 0] = dx  # out-tangent
    ch = Channel(0, "translation", "CUBICSPLINE", times, vals)
    t = np.linspace(0, 2, 17)
    np.testing.assert_allclose(sample_channel(ch, t)[:, 0], t ** 3, atol=1e-5)


def test_rotation_slerp_halfway():
    q = quat_from_axis_angle(np.array([0, 1.0, 0]), np.array([0.0, np.pi / 2]))
    ch = Channel(0, "rotation", "LINEAR", np.array([0.0, 1.0], np.float32),
                 q.astype(np.float32))
    r = quat_to_matrix(sample_channel(ch, np.array([0.5])))[0]
    expect = quat_to_matrix(quat_from_axis_angle(np.array([0, 1.0, 0]), np.array(np.pi / 4)))
    np.testing.assert_allclose(r, expect, atol=1e-6)


def test_loop_wraps_time():
    tpl = cylinder_chain()
    a = pose_template(tpl, "bend", [0.5]).positions
    b = pose_template(tpl, "bend", [2.5]).positions
    np.testing.assert_allclose(a, b, atol=1e-9)


def test_global_matrices_shapes():
    tpl = cylinder_chain(lengths=(0.2, 0.2, 0.2))
    local = local_matrices(sample_clip(tpl, None, np.zeros(4)))
    assert local.shape == (4, 3, 4, 4)
    assert global_matrices(local, tpl.node_parents).shape == (4, 3, 4, 4)


def test_unknown_clip_names_the_clips():
    with pytest.raises(KeyError, match="bend"):
        cylinder_chain().clip("walk")
