"""The 21 body measurements of the paper's Table 1, found on a template once (§3.5.1).

`analyse(template)` slices the mesh, re-posed from its bind pose into the canonical posture
(`crowd.analysis.posture`: upper arms 50 degrees under the horizontal, whatever posture it is
bound in), with planes placed from the rig (`crowd.analysis.rig`) and restricted to the body
regions of the segmentation (`crowd.analysis.segmentation`), and returns a
`crowd.analysis.measure.Measurer`: the rules that placed each slice, and the template's slices
round each place a rule can move to on another body (a band), as edge proxies (v_i, v_j, r). It
measures any deformed copy of the template, vectorised over thousands of bodies, by
evaluating the rules on that body's own joints and surface: what a fresh analysis of the
copy's own mesh finds, as `crowd measure` of a fitted avatar does.

How slices are cut and where each plane goes, and why (ANSUR II's definitions, the four
relative landmarks), is in `docs/analysis.md`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..errors import CrowdError
from ..mesh import weld_map
from ..template import Template
from .catalogue import KEYS, LANDMARKS
from .hull import hull_perimeter_xy, plane_coordinates
from .measure import (
    Band,
    Curve,
    Distance,
    Girth,
    Height,
    Level,
    Measurer,
    Plane,
    Ring,
    Sum,
)
from .posture import Posture, canonical_posture
from .rig import Rig, find_rig
from .segmentation import REGION_ID, Segmentation, segment, segment_cuts

# ANSUR II's mean omphalion sits this fraction of the way from the hip joints up to the neck
# joint, taking the hip joint at trochanterion - 12 mm and the neck joint at cervicale - 15 mm:
# 0.268 for women, 0.273 for men (means of the public ANSUR II data).
WAIST_FRACTION = 0.27
# ANSUR II's buttock point (buttock height) lies this fraction of the way from the crotch up
# to the omphalion: 0.26 for women, 0.20 for men (SD 0.09-0.10). A level, not the seat's
# greatest protrusion, which on a flat seat is no single level (RESULTS, Fitting).
HIP_FRACTION = 0.23
# The bust point lies this fraction of the way from the omphalion up to the neck joint
# (ANSUR II chest height, the neck joint at cervicale - 15 mm): 0.48 for women, 0.53 for men
# (SD 0.04-0.05). Taken a little under the women's, where the female mannequin's bust point
# is and where fitted men's chest slices stay clear of their arms (RESULTS, Fitting); from
# the neck joint rather than the shoulders, which a T-pose binding lifts.
CHEST_FRACTION = 0.45
# Offsets as fractions of stature, so that a scaled body is sliced at scaled places:
THIGH_BELOW_CROTCH = 0.018   # ANSUR's thigh girth is at the gluteal furrow (30 mm at 1.63 m)
ANKLE_RANGE = (0.60, 0.90)   # fraction of knee -> ankle searched for the minimum (ankle girth)
CALF_RANGE = (0.15, 0.60)    # ... and for the maximum (calf girth)
UPPER_ARM_AT = 0.5           # fraction of shoulder -> elbow where the upper arm is taped
# The acromion, from the shoulder joint's centre, as fractions of stature: 35 mm above and
# 30 mm outside it at 1.67 m, over the humeral head. The mannequins are built so (from
# ANSUR's acromial height and biacromial breadth), and the MakeHuman rigs' shoulder joints
# give adult biacromial breadths with it too (364 and 435 mm).
ACROMION_ABOVE_SHOULDER = 0.021
ACROMION_OUTSIDE_SHOULDER = 0.018
# The cervicale, where ANSUR's waist back length ends, 15 mm above the neck joint at 1.67 m
# (as WAIST_FRACTION takes it): ending at the joint's level read the mannequins built to the
# survey's means 0.3-0.7 SD short.
CERVICALE_ABOVE_NECK = 0.009
SCAN_STEPS = 16              # candidate planes per searched level; then as many again, finer
GOLDEN_STEPS = 12            # then golden-section steps round the best (0.3% of a fine step)
# Stature's ends: the highest of this many head vertices, the lowest of this many vertices
# (the soles). A deformation that keeps the body upright keeps its extremes among them.
HEAD_TOP_VERTICES = 24
SOLE_VERTICES = 48
# A slice whose level a rule sets is cut from a band of the template's slices round it,
# BAND_STEP of stature apart (1.7 mm at 1.67 m: a body's plane then lies within 0.8 mm of one,
# inside the strip of triangles that slice crosses), reaching this far each way (fractions
# of stature): how far the rule's level can move over the skin on a body of other
# proportions (a longer spine and a deeper crotch move the waist up it).
BAND_STEP = 0.001
BAND_REACH = {"thigh_girth": 0.04, "upper_arm_girth": 0.01, "hip_girth": 0.02,
              "waist_girth": 0.035, "chest_girth": 0.03}
BAND_JUMP = 0.08             # a band stops at a slice this much longer or shorter than the last
# The crotch and back curves are kept this far (fraction of stature) past the waist and the
# neck joint's level, to be measured up to wherever a body's rules put those.
CURVE_REACH = 0.05

# Joints the measurements read ('spine_top': the top spine joint, where the arms branch).
JOINTS = ("head", "neck", "spine_top", "foot_l", "foot_r", "thigh_l", "thigh_r",
          "upper_arm_l", "upper_arm_r", "calf_r", "forearm_l", "forearm_r", "hand_r")
_TRUNK = ("torso", "leg_l", "leg_r")
# The chest with the arms: a tape passes under them, where they hang apart from the chest,
# whatever the segmentation gives the skin under the armpits.
_CHEST = _TRUNK + ("arm_l", "arm_r")


class LandmarkError(CrowdError, ValueError):
    """A landmark that cannot be found on a template: names the template and the landmark."""

    def __init__(self, template: str, landmark: str, message: str):
        self.template = template
        self.landmark = landmark
        super().__init__(f"{template}: {landmark}: {message}")


# --- plane sections of a triangle mesh ---------------------------------------------------

@dataclass(frozen=True)
class Chain:
    """One connected piece of a plane's section of a mesh, in order along the surface.

    i, j : (K,) int64 the cut edges' vertices (i < j); t : (K,) float64 where the plane cuts
        each, as a fraction from i to j (point = (1 - t) p_i + t p_j, the paper's proxies).
    faces : (K,) int64 the triangle between point k and point k + 1 (the last one, back to
        point 0, only for a closed chain; -1 otherwise).
    closed : whether the chain is a loop.
    """

    i: np.ndarray
    j: np.ndarray
    t: np.ndarray
    faces: np.ndarray
    closed: bool

    def points(self, positions: np.ndarray) -> np.ndarray:
        """(K, 3) float64 the chain's points on `positions` (V, 3)."""
        p = np.asarray(positions, dtype=np.float64)
        return (1.0 - self.t)[:, None] * p[self.i] + self.t[:, None] * p[self.j]


def section(positions: np.ndarray, triangles: np.ndarray, origin, normal,
            keep: np.ndarray | None = None) -> list[Chain]:
    """The section of a mesh by the plane through `origin` (3,) with normal `normal` (3,).

    positions : (V, 3) float; triangles : (T, 3) int, consistently oriented, each edge shared
        by at most two of the kept triangles (a welded manifold; an open boundary is fine).
    keep : optional (T,) bool, the triangles that take part.
    Returns the chains, each ordered along the surface in the same rotational sense about
    `normal` (the triangles' orientation fixes it). A vertex exactly on the plane counts as
    above it, so every cut edge has one end strictly below.

    Each cut triangle has exactly two cut edges, one where its boundary (in its own order)
    goes from below to above the plane and one where it comes back; the segment between them
    links the first to the second. Neighbours traverse a shared edge in opposite directions,
    so every cut edge has one successor and one predecessor, except at an open boundary. The
    chains are ordered by pointer jumping (list ranking), all at once.
    """
    tri = np.asarray(triangles, dtype=np.int64)
    ids = np.nonzero(keep)[0] if keep is not None else np.arange(tri.shape[0])
    return _section(np.asarray(positions, dtype=np.float64), ids,
                    np.ascontiguousarray(tri[ids].T), origin, normal)


def _section(p: np.ndarray, ids: np.ndarray, corners: np.ndarray, origin, normal
             ) -> list[Chain]:
    """`section` of the triangles `ids` (T,), whose corners are (3, T) int64 (one contiguous
    row per corner: a plane is tested on three 1-D gathers, not on (T, 3) rows)."""
    d = (p - np.asarray(origin, dtype=np.float64)) @ np.asarray(normal, dtype=np.float64)
    above = d >= 0.0
    u = above.view(np.uint8)
    count = np.take(u, corners[0]) + np.take(u, corners[1])
    count += np.take(u, corners[2])
    cut = np.nonzero((count > 0) & (count < 3))[0]
    if not cut.size:
        return []
    ids, a = ids[cut], corners[:, cut].T
    s = above[a]
    b, sb = np.roll(a, -1, axis=1), np.roll(s, -1, axis=1)        # edge k is a[k] -> a[k+1]
    rows = np.arange(ids.size)
    k_in, k_out = np.argmax(~s & sb, axis=1), np.argmax(s & ~sb, axis=1)
    v = p.shape[0]

    def key(k: np.ndarray) -> np.ndarray:
        e = np.sort(np.stack([a[rows, k], b[rows, k]], axis=1), axis=1)
        return e[:, 0] * v + e[:, 1]

    keys, inv = np.unique(np.concatenate([key(k_in), key(k_out)]), return_inverse=True)
    src, dst = inv[:ids.size], inv[ids.size:]
    e = keys.size
    if max(np.bincount(src, minlength=e).max(), np.bincount(dst, minlength=e).max()) > 1:
        raise ValueError("the mesh is not manifold where the plane cuts it (an edge shared by "
                         "more than two triangles, or inconsistently oriented triangles)")
    succ = np.full(e, -1)
    pred = np.full(e, -1)
    face = np.full(e, -1)
    succ[src], pred[dst], face[src] = dst, src, ids
    ei, ej = keys // v, keys % v
    t = d[ei] / (d[ei] - d[ej])
    label, rank, is_loop = _chain_order(succ, pred)
    order = np.lexsort((rank, label))
    starts = np.nonzero(np.diff(label[order], prepend=-1))[0]
    chains = []
    for idx in np.split(order, starts[1:]):
        f = face[idx].copy()
        if not is_loop[idx[0]]:
            f[-1] = -1
        chains.append(Chain(ei[idx], ej[idx], t[idx], f, bool(is_loop[idx[0]])))
    return chains


def _chain_order(succ: np.ndarray, pred: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Chains and loops of a graph where every node has at most one successor and one
    predecessor (-1: none), by pointer jumping (log2 of the longest chain rounds).

    Returns label (E,) the first node of each node's chain (for a loop: its lowest index),
    rank (E,) steps from that node along succ, and is_loop (E,) bool.
    """
    e = succ.size
    rounds = max(1, int(np.ceil(np.log2(max(e, 2)))) + 1)
    head = np.where(pred >= 0, pred, np.arange(e))
    for _ in range(rounds):                       # jump to the chain's first node
        head = head[head]
    is_loop = pred[head] >= 0                     # a loop never reaches a first node
    low, jump = np.arange(e), succ.copy()
    for _ in range(rounds):                       # lowest index round each loop
        low[is_loop] = np.minimum(low[is_loop], low[jump[is_loop]])
        jump[is_loop] = jump[jump[is_loop]]
    label = np.where(is_loop, low, head)
    cut = pred.copy()
    cut[label[is_loop]] = -1                      # open each loop before its lowest node
    rank = (cut >= 0).astype(np.int64)
    ptr = cut.copy()
    while (ptr >= 0).any():
        live = ptr >= 0
        rank[live] += rank[ptr[live]]
        ptr[live] = ptr[ptr[live]]
    return label, rank, is_loop


def _top_spine(rig: Rig) -> str:
    return f"spine_{len(rig.spine)}"


def mid_scye_height(rig: Rig) -> float:
    """Height along the body's up, halfway from the top spine joint to the neck joint: where
    Table 1 takes the back and chest widths, and where the shoulder girdle's region ends."""
    return float(0.5 * (rig.positions[rig.roles[_top_spine(rig)]]
                        + rig.positions[rig.roles["neck"]]) @ rig.up)


def _winding(poly: np.ndarray, point: np.ndarray) -> int:
    """Winding number of the closed polygon (K, 2) round `point` (2,)."""
    q = poly - point
    r = np.roll(q, -1, axis=0)
    ang = np.arctan2(q[:, 0] * r[:, 1] - q[:, 1] * r[:, 0], (q * r).sum(axis=1))
    return int(np.rint(ang.sum() / (2.0 * np.pi)))


def _plane_axes(normal: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal axes of the plane with unit `normal`."""
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(normal, u)])


# --- proxies ------------------------------------------------------------------------------

class _Proxies:
    """Collects the proxy points and rings, then freezes them into arrays."""

    def __init__(self) -> None:
        self.ij: list[np.ndarray] = []
        self.r: list[np.ndarray] = []
        self.count = 0
        self.rings: list[Ring] = []

    def edges(self, i: np.ndarray, j: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Add edge points; returns their ids."""
        ids = np.arange(self.count, self.count + i.size)
        self.ij.append(np.stack([i, j], axis=1).astype(np.int64))
        self.r.append(np.asarray(r, dtype=np.float64))
        self.count += i.size
        return ids

    def chain(self, chain: Chain, sel: np.ndarray | slice = slice(None)) -> np.ndarray:
        return self.edges(chain.i[sel], chain.j[sel], chain.t[sel])

    def vertices(self, v: np.ndarray) -> np.ndarray:
        return self.edges(v, v, np.zeros(v.size))

    def ring(self, chain: Chain, hint: np.ndarray, third: np.ndarray, angle: np.ndarray
             ) -> int:
        """A closed loop as a ring, with the third edges (K, 2) of its triangles and its
        points' angles (K,) round its axis; returns its id."""
        third = np.asarray(third, dtype=np.int64)
        self.rings.append(Ring(self.chain(chain), np.asarray(hint, dtype=bool),
                               self.edges(third[:, 0], third[:, 1], np.zeros(len(third))),
                               np.asarray(angle, dtype=np.float64)))
        return len(self.rings) - 1


# --- the analysis ---------------------------------------------------------------------------

class _Analysis:
    """Everything the landmark recipes share: the welded mesh, the rig, the regions."""

    def __init__(self, template: Template, rig: Rig, seg: Segmentation):
        self.name = template.name
        self.rig = rig
        p = template.positions.astype(np.float64)
        rep = weld_map(p)
        tri = rep[template.triangles.astype(np.int64)]
        good = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 2] != tri[:, 0])
        self.p, self.tri, self.rep = p, tri[good], rep
        self.regions = seg.regions[rep]
        self.up, self.front, self.left = rig.up, rig.front, rig.left
        self.proxies = _Proxies()
        self._keep: dict[tuple[str, ...], tuple[np.ndarray, np.ndarray]] = {}

    def joint(self, role: str) -> np.ndarray:
        """(3,) bind-pose position of a rig role ('spine_top': the top spine joint)."""
        if role == "spine_top":
            role = _top_spine(self.rig)
        return self.rig.positions[self.rig.joint(role)]

    def h(self, x: np.ndarray) -> np.ndarray:
        """Height (along the body's up) of points (..., 3)."""
        return np.asarray(x) @ self.up

    def keep(self, regions: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
        """The triangles with all three vertices in `regions`: their ids (T,) and corners
        (3, T), as `_section` takes them."""
        if regions not in self._keep:
            inside = np.isin(self.regions, [REGION_ID[r] for r in regions])
            ids = np.nonzero(inside[self.tri].all(axis=1))[0]
            self._keep[regions] = ids, np.ascontiguousarray(self.tri[ids].T)
        return self._keep[regions]

    def chains(self, regions: tuple[str, ...], origin, normal, key: str) -> list[Chain]:
        try:
            return _section(self.p, *self.keep(regions), origin, normal)
        except ValueError as exc:
            raise LandmarkError(self.name, key, str(exc)) from None

    def loop(self, regions: tuple[str, ...], origin, normal, key: str) -> Chain | None:
        """The closed section loop round `origin` in the plane through it (the largest, should
        a fold give nested ones), or None."""
        normal = np.asarray(normal, dtype=np.float64)
        axes = _plane_axes(normal)
        best, best_len = None, -1.0
        for c in self.chains(regions, origin, normal, key):
            if not c.closed or c.i.size < 3:
                continue
            q = (c.points(self.p) - origin) @ axes.T
            if _winding(q, np.zeros(2)) != 0:
                length = float(np.linalg.norm(q - np.roll(q, -1, axis=0), axis=1).sum())
                if length > best_len:
                    best, best_len = c, length
        return best

    def need_loop(self, regions, origin, normal, key: str, where: str) -> Chain:
        c = self.loop(regions, origin, normal, key)
        if c is None:
            raise LandmarkError(self.name, key, f"no closed slice loop round {where} (regions "
                                                f"{', '.join(regions)})")
        return c

    def hull(self, c: Chain) -> tuple[float, np.ndarray]:
        """The template's tape girth (m) of a loop and its hull vertices (K,) bool, in the loop's
        order, exactly as `Measurer` computes them."""
        x, y = plane_coordinates(c.points(self.p).T[:, :, None])
        per, on = hull_perimeter_xy(x, y)
        return float(per[0]), on[:, 0]

    def ring(self, c: Chain, axis: tuple[np.ndarray, np.ndarray] | None = None) -> int:
        """A loop as a ring of the measurer, with its template hull as the hint and the third
        edge of each triangle it crosses: a plane a few mm off crosses the strip of those
        triangles on their edges, where it no longer crosses a cut edge. axis (a point and a
        direction; default the vertical through the mid-hips) is what its points' angles are
        taken round."""
        nxt = np.roll(np.arange(c.i.size), -1)
        corners = self.tri[c.faces]                                    # (K, 3)
        cut = np.stack([c.i, c.j, c.i[nxt], c.j[nxt]], axis=1)
        # The triangle's vertex on neither cut edge twice ... is the one both cut edges share;
        # the third edge joins the other two.
        shared = (corners[:, :, None] == cut[:, None, :2]).any(axis=2) & \
                 (corners[:, :, None] == cut[:, None, 2:]).any(axis=2)
        third = corners[~shared].reshape(-1, 2)
        if axis is None:
            axis = (self.mid_hips, self.up)
        q = (c.points(self.p) - axis[0]) @ _plane_axes(np.asarray(axis[1], dtype=float)).T
        return self.proxies.ring(c, self.hull(c)[1], third, np.arctan2(q[:, 1], q[:, 0]))

    def girth(self, c: Chain, plane: Plane) -> Girth:
        return Girth(self.ring(c), plane)

    @property
    def mid_hips(self) -> np.ndarray:
        """(3,) halfway between the hip joints: on the body's plane of symmetry, wherever the
        rig's pelvis joint sits."""
        return 0.5 * (self.joint("thigh_l") + self.joint("thigh_r"))

    def axis_point(self, level: float) -> np.ndarray:
        """Where the trunk's axis (the mid-hips to the neck joint) reaches height `level`."""
        a, b = self.mid_hips, self.joint("neck")
        return a + (b - a) * (level - self.h(a)) / (self.h(b) - self.h(a))

    def band(self, key: str, regions: tuple[str, ...], origin_at, normal: np.ndarray,
             home: float, reach: float, step: float, where: str) -> tuple[np.ndarray, int]:
        """The rings of a Band: loops on planes origin_at(home + k step) for |k step| <= reach,
        walking out from home each way while a loop closes round the origin and its girth
        stays within BAND_JUMP of its neighbour's (where the arms meet the chest, the loop
        suddenly takes them in). Returns the ring ids in order of the parameter and the index
        of home's."""
        first = self.loop(regions, origin_at(home), normal, key)
        if first is None:
            raise LandmarkError(self.name, key, f"no closed slice loop round {where} (regions "
                                                f"{', '.join(regions)})")
        found = {0: first}
        for sign in (-1, 1):
            prev = self.hull(first)[0]
            for k in range(1, int(reach / step + 1e-9) + 1):
                c = self.loop(regions, origin_at(home + sign * k * step), normal, key)
                if c is None:
                    break
                g = self.hull(c)[0]
                if abs(g - prev) > BAND_JUMP * prev:
                    break
                found[sign * k], prev = c, g
        ks = sorted(found)
        if len(ks) < 3 or ks[0] == 0 or ks[-1] == 0:
            raise LandmarkError(self.name, key, f"the slices round {where} stop at the "
                                "measuring level; the measurement could not follow a body "
                                "whose proportions move it")
        axis = (origin_at(home), normal)
        return (np.array([self.ring(found[k], axis) for k in ks], dtype=np.int64),
                ks.index(0))


def _walk(chain: Chain, heights: np.ndarray, start: int, step: int, stop: float
          ) -> np.ndarray | None:
    """Point indices along a chain from `start`, one `step` (+1 / -1) at a time, up to the
    first point above height `stop` (included); None where an open chain ends first or a loop
    comes round to `start`."""
    n = heights.shape[0]
    out = [start]
    i = start
    while heights[i] <= stop:
        i += step
        if chain.closed:
            i %= n
            if i == start:
                return None
        elif not 0 <= i < n:
            return None
        out.append(i)
    return np.array(out, dtype=np.int64)


def _sagittal(an: _Analysis, waist: float) -> tuple[Chain, np.ndarray]:
    """The mid-sagittal section of the trunk and head (the plane through the mid-hips normal
    to the body's left): its longest chain below and above the waist level."""
    best = None
    for c in an.chains(_TRUNK + ("head",), an.mid_hips, an.left, "front_lower_torso"):
        pts = c.points(an.p)
        h = an.h(pts)
        if h.min() < waist < h.max() and (best is None or c.i.size > best[0].i.size):
            best = (c, pts)
    if best is None:
        raise LandmarkError(an.name, "front_lower_torso", "the mid-sagittal section does not "
                                                          "cross the waist level")
    return best


def _search(an: _Analysis, key: str, regions, origin_at, normal, lo: float, hi: float, score,
            where: str) -> Chain:
    """The loop scoring highest over planes at parameters lo..hi (origin_at(u) -> (3,)):
    SCAN_STEPS planes, then as many again round the best, then a golden-section search round
    the best of those, so that the extremum is found wherever it lies, not on a grid."""
    def at(u: float) -> tuple[Chain | None, float]:
        c = an.loop(regions, origin_at(u), normal, key)
        return c, (score(c) if c is not None else -np.inf)

    def best_of(us: np.ndarray) -> tuple[Chain | None, float, float]:
        best, best_s, best_u = None, -np.inf, float(us[0])
        for u in us:
            c, sc = at(float(u))
            if c is not None and sc > best_s:
                best, best_s, best_u = c, sc, float(u)
        return best, best_s, best_u

    step = (hi - lo) / (SCAN_STEPS - 1)
    best, best_s, u = best_of(np.linspace(lo, hi, SCAN_STEPS))
    if best is None:
        raise LandmarkError(an.name, key, f"no closed slice loop round {where} (regions "
                                          f"{', '.join(regions)})")
    a, b = max(lo, u - step), min(hi, u + step)
    fine = best_of(np.linspace(a, b, SCAN_STEPS))
    if fine[0] is not None and fine[1] >= best_s:
        best, best_s, u = fine
    fine_step = (b - a) / (SCAN_STEPS - 1)
    a, b = max(lo, u - fine_step), min(hi, u + fine_step)
    g = 0.5 * (np.sqrt(5.0) - 1.0)
    x1, x2 = b - g * (b - a), a + g * (b - a)
    (c1, s1), (c2, s2) = at(x1), at(x2)
    for _ in range(GOLDEN_STEPS):
        if s1 >= s2:
            b, x2, c2, s2 = x2, x1, c1, s1
            x1 = b - g * (b - a)
            c1, s1 = at(x1)
        else:
            a, x1, c1, s1 = x1, x2, c2, s2
            x2 = a + g * (b - a)
            c2, s2 = at(x2)
    for c, sc in ((c1, s1), (c2, s2)):
        if c is not None and sc >= best_s:
            best, best_s = c, sc
    return best


def _measurer(an: _Analysis, template: Template, rig: Rig, posture: Posture, programs: list
              ) -> Measurer:
    """Freeze the proxies: edge points into the used vertices, the joints into skin joints;
    the template's own values measured on its bind pose, re-posed as every body is."""
    px = an.proxies
    ij = np.concatenate(px.ij)
    vertices, inv = np.unique(ij.ravel(), return_inverse=True)
    joints = np.array([an.rig.joint(_top_spine(an.rig) if r == "spine_top" else r)
                       for r in JOINTS], dtype=np.int64)
    m = Measurer(template=an.name, num_vertices=int(an.p.shape[0]),
                 num_joints=int(template.num_joints), landmarks=LANDMARKS,
                 programs=tuple(programs), vertices=vertices, joints=joints, joint_names=JOINTS,
                 edge_ij=inv.reshape(-1, 2), edge_r=np.concatenate(px.r), rings=tuple(px.rings),
                 posture=posture.on_rows(vertices, joints))
    m.values = m.measure(template.positions.astype(np.float64), rig.positions)
    return m


def analyse(template: Template, rig: Rig | None = None,
            segmentation: Segmentation | None = None) -> Measurer:
    """Find the 21 landmarks of Table 1 on `template` and return their Measurer.

    rig, segmentation : found with `crowd.analysis.rig.find_rig` /
    `crowd.analysis.segmentation.segment` when
        None (pass them when you have them: both are deterministic functions of the template).
    Raises LandmarkError naming the template and the landmark that cannot be placed.
    """
    rig = rig if rig is not None else find_rig(template)
    seg = segmentation if segmentation is not None else segment(template, rig)
    cuts = segment_cuts(rig)
    names = template.node_names
    for name, count in seg.counts().items():
        if not count:
            between = " and ".join(repr(names[template.skin_joints[k]]) for k in cuts[name])
            raise LandmarkError(template.name, f"segment {name}", "no vertex falls in it (cut "
                                f"at joint{'s' if len(cuts[name]) > 1 else ''} {between}): "
                                "the weights or the joint roles do not give it any skin")
    posture = canonical_posture(template, rig)
    posed, posed_joints = posture.apply(template.positions, rig.positions)
    an = _Analysis(dataclasses.replace(template, positions=posed),
                   dataclasses.replace(rig, positions=posed_joints), seg)
    joint = {role: k for k, role in enumerate(JOINTS)}
    up = an.up
    prog: dict[str, object] = {}

    def at_joint(role: str) -> Level:
        return Level("joint", joint=joint[role])

    # Stature: the top of the head above the soles.
    h_all = np.where(an.rep == np.arange(an.rep.size), an.h(an.p), np.nan)   # welded only
    order = np.argsort(h_all)                                                   # nan last
    floor = Level("min", an.proxies.vertices(order[:SOLE_VERTICES]))
    stature = float(np.nanmax(h_all) - np.nanmin(h_all))
    head = np.nonzero((an.regions == REGION_ID["head"]) & ~np.isnan(h_all))[0]
    top = Level("max", an.proxies.vertices(head[np.argsort(h_all[head])[-HEAD_TOP_VERTICES:]]))
    prog["body_height"] = Height(top, floor)
    step = BAND_STEP * stature

    # The waist from the skeleton; the crotch and the back's midline from the mid-sagittal
    # section, each curve reaching well past the heights it is measured between.
    hips = 0.5 * (an.h(an.joint("thigh_l")) + an.h(an.joint("thigh_r")))
    neck_h = float(an.h(an.joint("neck")))
    waist_h = float(hips + WAIST_FRACTION * (neck_h - hips))
    waist = Level("sum", parts=(at_joint("thigh_l"), at_joint("thigh_r"), at_joint("neck")),
                  weights=(0.5 * (1 - WAIST_FRACTION), 0.5 * (1 - WAIST_FRACTION),
                           WAIST_FRACTION))
    sag, sag_pts = _sagittal(an, waist_h)
    sag_h = an.h(sag_pts)
    low = int(np.argmin(sag_h))
    crotch_h = float(sag_h[low])
    reach = CURVE_REACH * stature
    walks = [_walk(sag, sag_h, low, s, waist_h + reach) for s in (1, -1)]
    if any(w is None for w in walks):
        raise LandmarkError(an.name, "front_lower_torso", "the mid-sagittal section has no "
                                                          "curve from the crotch up to the "
                                                          "waist, front and back")
    depth = [float(sag_pts[w[np.argmax(sag_h[w] > waist_h)]] @ an.front) for w in walks]
    forward = int(np.argmax(depth))
    front_w, back_w = walks[forward], walks[1 - forward]
    idx = np.concatenate([front_w[::-1], back_w[1:]])
    crotch_ids = an.proxies.chain(sag, idx)
    crotch_home = crotch_ids[sag_h[idx] <= waist_h]
    prog["front_lower_torso"] = Curve(crotch_ids, "to_lowest", top=waist, home=crotch_home)
    prog["back_lower_torso"] = Curve(crotch_ids, "from_lowest", top=waist, home=crotch_home)
    crotch = Level("min", crotch_ids)
    spine = _walk(sag, sag_h, low, (1, -1)[1 - forward], neck_h + reach)
    if spine is None:
        raise LandmarkError(an.name, "back_length", "the mid-sagittal section has no curve up "
                                                    "the back from the waist to the neck joint")
    spine_ids = an.proxies.chain(sag, spine)
    cervicale = Level("sum", parts=(at_joint("neck"), top, floor),
                      weights=(1.0, CERVICALE_ABOVE_NECK, -CERVICALE_ABOVE_NECK))
    cervicale_h = neck_h + CERVICALE_ABOVE_NECK * stature
    prog["back_length"] = Curve(
        spine_ids, "whole", bottom=waist, top=cervicale,
        home=spine_ids[(sag_h[spine] >= waist_h) & (sag_h[spine] <= cervicale_h)])

    def tape(c: Chain) -> float:
        return an.hull(c)[0]

    # Limb girths, right side, perpendicular to the bone.
    knee, ankle, hip_j = an.joint("calf_r"), an.joint("foot_r"), an.joint("thigh_r")
    calf_dir = (ankle - knee) / np.linalg.norm(ankle - knee)
    thigh_dir = (knee - hip_j) / np.linalg.norm(knee - hip_j)
    # The leg's slices may take in the torso and the other leg: segmentation leaves some of a
    # leg's root, or of a coarse mesh's knee, in the torso, and where a body's proportions
    # move the skin it gives the inner thighs to one or the other (a slice that the other leg
    # joins fails the band's jump check or is no loop round the bone). Never an arm: a hand
    # hangs by the thigh.
    leg = _TRUNK

    def on_calf(u: float) -> np.ndarray:
        return knee + u * (ankle - knee)

    # Each ring is cut on a body by its rule's plane: perpendicular to the bone, through its
    # own centre (an extremum the deformation carries), a joint or a bone's midpoint.
    along_calf = Plane(normal=((joint["calf_r"], joint["foot_r"]),))
    prog["ankle_girth"] = an.girth(_search(an, "ankle_girth", leg, on_calf, calf_dir,
                                           *ANKLE_RANGE, lambda c: -tape(c),
                                           "the right lower leg"), along_calf)
    prog["calf_girth"] = an.girth(_search(an, "calf_girth", leg, on_calf, calf_dir,
                                          *CALF_RANGE, tape, "the right lower leg"), along_calf)
    knee_n = (calf_dir + thigh_dir) / np.linalg.norm(calf_dir + thigh_dir)
    prog["knee_girth"] = an.girth(an.need_loop(leg, knee, knee_n, "knee_girth",
                                               "the right knee joint"),
                                  Plane(at=((joint["calf_r"], 1.0),),
                                        normal=((joint["thigh_r"], joint["calf_r"]),
                                                (joint["calf_r"], joint["foot_r"]))))
    # The thigh below the crotch, at the fraction of the thigh bone where it reaches that
    # height; the rule is evaluated anew on every body.
    thigh_at = Level("sum", parts=(crotch, top, floor),
                     weights=(1.0, -THIGH_BELOW_CROTCH, THIGH_BELOW_CROTCH))
    thigh_h = crotch_h - THIGH_BELOW_CROTCH * stature
    bone = float(np.linalg.norm(knee - hip_j))
    f = (an.h(hip_j) - thigh_h) / (an.h(hip_j) - an.h(knee))
    rings, home = an.band("thigh_girth", leg, lambda u: hip_j + u * (knee - hip_j), thigh_dir,
                          f, BAND_REACH["thigh_girth"] * stature / bone, step / bone,
                          "the right thigh")
    prog["thigh_girth"] = Band(rings, thigh_at, (joint["thigh_r"], joint["calf_r"]), "girth",
                               int(rings[home]))
    shoulder, elbow, wrist = (an.joint("upper_arm_r"), an.joint("forearm_r"),
                              an.joint("hand_r"))
    arm = ("arm_r", "torso")
    prog["wrist_girth"] = an.girth(an.need_loop(
        arm, wrist, (wrist - elbow) / np.linalg.norm(wrist - elbow), "wrist_girth",
        "the right wrist joint"), Plane(at=((joint["hand_r"], 1.0),),
                                        normal=((joint["forearm_r"], joint["hand_r"]),)))
    # The upper arm's skin round the armpit moves with the chest, so on another body the
    # bone's midpoint lies a few mm up or down the skin: a band.
    bone = float(np.linalg.norm(elbow - shoulder))
    rings, home = an.band("upper_arm_girth", arm, lambda u: shoulder + u * (elbow - shoulder),
                          (elbow - shoulder) / bone, UPPER_ARM_AT,
                          BAND_REACH["upper_arm_girth"] * stature / bone, step / bone,
                          "the right upper arm")
    prog["upper_arm_girth"] = Band(rings, UPPER_ARM_AT, (joint["upper_arm_r"],
                                                         joint["forearm_r"]), "girth",
                                   int(rings[home]))

    # Torso girths, horizontal, at levels set from the crotch, the waist and the shoulders.
    def torso_band(key: str, regions: tuple[str, ...], at: Level, level: float, where: str
                   ) -> tuple[np.ndarray, int]:
        return an.band(key, regions, an.axis_point, up, level, BAND_REACH[key] * stature,
                       step, where)

    hip_at = Level("sum", parts=(crotch, waist), weights=(1.0 - HIP_FRACTION, HIP_FRACTION))
    rings, home = torso_band("hip_girth", _TRUNK, hip_at,
                             crotch_h + HIP_FRACTION * (waist_h - crotch_h), "the hips")
    prog["hip_girth"] = Band(rings, hip_at, None, "girth", int(rings[home]))
    rings, home = torso_band("waist_girth", _TRUNK, waist, waist_h, "the waist")
    prog["waist_girth"] = Band(rings, waist, None, "girth", int(rings[home]))
    chest_at = Level("sum", parts=(waist, at_joint("neck")),
                     weights=(1.0 - CHEST_FRACTION, CHEST_FRACTION))
    rings, home = torso_band("chest_girth", _CHEST, chest_at,
                             waist_h + CHEST_FRACTION * (neck_h - waist_h), "the chest")
    prog["chest_girth"] = Band(rings, chest_at, None, "girth", int(rings[home]))
    prog["chest_width"] = Band(rings, chest_at, None, "breadth", int(rings[home]))

    # Lengths: the joints' own distances and heights, and bony landmarks a fraction of stature
    # from them (the acromions: ANSUR's biacromial breadth and acromion-radiale length).
    prog["back_width"] = Sum((Distance(joint["upper_arm_l"], joint["upper_arm_r"]),
                              prog["body_height"]), weights=(1.0, 2.0 * ACROMION_OUTSIDE_SHOULDER))
    prog["inside_leg"] = Height(crotch, floor)
    prog["waist_knee_length"] = Height(waist, at_joint("calf_r"))
    prog["waist_height"] = Height(waist, floor)
    prog["upper_arm_length"] = Sum((Distance(joint["upper_arm_r"], joint["forearm_r"]),
                                    prog["body_height"]), weights=(1.0, ACROMION_ABOVE_SHOULDER))
    prog["forearm_length"] = Distance(joint["forearm_r"], joint["hand_r"])
    prog["scye_length"] = Height(at_joint("neck"), at_joint("spine_top"))
    return _measurer(an, template, rig, posture, [prog[k] for k in KEYS])
