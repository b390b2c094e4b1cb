"""The 21 body measurements of the paper's Table 1, found on a template once (§3.5.1).

`analyse(template)` slices the bind-pose mesh with planes placed from the rig (`crowd.rig`) and
restricted to the body regions of the segmentation (`crowd.segmentation`), keeps each slice as
edge proxies (v_i, v_j, r) and returns a `crowd.measure.Measurer` that measures any deformed
copy of the template from those proxies alone, vectorised over thousands of bodies.

Slices: a plane's intersection with the mesh is walked into ordered chains of cut edges
(`section`). Only triangles whose three vertices lie in the landmark's regions take part (the
right leg for the calf, the torso and legs for the hip, never an arm), and of what is left only
the closed loop around the bone is kept: the one whose polygon, in the plane, encloses the point
where the bone (or, for the torso, the pelvis-to-neck axis) meets the plane. Vertices at one
position (UV or normal seams) are welded first, so seams never break a loop.

Where the planes go. Table 1 places slices at joints and at fractions of bones, and its lengths
are differences of joint coordinates that assume a vertical limb. Where ANSUR II (Gordon et al.
2014, whose variables each landmark is tied to) or ISO 7250 defines a measurement differently,
that definition is used, and `LANDMARKS` says so per landmark:

- limb girths are perpendicular to the bone; the calf is the maximum and the ankle the minimum
  over a range of the lower leg (ANSUR), the thigh is at the gluteal furrow, just below the
  crotch (ANSUR), the wrist at the wrist joint and the knee at the knee joint (Table 1), the
  upper arm at mid-length (ANSUR's biceps level; ANSUR tapes it flexed, a mannequin's is not);
- torso girths are horizontal (perpendicular to the body's up): the hip at the greatest
  backward protrusion of the buttocks, the chest at the bust point (greatest forward
  protrusion), the waist at the omphalion; a mesh shows no navel reliably, so its level is
  estimated from the skeleton (`WAIST_FRACTION`);
- heights (stature, crotch, waist) are vertical in the bind pose, from the soles; the arm
  lengths are Table 1's joints without its vertical arm: the forearm from elbow joint to wrist
  joint along the bone, the upper arm from the acromion, as ANSUR tapes it with the arm
  hanging: the acromion's height above the shoulder joint plus the joint-to-joint length;
- the acromion is a bony point that a mesh does not show, so it is placed from the shoulder
  joint, over the humeral head (`ACROMION_ABOVE_SHOULDER`, `ACROMION_OUTSIDE_SHOULDER`), the
  same on every body and in every posture. The back width is the biacromial breadth Table 2
  ties it to. (Table 1's back width, the torso's back half at mid-scye, read 2.3 SD short of
  the survey means on the mannequins built from them, and the top of the segmentation's
  shoulder seam, tried as the acromion, sits 52-59 mm over the mannequins' shoulder joints,
  1.0-1.4 SD long on the upper arm, and inside the joints on the MakeHuman rigs: fitted to
  typical people, both made every body's shoulders broader and its upper arms shorter);
- the crotch and back curves lie in the mid-sagittal plane and end where the waist (and, for
  the back, the neck joint's) level cuts them. They follow the midline's skin: where a tape
  would bridge the gluteal cleft (2-3 cm deep on the bodies here) the curve dips into it, and
  the curve is split at its lowest point, where ANSUR's crotch point need not lie.

Three landmarks measure what ANSUR measured, but not as ANSUR did, by an amount a mesh cannot
tell (`Landmark.relative`). The crotch curves: the cleft, and the split (the mannequins, built
to the survey's means, read the posterior length 2.6-3.6 SD short, and the templates here
split the curve 44-56% of the way back where ANSUR's means split it 55-57%). The chest width:
the full breadth of the chest's section, where ANSUR's caliper, with the arms hanging, stops
short of it (the survey's mean breadth, depth and girth fit no convex section: the girth is
92-98% of the perimeter of their rectangle; the mannequins read 2.9-4.6 SD wide). Survey
values become a template's targets there as ratios to the survey's mean (for the crotch
curves, of what they add to the crotch-to-waist rise; `crowd.anthropometry.to_template`), so
that fitting a typical person keeps the template's seat and chest, instead of doubling the
one and making the other narrow and deep.

Levels and offsets scale with the body (fractions of stature or of bones), so a template
scaled by k is sliced at the scaled places and measures exactly k times as much.

Table 1 measures the right side; so does this. Units: the template's metres in, millimetres
out, as ANSUR reports them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .errors import CrowdError
from .measure import (
    Breadth,
    Curve,
    Distance,
    Girth,
    Height,
    Landmark,
    Level,
    Measurer,
    Sum,
    hull_perimeter_xy,
    plane_coordinates,
)
from .mesh import weld_map
from .rig import Rig, find_rig
from .segmentation import REGION_ID, Segmentation, segment
from .template import Template

# ANSUR II's mean omphalion sits this fraction of the way from the hip joints up to the neck
# joint, taking the hip joint at trochanterion - 12 mm and the neck joint at cervicale - 15 mm:
# 0.268 for women, 0.273 for men (means of the public ANSUR II data).
WAIST_FRACTION = 0.27
# Offsets as fractions of stature, so that a scaled body is sliced at scaled places:
THIGH_BELOW_CROTCH = 0.018   # ANSUR's thigh girth is at the gluteal furrow (30 mm at 1.63 m)
HIP_ABOVE_CROTCH = 0.012     # the hip level is searched from here up to the waist (20 mm)
ANKLE_RANGE = (0.60, 0.90)   # fraction of knee -> ankle searched for the minimum (ankle girth)
CALF_RANGE = (0.15, 0.60)    # ... and for the maximum (calf girth)
# Fraction of waist -> shoulder joint height searched for the bust point: not from the waist
# itself, or a belly that sticks out further than the bust would be taken for it. (ANSUR II
# means: the chest height is 0.60 (women) and 0.67 (men) of the way.)
CHEST_RANGE = (0.35, 0.90)
UPPER_ARM_AT = 0.5           # fraction of shoulder -> elbow where the upper arm is taped
# The acromion, from the shoulder joint's centre, as fractions of stature: 35 mm above and
# 30 mm outside it at 1.67 m, over the humeral head. The mannequins are built so (from
# ANSUR's acromial height and biacromial breadth), and the MakeHuman rigs' shoulder joints
# give adult biacromial breadths with it too (364 and 435 mm).
ACROMION_ABOVE_SHOULDER = 0.021
ACROMION_OUTSIDE_SHOULDER = 0.018
SCAN_STEPS = 16              # candidate planes per searched level; then as many again, finer
# Stature's ends: the highest of this many head vertices, the lowest of this many vertices
# (the soles). A deformation that keeps the body upright keeps its extremes among them.
HEAD_TOP_VERTICES = 24
SOLE_VERTICES = 48
ANCHOR_REACH = 1.5           # anchor vertices lie within this x the nearest vertex's distance ...
ANCHOR_MIN_VERTICES = 24     # ... or are the nearest this many, whichever reaches further
ANCHOR_DIRECTIONS = 32       # and one is taken per direction round the joint

LANDMARKS: tuple[Landmark, ...] = (
    Landmark("ankle_girth", 1, "G", "anklecircumference", "06",
             "minimum girth perpendicular to the lower leg over 60-90% of knee to ankle (ANSUR: "
             "least girth just above the malleoli; Table 1: at the ankle joint)"),
    Landmark("calf_girth", 2, "G", "calfcircumference", "29",
             "maximum girth perpendicular to the lower leg over 15-60% of knee to ankle (ANSUR: "
             "maximum; Table 1: 1/3 of knee to ankle)"),
    Landmark("knee_girth", 3, "G", None, "72",
             "girth at the knee joint, perpendicular to the mean of the thigh and calf axes "
             "(Table 1); ANSUR II has no knee circumference"),
    Landmark("thigh_girth", 4, "G", "thighcircumference", "104",
             "girth perpendicular to the thigh through its axis 1.8% of stature (30 mm) below "
             "the crotch (ANSUR: gluteal furrow; Table 1: 1/4 of hip to knee)"),
    Landmark("wrist_girth", 5, "G", "wristcircumference", "127",
             "girth perpendicular to the forearm at the wrist joint (Table 1; ANSUR: at the "
             "stylion)"),
    Landmark("upper_arm_girth", 6, "G", "bicepscircumferenceflexed", "12",
             "girth perpendicular to the upper arm at mid-length (ANSUR: biceps level, flexed; "
             "Table 1: 1/4 of shoulder to elbow)"),
    Landmark("hip_girth", 7, "G", "buttockcircumference", "24",
             "horizontal girth at the greatest backward protrusion of the buttocks, searched "
             "from 1.2% of stature (20 mm) above the crotch to the waist (ANSUR)"),
    Landmark("waist_girth", 8, "G", "waistcircumference", "114",
             "horizontal girth at the omphalion level, estimated 27% of the way from the hip "
             "joints to the neck joint (ANSUR II: at the omphalion)"),
    Landmark("front_lower_torso", 9, "OG",
             "crotchlengthomphalion - crotchlengthposterioromphalion", "40-43",
             "surface length in the mid-sagittal plane from the waist level in front down to "
             "the crotch point (the curve's lowest point; ANSUR's split may lie elsewhere: "
             "relative)", relative=True),
    Landmark("back_lower_torso", 10, "OG", "crotchlengthposterioromphalion", "43",
             "surface length in the mid-sagittal plane from the crotch point up to the waist "
             "level at the back (into the gluteal cleft, which a tape would bridge: relative)",
             relative=True),
    Landmark("chest_girth", 11, "G", "chestcircumference", "34",
             "horizontal girth at the bust point, the torso's greatest forward protrusion over "
             "35-90% of the way from the waist up to the shoulder joints (ANSUR)"),
    Landmark("back_width", 12, "L", "biacromialbreadth", "11",
             "distance between the acromions, each taken 1.8% of stature (30 mm) outside its "
             "shoulder joint (ANSUR: biacromial breadth, as Table 2 ties it; Table 1: the "
             "width of the back half of the torso between the top spine and neck joints)"),
    Landmark("chest_width", 13, "L", "chestbreadth", "33",
             "left-right extent of the torso at the chest girth's level (ANSUR: chest breadth "
             "at the bust point, between the hanging arms; Table 1 uses the upper chest)",
             relative=True),
    Landmark("inside_leg", 14, "L", "crotchheight", "39",
             "height of the crotch point above the soles (ANSUR crotch height)"),
    Landmark("waist_knee_length", 15, "L", "waistheightomphalion - kneeheightmidpatella",
             "119-73", "height of the waist level above the knee joint (ANSUR's midpatella is "
             "taken at the knee joint)"),
    Landmark("waist_height", 16, "L", "waistheightomphalion", "119",
             "height of the waist level above the soles"),
    Landmark("back_length", 17, "L", "waistbacklength", "111",
             "surface length along the back's midline from the waist level up to the neck "
             "joint's level (ANSUR: cervicale to waist; Table 1: neck to spine joint)"),
    Landmark("upper_arm_length", 18, "L", "acromionradialelength", "92",
             "acromion to the elbow joint with the arm hanging: the acromion's height above the "
             "shoulder joint, 2.1% of stature (35 mm), plus the joint-to-joint length (ANSUR: "
             "acromion to radiale; Table 1: shoulder to elbow joint)"),
    Landmark("forearm_length", 19, "L", "radialestylionlength", "88",
             "elbow joint to wrist joint along the bone"),
    Landmark("scye_length", 20, "L", None, "90",
             "vertical distance from the top spine joint (where the arms branch) to the neck "
             "joint (Table 1); ANSUR II has no scye depth"),
    Landmark("body_height", 21, "L", "stature", "100",
             "top of the head above the soles, vertically"),
)
KEYS = tuple(lm.key for lm in LANDMARKS)
# Joints measured through anchors ('spine_top': the top spine joint, where the arms branch).
ANCHORS = ("head", "neck", "spine_top", "foot_l", "foot_r", "thigh_l", "thigh_r",
           "upper_arm_l", "upper_arm_r", "calf_r", "forearm_r", "hand_r")
# Regions an anchor's vertices may come from (a hanging hand never lends vertices to a hip).
_ANCHOR_REGIONS = {
    "head": ("head", "torso"), "neck": ("head", "torso"), "spine_top": ("torso",),
    "foot_l": ("leg_l",),
    "foot_r": ("leg_r",), "thigh_l": ("leg_l", "torso"), "thigh_r": ("leg_r", "torso"),
    "upper_arm_l": ("arm_l", "torso"), "upper_arm_r": ("arm_r", "torso"),
    "calf_r": ("leg_r",), "forearm_r": ("arm_r",), "hand_r": ("arm_r",),
}
_TRUNK = ("torso", "leg_l", "leg_r")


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
    """Collects the proxy points, cut points and anchors, then freezes them into arrays."""

    def __init__(self) -> None:
        self.ij: list[np.ndarray] = []
        self.r: list[np.ndarray] = []
        self.count = 0
        self.cuts: list[tuple[int, int, float]] = []
        self.anchors: list[tuple[np.ndarray, np.ndarray]] = []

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

    def cut(self, a: int, b: int, s: float) -> int:
        """A point at fraction s from edge point a to edge point b; returns its id, which
        counts after every edge point (fixed up in `measurer`)."""
        self.cuts.append((int(a), int(b), float(s)))
        return -len(self.cuts)                                    # placeholder: cut k is -k-1

    def anchor(self, index: np.ndarray, weight: np.ndarray) -> None:
        self.anchors.append((np.asarray(index, dtype=np.int64), np.asarray(weight)))


def _affine_weights(points: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(K,) weights w, sum 1, with sum w_k points_k = target, nearest to uniform (min-norm
    correction of 1/K): w = 1/K + A^T (A A^T)^-1 (b - A 1/K), A = [points^T; 1]."""
    k = points.shape[0]
    a = np.vstack([points.T, np.ones(k)])                         # (4, K)
    w0 = np.full(k, 1.0 / k)
    rhs = np.append(target, 1.0) - a @ w0
    return w0 + a.T @ np.linalg.solve(a @ a.T, rhs)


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

    def girth(self, c: Chain) -> Girth:
        _, on = self.hull(c)
        return Girth(self.proxies.chain(c), on)

    def axis_point(self, level: float) -> np.ndarray:
        """Where the pelvis-to-neck axis reaches height `level`."""
        a, b = self.joint("pelvis"), self.joint("neck")
        return a + (b - a) * (level - self.h(a)) / (self.h(b) - self.h(a))

    def anchor(self, role: str) -> None:
        """Joint `role` as an affine combination of welded vertices round it: of the vertices
        within ANCHOR_REACH x the nearest one's distance, the one lying most nearly in each of
        ANCHOR_DIRECTIONS directions from the joint. Vertices on every side keep the weights
        near uniform (1 / count), so a deformed surface moves the anchor as it moves the joint's
        surroundings, without the leverage of an extrapolation."""
        j = self.joint(role)
        regions = _ANCHOR_REGIONS[role]
        cand = np.nonzero(np.isin(self.regions, [REGION_ID[r] for r in regions])
                          & (self.rep == np.arange(self.rep.size)))[0]
        if cand.size < 4:
            raise LandmarkError(self.name, f"{role} joint", f"{cand.size} vertices in regions "
                                f"{', '.join(regions)}; an anchor needs 4 round the joint")
        off = self.p[cand] - j
        d = np.linalg.norm(off, axis=1)
        m = min(ANCHOR_MIN_VERTICES, cand.size) - 1
        near = d <= max(ANCHOR_REACH * d.min(), np.partition(d, m)[m])
        cand, off, d = cand[near], off[near], d[near]
        k = np.arange(ANCHOR_DIRECTIONS) + 0.5                        # Fibonacci sphere
        z = 1.0 - 2.0 * k / ANCHOR_DIRECTIONS
        phi = np.pi * (3.0 - np.sqrt(5.0)) * k
        dirs = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z],
                        axis=1)
        idx = cand[np.unique(np.argmax((off / d[:, None]) @ dirs.T, axis=0))]
        spread = np.linalg.svd(self.p[idx] - self.p[idx].mean(axis=0), compute_uv=False)
        if idx.size < 4 or spread[-1] <= 1e-6 * spread[0]:
            raise LandmarkError(self.name, f"{role} joint", "the vertices round the joint are "
                                "coplanar; they cannot place it")
        self.proxies.anchor(idx, _affine_weights(self.p[idx], j))


def _crossings(chain: Chain, pts: np.ndarray, heights: np.ndarray, level: float
               ) -> list[tuple[int, float]]:
    """Where a chain crosses height `level`: (segment k, fraction s from point k to point
    k + 1) for each of its segments (the closing one too, for a loop) that straddles it."""
    a = heights - level
    b = np.roll(a, -1)
    k = np.nonzero((a < 0) != (b < 0))[0]
    if not chain.closed:
        k = k[k < pts.shape[0] - 1]
    return [(int(i), float(a[i] / (a[i] - b[i]))) for i in k]


def _between(n: int, c0: int, c1: int, closed: bool) -> np.ndarray | None:
    """Point indices after segment c0 up to the start of segment c1, walking forward: the
    points between crossings on those segments; None where an open chain would wrap."""
    if c1 > c0:
        return np.arange(c0 + 1, c1 + 1)
    if not closed:
        return None
    return np.concatenate([np.arange(c0 + 1, n), np.arange(0, c1 + 1)])


def _curve(an: _Analysis, chain: Chain, pts: np.ndarray, c0: tuple[int, float],
           c1: tuple[int, float], inside) -> np.ndarray | None:
    """Proxy ids of the curve along `chain` from crossing c0 to crossing c1 (cut point, chain
    points, cut point), taking whichever way round has every chain point in it satisfy
    inside(points (K, 3)) -> (K,) bool; None when neither does."""
    n = pts.shape[0]
    for a, b, forward in ((c0, c1, True), (c1, c0, False)):
        idx = _between(n, a[0], b[0], chain.closed)
        if idx is None or not idx.size or not inside(pts[idx]).all():
            continue
        ids = an.proxies.chain(chain, idx)

        def cut_at(c: tuple[int, float]) -> int:
            pa, pb = an.proxies.chain(chain, np.array([c[0], (c[0] + 1) % n]))
            return an.proxies.cut(pa, pb, c[1])

        ids = np.concatenate([[cut_at(a)], ids, [cut_at(b)]])
        return ids if forward else ids[::-1]
    return None


def _sagittal(an: _Analysis, waist: float) -> tuple[Chain, np.ndarray]:
    """The mid-sagittal section of the trunk and head (the plane through the pelvis joint
    normal to the body's left): its longest chain crossing the waist level at least twice."""
    best = None
    for c in an.chains(_TRUNK + ("head",), an.joint("pelvis"), an.left, "front_lower_torso"):
        pts = c.points(an.p)
        if len(_crossings(c, pts, an.h(pts), waist)) >= 2 and (
                best is None or c.i.size > best[0].i.size):
            best = (c, pts)
    if best is None:
        raise LandmarkError(an.name, "front_lower_torso", "the mid-sagittal section does not "
                                                          "cross the waist level twice")
    return best


def _measurer(an: _Analysis, template: Template, programs: list) -> Measurer:
    """Freeze the proxies: rows into the used vertices, cut placeholders after the edges."""
    px = an.proxies
    ij = np.concatenate(px.ij)
    e = ij.shape[0]

    def fix(ids: np.ndarray) -> np.ndarray:
        ids = np.asarray(ids, dtype=np.int64)
        return np.where(ids < 0, e - ids - 1, ids)

    def fixed(prog):
        if isinstance(prog, Sum):
            return replace(prog, parts=tuple(fixed(p) for p in prog.parts))
        if isinstance(prog, Height):
            return Height(*(replace(lv, points=fix(lv.points)) for lv in (prog.top, prog.bottom)))
        if hasattr(prog, "points"):
            return replace(prog, points=fix(prog.points))
        return prog

    cut_ab = np.array([c[:2] for c in px.cuts], dtype=np.int64).reshape(-1, 2)
    cut_s = np.array([c[2] for c in px.cuts], dtype=np.float64)
    width = max(a[0].size for a in px.anchors)
    a_idx = np.zeros((len(px.anchors), width), dtype=np.int64)
    a_w = np.zeros((len(px.anchors), width))
    for k, (idx, w) in enumerate(px.anchors):
        a_idx[k], a_w[k, :w.size] = idx[0], w                      # padding: weight 0
        a_idx[k, :idx.size] = idx
    vertices, inv = np.unique(np.concatenate([ij.ravel(), a_idx.ravel()]), return_inverse=True)
    m = Measurer(template=an.name, num_vertices=int(an.p.shape[0]), landmarks=LANDMARKS,
                 programs=tuple(fixed(p) for p in programs), vertices=vertices,
                 edge_ij=inv[:ij.size].reshape(-1, 2), edge_r=np.concatenate(px.r),
                 cut_ab=cut_ab, cut_s=cut_s, anchor_index=inv[ij.size:].reshape(a_idx.shape),
                 anchor_weight=a_w, anchor_names=ANCHORS)
    m.values = m.measure(template.positions.astype(np.float64))
    return m


def analyse(template: Template, rig: Rig | None = None,
            segmentation: Segmentation | None = None) -> Measurer:
    """Find the 21 landmarks of Table 1 on `template` and return their Measurer.

    rig, segmentation : found with `crowd.rig.find_rig` / `crowd.segmentation.segment` when
        None (pass them when you have them: both are deterministic functions of the template).
    Raises LandmarkError naming the template and the landmark that cannot be placed.
    """
    rig = rig if rig is not None else find_rig(template)
    seg = segmentation if segmentation is not None else segment(template, rig)
    an = _Analysis(template, rig, seg)
    for role in ANCHORS:
        an.anchor(role)
    anchor = {role: k for k, role in enumerate(ANCHORS)}
    up = an.up
    prog: dict[str, object] = {}

    # Levels: the waist from the skeleton, the crotch from the mid-sagittal section.
    hips = 0.5 * (an.h(an.joint("thigh_l")) + an.h(an.joint("thigh_r")))
    neck_h = an.h(an.joint("neck"))
    waist = hips + WAIST_FRACTION * (neck_h - hips)
    sag, sag_pts = _sagittal(an, waist)
    sag_h = an.h(sag_pts)
    crotch = float(sag_h.min())
    h_all = np.where(an.rep == np.arange(an.rep.size), an.h(an.p), np.nan)   # welded only
    order = np.argsort(h_all)                                                   # nan last
    floor = Level("min", an.proxies.vertices(order[:SOLE_VERTICES]))
    stature = float(np.nanmax(h_all) - np.nanmin(h_all))
    head = np.nonzero((an.regions == REGION_ID["head"]) & ~np.isnan(h_all))[0]
    top = head[np.argsort(h_all[head])[-HEAD_TOP_VERTICES:]]

    def tape(c: Chain) -> float:
        return an.hull(c)[0]

    def search(key: str, regions, origin_at, normal, lo: float, hi: float, score, where: str
               ) -> Chain:
        """The loop scoring highest over planes at parameters lo..hi (origin_at(u) -> (3,)),
        searched on SCAN_STEPS planes and then as many again round the best."""
        def best_of(us: np.ndarray) -> tuple[Chain | None, float, float]:
            best, best_s, best_u = None, -np.inf, float(us[0])
            for u in us:
                c = an.loop(regions, origin_at(u), normal, key)
                if c is not None and score(c) > best_s:
                    best, best_s, best_u = c, score(c), float(u)
            return best, best_s, best_u

        step = (hi - lo) / (SCAN_STEPS - 1)
        best, _, u = best_of(np.linspace(lo, hi, SCAN_STEPS))
        if best is None:
            raise LandmarkError(an.name, key, f"no closed slice loop round {where} (regions "
                                              f"{', '.join(regions)})")
        fine = best_of(np.linspace(max(lo, u - step), min(hi, u + step), SCAN_STEPS))[0]
        return fine if fine is not None else best

    # Limb girths, right side, perpendicular to the bone.
    knee, ankle, hip_j = an.joint("calf_r"), an.joint("foot_r"), an.joint("thigh_r")
    calf_dir = (ankle - knee) / np.linalg.norm(ankle - knee)
    thigh_dir = (knee - hip_j) / np.linalg.norm(knee - hip_j)
    # A limb's region with the torso: segmentation may leave a few vertices of a limb's root,
    # or of a coarse mesh's knee, in the torso; never the other limbs or the head.
    leg = ("leg_r", "torso")

    def on_calf(u: float) -> np.ndarray:
        return knee + u * (ankle - knee)

    prog["ankle_girth"] = an.girth(search("ankle_girth", leg, on_calf, calf_dir, *ANKLE_RANGE,
                                          lambda c: -tape(c), "the right lower leg"))
    prog["calf_girth"] = an.girth(search("calf_girth", leg, on_calf, calf_dir, *CALF_RANGE,
                                         tape, "the right lower leg"))
    knee_n = (calf_dir + thigh_dir) / np.linalg.norm(calf_dir + thigh_dir)
    prog["knee_girth"] = an.girth(an.need_loop(leg, knee, knee_n, "knee_girth",
                                               "the right knee joint"))
    thigh_level = crotch - THIGH_BELOW_CROTCH * stature
    f = (an.h(hip_j) - thigh_level) / (an.h(hip_j) - an.h(knee))
    prog["thigh_girth"] = an.girth(an.need_loop(leg, hip_j + f * (knee - hip_j), thigh_dir,
                                                "thigh_girth", "the right thigh"))
    shoulder, elbow, wrist = (an.joint("upper_arm_r"), an.joint("forearm_r"),
                              an.joint("hand_r"))
    arm = ("arm_r", "torso")
    prog["wrist_girth"] = an.girth(an.need_loop(
        arm, wrist, (wrist - elbow) / np.linalg.norm(wrist - elbow), "wrist_girth",
        "the right wrist joint"))
    prog["upper_arm_girth"] = an.girth(an.need_loop(
        arm, shoulder + UPPER_ARM_AT * (elbow - shoulder),
        (elbow - shoulder) / np.linalg.norm(elbow - shoulder), "upper_arm_girth",
        "the right upper arm"))

    # Torso girths, horizontal.
    def front_of(c: Chain) -> np.ndarray:
        return c.points(an.p) @ an.front

    hip = search("hip_girth", _TRUNK, an.axis_point, up, crotch + HIP_ABOVE_CROTCH * stature,
                 waist, lambda c: -front_of(c).min(), "the hips")
    prog["hip_girth"] = an.girth(hip)
    prog["waist_girth"] = an.girth(an.need_loop(_TRUNK, an.axis_point(waist), up,
                                                "waist_girth", "the waist"))
    rise = float(an.h(shoulder)) - waist
    chest = an.girth(search("chest_girth", _TRUNK, an.axis_point, up,
                            waist + CHEST_RANGE[0] * rise, waist + CHEST_RANGE[1] * rise,
                            lambda c: front_of(c).max(), "the chest"))
    prog["chest_girth"] = chest
    prog["chest_width"] = Breadth(chest.points)

    # Back width as ANSUR's biacromial breadth: the shoulder joints' distance plus the
    # acromions' reach outside them (a fraction of stature, so a scaled body scales).
    prog["body_height"] = Height(Level("max", an.proxies.vertices(top)), floor)
    prog["back_width"] = Sum((Distance(anchor["upper_arm_l"], anchor["upper_arm_r"]),
                              prog["body_height"]), weights=(1.0, 2.0 * ACROMION_OUTSIDE_SHOULDER))

    # The mid-sagittal curves: the crotch curve from the waist in front to the waist behind
    # (split at its lowest point), and the back's midline from the waist up to the neck joint.
    n = sag_pts.shape[0]
    crossing = _crossings(sag, sag_pts, sag_h, waist)
    depth = [float(((1 - s) * sag_pts[k] + s * sag_pts[(k + 1) % n]) @ an.front)
             for k, s in crossing]
    front_c, back_c = crossing[int(np.argmax(depth))], crossing[int(np.argmin(depth))]
    crotch_curve = _curve(an, sag, sag_pts, front_c, back_c, lambda q: an.h(q) < waist)
    if crotch_curve is None:
        raise LandmarkError(an.name, "front_lower_torso", "the mid-sagittal section has no "
                                                          "curve under the waist, front to back")
    prog["front_lower_torso"] = Curve(crotch_curve, "to_lowest")
    prog["back_lower_torso"] = Curve(crotch_curve, "from_lowest")
    for c1 in _crossings(sag, sag_pts, sag_h, neck_h):
        spine = _curve(an, sag, sag_pts, back_c, c1,
                       lambda q: (an.h(q) > waist) & (an.h(q) < neck_h))
        if spine is not None:
            prog["back_length"] = Curve(spine)
            break
    else:
        raise LandmarkError(an.name, "back_length", "the mid-sagittal section has no curve up "
                                                    "the back from the waist to the neck joint")

    # Lengths.
    waist_level = Level("mean", prog["waist_girth"].points)
    prog["inside_leg"] = Height(Level("min", crotch_curve), floor)
    prog["waist_knee_length"] = Height(waist_level, Level("anchor", anchor=anchor["calf_r"]))
    prog["waist_height"] = Height(waist_level, floor)
    prog["upper_arm_length"] = Sum((Distance(anchor["upper_arm_r"], anchor["forearm_r"]),
                                    prog["body_height"]), weights=(1.0, ACROMION_ABOVE_SHOULDER))
    prog["forearm_length"] = Distance(anchor["forearm_r"], anchor["hand_r"])
    prog["scye_length"] = Height(Level("anchor", anchor=anchor["neck"]),
                                 Level("anchor", anchor=anchor["spine_top"]))
    return _measurer(an, template, [prog[k] for k in KEYS])
