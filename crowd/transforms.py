"""Batched rigid-transform math: quaternions (x, y, z, w) and 4x4 column-vector matrices.

Python math uses column vectors everywhere (`M @ v`, translation in `M[:3, 3]`). glTF stores
matrices column-major, so a flat glTF matrix `m` is `m.reshape(4, 4).T` here; GLSL's `mat4` is
column-major too, so the GPU gets `M.T` flattened. `to_gl` / `from_gltf` are the only places
that convert. pyrr uses row vectors: never feed its matrices in directly.
"""

from __future__ import annotations

import numpy as np


def from_gltf(flat: np.ndarray) -> np.ndarray:
    """glTF column-major float[16] (..., 16) -> column-vector matrices (..., 4, 4)."""
    flat = np.asarray(flat)
    return np.swapaxes(flat.reshape(*flat.shape[:-1], 4, 4), -1, -2)


def to_gltf(m: np.ndarray) -> np.ndarray:
    """Column-vector matrices (..., 4, 4) -> glTF / GLSL column-major (..., 16)."""
    m = np.asarray(m)
    return np.swapaxes(m, -1, -2).reshape(*m.shape[:-2], 16)


def to_gl(m: np.ndarray) -> np.ndarray:
    """Column-vector matrices (..., 4, 4) -> (..., 16) float32 in GLSL's mat4 memory order
    (column-major, as glTF's): what every uniform and storage buffer of matrices is given."""
    return np.ascontiguousarray(to_gltf(m), dtype=np.float32)


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """q : (..., 4) -> unit quaternions; a zero quaternion becomes the identity."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    ident = np.zeros_like(q)
    ident[..., 3] = 1.0
    return np.where(n > 1e-12, q / np.where(n > 1e-12, n, 1.0), ident)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (..., 4) xyzw quaternions (apply b first, then a)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], axis=-1)


def quat_from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """axis : (..., 3) (normalised here), angle : (...) radians -> (..., 4) xyzw."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    half = 0.5 * np.asarray(angle, dtype=np.float64)[..., None]
    return np.concatenate([axis * np.sin(half), np.cos(half)], axis=-1)


def quat_slerp(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-path spherical interpolation; a, b : (..., 4), t : (...) in [0, 1].

    Falls back to normalised lerp where the quaternions are nearly equal (sin θ ~ 0).
    """
    a = quat_normalize(a)
    b = quat_normalize(b)
    t = np.asarray(t, dtype=np.float64)[..., None]
    dot = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(dot < 0.0, -b, b)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    near = sin_t < 1e-6
    safe = np.where(near, 1.0, sin_t)
    wa = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    wb = np.where(near, t, np.sin(t * theta) / safe)
    return quat_normalize(wa * a + wb * b)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) xyzw (normalised here) -> (..., 3, 3) rotation matrices."""
    x, y, z, w = np.moveaxis(quat_normalize(q), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], axis=-2)


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) xyzw unit quaternions (w >= 0)."""
    r = np.asarray(r, dtype=np.float64)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    # Shepperd's method: take the largest of the four squared components for stability.
    cand = np.stack([1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22,
                     1 + m00 + m11 + m22], axis=-1)
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-300)) * 2
    q = np.zeros(r.shape[:-2] + (4,))
    r10, r01 = r[..., 1, 0], r[..., 0, 1]
    r20, r02 = r[..., 2, 0], r[..., 0, 2]
    r21, r12 = r[..., 2, 1], r[..., 1, 2]
    rows = [
        np.stack([s / 4, (r01 + r10) / s, (r02 + r20) / s, (r21 - r12) / s], -1),
        np.stack([(r01 + r10) / s, s / 4, (r12 + r21) / s, (r02 - r20) / s], -1),
        np.stack([(r02 + r20) / s, (r12 + r21) / s, s / 4, (r10 - r01) / s], -1),
        np.stack([(r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, s / 4], -1),
    ]
    for i, row in enumerate(rows):
        q = np.where((k == i)[..., None], row, q)
    q = np.where(q[..., 3:4] < 0, -q, q)
    return quat_normalize(q)


def trs_matrix(t: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Local transform T * R * S (glTF order). t, s : (..., 3), q : (..., 4) -> (..., 4, 4)."""
    t = np.asarray(t, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)
    r = quat_to_matrix(q)
    shape = np.broadcast_shapes(t.shape[:-1], s.shape[:-1], r.shape[:-2])
    m = np.zeros(shape + (4, 4))
    m[..., :3, :3] = r * s[..., None, :]  # R @ diag(s): scale column k by s_k
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


def decompose_trs(m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(..., 4, 4) affine without shear -> (t (..., 3), q (..., 4), s (..., 3)).

    A negative determinant is carried by a negative x scale.
    """
    m = np.asarray(m, dtype=np.float64)
    t = m[..., :3, 3].copy()
    a = m[..., :3, :3]
    s = np.linalg.norm(a, axis=-2)
    det = np.linalg.det(a)
    s[..., 0] = np.where(det < 0, -s[..., 0], s[..., 0])
    r = a / np.where(np.abs(s) > 1e-12, s, 1.0)[..., None, :]
    return t, matrix_to_quat(r), s


def transform_points(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply (..., 4, 4) to points (..., 3) (broadcast over leading axes)."""
    m = np.asarray(m)
    return np.einsum("...ij,...j->...i", m[..., :3, :3], p) + m[..., :3, 3]
