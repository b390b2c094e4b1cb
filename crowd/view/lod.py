"""Levels of detail: coarser triangle lists over the template's own vertices.

Far people cover a few pixels but cost as many triangles as near ones. A coarser level here
keeps every vertex (the skin pass deforms and skins them all anyway) and only draws fewer
triangles: vertices are clustered on a grid, each cluster drawn through one of its own
vertices, and triangles that collapse are dropped. Clusters never mix vertices that follow
different joints most, so an arm never merges with the hip it hangs beside, whatever pose the
clip brings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..template import Template

# Grid cells as fractions of the body's height, one per coarser level.
LOD_CELLS = (0.018, 0.04)
# A person whose bounding sphere spans fewer pixels than these gets the next level.
LOD_PIXELS = (160.0, 60.0)


@dataclass
class Levels:
    """Index lists of every level, concatenated.

    indices : (I,) uint32, level k at first[k] .. first[k] + count[k].
    first, count : (L,) int.
    """

    indices: np.ndarray
    first: np.ndarray
    count: np.ndarray


def decimate(positions: np.ndarray, triangles: np.ndarray, group: np.ndarray, cell: float
             ) -> np.ndarray:
    """Vertex-clustering decimation onto existing vertices.

    positions : (V, 3); triangles : (T, 3); group : (V,) int, vertices of different groups
    never share a cluster; cell : grid size (m). Returns (T', 3) uint32 triangles over the same
    vertices, T' <= T, none degenerate, none repeated, orientation kept.
    """
    p = np.asarray(positions, dtype=np.float64)
    key = np.concatenate([np.floor((p - p.min(axis=0)) / cell).astype(np.int64),
                          np.asarray(group, np.int64)[:, None]], axis=1)
    _, cluster = np.unique(key, axis=0, return_inverse=True)
    cluster = cluster.reshape(-1)
    k = int(cluster.max()) + 1
    # Each cluster is drawn through its vertex nearest the cluster's mean position.
    mean = np.zeros((k, 3))
    np.add.at(mean, cluster, p)
    mean /= np.bincount(cluster, minlength=k)[:, None]
    d = np.linalg.norm(p - mean[cluster], axis=1)
    order = np.lexsort((d, cluster))
    first = np.ones(len(order), bool)
    first[1:] = cluster[order][1:] != cluster[order][:-1]
    rep = np.zeros(k, np.int64)
    rep[cluster[order][first]] = order[first]
    tri = rep[cluster[np.asarray(triangles, np.int64)]]
    keep = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    tri = tri[keep]
    # The same triangle may come out of several fine ones: keep one (rotation-invariant key).
    rot = np.argmin(tri, axis=1)
    canon = np.stack([tri[np.arange(len(tri)), (rot + i) % 3] for i in range(3)], axis=1)
    _, unique = np.unique(canon, axis=0, return_index=True)
    return tri[np.sort(unique)].astype(np.uint32)


def build_levels(template: Template, cells: tuple[float, ...] = LOD_CELLS) -> Levels:
    """Level 0 is the template's own triangles; then one level per cell size (a fraction of
    the body's height), grouped by each vertex's dominant joint."""
    height = float(np.ptp(template.positions[:, 1])) or 1.0
    dominant = template.joints[np.arange(template.num_vertices),
                               np.argmax(template.weights, axis=1)]
    lists = [np.asarray(template.triangles, np.uint32)]
    lists += [decimate(template.positions, template.triangles, dominant, c * height)
              for c in cells]
    count = np.array([t.size for t in lists])
    first = np.concatenate([[0], np.cumsum(count)[:-1]])
    return Levels(np.concatenate([t.reshape(-1) for t in lists]), first, count)


def choose_level(sphere_pixels: np.ndarray, thresholds: tuple[float, ...] = LOD_PIXELS
                 ) -> np.ndarray:
    """(N,) projected bounding-sphere diameters (px) -> (N,) level index."""
    level = np.zeros(sphere_pixels.shape, np.int64)
    for t in thresholds:
        level += sphere_pixels < t
    return level
