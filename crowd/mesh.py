"""Triangle-mesh helpers for analysis: welding coincident vertices and vertex normals.

Exporters split a vertex wherever its UV or normal is discontinuous, so one surface point becomes
several vertices at the same position. Analysis (normals, segmentation, deformation) must treat
those copies as one point or the surface opens along its seams; `weld_map` finds them.
"""

from __future__ import annotations

import itertools

import numpy as np

WELD_TOL = 1e-6  # fraction of the bounding-box diagonal (1.7 µm on a 1.7 m body)


def weld_map(positions: np.ndarray, tol: float = WELD_TOL) -> np.ndarray:
    """Map each vertex to the lowest-index vertex of its group of coincident positions.

    positions : (V, 3) float, any units.
    tol : weld distance as a fraction of the bounding-box diagonal d. Two vertices whose
        coordinates all differ by less than tol * d are always in one group; vertices more than
        2 * tol * d apart on some axis join only through a chain of closer ones.
    Returns (V,) int64 `rep` with rep[rep] == rep, rep[i] <= i, and rep[i] == rep[j] for welded
    vertices; unwelded vertices map to themselves.

    Rounding onto one grid would split a close pair that straddles a cell boundary however
    close it is. With cells of 2 * tol * d, a gap shorter than tol * d crosses a boundary of at
    most one of two grids offset by half a cell, on each axis; so among the 8 grids that pick
    an offset per axis, one holds the pair in a single cell. The groups of the 8 grids are
    merged by propagating the smallest vertex index until nothing changes.
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"positions must be (V, 3), got {p.shape}")
    v = p.shape[0]
    if v == 0:
        return np.zeros(0, dtype=np.int64)
    lo = p.min(axis=0)
    diag = float(np.linalg.norm(p.max(axis=0) - lo))
    cell = 2.0 * tol * diag if diag > 0 else 1.0
    grid = (p - lo) / cell
    groups = []
    for offset in itertools.product((0.0, 0.5), repeat=3):
        keys = np.floor(grid + np.asarray(offset)).astype(np.int64)     # >= 0
        span = keys.max(axis=0) + 1
        if float(np.prod(span.astype(np.float64))) < 2.0 ** 62:
            # One integer per cell: a 1-D unique sorts numbers, not (V, 3) rows of bytes.
            cells = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
            groups.append(np.unique(cells, return_inverse=True)[1].reshape(-1))
        else:
            groups.append(np.unique(keys, axis=0, return_inverse=True)[1].reshape(-1))
    rep = np.arange(v, dtype=np.int64)
    while True:
        before = rep
        for g in groups:
            smallest = np.full(int(g.max()) + 1, v, dtype=np.int64)
            np.minimum.at(smallest, g, rep)
            rep = smallest[g]
        if np.array_equal(rep, before):
            return rep


def vertex_normals(positions: np.ndarray, triangles: np.ndarray,
                   tol: float = WELD_TOL) -> np.ndarray:
    """Area-weighted unit vertex normals, equal on all copies of a welded vertex.

    positions : (V, 3) float; triangles : (T, 3) int, counter-clockwise seen from outside.
    tol : weld tolerance passed to `weld_map`.
    Returns (V, 3) float32 unit vectors. Each welded group gets the sum of the cross products
    (twice the area times the unit face normal) of every triangle touching any of its copies,
    normalised. A vertex on no triangle of non-zero area gets +Y, so the result is always unit.
    """
    p = np.asarray(positions, dtype=np.float64)
    tri = np.asarray(triangles)
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise ValueError(f"triangles must be (T, 3), got {tri.shape}")
    tri = tri.astype(np.int64)
    rep = weld_map(p, tol)
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    face = np.cross(b - a, c - a)  # (T, 3), |face| = 2 * area
    acc = np.zeros((p.shape[0], 3))
    corners = rep[tri].reshape(-1)  # (3T,) welded corner of each (triangle, corner)
    for k in range(3):
        acc[:, k] = np.bincount(corners, weights=np.repeat(face[:, k], 3), minlength=p.shape[0])
    n = acc[rep]
    length = np.linalg.norm(n, axis=1, keepdims=True)
    up = np.zeros_like(n)
    up[:, 1] = 1.0
    n = np.where(length > 0, n / np.where(length > 0, length, 1.0), up)
    return n.astype(np.float32)
