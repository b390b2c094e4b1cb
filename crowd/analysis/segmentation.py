"""Mesh segmentation in the joints' LCS (paper §3.2.3-3.2.5): one segment id per vertex.

Entry points: `segment(template, rig=None)` -> Segmentation (labels (V,) into SEGMENTS,
regions (V,) into REGIONS, the joint that took each vertex, the T-posture positions);
`segment_cuts(rig)` (the joints each segment is cut between); `t_posture`. Where the cuts go
and why: `docs/analysis.md`. The segment names are fixed (SEGMENTS) whatever the rig.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..mesh import weld_map
from ..template import Template
from ..transforms import quat_from_axis_angle, quat_to_matrix
from .rig import SIDES, Rig, find_rig

SEGMENTS = ("head", "neck", "chest", "abdomen", "pelvis",
            "upper_arm_l", "forearm_l", "hand_l", "upper_arm_r", "forearm_r", "hand_r",
            "thigh_l", "calf_l", "foot_l", "thigh_r", "calf_r", "foot_r")
REGIONS = ("head", "arm_l", "arm_r", "leg_l", "leg_r", "torso")
SEGMENT_ID = {name: i for i, name in enumerate(SEGMENTS)}
REGION_ID = {name: i for i, name in enumerate(REGIONS)}

MAJOR_WEIGHT = 0.5  # a vertex follows a limb when the limb's joints hold at least this weight
# A limb's weight below this on a vertex is taken for a painting defect (§3.2.1): it does not
# drag the vertex along when the arms are raised to the T posture (a 5 % defect on a foot
# would move it ~6 cm as the arm turns 45° about a shoulder 1.5 m away).
DEFECT_WEIGHT = 0.1
ARM_CUT_DEG = 45.0  # degrees the arm-cut plane leans from the arm's normal towards the head


@dataclass
class Segmentation:
    """Which body segment each vertex belongs to.

    labels : (V,) uint8 index into SEGMENTS.
    regions : (V,) uint8 index into REGIONS (the main region a segment was cut from).
    joint : (V,) int32 skin joint of the chain joint that took the vertex (pelvis, spine_k,
        neck, head, upper_arm, forearm, hand, thigh, calf or foot).
    t_pose : (V, 3) float64 the vertices in the T posture (`t_posture`), where everything but
        the arms' own segments was cut.
    """

    labels: np.ndarray
    regions: np.ndarray
    joint: np.ndarray
    t_pose: np.ndarray

    def counts(self) -> dict[str, int]:
        """Segment name -> vertex count, in SEGMENTS order (zero counts included)."""
        n = np.bincount(self.labels, minlength=len(SEGMENTS))
        return {name: int(c) for name, c in zip(SEGMENTS, n, strict=True)}

    def mask(self, segment: str) -> np.ndarray:
        """(V,) bool vertices of `segment` (a SEGMENTS name); KeyError listing them otherwise."""
        if segment not in SEGMENT_ID:
            raise KeyError(f"no segment {segment!r}; segments: {', '.join(SEGMENTS)}")
        return self.labels == SEGMENT_ID[segment]


def _chains(rig: Rig) -> dict[str, list[tuple[str, int]]]:
    """Region -> its chain of (segment name, skin joint), root first."""
    spine = rig.spine
    torso = [("pelvis", rig.roles["pelvis"])]
    torso += [("chest" if i == len(spine) - 1 else "abdomen", k) for i, k in enumerate(spine)]
    torso.append(("neck", rig.roles["neck"]))
    out = {"head": [("head", rig.roles["head"])], "torso": torso}
    for s in SIDES:
        out[f"arm_{s}"] = [(f"{r}_{s}", rig.roles[f"{r}_{s}"])
                           for r in ("upper_arm", "forearm", "hand")]
        out[f"leg_{s}"] = [(f"{r}_{s}", rig.roles[f"{r}_{s}"]) for r in ("thigh", "calf", "foot")]
    return out


def segment_cuts(rig: Rig) -> dict[str, tuple[int, ...]]:
    """Segment name -> the skin joints it is cut between: its own joint's cut, and the next
    joint of its chain's (a chain's leaf segment, and the head, have only their own)."""
    out = {}
    for chain in _chains(rig).values():
        for i, (name, k) in enumerate(chain):
            out[name] = (k,) + ((chain[i + 1][1],) if i + 1 < len(chain) else ())
    return out


def chain_owners(rig: Rig, chain_joints: list[int]) -> np.ndarray:
    """(J,) int64 position in `chain_joints` of each skin joint's nearest ancestor-or-self in
    it (a finger's is its hand, a toe's its foot, a clavicle's the chest); joints with none
    (a root above the pelvis) get the pelvis's."""
    where = {k: i for i, k in enumerate(chain_joints)}
    out = np.zeros(len(rig.parents), dtype=np.int64)
    for j in range(len(rig.parents)):
        k = j
        while k >= 0 and k not in where:
            k = int(rig.parents[k])
        out[j] = where[k] if k >= 0 else where[rig.roles["pelvis"]]
    return out


def _beyond_cut(rig: Rig, parent: int, k: int, points: np.ndarray) -> np.ndarray:
    """(P,) bool: points past the cut between chain joint `parent`'s bone and joint k's.

    The cut goes through joint k. Where the two bones are in line it is the plane x = |bone|
    of the parent's LCS (the paper's filter); where they meet at an angle, both bones' own
    planes would leave a wedge unclaimed on one side and claimed twice on the other, so the cut
    is the plane halfway between them (a mitre) and the neighbours share one boundary. The
    pelvis's bone counts as the body's up: its joint may lie off the body (a root behind the
    hips), and its bone to the spine then leans by anything.
    """
    below = rig.up if parent == rig.roles["pelvis"] else rig.lcs[parent][0, :3]
    normal = below + rig.lcs[k][0, :3]  # sum of the two unit axes
    return (points - rig.positions[k]) @ normal >= 0.0


def _subtree_weight(template: Template, rig: Rig, root: int) -> np.ndarray:
    """(V,) float64 weight each vertex gives skin joint `root` and its descendants, zero where
    that is a defect (below DEFECT_WEIGHT)."""
    inside = np.zeros(len(rig.parents), dtype=bool)
    inside[root] = True
    for _ in range(len(rig.parents)):  # parents may come after children in skin order
        grown = inside | ((rig.parents >= 0) & inside[np.maximum(rig.parents, 0)])
        if np.array_equal(grown, inside):
            break
        inside = grown
    w = (template.weights * inside[template.joints]).sum(axis=1).astype(np.float64)
    return np.where(w >= DEFECT_WEIGHT, w, 0.0)


def _level(rig: Rig, side: str, pivot: np.ndarray, bone: np.ndarray) -> np.ndarray:
    """(4, 4) the turn about the body's front axis through `pivot` that makes `bone` (3,), a
    bone on `side` ('l' | 'r'), horizontal."""
    outward = (1.0 if side == "l" else -1.0) * rig.left
    elevation = np.arctan2(bone @ rig.up, bone @ outward)  # < 0 for a bone sloping down
    # About +front a rotation takes left towards up: the left side turns by -elevation, the
    # right side (pointing to -left) by +elevation.
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(quat_from_axis_angle(rig.front, -elevation if side == "l"
                                                    else elevation))
    m[:3, 3] = pivot - m[:3, :3] @ pivot
    return m


def _moved(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ m[:3, :3].T + m[:3, 3]


def t_posture(template: Template, rig: Rig) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The bind-pose vertices in the T posture of §3.2.4, by linear blend skinning: on each
    side the clavicle (when there is one) and then the upper arm are turned about the body's
    front axis through their joints until their bones are horizontal.

    Levelling the clavicle too is what makes the posture canonical: a T-pose binding usually
    raises the shoulder as well as the arm, and two bindings of one body that differ by any
    turn of the clavicle and upper arm in the frontal plane end up in the same posture.
    Returns the vertices (V, 3) float64 and side ('l' | 'r') -> (3,) where the shoulder (the
    upper arm's joint) has moved to.
    """
    pos = template.positions.astype(np.float64)
    out = pos.copy()
    shoulders = {}
    for s in SIDES:
        upper = rig.roles[f"upper_arm_{s}"]
        shoulder, elbow = rig.positions[[upper, rig.roles[f"forearm_{s}"]]]
        w_arm = _subtree_weight(template, rig, upper)[:, None]
        turn = np.eye(4)  # what has turned the upper arm's parent so far
        clavicle = rig.roles.get(f"clavicle_{s}")
        if clavicle is not None:
            c = rig.positions[clavicle]
            turn = _level(rig, s, c, shoulder - c)
            w_clav = _subtree_weight(template, rig, clavicle)[:, None] - w_arm
            out += w_clav * (_moved(turn, pos) - pos)
            shoulder, elbow = _moved(turn, np.stack([shoulder, elbow]))
        # The upper arm turns about its (moved) shoulder, after the clavicle's turn.
        turn = _level(rig, s, shoulder, elbow - shoulder) @ turn
        out += w_arm * (_moved(turn, pos) - pos)
        shoulders[s] = shoulder
    return out, shoulders


def segment(template: Template, rig: Rig | None = None) -> Segmentation:
    """Segment `template`'s bind pose (`docs/analysis.md`) with `rig`, found with
    `rig.find_rig` when None (which raises RigError for a skeleton that is not humanoid)."""
    rig = rig if rig is not None else find_rig(template)
    pos = template.positions.astype(np.float64)
    v = pos.shape[0]
    chains = _chains(rig)
    chain_joints = [k for chain in chains.values() for _, k in chain]
    owner = chain_owners(rig, chain_joints)
    # cw[v, i]: weight vertex v gives chain joint i and the joints it owns (V, K); a region
    # "follows" the weights of its chain's joints.
    idx = owner[template.joints.astype(np.int64)]                                  # (V, 4)
    flat = np.arange(v)[:, None] * len(chain_joints) + idx
    cw = np.bincount(flat.ravel(), weights=template.weights.astype(np.float64).ravel(),
                     minlength=v * len(chain_joints)).reshape(v, len(chain_joints))
    col = {k: i for i, k in enumerate(chain_joints)}
    limb_weight = {name: cw[:, [col[k] for _, k in chain]].sum(axis=1)
                   for name, chain in chains.items()}

    t_pose, shoulders = t_posture(template, rig)

    def x_in(k: int) -> np.ndarray:
        return rig.to_local(k, t_pose)[:, 0]

    region = np.full(v, REGION_ID["torso"], dtype=np.uint8)
    free = np.ones(v, dtype=bool)
    # Past the head's plane a vertex is head unless it mostly follows a limb (a raised hand).
    limbs = np.maximum.reduce([limb_weight[f"{part}_{s}"] for part in ("arm", "leg")
                               for s in SIDES])
    past_plane = (x_in(rig.roles["head"]) >= 0) & (limbs < MAJOR_WEIGHT)
    head = free & _beyond_cut(rig, rig.spine[-1], rig.roles["neck"], t_pose) & (
        (limb_weight["head"] >= MAJOR_WEIGHT) | past_plane)
    region[head] = REGION_ID["head"]
    free &= ~head

    tilt = np.radians(ARM_CUT_DEG)
    for s in SIDES:
        outward = (1.0 if s == "l" else -1.0) * rig.left
        normal = np.cos(tilt) * outward + np.sin(tilt) * rig.up
        arm = (free & ((t_pose - shoulders[s]) @ normal > 0)
               & (limb_weight[f"arm_{s}"] >= MAJOR_WEIGHT))
        region[arm] = REGION_ID[f"arm_{s}"]
        free &= ~arm

    hips = 0.5 * (rig.positions[rig.roles["thigh_l"]] + rig.positions[rig.roles["thigh_r"]])
    legs = (free & ((t_pose - hips) @ rig.up < 0)
            & (limb_weight["leg_l"] + limb_weight["leg_r"] >= MAJOR_WEIGHT))
    left = (t_pose - hips) @ rig.left > 0
    region[legs & left] = REGION_ID["leg_l"]
    region[legs & ~left] = REGION_ID["leg_r"]

    labels = np.zeros(v, dtype=np.uint8)
    joint = np.zeros(v, dtype=np.int32)
    for name, chain in chains.items():
        todo = region == REGION_ID[name]
        ks = [k for _, k in chain]
        where = pos if name.startswith("arm_") else t_pose
        # Leaf first: segment i takes what lies past the cut at its joint; the root the rest.
        for i in range(len(chain) - 1, -1, -1):
            take = todo & (_beyond_cut(rig, ks[i - 1], ks[i], where) if i else todo)
            labels[take], joint[take] = SEGMENT_ID[chain[i][0]], ks[i]
            todo &= ~take

    rep = weld_map(pos)
    return Segmentation(labels=labels[rep], regions=region[rep], joint=joint[rep],
                        t_pose=t_pose)


# Linear RGB per segment, in SEGMENTS order, for the picture (`crowd.app.pictures`) and the
# demo's colouring; a part's left and right differ in lightness.
SEGMENT_COLORS = np.array([
    (0.85, 0.70, 0.55), (0.80, 0.12, 0.12), (0.12, 0.30, 0.85), (0.10, 0.65, 0.65),
    (0.90, 0.72, 0.04),
    (0.06, 0.50, 0.10), (0.45, 0.10, 0.75), (0.90, 0.35, 0.02),   # upper arm, forearm, hand l
    (0.50, 0.90, 0.30), (0.95, 0.45, 0.85), (1.00, 0.75, 0.35),   # ... r
    (0.20, 0.15, 0.60), (0.03, 0.40, 0.30), (0.45, 0.10, 0.06),   # thigh, calf, foot l
    (0.60, 0.65, 0.98), (0.80, 0.90, 0.45), (0.92, 0.92, 0.92),   # ... r
])
