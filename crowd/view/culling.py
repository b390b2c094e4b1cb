"""Frustum culling of people by bounding sphere: the numpy twin of `shaders/cull.comp`.

The sphere is centred on the skeleton's root joint as posed. Its radius is the template's
reach from that joint: for every vertex, the length of the bone chain from the root joint to
each joint that moves it plus the vertex's distance from that joint. With rigid bones (joint
rotations, fixed offsets) a skinned vertex is a weighted mean of rigidly moved copies, each
within that reach, so the sphere holds the person in every pose. Clips that scale joints or
stretch offsets break that promise; `reach_radius` takes a `slack` factor for them.
"""

from __future__ import annotations

import numpy as np

from ..template import Template


def frustum_planes(view_proj: np.ndarray) -> np.ndarray:
    """(4, 4) column-vector view-projection -> (6, 4) planes (n, d), |n| = 1, with
    n·p + d >= 0 inside (left, right, bottom, top, near, far; Gribb & Hartmann)."""
    m = np.asarray(view_proj, dtype=np.float64)
    rows = [m[3] + m[0], m[3] - m[0], m[3] + m[1], m[3] - m[1], m[3] + m[2], m[3] - m[2]]
    planes = np.stack(rows)
    return planes / np.linalg.norm(planes[:, :3], axis=1, keepdims=True)


def root_joint(template: Template) -> int:
    """The skin joint nearest the top of the hierarchy (ties: the lower index)."""
    depth = np.zeros(template.num_nodes, dtype=int)
    for m, p in enumerate(template.node_parents):
        depth[m] = depth[p] + 1 if p >= 0 else 0
    return int(np.argmin(depth[template.skin_joints]))


def bind_joint_positions(template: Template) -> np.ndarray:
    """(J, 3) joint positions in the bind pose (from the inverse bind matrices)."""
    return np.linalg.inv(template.inverse_bind.astype(np.float64))[:, :3, 3]


def reach_radius(template: Template, slack: float = 1.02) -> float:
    """Radius (m) of a sphere about the root joint that holds the body in any rigid pose."""
    j = template.num_joints
    pos = bind_joint_positions(template)
    node_to_joint = {int(n): k for k, n in enumerate(template.skin_joints)}
    # Chain length from the root joint to each joint, through joint ancestors (a skeleton
    # has one top joint; a second top joint would count as fixed to the first).
    chain = np.zeros(j)
    order = np.argsort(template.skin_joints)  # parents (lower node index) first
    for k in order:
        p = int(template.node_parents[template.skin_joints[k]])
        while p >= 0 and p not in node_to_joint:
            p = int(template.node_parents[p])
        if p >= 0:
            chain[k] = chain[node_to_joint[p]] + np.linalg.norm(pos[k] - pos[node_to_joint[p]])
    influence = template.weights > 0
    d = (chain[template.joints] + np.linalg.norm(
        template.positions[:, None, :].astype(np.float64) - pos[template.joints], axis=-1))
    return float(np.where(influence, d, 0.0).max()) * slack


def visible(palette: np.ndarray, root: int, root_bind: np.ndarray, radius: float,
            planes: np.ndarray) -> np.ndarray:
    """(N, J, 4, 4) palettes -> (N,) bool: the sphere touches the frustum."""
    c = sphere_centres(palette, root, root_bind)
    dist = c @ planes[:, :3].T + planes[:, 3]                            # (N, 6)
    return np.all(dist >= -radius, axis=1)


def sphere_centres(palette: np.ndarray, root: int, root_bind: np.ndarray) -> np.ndarray:
    """(N, J, 4, 4) palettes -> (N, 3) posed root joints, the spheres' centres."""
    return palette[:, root, :3, :3] @ root_bind + palette[:, root, :3, 3]


def sphere_pixels(centres: np.ndarray, eye: np.ndarray, radius: float,
                  pixels_per_radian: float) -> np.ndarray:
    """(N,) approximate on-screen diameter (px) of each bounding sphere."""
    dist = np.maximum(np.linalg.norm(centres - eye, axis=1), 1e-6)
    return 2.0 * radius * pixels_per_radian / dist
