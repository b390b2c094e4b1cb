"""Levels of detail: meshes of their own, with about 25%, 6% and 1.5% of the template's
vertices, and the on-screen size at which a person switches to each.

Entry points: `build_levels(template)` -> Levels (`levels_for`: the same, once per template
and process); `choose_level(sphere_pixels, thresholds)` (the numpy twin of the choice in
`shaders/cull.comp`); `level_counts(wanted, slots)` (its twin of a full level sending people
on to the next); `switch_pixels(levels, radius)`.

A level is made once per template by quadric edge-collapse simplification
(fast-simplification, of the welded mesh, so UV seams do not hold edges open) and keeps, of each
group of vertices it collapsed into one, the template vertex that survived, where it lies on the
template: a level's vertices are template vertices, so each carries exactly that vertex's skin
weights, segment and deformation basis, and a sized person keeps their size at every level
(a level's vertex deforms as the template surface under it, because it is on it). Triangles
are the simplification's, over those vertices; none repeats or degenerates.

A level's geometric error is the largest distance from a template vertex to the level's surface
(each vertex against the triangles round the vertex it was collapsed into). A person switches to
level k once that error, seen at their distance, spans under ERROR_PIXELS: the sphere holding
them (radius R) is then under 2 R ERROR_PIXELS / error_k pixels across; and back only once
their size is HYSTERESIS past that (no flicker for a size that wobbles about it).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import fast_simplification
import numpy as np

from ..mesh import weld_map
from ..template import Template

# Share of the template's vertices each coarser level keeps.
LOD_KEEP = (0.25, 0.06, 0.015)
# A level is used once its geometric error projects to under this many pixels: the plaza at
# 1280x720 is 16x faster a frame than with everyone at level 0 and 1.7 grey levels from it
# on average (1 px: 25x and 2.1; benchmarks/RESULTS.md).
ERROR_PIXELS = 0.6
# A person's level changes only once their size on screen is this share past the switch.
HYSTERESIS = 0.1
# fast-simplification's aggressiveness (its default): lower keeps shape better, slower.
AGGRESSION = 7.0
# Template vertices whose distance to a level is measured against all its triangles.
EXACT_VERTICES = 64
# A level with fewer vertices than this is not made (a template too small for it).
MIN_VERTICES = 64


@dataclass
class Levels:
    """Every level's triangles, over template vertex ids, concatenated; and each level's own
    vertices and geometric error.

    indices : (I,) uint32, level k's at first[k] .. first[k] + count[k] (template vertex ids).
    first, count : (L,) int.
    vertices : L arrays (V_k,) int64, the template vertices of level k, ascending (level 0:
        all of them).
    error : (L,) float64 metres, each level's geometric error (0 for level 0).
    """

    indices: np.ndarray
    first: np.ndarray
    count: np.ndarray
    vertices: list[np.ndarray]
    error: np.ndarray

    def local_indices(self, k: int) -> np.ndarray:
        """(count[k],) uint32 level k's triangles over its own vertices (`vertices[k]`)."""
        ids = self.indices[self.first[k]:self.first[k] + self.count[k]]
        return np.searchsorted(self.vertices[k], ids).astype(np.uint32)


def _closest_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
                      ) -> np.ndarray:
    """(N,) distances from points p to triangles (a, b, c), all (N, 3) (Ericson, Real-Time
    Collision Detection, 5.1.5: the closest point's Voronoi region of the triangle)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    tiny = np.finfo(np.float64).tiny
    denom = va + vb + vc
    v = vb / np.where(np.abs(denom) > tiny, denom, 1.0)
    w = vc / np.where(np.abs(denom) > tiny, denom, 1.0)
    q = a + v[:, None] * ab + w[:, None] * ac                       # inside the face
    # Edges, then corners, where the point lies beyond them (later cases win).
    def on_edge(cond, s, e, t):
        return np.where(cond[:, None], s + np.clip(t, 0.0, 1.0)[:, None] * (e - s), q)

    def safe(x):
        return np.where(np.abs(x) > tiny, x, 1.0)

    q = on_edge((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), b, c,
                (d4 - d3) / safe((d4 - d3) + (d5 - d6)))
    q = on_edge((vb <= 0) & (d2 >= 0) & (d6 <= 0), a, c, d2 / safe(d2 - d6))
    q = on_edge((vc <= 0) & (d1 >= 0) & (d3 <= 0), a, b, d1 / safe(d1 - d3))
    q = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, q)
    q = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, q)
    q = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, q)
    return np.linalg.norm(p - q, axis=1)


def simplify(template: Template, keep: float) -> tuple[np.ndarray, np.ndarray, float]:
    """One level: (T', 3) uint32 triangles over template vertex ids, (V',) their vertices and
    the geometric error (m), for a level with about `keep` of the template's vertices."""
    p = np.asarray(template.positions, dtype=np.float64)
    rep = weld_map(p)
    welded = np.unique(rep)                       # template ids of the welded vertices
    dense = np.searchsorted(welded, rep)          # template vertex -> welded row
    tri = dense[np.asarray(template.triangles, np.int64)]
    tri = tri[(tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])]
    _, _, collapses = fast_simplification.simplify(
        p[welded], tri.astype(np.int32), target_reduction=1.0 - keep, agg=AGGRESSION,
        return_collapses=True)
    _, out_tri, mapping = fast_simplification.replay_simplification(
        p[welded], tri.astype(np.int32), collapses)
    # Each output vertex is the welded vertex that survived its collapses.
    survivor = np.setdiff1d(np.arange(welded.size), collapses[:, 1])
    rows = np.zeros(int(mapping.max()) + 1, dtype=np.int64)
    rows[mapping[survivor]] = survivor
    level = welded[rows[np.asarray(out_tri, np.int64)]]                  # template ids
    level = level[(level[:, 0] != level[:, 1]) & (level[:, 1] != level[:, 2])
                  & (level[:, 0] != level[:, 2])]
    rot = np.argmin(level, axis=1)
    canon = np.stack([level[np.arange(len(level)), (rot + i) % 3] for i in range(3)], axis=1)
    _, unique = np.unique(canon, axis=0, return_index=True)
    level = level[np.sort(unique)]
    # The error: each template vertex against the level's triangles round the vertex its
    # group collapsed into.
    out_of = mapping[dense]                                              # (V,) output vertex
    owner = rows[out_of]
    corner = np.searchsorted(welded, level.reshape(-1))                  # welded rows
    tri_of = np.repeat(np.arange(len(level)), 3)
    order = np.argsort(corner, kind="stable")
    starts = np.searchsorted(corner[order], np.arange(welded.size + 1))
    count = starts[owner + 1] - starts[owner]
    pairs_v = np.repeat(np.arange(p.shape[0]), count)
    offset = np.arange(pairs_v.size) - np.repeat(np.cumsum(count) - count, count)
    pairs_t = tri_of[order[starts[owner][pairs_v] + offset]]
    d = _closest_distance(p[pairs_v], *(p[level[pairs_t, i]] for i in range(3)))
    nearest = np.full(p.shape[0], np.inf)
    np.minimum.at(nearest, pairs_v, d)
    lonely = ~np.isfinite(nearest)         # a vertex whose survivor lost every triangle
    if lonely.any():
        nearest[lonely] = np.linalg.norm(p[lonely] - p[welded[owner[lonely]]], axis=1)
    # Those are upper bounds (the nearest triangle may lie beyond the ring): the worst
    # EXACT_VERTICES are measured against every triangle, the rest stay bounded by theirs.
    worst = np.argsort(-nearest)[:EXACT_VERTICES]
    a, b, c = (p[level[:, i]] for i in range(3))
    exact = [_closest_distance(np.broadcast_to(p[v], a.shape), a, b, c).min() for v in worst]
    rest = np.delete(nearest, worst)
    error = max(max(exact), float(rest.max()) if rest.size else 0.0)
    return level.astype(np.uint32), np.unique(level), error


def build_levels(template: Template, keep: tuple[float, ...] = LOD_KEEP) -> Levels:
    """Level 0 is the template's own triangles; then one simplified level per share `keep`
    that leaves at least MIN_VERTICES vertices."""
    lists = [np.asarray(template.triangles, np.uint32)]
    vertices = [np.arange(template.num_vertices, dtype=np.int64)]
    error = [0.0]
    for k in keep:
        if k * template.num_vertices < MIN_VERTICES:
            break
        tri, verts, err = simplify(template, k)
        lists.append(tri)
        vertices.append(verts)
        error.append(err)
    count = np.array([t.size for t in lists])
    first = np.concatenate([[0], np.cumsum(count)[:-1]])
    return Levels(np.concatenate([t.reshape(-1) for t in lists]), first, count, vertices,
                  np.array(error))


_LEVELS: dict[str, Levels] = {}


def levels_for(template: Template) -> Levels:
    """`build_levels(template)`, made once per process for each template (by the digest of
    its positions and triangles: a second of work per template, and every pipeline on it
    needs the same)."""
    h = hashlib.sha256(np.ascontiguousarray(template.positions).tobytes())
    h.update(np.ascontiguousarray(template.triangles).tobytes())
    key = h.hexdigest()
    if key not in _LEVELS:
        _LEVELS[key] = build_levels(template)
    return _LEVELS[key]


def switch_pixels(levels: Levels, radius: float, error_pixels: float = ERROR_PIXELS
                  ) -> tuple[float, ...]:
    """Per coarser level, the sphere diameter (px) under which it is used: its error seen at
    that distance spans error_pixels. Never increasing, so a farther person never gets a
    finer level."""
    out = 2.0 * radius * error_pixels / np.maximum(levels.error[1:], 1e-9)
    return tuple(float(x) for x in np.minimum.accumulate(out))


def choose_level(sphere_pixels: np.ndarray, thresholds: tuple[float, ...],
                 last: np.ndarray | None = None, band: float = HYSTERESIS) -> np.ndarray:
    """(N,) projected bounding-sphere diameters (px) and each person's level in the last
    frame (None, or -1 for a person: none yet, as the GPU starts) -> (N,) level index. A
    level changes only once the size is `band` past its switch; with no last level the size
    alone decides."""
    coarser = np.zeros(sphere_pixels.shape, np.int64)
    finer = np.zeros(sphere_pixels.shape, np.int64)
    sized = np.zeros(sphere_pixels.shape, np.int64)
    for t in thresholds:
        coarser += sphere_pixels < t * (1.0 - band)
        finer += sphere_pixels < t * (1.0 + band)
        sized += sphere_pixels < t
    if last is None:
        return sized
    return np.where(last < 0, sized, np.clip(last, coarser, finer))


def level_counts(wanted: np.ndarray, slots: tuple[int, ...]) -> np.ndarray:
    """How many people each level draws when `wanted` (K,) want it and it has `slots` (K,)
    places: a full level sends the rest on to the next, coarser one (the coarsest has room
    for all), as the cull pass does (`shaders/cull.comp`). Which people move on is the GPU's
    order; how many is not."""
    out = np.zeros(len(wanted), np.int64)
    carry = 0
    for k, (w, s) in enumerate(zip(wanted, slots, strict=True)):
        out[k] = min(int(w) + carry, int(s))
        carry = int(w) + carry - out[k]
    if carry:
        raise ValueError(f"{carry} people found no slot: the coarsest level needs room for all")
    return out
