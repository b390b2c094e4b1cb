"""Quaternion and matrix helpers against independent formulations (pyrr, scipy)."""

import numpy as np
import pyrr
import pytest
from scipy.spatial.transform import Rotation

from crowd import transforms as tf

RNG = np.random.default_rng(7)


def random_quats(n):
    return tf.quat_normalize(RNG.normal(size=(n, 4)))


def test_quat_to_matrix_matches_scipy():
    q = random_quats(50)
    np.testing.assert_allclose(tf.quat_to_matrix(q), Rotation.from_quat(q).as_matrix(),
                               atol=1e-12)


def test_matrix_to_quat_round_trip():
    q = random_quats(200)
    q2 = tf.matrix_to_quat(tf.quat_to_matrix(q))
    # q and -q are the same rotation.
    np.testing.assert_allclose(np.abs(np.sum(q * q2, axis=-1)), 1.0, atol=1e-12)


def test_quat_multiply_composes_like_matrices():
    a, b = random_quats(20), random_quats(20)
    np.testing.assert_allclose(tf.quat_to_matrix(tf.quat_multiply(a, b)),
                               tf.quat_to_matrix(a) @ tf.quat_to_matrix(b), atol=1e-12)


def test_slerp_matches_scipy_and_takes_shortest_path():
    from scipy.spatial.transform import Slerp

    a, b = random_quats(1)[0], random_quats(1)[0]
    t = np.linspace(0, 1, 11)
    ours = tf.quat_slerp(np.repeat(a[None], 11, 0), np.repeat(b[None], 11, 0), t)
    ref = Slerp([0, 1], Rotation.from_quat([a, b]))(t).as_matrix()
    np.testing.assert_allclose(tf.quat_to_matrix(ours), ref, atol=1e-10)
    # -b is the same rotation as b: the path must not change.
    ours_neg = tf.quat_slerp(np.repeat(a[None], 11, 0), np.repeat(-b[None], 11, 0), t)
    np.testing.assert_allclose(tf.quat_to_matrix(ours_neg), ref, atol=1e-10)


def test_trs_against_pyrr_row_vector_convention():
    t = RNG.normal(size=3)
    q = random_quats(1)[0]
    s = RNG.uniform(0.5, 2.0, size=3)
    ours = tf.trs_matrix(t, q, s)
    # pyrr composes row vectors: M_row = S * R * T, so ours == M_row.T.
    m_row = (pyrr.matrix44.create_from_scale(s)
             @ pyrr.matrix44.create_from_matrix33(Rotation.from_quat(q).as_matrix().T)
             @ pyrr.matrix44.create_from_translation(t))
    np.testing.assert_allclose(ours, m_row.T, atol=1e-12)


def test_decompose_inverts_trs():
    t = RNG.normal(size=(10, 3))
    q = random_quats(10)
    s = RNG.uniform(0.5, 2.0, size=(10, 3))
    t2, q2, s2 = tf.decompose_trs(tf.trs_matrix(t, q, s))
    np.testing.assert_allclose(tf.trs_matrix(t2, q2, s2), tf.trs_matrix(t, q, s), atol=1e-12)


def test_gltf_column_major_conversion():
    m = tf.trs_matrix(np.array([1.0, 2.0, 3.0]), np.array([0, 0, 0, 1.0]), np.ones(3))
    flat = tf.to_gltf(m)
    # glTF stores the translation in elements 12..14.
    assert flat[12:15].tolist() == [1.0, 2.0, 3.0]
    np.testing.assert_array_equal(tf.from_gltf(flat), m)


@pytest.mark.parametrize("shape", [(3,), (2, 5)])
def test_shapes_broadcast(shape):
    q = tf.quat_normalize(RNG.normal(size=shape[:-1] + (4,)) if len(shape) > 1
                          else RNG.normal(size=4))
    assert tf.quat_to_matrix(q).shape == q.shape[:-1] + (3, 3)


def test_to_gl_is_glsl_column_major_float32():
    """A translation lands in elements 12-14 of GLSL's mat4 memory, as glTF stores it."""
    from crowd.transforms import to_gl

    m = np.eye(4)
    m[:3, 3] = (1.0, 2.0, 3.0)
    m[0, 1] = 5.0                          # row 0, column 1: element 4 in column-major order
    flat = to_gl(np.stack([m, np.eye(4)]))
    assert flat.dtype == np.float32 and flat.shape == (2, 16) and flat.flags.c_contiguous
    np.testing.assert_array_equal(flat[0, 12:15], [1.0, 2.0, 3.0])
    assert flat[0, 4] == 5.0 and flat[0, 1] == 0.0
