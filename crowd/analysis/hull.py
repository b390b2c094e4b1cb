"""Convex-hull perimeters of many polygons at once: what a tape round a slice measures.

Entry points: `convex_hull_perimeter(points (B, K, 2), hint)` -> (perimeter (B,), on_hull
(B, K)); `hull_perimeter_xy(x, y, hint)` on point-major coordinates (K, B);
`plane_coordinates(loops (3, K, B))` -> each loop in its own plane (Newell's normal), about its
centroid. A hint (the hull vertices of a similar polygon: the template's, or a body's previous
one) is checked and taken when it holds, which spares the sort and peel of a full hull.
"""

from __future__ import annotations

import numpy as np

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
# A hull pattern that this many bodies share is checked once for all of them.
SHARED_HINT_BODIES = 16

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


def row_sum(a: np.ndarray) -> np.ndarray:
    """(K, B) -> (B,) column sums in a's dtype, accumulated in float64: a sum down rows adds
    one row at a time, without the pairwise summation numpy gives a contiguous axis, and in
    float32 a few hundred edge lengths would lose micrometres."""
    return a.sum(axis=0, dtype=np.float64).astype(a.dtype, copy=False)


def _extent(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(B,) the larger side of each polygon's bounding box, for body-major (B, K) x, y."""
    return np.maximum(x.max(axis=1) - x.min(axis=1), y.max(axis=1) - y.min(axis=1))


def next_row(a: np.ndarray) -> np.ndarray:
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
        perimeter = row_sum(length[:h])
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
