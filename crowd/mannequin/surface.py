"""Polygonising a field into a closed triangle mesh: surface nets, projection, relaxation.

Surface nets put a vertex in every grid cell the surface crosses and one quad across every
grid edge whose ends differ in sign, so the mesh is closed by construction and its quads are
near-square; splitting each quad along its shorter diagonal gives well-shaped triangles. Plain
surface nets make non-manifold edges where two sheets pass through one cell (features thinner
than a cell, such as fingers); here each cell gets one vertex per sheet, with the ambiguous
faces resolved by a rule both neighbouring cells agree on. Vertices are then moved onto the
zero set by Newton steps and spread evenly over it by tangential Laplacian relaxation, which
keeps the shape
exact instead of shrinking it as plain smoothing would.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

Field = Callable[[np.ndarray], np.ndarray]

# Corner k of a cell sits at offset ((k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1).
_CORNERS = np.array([[(k >> a) & 1 for a in range(3)] for k in range(8)])
_EDGES = np.array([(a, a | (1 << bit)) for a in range(8) for bit in range(3)
                   if not a & (1 << bit)])  # (12, 2) corner pairs, low corner first
_EDGE_INDEX = {(int(a), int(b)): i for i, (a, b) in enumerate(_EDGES)}


def _root(parent: list[int], i: int) -> int:
    """Union-find root of i."""
    while parent[i] != i:
        i = parent[i]
    return i


def _component_table() -> np.ndarray:
    """(256, 12) int: for each corner-sign configuration (bit k = corner k inside), the surface
    component each cell edge's crossing belongs to, -1 where the edge does not cross.

    Crossings are linked through the cell's faces: a face with two crossings links them; a
    face with four (a checkerboard, the ambiguous case) links the two crossings beside each
    inside corner, so inside corners never join across a face. The rule depends on the face's
    signs alone, so both cells sharing a face read it the same way, and giving each component
    its own vertex makes every mesh edge a manifold edge (plain surface nets would join the two
    sheets at one vertex).
    """
    faces = []
    for axis in range(3):
        for side in (0, 1):
            ring = [k for k in (0, 1, 3, 2, 4, 5, 7, 6) if (k >> axis) & 1 == side]
            # order the four corners of the face cyclically
            a, b = [(axis + 1) % 3, (axis + 2) % 3]
            ring = sorted(ring, key=lambda k: {(0, 0): 0, (1, 0): 1, (1, 1): 2, (0, 1): 3}[
                ((k >> a) & 1, (k >> b) & 1)])
            faces.append(ring)
    table = np.full((256, 12), -1, dtype=np.int64)
    for config in range(256):
        inside = [(config >> k) & 1 for k in range(8)]
        parent = list(range(12))

        crossing = [inside[a] != inside[b] for a, b in _EDGES]
        for ring in faces:
            edges = [_EDGE_INDEX[tuple(sorted((ring[i], ring[(i + 1) % 4])))] for i in range(4)]
            cut = [i for i in range(4) if crossing[edges[i]]]
            if len(cut) == 2:
                links = [(edges[cut[0]], edges[cut[1]])]
            elif len(cut) == 4:
                # edge i joins corners i and i+1; pair the two edges meeting at inside corners
                links = [(edges[(i - 1) % 4], edges[i]) for i in range(4) if inside[ring[i]]]
            else:
                links = []
            for u, v in links:
                parent[_root(parent, u)] = _root(parent, v)
        roots = {}
        for e in range(12):
            if crossing[e]:
                table[config, e] = roots.setdefault(_root(parent, e), len(roots))
    return table


_COMPONENTS = _component_table()


def grid_points(lo: np.ndarray, shape: tuple[int, int, int], h: float) -> np.ndarray:
    """Points of a regular grid: (nx * ny * nz, 3) float64, x slowest (C order of the shape)."""
    axes = [lo[a] + h * np.arange(shape[a]) for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def surface_nets(values: np.ndarray, lo: np.ndarray, h: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Surface nets with one vertex per surface component of a cell (see _component_table).

    values : (nx, ny, nz) float, negative inside; every boundary sample must be outside.
    lo : (3,) position of sample (0, 0, 0); h : grid spacing.
    Returns vertices (V, 3) float64 (mean of the component's edge crossings) and triangles
    (T, 3) int64, counter-clockwise seen from outside (where the field is positive).
    """
    inside = values < 0
    if inside[[0, -1]].any() or inside[:, [0, -1]].any() or inside[:, :, [0, -1]].any():
        raise ValueError("surface_nets: the surface reaches the grid boundary; enlarge the grid")
    nx, ny, nz = values.shape
    config = np.zeros((nx - 1, ny - 1, nz - 1), dtype=np.int64)
    for k, (cx, cy, cz) in enumerate(_CORNERS):
        config |= inside[cx:nx - 1 + cx, cy:ny - 1 + cy, cz:nz - 1 + cz].astype(np.int64) << k
    ncomp = _COMPONENTS.max(axis=1) + 1                                # (256,)
    cells = np.argwhere(ncomp[config] > 0)                             # (C, 3) active cells
    cfg = config[tuple(cells.T)]
    base = np.full(config.shape, -1, dtype=np.int64)
    counts = ncomp[cfg]
    base[tuple(cells.T)] = np.cumsum(counts) - counts                  # first vertex of a cell
    nv = int(counts.sum())

    corner_values = np.stack([values[cells[:, 0] + cx, cells[:, 1] + cy, cells[:, 2] + cz]
                              for cx, cy, cz in _CORNERS], axis=-1)     # (C, 8)
    acc = np.zeros((nv, 3))
    num = np.zeros(nv)
    for e, (a, b) in enumerate(_EDGES):
        comp = _COMPONENTS[cfg, e]
        cross = comp >= 0
        va, vb = corner_values[cross, a], corner_values[cross, b]
        t = va / (va - vb)
        point = cells[cross] + _CORNERS[a] + t[:, None] * (_CORNERS[b] - _CORNERS[a])
        target = base[tuple(cells[cross].T)] + comp[cross]
        np.add.at(acc, target, point)
        np.add.at(num, target, 1.0)
    vertices = lo + h * acc / num[:, None]

    quads = []
    for axis in range(3):
        # A sign change on the grid edge from sample s to s + e_axis; the four cells around it
        # are s - i e1 - j e2 (i, j in {0, 1}) with (axis, e1, e2) cyclic, so e1 x e2 = e_axis.
        e1, e2 = (axis + 1) % 3, (axis + 2) % 3
        lo_s = [0, 0, 0]
        hi_s = [nx, ny, nz]
        hi_s[axis] -= 1
        lo_s[e1] = lo_s[e2] = 1
        hi_s[e1] -= 1
        hi_s[e2] -= 1
        step = np.zeros(3, dtype=np.int64)
        step[axis] = 1
        s0 = inside[lo_s[0]:hi_s[0], lo_s[1]:hi_s[1], lo_s[2]:hi_s[2]]
        s1 = inside[lo_s[0] + step[0]:hi_s[0] + step[0], lo_s[1] + step[1]:hi_s[1] + step[1],
                    lo_s[2] + step[2]:hi_s[2] + step[2]]
        where = np.argwhere(s0 != s1) + np.asarray(lo_s)                # (Q, 3) sample s
        outward = s0[tuple((where - np.asarray(lo_s)).T)]              # inside -> outside
        ring = []
        for i, j in ((1, 1), (0, 1), (0, 0), (1, 0)):                  # CCW about +axis
            off = np.zeros(3, dtype=np.int64)
            off[e1], off[e2] = i, j
            cell = where - off
            # In that cell the grid edge runs between the corners at `off` and `off + e_axis`.
            lo_corner = int(off @ (1 << np.arange(3)))
            edge = _EDGE_INDEX[(lo_corner, lo_corner | (1 << axis))]
            idx = tuple(cell.T)
            ring.append(base[idx] + _COMPONENTS[config[idx], edge])
        q = np.stack(ring, axis=1)                                     # (Q, 4)
        quads.append(np.where(outward[:, None], q, q[:, ::-1]))
    quads = np.concatenate(quads)
    return vertices, split_quads(vertices, quads)


def split_quads(vertices: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """(Q, 4) counter-clockwise quads -> (2Q, 3) triangles, each cut along its shorter diagonal."""
    a, b, c, d = quads.T
    ac = np.linalg.norm(vertices[a] - vertices[c], axis=1)
    bd = np.linalg.norm(vertices[b] - vertices[d], axis=1)
    use_ac = (ac <= bd)[:, None]
    t0 = np.where(use_ac, np.stack([a, b, c], 1), np.stack([a, b, d], 1))
    t1 = np.where(use_ac, np.stack([a, c, d], 1), np.stack([b, c, d], 1))
    return np.concatenate([t0, t1])


def field_gradient(field: Field, p: np.ndarray, eps: float = 1e-5
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Value (P,) and central-difference gradient (P, 3) of `field` at p (P, 3)."""
    offsets = np.concatenate([np.zeros((1, 3)), eps * np.eye(3), -eps * np.eye(3)])
    f = field((p[None] + offsets[:, None]).reshape(-1, 3)).reshape(7, -1)  # (7, P)
    return f[0], (f[1:4] - f[4:7]).T / (2 * eps)


def project(field: Field, p: np.ndarray, iterations: int = 4) -> np.ndarray:
    """Newton steps p -= f grad / |grad|^2 onto the zero set; (P, 3) -> (P, 3)."""
    for _ in range(iterations):
        f, g = field_gradient(field, p)
        p = p - (f / np.maximum(np.einsum("pi,pi->p", g, g), 1e-12))[:, None] * g
    return p


def vertex_neighbour_mean(p: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Mean over each vertex's edge neighbours of per-vertex values p (V, C) -> (V, C)."""
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    # On a closed oriented mesh every undirected edge appears once in each direction, so the
    # directed edge list names each neighbour exactly once per vertex.
    src, dst = edges[:, 0], edges[:, 1]
    n = p.shape[0]
    total = np.stack([np.bincount(src, weights=p[dst, k], minlength=n)
                      for k in range(p.shape[1])], 1)
    degree = np.bincount(src, minlength=n)
    return total / np.maximum(degree, 1)[:, None]


def relax(field: Field, p: np.ndarray, triangles: np.ndarray, iterations: int = 4,
          rate: float = 0.5) -> np.ndarray:
    """Tangential Laplacian relaxation with re-projection: evens out the triangles while every
    vertex stays on the zero set. p : (V, 3) -> (V, 3)."""
    for _ in range(iterations):
        _, g = field_gradient(field, p)
        nrm = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
        move = vertex_neighbour_mean(p, triangles) - p
        move -= np.einsum("pi,pi->p", move, nrm)[:, None] * nrm
        p = project(field, p + rate * move, iterations=1)
    return project(field, p, iterations=3)


@dataclass
class ManifoldReport:
    """Topology of a triangle mesh.

    boundary_edges : undirected edges on one triangle; nonmanifold_edges : on three or more;
    misoriented_edges : directed edges used twice (neighbours disagree on orientation);
    components : connected components; euler : V - E + F (2 per sphere-like component).
    """

    boundary_edges: int
    nonmanifold_edges: int
    misoriented_edges: int
    components: int
    euler: int

    @property
    def closed_manifold(self) -> bool:
        return self.boundary_edges == 0 and self.nonmanifold_edges == 0 \
            and self.misoriented_edges == 0


def manifold_report(triangles: np.ndarray, num_vertices: int) -> ManifoldReport:
    """Edge-use counts, orientation agreement, components and Euler characteristic.

    triangles : (T, 3) int.
    """
    tri = np.asarray(triangles, dtype=np.int64)
    directed = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    key_dir = directed[:, 0] * num_vertices + directed[:, 1]
    _, dir_count = np.unique(key_dir, return_counts=True)
    und = np.sort(directed, axis=1)
    key = und[:, 0] * num_vertices + und[:, 1]
    uniq, count = np.unique(key, return_counts=True)
    # Components by repeatedly taking the smallest label over edges (label propagation).
    label = np.arange(num_vertices)
    a, b = uniq // num_vertices, uniq % num_vertices
    while True:
        m = np.minimum(label[a], label[b])
        new = label.copy()
        np.minimum.at(new, a, m)
        np.minimum.at(new, b, m)
        new = new[new]
        if np.array_equal(new, label):
            break
        label = new
    used = np.unique(tri)
    return ManifoldReport(
        boundary_edges=int(np.sum(count == 1)),
        nonmanifold_edges=int(np.sum(count > 2)),
        misoriented_edges=int(np.sum(dir_count > 1)),
        components=int(np.unique(label[used]).shape[0]),
        euler=int(used.shape[0] - uniq.shape[0] + tri.shape[0]),
    )
