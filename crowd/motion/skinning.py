"""Forward kinematics and linear blend skinning, batched over N instances.

This is the numpy reference every GPU shader is checked against (DESIGN.md). Notation:
N instances, M nodes, J skin joints, V vertices. Column vectors throughout.

    world[n, m]   = world[n, parent(m)] @ local[n, m]               (the `parents` loop)
    palette[n, j] = world[n, skin_joints[j]] @ inverse_bind[j]        (glTF joint matrix)
    B[n, v]       = sum_k weights[v, k] * palette[n, joints[v, k]]
    p'[n, v]      = B[n, v] @ p[v];   n'[n, v] ∝ cof(B[n, v][:3, :3]) @ n[v]

A skinned mesh ignores its own node's transform (glTF spec), so positions come out in the
space of the skeleton's roots. Normals use the cofactor matrix (det · A⁻ᵀ), which is correct
for scaled and sheared blends as well as rigid ones and needs no inverse.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..template import Template
from ..transforms import trs_matrix
from .animation import LocalPose, sample_clip

# Bounds the float64 (chunk, V, 3, 4) blend temporaries to about 200 MB.
_CHUNK_ELEMENTS = 2_000_000


def local_matrices(pose: LocalPose) -> np.ndarray:
    """LocalPose -> (N, M, 4, 4) float64 local transforms T @ R @ S."""
    return trs_matrix(pose.translations, pose.rotations, pose.scales)


def global_matrices(local: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Forward kinematics.

    local : (N, M, 4, 4); parents : (M,) int, parents[m] < m, -1 for roots.
    returns (N, M, 4, 4) world transforms.
    """
    world = np.array(local, dtype=np.float64, copy=True)
    for m, p in enumerate(parents):
        if p >= 0:
            world[:, m] = world[:, p] @ local[:, m]  # (N,4,4) @ (N,4,4)
    return world


def joint_palette(template: Template, world: np.ndarray) -> np.ndarray:
    """(N, M, 4, 4) world node transforms -> (N, J, 4, 4) skinning matrices."""
    return world[:, template.skin_joints] @ template.inverse_bind.astype(np.float64)


def cofactor3(a: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3, 3) cofactor matrices: columns a1×a2, a2×a0, a0×a1."""
    c0, c1, c2 = a[..., :, 0], a[..., :, 1], a[..., :, 2]
    return np.stack([np.cross(c1, c2), np.cross(c2, c0), np.cross(c0, c1)], axis=-1)


def linear_blend_skin(positions: np.ndarray, normals: np.ndarray, joints: np.ndarray,
                      weights: np.ndarray, palette: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Skin V vertices with N palettes.

    positions, normals : (V, 3) or (N, V, 3) (per-instance rest shapes, e.g. deformed bodies)
    joints : (V, 4) int; weights : (V, 4) float, rows sum to 1
    palette : (N, J, 4, 4)
    returns positions (N, V, 3) float64 and unit normals (N, V, 3) float64.
    """
    palette = np.asarray(palette, dtype=np.float64)
    n = palette.shape[0]
    v = joints.shape[0]
    pos = np.asarray(positions, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    per_instance = pos.ndim == 3
    w = np.asarray(weights, dtype=np.float64)
    idx = np.asarray(joints, dtype=np.int64)
    out_p = np.zeros((n, v, 3))
    out_n = np.zeros((n, v, 3))
    step = max(1, _CHUNK_ELEMENTS // max(1, v * 12))
    for s in range(0, n, step):
        pal = palette[s:s + step, :, :3, :]                          # (c, J, 3, 4)
        blend = np.einsum("vk,cvkij->cvij", w, pal[:, idx])           # (c, V, 3, 4)
        p = pos[s:s + step] if per_instance else pos[None]
        q = nrm[s:s + step] if per_instance else nrm[None]
        out_p[s:s + step] = np.einsum("cvij,cvj->cvi", blend[..., :3], p) + blend[..., 3]
        nn = np.einsum("cvij,cvj->cvi", cofactor3(blend[..., :3]), q)
        out_n[s:s + step] = nn / np.maximum(np.linalg.norm(nn, axis=-1, keepdims=True), 1e-30)
    return out_p, out_n


@dataclass
class Posed:
    """N skinned poses of one template.

    positions, normals : (N, V, 3) float64; world : (N, M, 4, 4); palette : (N, J, 4, 4).
    """

    positions: np.ndarray
    normals: np.ndarray
    world: np.ndarray
    palette: np.ndarray


def pose_template(template: Template, clip: str | None, times, loop: bool = True) -> Posed:
    """Sample `clip` (a clip name, or None for the rest pose) at times (N,) and skin."""
    c = template.clip(clip) if clip is not None else None
    local = local_matrices(sample_clip(template, c, times, loop=loop))
    world = global_matrices(local, template.node_parents)
    palette = joint_palette(template, world)
    p, nrm = linear_blend_skin(template.positions, template.normals, template.joints,
                               template.weights, palette)
    return Posed(p, nrm, world, palette)
