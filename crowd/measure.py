"""Measuring bodies from slice proxies, vectorised over N bodies (paper §3.5.1, eq. 6).

The analysis (`crowd.landmarks.analyse`) slices the template once and keeps every intersection
point as the paper does (eq. 5): the cut edge (v_i, v_j) and where on it the plane crossed,
here as the fraction r of the edge from v_i, so the point is `(1 - r) v_i + r v_j` (the paper's
ratio |v_i - x| / |x - v_j| is r / (1 - r)). Measuring any deformed body is then interpolation
on those proxies, never a new slice: `Measurer.measure` gathers the few thousand proxy vertices
of N bodies, interpolates, and reduces each landmark to millimetres.

Every proxy is a fixed linear combination of template vertices, so a body that is moved,
rotated or scaled measures exactly as its template does, or exactly scaled:

- *edge points* (i, j, r), the paper's proxies; a single vertex is (i, i, 0);
- *cut points* (a, b, s): the point at fraction s between edge points a and b, where a second
  plane cuts an open curve between two of its points (the ends of the crotch and back curves);
- *joint anchors*: affine combinations (weights summing to 1) of the vertices around a joint
  that reproduce its bind-pose position exactly. Lengths between joints and each body's axes
  (up: feet to head; left: across the hips and shoulders, as `crowd.rig` finds them) come from
  anchors, so measuring needs vertex positions only, never a skeleton.

Girths are what a tape measures: the perimeter of the convex hull of the slice points in the
slice's plane (`convex_hull_perimeter`); the plain polygon perimeter (eq. 6) is available with
`girth="polygon"`. A deformed body's slice plane is the one through its interpolated points with
Newell's normal (the loop's area-weighted normal; for a loop around a limb it is the limb's
axis), so the plane moves and tilts with the body and needs no skeleton.

Arrays are laid out coordinate- and point-major internally ((3, P, N): per coordinate, one
row of N bodies per point), which keeps every step a plain array operation over N bodies at
once, and every shift, selection or reduction over a loop's points one over whole rows.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from .errors import CrowdError

MM_PER_M = 1000.0  # templates are in metres (glTF), measurements in millimetres (ANSUR)
GIRTH_MODES = ("hull", "polygon")
# Hull tests work within tol, this many float ulps of the slice's size (2.7 µm for a 36 cm
# slice in float32, 5e-15 m in float64: far above the rounding of coordinates taken about the
# slice's centre). The size is the larger side of the points' bounding box for the peel, and
# the hinted polygon's perimeter / pi for hint checks (a sum they need anyway; within a
# factor 0.64-1.41 of the side for a convex polygon). Points closer than tol count as
# copies, and a hint is taken for a body's hull when each of its corners that does not
# plainly turn left, and each point it leaves outside, changes the perimeter by at most
# tol / 2: a bound on the perimeter itself, where a bound on cross products admitted points
# far outside short chords (0.2 mm of girth lost on bodies jittered by 2 mm, up to 30 µm on
# fitted ones).
HULL_ULPS = 64
# Bodies are measured in chunks of about this many (body, proxy point) pairs, bounding the
# temporaries to a few hundred MB.
CHUNK_POINTS = 2_000_000
# Chunks go to one thread per core: numpy lets go of the GIL inside each array operation, and
# a chunk's operations are large enough that the threads spend most of their time there
# (10,000 bodies on two cores: 1.5-1.8x). A chunk is never split below this many bodies.
MIN_CHUNK_BODIES = 128
# A hull pattern that this many bodies share is checked once for all of them.
SHARED_HINT_BODIES = 16
# Rows x bodies per block where a chunk is gathered in blocks (3 coordinates x 128 KB:
# well inside the 2 MB L2 with its inputs).
BLOCK_ELEMENTS = 32_768


def _cores() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class MeasureError(CrowdError, ValueError):
    """Positions that cannot be measured with a template's proxies (wrong shape or size)."""


# --- convex hulls of many polygons at once -------------------------------------------------
#
# Polygons come point-major: x, y (K, B), one row per point and one column per polygon
# (body). Checking one hint shared by all shifts, takes and reduces whole contiguous rows of
# B values, which numpy runs as single flat loops (body-major rows (B, K) cost a loop per
# body for every sliced operation: 2x). What follows each polygon's own neighbours (its own
# hint, the peel) gathers along its points and runs body-major, where they stay in a few
# cache lines (point-major: 1.8x slower).

def _tolerance(size: np.ndarray) -> np.ndarray:
    """(B,) sizes -> (B,) HULL_ULPS ulps of each: the distance within which a point counts
    as on a line or as a copy."""
    return (HULL_ULPS * np.finfo(size.dtype).eps) * size


def _sum(a: np.ndarray) -> np.ndarray:
    """(K, B) -> (B,) column sums in a's dtype, accumulated in float64: a sum down rows adds
    one row at a time, without the pairwise summation numpy gives a contiguous axis, and in
    float32 a few hundred edge lengths would lose micrometres."""
    return a.sum(axis=0, dtype=np.float64).astype(a.dtype, copy=False)


def _extent(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(B,) the larger side of each polygon's bounding box, for body-major (B, K) x, y."""
    return np.maximum(x.max(axis=1) - x.min(axis=1), y.max(axis=1) - y.min(axis=1))


def _next(a: np.ndarray) -> np.ndarray:
    """(K, B) -> each polygon's next point in every row, cyclically (np.roll(a, -1, 0)
    without its Python-level overhead, which counts on small calls)."""
    return np.concatenate((a[1:], a[:1]), axis=0)


def _cyclic_neighbours(alive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, K) bool -> (prev, next) (B, K) int64: the nearest alive entry before and after each
    entry in its row, cyclically (each row has one), as flat indices into a (B, K) array (for
    `take`, much cheaper than take_along_axis)."""
    b, k = alive.shape
    col = np.arange(k)
    last = np.maximum.accumulate(np.where(alive, col, -1), axis=1)     # alive at or before
    first = np.minimum.accumulate(np.where(alive, col, k)[:, ::-1], axis=1)[:, ::-1]
    prev = np.concatenate([last[:, -1:], last[:, :-1]], axis=1)
    prev = np.where(prev < 0, last[:, -1:], prev)
    nxt = np.concatenate([first[:, 1:], first[:, :1]], axis=1)
    nxt = np.where(nxt >= k, first[:, :1], nxt)
    row = k * np.arange(b)[:, None]
    return prev + row, nxt + row


def _peel(x: np.ndarray, y: np.ndarray, alive: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray]:
    """Convex hulls of star-shaped polygons, every row at once.

    x, y : (B, K) float, each row sorted counter-clockwise about a point c inside its hull
        (at equal angles nearest first); alive (B, K) bool, the points that may be hull
        vertices (at least every hull vertex; all, when nothing is known).
    Returns (perimeter (B,), alive (B, K) bool: the hull's vertices, in the rows' order).

    Sklansky's observation, done in parallel: in such a polygon a vertex where the boundary
    turns right lies in the triangle (c, its neighbours), so it is no hull vertex and can go,
    and so can a vertex in line between its neighbours. Each round removes all of them in
    every row at once, and rows stop when none is left: what remains turns left everywhere,
    winds once round c, and is the hull. A copy of its predecessor goes only if that one is
    not going too, so that of two copies of a hull vertex one stays. A convex stretch hidden in
    a dent loses only its end points each round, so start with `alive` as small as is known.
    """
    b, k = x.shape
    tol = _tolerance(_extent(x, y))[:, None]
    alive = alive.copy()
    rows = np.arange(b)
    while rows.size:
        a, xs, ys, t = alive[rows], x[rows], y[rows], tol[rows]
        prev, nxt = _cyclic_neighbours(a)
        ux, uy = xs - xs.take(prev, mode="clip"), ys - ys.take(prev, mode="clip")
        vx, vy = xs.take(nxt, mode="clip") - xs, ys.take(nxt, mode="clip") - ys
        lu = np.sqrt(ux * ux + uy * uy)            # each edge's length, at its far end
        turn = ux * vy - uy * vx
        bend = t * (lu + lu.take(nxt, mode="clip"))  # in line within tol of the edges' lines
        right = a & (turn < -bend)
        flat = a & ~right & (turn <= bend) & (ux * vx + uy * vy >= 0)
        apart = lu > t                                # not a copy of its predecessor
        pop = right | (flat & (apart | ~(right | flat).take(prev, mode="clip")))
        alive[rows] = a & ~pop
        rows = rows[pop.any(axis=1)]
    _, nxt = _cyclic_neighbours(alive)
    dx, dy = x.take(nxt, mode="clip") - x, y.take(nxt, mode="clip") - y
    return np.where(alive, np.sqrt(dx * dx + dy * dy), 0.0).sum(axis=1), alive


def _convex_corners(ex: np.ndarray, ey: np.ndarray, elength: np.ndarray, fx: np.ndarray,
                    fy: np.ndarray, flength: np.ndarray, tol: np.ndarray,
                    skip: np.ndarray | None = None) -> np.ndarray:
    """Corners from edges e to f (same shapes; lengths given) that a hull may have: turning
    left, or so nearly straight on that cutting the corner would shorten the polygon by at
    most tol / 2 (`_tolerance`, broadcasting against them). A corner that turns back is never one.
    Entries where `skip` is set pass."""
    turn = ex * fy - ey * fx
    ok = (turn >= 0) & (ex * fx + ey * fy >= 0)                  # left, under 90 degrees
    if skip is not None:
        ok |= skip
    # Most corners are done; the costlier tests only where some are not (numpy's nonzero costs
    # as much as the tests, so they run on whole arrays).
    if not ok.all():
        ok |= turn > tol * (elength + flength)                    # sharper left turns
    if not ok.all():
        sx, sy = ex + fx, ey + fy
        ok |= elength + flength - np.sqrt(sx * sx + sy * sy) <= 0.5 * tol
    return ok


def _on_the_inside(ax: np.ndarray, ay: np.ndarray, ex: np.ndarray, ey: np.ndarray,
                   length: np.ndarray, px: np.ndarray, py: np.ndarray, tol: np.ndarray,
                   skip: np.ndarray | None = None) -> np.ndarray:
    """Points p left of edges a -> a + e (all one shape; `length` |e|), or so little right of
    them that the hull through p would be at most tol / 2 (broadcasting) longer. Entries where
    `skip` is set pass."""
    qx, qy = px - ax, py - ay
    ok = ex * qy - ey * qx >= 0
    if skip is not None:
        ok |= skip
    if not ok.all():
        bx, by = ex - qx, ey - qy                                 # p -> a + e
        ok |= np.sqrt(qx * qx + qy * qy) + np.sqrt(bx * bx + by * by) - length <= 0.5 * tol
    return ok


def _hull_from_hint(x: np.ndarray, y: np.ndarray, hint: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Try given hull vertices as each row's hull.

    x, y : (B, K) float about the rows' centroids c (the origin), in a cyclic order round c (a
        slice loop's, or any order a row's previous hull was found in); hint : (B, K) bool,
        at least 3 set per row.
    Returns (perimeter (B,), ok (B,) bool, inside (B, K) bool, hint (B, K) bool: the hint
    less copies of their hinted predecessor (within `_tolerance` of the hinted polygon's
    perimeter / pi, the size of a circle of that perimeter), whose zero edges would hide a
    turn; they join the other points). A point is inside when it is no hint and lies in the
    triangle (c, a, b) of c and the hinted points a, b it sits between in the cyclic order
    (or outside a -> b by so little that a hull through it would be at most tol / 2 longer):
    c is inside the hull, so such a point is not a hull vertex whatever else holds. Where ok,
    the hinted points form a polygon Q that winds once counter-clockwise round c, convex but
    for corners worth at most tol / 2 of perimeter each, and every other point is inside;
    those triangles tile Q, so Q holds every point and is the hull, of the perimeter
    returned, to within tol / 2 per corner or point let through.
    """
    prev, nxt = _cyclic_neighbours(hint)
    ux, uy = x - x.take(prev, mode="clip"), y - y.take(prev, mode="clip")
    lu = np.sqrt(ux * ux + uy * uy)                   # at a hinted point: its edge from prev
    tol = _tolerance(np.where(hint, lu, 0.0).sum(axis=1) / np.pi)[:, None]
    copy = hint & (lu <= tol)
    if copy.any():
        hint = hint & ~copy
        prev, nxt = _cyclic_neighbours(hint)
        ux, uy = x - x.take(prev, mode="clip"), y - y.take(prev, mode="clip")
        lu = np.sqrt(ux * ux + uy * uy)
    ax, ay = x.take(prev, mode="clip"), y.take(prev, mode="clip")
    bx, by = x.take(nxt, mode="clip"), y.take(nxt, mode="clip")
    # At a hinted point p: its edges a -> p -> b make a convex corner and keep c on their left.
    vx, vy = bx - x, by - y
    lv = np.sqrt(vx * vx + vy * vy)
    vertex_ok = _convex_corners(ux, uy, lu, vx, vy, lv, tol,
                                skip=~hint) & (vx * y - vy * x <= 0)
    # ... and the edges wind once round c (all turns left with c inside also holds for a
    # pentagram): with c on their left, edges cross the ray from c along +x upwards only, so
    # the winding number is the count of edges that cross the line y = 0 upwards.
    winding = np.count_nonzero(hint & (y < 0) & (by >= 0), axis=1)
    ok = np.where(hint, vertex_ok, True).all(axis=1) & (winding == 1)
    inside = ~hint & (ax * y - ay * x >= 0)                       # left of c -> a
    inside &= x * by - y * bx >= 0                                # left of b -> c
    inside &= _on_the_inside(ax, ay, bx - ax, by - ay, lv.take(prev, mode="clip"), x, y,
                             tol, skip=hint)                      # of a -> b (a's edge)
    ok &= (hint | inside).all(axis=1)
    return np.where(hint, lv, 0.0).sum(axis=1), ok, inside, hint


def _hull_from_shared_hint(x: np.ndarray, y: np.ndarray, hint: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """`_hull_from_hint` for one hint (K,) bool shared by every polygon, on the hinted rows
    alone (a template's hull tried on its deformed copies): the same tests, without finding
    each polygon's neighbours. A hinted point that is a copy of its hinted predecessor in some
    polygon leaves the hint for every polygon and has to be inside like the other points.
    Returns (perimeter (B,), ok (B,) bool, proven (K, F) bool: for the F polygons that fail,
    in order, the points proven inside as in `_hull_from_hint`; or None where copies left the
    hint: then a polygon without them may still pass its own check)."""
    shared = hint
    tol = None
    while True:
        hv = np.flatnonzero(hint)
        h = hv.size
        # The hinted rows and the first two again: edge i runs from vertex i to i + 1, corner
        # i + 1 joins edges i and i + 1, and every slice of rows is contiguous.
        ring = np.concatenate([hv, hv[:2]])
        ax, ay = x.take(ring, axis=0, mode="clip"), y.take(ring, axis=0, mode="clip")
        ex, ey = ax[1:] - ax[:-1], ay[1:] - ay[:-1]                # (H + 1, B)
        length = np.sqrt(ex * ex + ey * ey)
        perimeter = _sum(length[:h])
        if tol is None:
            tol = _tolerance(perimeter / np.pi)
        short = length[:h] <= tol
        copy = short.any(axis=1)
        if not copy.any() or h - np.count_nonzero(copy) < 3:
            break
        hint = hint.copy()
        hint[np.roll(hv, -1)[copy]] = False
    ok = _convex_corners(ex[:h], ey[:h], length[:h], ex[1:], ey[1:], length[1:], tol).all(axis=0)
    ok &= (ex[:h] * ay[:h] - ey[:h] * ax[:h] <= 0).all(axis=0)   # c left of every edge
    ok &= ((ay[:h] < 0) & (ay[1:h + 1] >= 0)).sum(axis=0) == 1    # once round c
    ok &= ~short.any(axis=0)
    rest = np.flatnonzero(~hint)
    if rest.size:
        # The edge each other point sits after (points before the first vertex: the last).
        edge = (np.searchsorted(hv, rest) - 1) % h
        px, py = x.take(rest, axis=0, mode="clip"), y.take(rest, axis=0, mode="clip")
        ax, ay, ex, ey, length = (v.take(edge, axis=0, mode="clip")
                                  for v in (ax, ay, ex, ey, length))
        cross = ax * py - ay * px
        inside = cross >= 0                                       # left of c -> a
        inside &= px * ey - py * ex >= cross                      # left of b = a + e -> c
        inside &= _on_the_inside(ax, ay, ex, ey, length, px, py, tol)  # of a -> b
        ok &= inside.all(axis=0)
    proven = None
    if hint is shared:
        proven = np.zeros((x.shape[0], x.shape[1] - np.count_nonzero(ok)), dtype=bool)
        if rest.size:
            proven[rest] = inside[:, ~ok]
    return perimeter, ok, proven


def hull_perimeter_xy(x: np.ndarray, y: np.ndarray, hint: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """`convex_hull_perimeter` on coordinate planes, point-major: x, y (K, B) float, each
    column about its centroid (as `plane_coordinates` gives them), hint None, (K,) or (K, B)
    bool -> (perimeter (B,), on_hull (K, B) bool), in the dtype of x."""
    k, b = x.shape
    if hint is None or not b:
        return _hull_columns(x, y, hint)
    hint = np.asarray(hint, dtype=bool)
    if hint.ndim == 1:
        if np.count_nonzero(hint) < 3:
            return _hull_columns(x, y, None)
        return _hull_shared(x, y, hint)
    if (hint == hint[:, :1]).all():
        return _hull_shared(x, y, hint[:, 0]) if np.count_nonzero(hint[:, 0]) >= 3 else \
            _hull_columns(x, y, None)
    if b < SHARED_HINT_BODIES:
        return _hull_columns(x, y, hint)
    # Per-body hints are mostly a few patterns (a fit's bodies keep the template's hull on
    # most girths, and nudged copies of one body share theirs): each pattern that enough
    # bodies share is checked as one shared hint, the other bodies each on their own. Bodies
    # are grouped by a random weighting of their hints (np.unique on columns costs 10x more);
    # two patterns that collided would only cost time, the result never depends on a hint.
    key = np.random.default_rng(k).random(k) @ hint
    _, group, counts = np.unique(key, return_inverse=True, return_counts=True)
    perimeter = np.zeros(b, dtype=x.dtype)
    on_hull = np.zeros((k, b), dtype=bool)
    alone = np.ones(b, dtype=bool)
    for g in np.flatnonzero(counts >= SHARED_HINT_BODIES):
        cols = np.flatnonzero(group == g)
        if np.count_nonzero(hint[:, cols[0]]) >= 3:
            perimeter[cols], on_hull[:, cols] = _hull_shared(x[:, cols], y[:, cols],
                                                             hint[:, cols[0]])
            alone[cols] = False
    if alone.all():
        return _hull_columns(x, y, hint)
    if alone.any():
        perimeter[alone], on_hull[:, alone] = _hull_columns(x[:, alone], y[:, alone],
                                                            hint[:, alone])
    return perimeter, on_hull


def _hull_shared(x: np.ndarray, y: np.ndarray, hint: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """`hull_perimeter_xy` with one hint (K,) bool (at least 3 set) for every polygon."""
    k, b = x.shape
    per, ok, proven = _hull_from_shared_hint(x, y, hint)
    perimeter = np.zeros(b, dtype=x.dtype)
    on_hull = np.zeros((k, b), dtype=bool)
    perimeter[ok], on_hull[:, ok] = per[ok], hint[:, None]
    cols = np.nonzero(~ok)[0]
    if cols.size and proven is None:
        perimeter[cols], on_hull[:, cols] = _hull_columns(
            x[:, cols], y[:, cols], np.broadcast_to(hint[:, None], (k, cols.size)))
    elif cols.size:
        # The polygons it fails are sorted and peeled from the points it did not prove inside:
        # first one of them, whose hull is then the shared hint of the others (copies of one
        # body nudged apart, as in a Jacobian, mostly share it), then the others.
        first = cols[:1]
        perimeter[first], on_hull[:, first] = _hull_columns(x[:, first], y[:, first],
                                                            start=~proven[:, :1])
        rest, start = cols[1:], ~proven[:, 1:]
        if rest.size and np.count_nonzero(on_hull[:, first]) >= 3:
            near = on_hull[:, first[0]]
            per, ok, _ = _hull_from_shared_hint(x[:, rest], y[:, rest], near)
            perimeter[rest[ok]], on_hull[:, rest[ok]] = per[ok], near[:, None]
            rest, start = rest[~ok], start[:, ~ok]
        if rest.size:
            perimeter[rest], on_hull[:, rest] = _hull_columns(x[:, rest], y[:, rest],
                                                              start=start)
    return perimeter, on_hull


def _hull_columns(x: np.ndarray, y: np.ndarray, hint: np.ndarray | None = None,
                  start: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """`hull_perimeter_xy` with a hint per polygon (or none) or, given `start` (K, B) bool, the
    points that may be hull vertices, sorted and peeled from those. Works body-major (B, K):
    finding each polygon's own neighbours gathers along its points, which row by row stays in
    a few cache lines and point-major strides across all the bodies."""
    xb, yb = np.ascontiguousarray(x.T), np.ascontiguousarray(y.T)
    if start is not None:
        per, on_hull = _sort_and_peel(xb, yb, np.ascontiguousarray(start.T))
    else:
        per, on_hull = _hull_rows(xb, yb, None if hint is None else
                                  np.ascontiguousarray(np.broadcast_to(hint, x.shape).T))
    return per, np.ascontiguousarray(on_hull.T)


def _hull_rows(x: np.ndarray, y: np.ndarray, hint: np.ndarray | None
               ) -> tuple[np.ndarray, np.ndarray]:
    """`hull_perimeter_xy` body-major, x, y (B, K), with a hint (B, K) per row (or none): each
    row's hint checked on its own, the rows it fails sorted and peeled."""
    b, k = x.shape
    perimeter = np.zeros(b, dtype=x.dtype)
    on_hull = np.zeros((b, k), dtype=bool)
    todo = np.ones(b, dtype=bool)
    start = np.ones((b, k), dtype=bool)          # points that may be hull vertices
    if hint is not None:
        hint = np.broadcast_to(np.asarray(hint, dtype=bool), (b, k))
        hinted = np.count_nonzero(hint, axis=1) >= 3
        if hinted.any():
            per, ok, inside, used = _hull_from_hint(x[hinted], y[hinted], hint[hinted])
            rows = np.nonzero(hinted)[0]
            perimeter[rows[ok]] = per[ok]
            on_hull[rows[ok]] = used[ok]
            todo[rows[ok]] = False
            start[rows] = ~inside
    if todo.any():
        perimeter[todo], on_hull[todo] = _sort_and_peel(x[todo], y[todo], start[todo])
    return perimeter, on_hull


def _sort_and_peel(x: np.ndarray, y: np.ndarray, start: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Hulls of rows of points in any order: x, y (B, K), start (B, K) bool the points that
    may be hull vertices. Returns (perimeter (B,), on_hull (B, K) bool)."""
    # In float64 whatever the input: one rounding that flips a near-straight turn in a thin
    # slice would cost more than the bit.
    sx, sy = x.astype(np.float64), y.astype(np.float64)
    dx, dy = sx - sx.mean(axis=1, keepdims=True), sy - sy.mean(axis=1, keepdims=True)
    # By angle about the centroid; at equal angles nearest first.
    order = np.lexsort((dx * dx + dy * dy, np.arctan2(dy, dx)), axis=-1)
    ox, oy = np.take_along_axis(sx, order, axis=1), np.take_along_axis(sy, order, axis=1)
    per, alive = _peel(ox, oy, np.take_along_axis(start, order, axis=1))
    on_hull = np.zeros(alive.shape, dtype=bool)
    np.put_along_axis(on_hull, order, alive, axis=1)
    return per.astype(x.dtype), on_hull


def convex_hull_perimeter(points: np.ndarray, hint: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Perimeter of the convex hull of each row of 2-D points, all rows at once.

    points : (B, K, 2) float, K >= 1, any order; duplicates and collinear points allowed.
    hint : optional (K,) or (B, K) bool, hull vertices to try: those of a reference row whose
        points are in the same counter-clockwise cyclic order (the template's slice loop, of
        which `points` are deformed copies), or each row's own from a similar earlier set.
        Rows whose hull they provably are (`_hull_from_hint`) take a few array operations; the
        others, and all rows without a hint, are sorted by angle about their centroid (which
        lies inside the hull) and peeled (`_peel`), starting from the points the hint does not
        already prove inside. The result never depends on the hint, only the time does.
    Returns (perimeter (B,), on_hull (B, K) bool: the hull's vertices; a point on a hull edge may
        or may not be flagged, which does not change the perimeter). float64 unless points are
        float32.
    """
    p = np.asarray(points)
    if p.ndim != 3 or p.shape[2] != 2 or p.shape[1] < 1:
        raise ValueError(f"points must be (B, K, 2) with K >= 1, got {p.shape}")
    dtype = np.float32 if p.dtype == np.float32 else np.float64
    if hint is not None:
        hint = np.asarray(hint, dtype=bool)
        if hint.shape not in ((p.shape[1],), p.shape[:2]):
            raise ValueError(f"hint must be ({p.shape[1]},) or {p.shape[:2]} bool, got "
                             f"{hint.shape}")
        hint = hint.T
    q = p - p.mean(axis=1, keepdims=True)
    per, on_hull = hull_perimeter_xy(np.ascontiguousarray(q[..., 0].T, dtype=dtype),
                                     np.ascontiguousarray(q[..., 1].T, dtype=dtype), hint)
    return per, on_hull.T


def plane_coordinates(loops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3, K, B) closed loops, coordinate- and point-major -> x, y (K, B): each loop in the
    plane through its centroid with its Newell normal n (the sum over the loop of
    p_k x p_k+1, i.e. twice its area vector), on axes u (towards the loop's first point) and
    v = n x u, so the loop runs counter-clockwise."""
    q = loops - (np.einsum("dkb->db", loops) / loops.shape[1])[:, None]  # about the centroid
    q0, q1, q2 = q

    def cross_sum(a: np.ndarray, b: np.ndarray) -> np.ndarray:   # sum_k a_k b_k+1 - b_k a_k+1
        return (np.einsum("kb,kb->b", a[:-1], b[1:]) - np.einsum("kb,kb->b", b[:-1], a[1:])
                + a[-1] * b[0] - b[-1] * a[0])

    n = np.stack([cross_sum(q1, q2), cross_sum(q2, q0), cross_sum(q0, q1)])
    n /= np.maximum(np.sqrt((n * n).sum(axis=0)), np.finfo(n.dtype).tiny)
    u = q[:, 0].copy()
    u -= (u * n).sum(axis=0) * n
    u /= np.maximum(np.sqrt((u * u).sum(axis=0)), np.finfo(u.dtype).tiny)
    v = np.stack([n[1] * u[2] - n[2] * u[1], n[2] * u[0] - n[0] * u[2],
                  n[0] * u[1] - n[1] * u[0]])                      # n x u
    # One einsum pass per axis: faster than its three products and two sums.
    return np.einsum("dkb,db->kb", q, u), np.einsum("dkb,db->kb", q, v)


def loop_girth(loops: np.ndarray, hint: np.ndarray | None = None, girth: str = "hull"
               ) -> np.ndarray:
    """Girth of closed slice loops in their own planes (Newell's), what `Measurer` reports.

    loops : (B, K, 3) float, each row an ordered closed loop (a slice's points on one body).
    hint : optional (K,) bool hull vertices of the template's loop (`convex_hull_perimeter`).
    girth : 'hull' (a tape: convex hull perimeter) or 'polygon' (the loop's own perimeter).
    Returns (B,) perimeters, in the units of `loops`, float32 for float32 input else float64.
    """
    p = np.asarray(loops)
    if p.ndim != 3 or p.shape[2] != 3 or p.shape[1] < 3:
        raise ValueError(f"loops must be (B, K, 3) with K >= 3, got {p.shape}")
    dtype = np.float32 if p.dtype == np.float32 else np.float64
    return _loop_girth(np.ascontiguousarray(np.transpose(p, (2, 1, 0)), dtype=dtype), hint,
                       girth)


def _loop_girth(q: np.ndarray, hint: np.ndarray | None, girth: str) -> np.ndarray:
    """`loop_girth` on coordinate- and point-major loops (3, K, B)."""
    x, y = plane_coordinates(q)
    if girth == "hull":
        return hull_perimeter_xy(x, y, hint)[0]
    if girth != "polygon":
        raise MeasureError(f"girth must be one of {GIRTH_MODES}, got {girth!r}")
    dx, dy = _next(x) - x, _next(y) - y
    return _sum(np.sqrt(dx * dx + dy * dy))


def _point_major(x: np.ndarray, dtype) -> np.ndarray:
    """(n, U, 3) -> (3, U, n) contiguous in dtype, copied in blocks of vertices: a plain
    transposing copy strides through the whole input for every output row (2x slower)."""
    n, u, _ = x.shape
    out = np.zeros((3, u, n), dtype=dtype)
    step = max(8, BLOCK_ELEMENTS // n)
    for lo in range(0, u, step):
        out[:, lo:lo + step] = x[:, lo:lo + step].transpose(2, 1, 0)
    return out


# --- the landmarks' measuring programs ---------------------------------------------------

@dataclass(frozen=True)
class Landmark:
    """One measurement of the paper's Table 1.

    key : stable snake_case name (`waist_girth`).
    paper_id : its row in Table 1 (1..21; the paper uses the body's right side).
    kind : Table 1's type: 'G' girth, 'OG' open girth, 'L' length.
    ansur2 : the ANSUR II variable it corresponds to, or a difference of two
        ('crotchlengthomphalion - crotchlengthposterioromphalion'); None where ANSUR II has no
        counterpart.
    table2 : the ANSUR (1988) measurement number Table 2 gives, as printed ('119-73').
    definition : how it is measured here, in one line.
    relative : the landmark measures what `ansur2` is, but not as ANSUR measured it, by an
        amount the mesh cannot tell (`crowd.landmarks`): survey values become a template's
        targets as ratios to the survey's mean (the crotch curves: of their excess over the
        rise; `crowd.anthropometry.to_template`).
    """

    key: str
    paper_id: int
    kind: str
    ansur2: str | None
    table2: str
    definition: str
    relative: bool = False

    def ansur2_variables(self) -> tuple[str, ...]:
        """The ANSUR II column names `ansur2` uses (none, one, or two for a difference)."""
        if self.ansur2 is None:
            return ()
        return tuple(part.strip() for part in self.ansur2.split(" - "))


@dataclass(frozen=True)
class Level:
    """A height on the body: proxy points reduced by 'max' | 'min' | 'mean' along the body's
    up axis, or one joint anchor ('anchor' with `anchor` its row)."""

    reduce: str
    points: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    anchor: int = -1


@dataclass(frozen=True)
class Girth:
    """A closed slice loop: points (K,) int64 proxy points in loop order (counter-clockwise
    about the plane normal), hint (K,) bool its hull vertices on the template."""

    points: np.ndarray
    hint: np.ndarray


@dataclass(frozen=True)
class Curve:
    """An open slice curve: points (K,) int64 in order. part: 'whole', 'to_lowest' (from the
    first point to the lowest along up) or 'from_lowest' (from the lowest to the last)."""

    points: np.ndarray
    part: str = "whole"


@dataclass(frozen=True)
class Height:
    """Vertical distance `top` - `bottom` along the body's up axis."""

    top: Level
    bottom: Level


@dataclass(frozen=True)
class Distance:
    """Straight distance between two joint anchors (rows a, b)."""

    a: int
    b: int


@dataclass(frozen=True)
class Breadth:
    """Extent of proxy points (K,) int64 along the body's left axis."""

    points: np.ndarray


@dataclass(frozen=True)
class Sum:
    """The weighted sum of programs' lengths (`parts`: Height, Distance, ...), one weight per
    part: a joint-to-joint length plus a fraction of stature, where a bony landmark sits at
    a fixed offset from a joint."""

    parts: tuple
    weights: tuple


Program = Girth | Curve | Height | Distance | Breadth | Sum


def _program_points(prog: Program) -> list[np.ndarray]:
    """The proxy points a program reads."""
    if isinstance(prog, Height):
        return [lv.points for lv in (prog.top, prog.bottom)]
    if isinstance(prog, Sum):
        return [p for part in prog.parts for p in _program_points(part)]
    return [prog.points] if hasattr(prog, "points") else []


@dataclass
class Measurer:
    """The landmarks of one template as proxies; measures any number of deformed copies.

    Built once per template by `crowd.landmarks.analyse`. Arrays index the template's vertices
    only through `vertices`; everything else indexes into it or into the proxy points.

    template : the template's name, for messages.
    num_vertices : V of the template.
    landmarks : the 21 Landmark records, in `keys` order (Table 1 order).
    programs : one measuring program per landmark.
    vertices : (U,) int64 template vertices the proxies read (sorted).
    edge_ij : (E, 2) int64 the two ends of each edge point, as rows into `vertices`.
    edge_r : (E,) float64 fraction along the edge from its first end.
    cut_ab : (C, 2) int64 the two edge points each cut point lies between.
    cut_s : (C,) float64 fraction from the first. Proxy point p < E is edge point p, p >= E is
        cut point p - E.
    anchor_index : (A, M) int64 rows into `vertices`; anchor_weight : (A, M) float64, each row
        summing to 1 (padded with weight 0 on the row's first vertex).
    anchor_names : A joint roles ('head', 'foot_l', ...).
    values : (21,) float64 the template's own measurements, mm.
    """

    template: str
    num_vertices: int
    landmarks: tuple[Landmark, ...]
    programs: tuple[Program, ...]
    vertices: np.ndarray
    edge_ij: np.ndarray
    edge_r: np.ndarray
    cut_ab: np.ndarray
    cut_s: np.ndarray
    anchor_index: np.ndarray
    anchor_weight: np.ndarray
    anchor_names: tuple[str, ...]
    values: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        # Measuring takes with mode="clip" (numpy's bounds check per index halves a gather's
        # speed), so every index is checked here, once.
        u, e = self.vertices.shape[0], self.edge_r.shape[0]
        points = [p for prog in self.programs for p in _program_points(prog)]
        for name, idx, size in (("edge_ij", self.edge_ij, u), ("cut_ab", self.cut_ab, e),
                                ("anchor_index", self.anchor_index, u),
                                ("program points", np.concatenate(points or [np.zeros(0, int)]),
                                 e + self.cut_s.shape[0])):
            if idx.size and (idx.min() < 0 or idx.max() >= size):
                raise MeasureError(f"{self.template}: {name} must index [0, {size}), got "
                                   f"[{idx.min()}, {idx.max()}]")

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(lm.key for lm in self.landmarks)

    def anchor(self, role: str) -> int:
        return self.anchor_names.index(role)

    def as_dict(self, values: np.ndarray) -> dict[str, float]:
        """(21,) values (one body) -> {key: mm}."""
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        if v.shape[0] != len(self.landmarks):
            raise MeasureError(f"{self.template}: {v.shape[0]} values for "
                               f"{len(self.landmarks)} landmarks")
        return {k: float(x) for k, x in zip(self.keys, v, strict=True)}

    def measure(self, positions: np.ndarray, girth: str = "hull") -> np.ndarray:
        """Measure bodies that are deformed copies of the template (same vertex order).

        positions : (N, V, 3) or (V, 3) float32/float64, metres, in the template's vertex order.
        girth : 'hull' (what a tape measures) or 'polygon' (the slice's plain perimeter, eq. 6).
        Returns (N, 21) float64 millimetres in `keys` order ((21,) for one (V, 3) body).
        Computed in the input's precision (float32: about 1e-7 relative).
        """
        p = np.asarray(positions)
        one = p.ndim == 2
        if one:
            p = p[None]
        if p.ndim != 3 or p.shape[1:] != (self.num_vertices, 3):
            raise MeasureError(f"{self.template}: positions are {p.shape}, expected "
                               f"(N, {self.num_vertices}, 3) or ({self.num_vertices}, 3)")
        out = self.measure_proxies(p[:, self.vertices], girth=girth)
        return out[0] if one else out

    def hull_hints(self, n: int) -> dict[int, np.ndarray]:
        """Per-body hull hints for `measure_proxies`: {landmark column: (n, K) bool}, every
        girth's template hull for each of n bodies."""
        return {k: np.repeat(p.hint[None], n, axis=0) for k, p in enumerate(self.programs)
                if isinstance(p, Girth)}

    def measure_proxies(self, proxy_positions: np.ndarray, girth: str = "hull",
                        hulls: dict[int, np.ndarray] | None = None) -> np.ndarray:
        """`measure` on the proxy vertices alone: (N, U, 3) positions of `vertices` -> (N, 21)
        mm. What a fitting loop deforms and measures instead of whole bodies.

        hulls : optional per-body hints (`hull_hints`), each body's girth hulls from an
            earlier measurement of a similar body (a fit's previous step), tried instead of
            the template's; overwritten with this measurement's. Only the time depends on
            them.
        """
        x = np.asarray(proxy_positions)
        if x.ndim != 3 or x.shape[1:] != (self.vertices.shape[0], 3):
            raise MeasureError(f"{self.template}: proxy positions are {x.shape}, expected "
                               f"(N, {self.vertices.shape[0]}, 3) (positions[:, vertices])")
        dtype = np.float32 if x.dtype == np.float32 else np.float64
        return self._measure_chunks(x.shape[0], lambda lo, hi: _point_major(x[lo:hi], dtype),
                                    girth, hulls)

    def measure_combinations(self, weights: np.ndarray, shapes: np.ndarray,
                             girth: str = "hull", hulls: dict[int, np.ndarray] | None = None
                             ) -> np.ndarray:
        """`measure_proxies` on proxies that mix fixed shapes: body n's proxy vertices are
        sum_c weights[n, c] shapes[:, :, c] (a deformation linear in its coefficients, the
        template's positions one of the shapes).

        weights : (N, C) float; shapes : (3, U, C) float, coordinate- and point-major, the
            layout measuring works in. Each chunk of bodies is then one matrix product, with
            nothing to transpose (building (N, U, 3) and transposing it cost 3.5x more).
        Computed in the precision of `shapes`; the rest as `measure_proxies`.
        """
        w = np.asarray(weights)
        s = np.asarray(shapes)
        if s.ndim != 3 or s.shape[:2] != (3, self.vertices.shape[0]) or w.ndim != 2 \
                or w.shape[1] != s.shape[2]:
            raise MeasureError(f"{self.template}: weights {w.shape} and shapes {s.shape} do "
                               f"not combine: expected (N, C) and "
                               f"(3, {self.vertices.shape[0]}, C)")
        dtype = np.float32 if s.dtype == np.float32 else np.float64
        flat = np.ascontiguousarray(s.reshape(-1, s.shape[2]), dtype=dtype)
        w = w.astype(dtype, copy=False)
        return self._measure_chunks(
            w.shape[0], lambda lo, hi: (flat @ w[lo:hi].T).reshape(3, s.shape[1], -1),
            girth, hulls)

    def _measure_chunks(self, n: int, chunk_of, girth: str,
                        hulls: dict[int, np.ndarray] | None) -> np.ndarray:
        """(n, 21) mm for n bodies whose point-major proxies chunk_of(lo, hi) gives (3, U,
        hi - lo), measured chunk by chunk on a thread per core."""
        if girth not in GIRTH_MODES:
            raise MeasureError(f"girth must be one of {GIRTH_MODES}, got {girth!r}")
        out = np.zeros((n, len(self.programs)))
        if hulls is not None:
            for k, h in hulls.items():
                prog = self.programs[k]
                if not isinstance(prog, Girth) or h.shape != (n, prog.points.shape[0]):
                    raise MeasureError(f"{self.template}: hull hints for column {k} must be "
                                       f"(N, K) bool of a girth (hull_hints)")
        step = max(1, CHUNK_POINTS // max(1, self.vertices.shape[0] + self.edge_r.shape[0]))
        workers = _cores()
        # Enough chunks for every core, where the bodies allow it.
        step = min(step, max(MIN_CHUNK_BODIES, -(-n // workers)))

        def chunk(lo: int) -> None:
            # Each chunk writes its own rows of `out` and of the hints, nothing shared.
            hi = min(lo + step, n)
            out[lo:hi] = self._measure_chunk(
                chunk_of(lo, hi), girth,
                {} if hulls is None else {k: h[lo:hi] for k, h in hulls.items()})

        starts = range(0, n, step)
        if workers > 1 and len(starts) > 1:
            with ThreadPoolExecutor(min(workers, len(starts))) as pool:
                for _ in pool.map(chunk, starts):  # re-raises a chunk's error
                    pass
        else:
            for lo in starts:
                chunk(lo)
        return out

    # -- evaluation on one chunk, coordinate- and point-major (3, ..., n) --------------------

    def _points(self, xs: np.ndarray) -> np.ndarray:
        """(3, U, n) proxy vertices -> (3, P, n) proxy points (edge points, then cut points)."""
        e_count, n = self.edge_r.shape[0], xs.shape[2]
        pts = np.zeros((3, e_count + self.cut_s.shape[0], n), dtype=xs.dtype)
        r = self.edge_r.astype(xs.dtype)[:, None]
        i, j = self.edge_ij[:, 0], self.edge_ij[:, 1]
        # In blocks of edges whose ends stay in cache between gathering and interpolating:
        # whole, the ends are 20 MB of memory traffic for 542 bodies (blocks: 2x faster).
        step = max(8, BLOCK_ELEMENTS // n)
        for lo in range(0, e_count, step):
            hi = min(lo + step, e_count)
            a = np.take(xs, i[lo:hi], axis=1, mode="clip")
            e = pts[:, lo:hi]
            np.subtract(np.take(xs, j[lo:hi], axis=1, mode="clip"), a, out=e)
            e *= r[lo:hi]
            e += a
        # Cut points between edge points, taken from the whole array (a take from the view of
        # its edge points would copy that first).
        c = np.take(pts, self.cut_ab[:, 0], axis=1, mode="clip")
        c += self.cut_s.astype(xs.dtype)[:, None] * (np.take(pts, self.cut_ab[:, 1], axis=1,
                                                             mode="clip") - c)
        pts[:, e_count:] = c
        return pts

    def _anchors(self, xs: np.ndarray) -> np.ndarray:
        """(3, U, n) -> (3, A, n) joint anchors: sum_m w[a, m] x[index[a, m]], accumulated in
        float64 (summed across rows; see `_sum`)."""
        w = self.anchor_weight
        a = np.take(xs, self.anchor_index.ravel(), axis=1, mode="clip")
        return np.einsum("damn,am->dan", a.reshape(3, *w.shape, xs.shape[2]), w,
                         dtype=np.float64, casting="same_kind").astype(xs.dtype, copy=False)

    @staticmethod
    def _rows(a: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """a[..., ids, :]: a view when ids are consecutive (a slice loop's points are), else a
        copy."""
        if ids.size and ids[-1] - ids[0] == ids.size - 1 and (ids[1:] - ids[:-1] == 1).all():
            return a[..., ids[0]:ids[-1] + 1, :]
        return np.take(a, ids, axis=-2, mode="clip")

    def _measure_chunk(self, xs: np.ndarray, girth: str, hulls: dict[int, np.ndarray]
                       ) -> np.ndarray:
        pts = self._points(xs)
        anc = self._anchors(xs)
        up = anc[:, self.anchor("head")] - 0.5 * (anc[:, self.anchor("foot_l")]
                                                  + anc[:, self.anchor("foot_r")])
        up /= np.sqrt((up * up).sum(axis=0))
        lat = (anc[:, self.anchor("thigh_l")] - anc[:, self.anchor("thigh_r")]
               + anc[:, self.anchor("upper_arm_l")] - anc[:, self.anchor("upper_arm_r")])
        lat -= (lat * up).sum(axis=0) * up
        left = lat / np.sqrt((lat * lat).sum(axis=0))                 # (3, n)
        height = np.einsum("dpn,dn->pn", pts, up)                     # (P, n) along up
        out = np.zeros((xs.shape[2], len(self.programs)))
        for k, prog in enumerate(self.programs):
            out[:, k] = self._run(prog, pts, anc, height, up, left, girth, hulls.get(k))
        return out * MM_PER_M

    def _level(self, lv: Level, anc: np.ndarray, height: np.ndarray,
               up: np.ndarray) -> np.ndarray:
        if lv.reduce == "anchor":
            return (anc[:, lv.anchor] * up).sum(axis=0)
        h = self._rows(height, lv.points)
        if lv.reduce == "mean":
            return _sum(h) / h.shape[0]
        return {"max": h.max, "min": h.min}[lv.reduce](axis=0)

    def _run(self, prog: Program, pts: np.ndarray, anc: np.ndarray, height: np.ndarray,
             up: np.ndarray, left: np.ndarray, girth: str, hull: np.ndarray | None
             ) -> np.ndarray:
        if isinstance(prog, Girth):
            if hull is None or girth != "hull":
                return _loop_girth(self._rows(pts, prog.points), prog.hint, girth)
            x, y = plane_coordinates(self._rows(pts, prog.points))
            per, on_hull = hull_perimeter_xy(x, y, np.ascontiguousarray(hull.T))
            hull[...] = on_hull.T
            return per
        if isinstance(prog, Curve):
            d = np.diff(self._rows(pts, prog.points), axis=1)
            seg = np.sqrt((d * d).sum(axis=0))                         # (K - 1, n)
            if prog.part == "whole":
                return _sum(seg)
            low = np.argmin(self._rows(height, prog.points), axis=0)  # (n,) crotch point
            before = np.arange(seg.shape[0])[:, None] < low
            return _sum(np.where(before == (prog.part == "to_lowest"), seg, 0.0))
        if isinstance(prog, Height):
            return (self._level(prog.top, anc, height, up)
                    - self._level(prog.bottom, anc, height, up))
        if isinstance(prog, Distance):
            d = anc[:, prog.a] - anc[:, prog.b]
            return np.sqrt((d * d).sum(axis=0))
        if isinstance(prog, Sum):
            return sum(k * self._run(p, pts, anc, height, up, left, girth, None)
                       for k, p in zip(prog.weights, prog.parts, strict=True))
        if isinstance(prog, Breadth):
            s = np.einsum("dkn,dn->kn", self._rows(pts, prog.points), left)
            return s.max(axis=0) - s.min(axis=0)
        raise TypeError(f"unknown measuring program {type(prog).__name__}")
