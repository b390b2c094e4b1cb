"""Joint roles and bone frames: what each joint of a humanoid skeleton is, and its LCS.

Any humanoid glTF skeleton is mapped onto canonical roles (pelvis, spine_1..n, neck, head,
clavicle/upper_arm/forearm/hand and thigh/calf/foot/toe per side) from its topology and its
bind-pose geometry; joint names are only a hint, and a TOML mapping file overrides.

Everything here works in the skin's bind-pose space: the space the mesh positions are in, where
joint j sits at `inverse(inverse_bind[j])[:3, 3]`. Node transforms above the skeleton (the
Z-up-to-Y-up root rotation of the Khronos samples, say) are deliberately not used, so the body's
up (feet to head) and front (where the toes point) are found from the geometry rather than
assumed to be +Y and +Z; a body that is rotated, off the origin or not facing +Z works alike.

Entry points: `find_rig(template, mapping=None)` -> Rig (roles, bind-pose joint positions
(J, 3), bone frames (J, 4, 4), body axes); `name_hint`; `load_mapping`. How each role is found
(the pelvis, the chest, limb chains split in series, the neck, the body's axes) and each
joint's frame is built: `docs/analysis.md`.
"""

from __future__ import annotations

import difflib
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import CrowdError
from ..exchange.io_util import read_text_input
from ..template import Template

LONG_REACH = 0.15  # fraction of the skeleton's size a limb subtree must reach (fingers do not)
PARALLEL_DEG = 10.0  # degrees; a bone closer than this to the front uses up as its reference
# degrees; an unnamed joint whose bones on either side run closer than this splits one bone
# (a knee or an elbow bound straight bends by more than this in every rig seen here)
SPLIT_DEG = 2.5
SIDES = ("l", "r")
ARM_ROLES = ("clavicle", "upper_arm", "forearm", "hand")
LEG_ROLES = ("thigh", "calf", "foot", "toe")
OPTIONAL_ROLES = ("clavicle_l", "clavicle_r", "toe_l", "toe_r")
# Every role but the spine joints, which are numbered spine_1 (on the pelvis) .. spine_n.
ROLES = (("pelvis", "neck", "head")
         + tuple(f"{r}_{s}" for s in SIDES for r in ARM_ROLES)
         + tuple(f"{r}_{s}" for s in SIDES for r in LEG_ROLES))
REQUIRED_ROLES = tuple(r for r in ROLES if r not in OPTIONAL_ROLES) + ("spine_1",)


class RigError(CrowdError, ValueError):
    """A skeleton whose roles cannot be found, or a bad role mapping.

    template : the template's name; missing : role -> why it could not be found.
    """

    def __init__(self, template: str, message: str, missing: dict[str, str] | None = None):
        self.template = template
        self.missing = dict(missing or {})
        by_reason: dict[str, list[str]] = {}
        for role, why in self.missing.items():
            by_reason.setdefault(why, []).append(role)
        lines = [f"{template}: {message}"]
        lines += [f"  {', '.join(roles)}: {why}" for why, roles in by_reason.items()]
        super().__init__("\n".join(lines))


@dataclass
class Rig:
    """The roles, bind-pose joint positions and bone frames of a template's skeleton.

    roles : role name -> skin joint index (into `Template.skin_joints`); always the
        REQUIRED_ROLES plus spine_2..spine_n and whichever OPTIONAL_ROLES the skeleton has.
    parents : (J,) int32 skin-joint parent (nearest ancestor node that is a skin joint),
        -1 for roots.
    positions : (J, 3) float64 bind-pose joint positions in the skin's (mesh) space.
    child : (J,) int32 the joint each bone points to (+X of its LCS), -1 where the joint
        continues its parent's direction (leaves, zero-length bones).
    lcs : (J, 4, 4) float64 column-vector matrices from the skin's space to each joint's LCS:
        `lcs[j] @ [p, 1]` puts joint j at the origin and its bone on +X.
    up, front, left : (3,) float64 unit body axes in the skin's space; left = up x front.
    name : the template's name, for messages.
    notes : where the joint names disagree with what the geometry found (a hint that the
        names, or the model, are mirrored); informational.
    """

    roles: dict[str, int]
    parents: np.ndarray
    positions: np.ndarray
    child: np.ndarray
    lcs: np.ndarray
    up: np.ndarray
    front: np.ndarray
    left: np.ndarray
    name: str = "template"
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def spine(self) -> list[int]:
        """Skin joints spine_1..spine_n, pelvis side first."""
        return _spine(self.roles)

    def joint(self, role: str) -> int:
        """The skin joint of `role`; RigError naming the roles there are otherwise."""
        if role not in self.roles:
            raise RigError(self.name, f"no joint has the role {role!r}; roles: "
                                      f"{', '.join(self.roles)}")
        return self.roles[role]

    def body_frame(self) -> np.ndarray:
        """(3, 3) float64 rotation whose columns are left, up, front: `body_frame().T @ p`
        expresses a skin-space direction in glTF's convention (+X left, +Y up, +Z front)."""
        return np.stack([self.left, self.up, self.front], axis=1)

    def to_local(self, joint: int | str, points: np.ndarray) -> np.ndarray:
        """points (..., 3) in the skin's space -> (..., 3) float64 in the LCS of `joint` (a skin
        joint index or a role name)."""
        j = self.joint(joint) if isinstance(joint, str) else int(joint)
        m = self.lcs[j]
        return np.asarray(points, dtype=np.float64) @ m[:3, :3].T + m[:3, 3]


# --- the skeleton as a tree of skin joints ------------------------------------------------

def skin_parents(template: Template) -> np.ndarray:
    """(J,) int32: each skin joint's nearest ancestor node that is a skin joint, -1 if none."""
    index = np.full(template.num_nodes, -1, dtype=np.int64)
    index[template.skin_joints] = np.arange(template.num_joints)
    out = np.full(template.num_joints, -1, dtype=np.int32)
    for j, node in enumerate(template.skin_joints.tolist()):
        p = int(template.node_parents[node])
        while p >= 0 and index[p] < 0:
            p = int(template.node_parents[p])
        out[j] = index[p] if p >= 0 else -1
    return out


def bind_positions(template: Template) -> np.ndarray:
    """(J, 3) float64 bind-pose joint positions in the skin's space, from the inverse bind
    matrices (the joint's origin is where its inverse bind matrix sends the origin back to)."""
    ibm = template.inverse_bind.astype(np.float64)
    det = np.linalg.det(ibm[:, :3, :3])
    bad = np.nonzero(~np.isfinite(det) | (np.abs(det) < 1e-12))[0]
    if bad.size:
        raise RigError(template.name, f"skins[0].inverseBindMatrices[{int(bad[0])}] is "
                                      "singular; the joint's bind position is undefined")
    return np.linalg.inv(ibm)[:, :3, 3]


@dataclass
class _Skeleton:
    """Skin joints as a tree, with what detection needs about each joint."""

    name: str
    names: list[str]
    parents: np.ndarray          # (J,) int32
    children: list[list[int]]
    subtree: list[np.ndarray]    # joints of each joint's subtree, itself included
    depth: np.ndarray            # (J,) int64 joints above each joint
    positions: np.ndarray        # (J, 3) float64
    top: np.ndarray              # (V,) int64 the joint holding each vertex's largest weight
    followers: np.ndarray        # (J,) int64 vertices whose largest weight is on the joint
    size: float                  # bounding-box diagonal of the joint positions

    def reach(self, base: int, child: int) -> float:
        """How far child's subtree reaches from joint `base`."""
        d = self.positions[self.subtree[child]] - self.positions[base]
        return float(np.sqrt((d * d).sum(axis=1)).max())

    def long_children(self, j: int) -> list[int]:
        return [c for c in self.children[j] if self.reach(j, c) >= LONG_REACH * self.size]

    def tip(self, base: int, child: int) -> np.ndarray:
        """(3,) position of the joint of child's subtree furthest from `base`."""
        sub = self.subtree[child]
        d = np.linalg.norm(self.positions[sub] - self.positions[base], axis=1)
        return self.positions[sub[int(np.argmax(d))]]


def _skeleton(template: Template) -> _Skeleton:
    parents = skin_parents(template)
    j = template.num_joints
    children: list[list[int]] = [[] for _ in range(j)]
    # Skin order need not put parents first; node order does (Template.node_parents[i] < i).
    order = np.argsort(template.skin_joints, kind="stable")
    for k in order.tolist():
        if parents[k] >= 0:
            children[parents[k]].append(k)
    subtree: list[list[int]] = [[k] for k in range(j)]
    for k in order[::-1].tolist():
        if parents[k] >= 0:
            subtree[parents[k]].extend(subtree[k])
    depth = np.zeros(j, dtype=np.int64)
    for k in order.tolist():
        if parents[k] >= 0:
            depth[k] = depth[parents[k]] + 1
    positions = bind_positions(template)
    top = template.joints[np.arange(template.num_vertices),
                          np.argmax(template.weights, axis=1)].astype(np.int64)
    followers = np.bincount(top, minlength=j)
    size = float(np.linalg.norm(np.ptp(positions, axis=0))) if j else 0.0
    return _Skeleton(template.name, template.joint_names(), parents, children,
                     [np.asarray(s) for s in subtree], depth, positions, top, followers, size)


# --- names as a hint ----------------------------------------------------------------------

_NOISE = {"mixamorig", "bip", "def", "org", "mch", "jnt", "joint", "bone", "b", "j", "c"}
_SIDE_TOKENS = {"l": "l", "left": "l", "r": "r", "right": "r"}
_SIDE_WORD = {"l": "left", "r": "right"}
_HINTS = (  # first match wins: fingers, twist bones and end sites before the limbs they name
    (None, r"thumb|index|middle|ring|pinky|finger|twist|end$|nub$|eye|jaw|tongue"),
    ("clavicle", r"clavicle|collar|shoulder"),
    ("forearm", r"forearm|lowerarm|elbow"),
    ("upper_arm", r"upperarm|uparm|^arm$"),
    ("hand", r"hand|wrist"),
    ("thigh", r"thigh|upleg|upperleg"),
    ("calf", r"calf|lowerleg|^leg$|shin|knee"),
    ("foot", r"foot|ankle"),
    ("toe", r"toe|ball"),
    ("neck", r"neck"),
    ("head", r"head|skull"),
    ("pelvis", r"pelvis|hips?$"),
    ("spine", r"spine|chest|torso|abdomen"),
)


def name_hint(name: str) -> tuple[str | None, str | None]:
    """What a joint name suggests: (role without side, 'l' | 'r' | None).

    Understands Mixamo (`mixamorig:LeftUpLeg`), Unreal (`thigh_l`, `upperarm_r`), Blender
    (`DEF-thigh.L`), 3ds Max (`Bip01 L Thigh`) and our own names (`upper_arm_l`); fingers,
    twist bones and end sites give (None, side). ('hip' alone means the pelvis; with a side,
    the thigh.)
    """
    base = name.rsplit(":", 1)[-1].rsplit("|", 1)[-1]
    base = re.sub(r"([a-z0-9])([A-Z])", r"\1_\2", base).lower()
    tokens = [re.sub(r"\d+", "", t) for t in re.split(r"[^a-z0-9]+", base)]
    side = None
    kept = []
    for t in tokens:
        if t in _SIDE_TOKENS:
            side = _SIDE_TOKENS[t]
        elif t and t not in _NOISE:
            kept.append(t)
    key = "".join(kept)
    if key == "hip":
        return ("thigh" if side else "pelvis"), side
    for role, pattern in _HINTS:
        if re.search(pattern, key):
            return role, side
    return None, side


# --- detection ----------------------------------------------------------------------------

@dataclass
class _Body:
    """Roles found before left and right are known: limbs come as an unordered pair."""

    pelvis: int
    spine: list[int]
    neck: int
    head: int
    arms: list[dict[str, int]]   # two of {clavicle?, upper_arm, forearm, hand}
    legs: list[dict[str, int]]   # two of {thigh, calf, foot, toe?}


def _follow(sk: _Skeleton, start: int) -> list[int]:
    """The limb chain from `start`: through the child reaching furthest, stopping where two or
    more child chains branch (a hand's fingers), without trailing joints no vertex follows."""
    chain = [start]
    while True:
        kids = sk.children[chain[-1]]
        if not kids or sum(1 for c in kids if sk.children[c]) >= 2:
            break
        chain.append(max(kids, key=lambda c: sk.reach(chain[-1], c)))
    while len(chain) > 1 and sk.followers[chain[-1]] == 0:
        chain.pop()
    return chain


def _runs(sk: _Skeleton, chain: list[int], by_name: bool) -> list[list[int]]:
    """The chain's joints grouped into segments, a joint continuing its predecessor's segment
    when (by_name) both names suggest the same role (`upperarm01`, `upperarm02`; Rigify's
    `upper_arm.L`, `upper_arm.L.001`), or (by geometry) when the bones on either side of it
    run within SPLIT_DEG of each other (a joint split off along the bone)."""
    hints = [name_hint(sk.names[j])[0] for j in chain]
    runs = [[chain[0]]]
    for i in range(1, len(chain)):
        if by_name:
            same = hints[i] is not None and hints[i] == hints[i - 1]
        else:
            a = _unit(sk.positions[chain[i]] - sk.positions[chain[i - 1]])
            b = _unit(sk.positions[chain[min(i + 1, len(chain) - 1)]] - sk.positions[chain[i]])
            same = i + 1 < len(chain) and bool(a @ b > np.cos(np.radians(SPLIT_DEG)))
        if same:
            runs[-1].append(chain[i])
        else:
            runs.append([chain[i]])
    return runs


def _split_limb(sk: _Skeleton, chain: list[int], arm: bool) -> dict[str, int] | str:
    """Roles along a limb chain (`docs/analysis.md`, step 4): role -> joint, or why the
    chain is not a limb. The chain's segments (`_runs`) take the roles, each by its first
    joint. Names decide when, grouped by name, they name the three main segments once each,
    in order; otherwise the segments are grouped by geometry and the two longest consecutive
    ones decide."""
    first, second, end = ("upper_arm", "forearm", "hand") if arm else ("thigh", "calf", "foot")
    heads = [r[0] for r in _runs(sk, chain, by_name=True)]
    hints = [name_hint(sk.names[j])[0] for j in heads]
    named = [hints.index(r) if hints.count(r) == 1 else -1 for r in (first, second, end)]
    if min(named) >= 0 and named[1] == named[0] + 1 and named[2] == named[1] + 1:
        i = named[0]
    else:
        heads = [r[0] for r in _runs(sk, chain, by_name=False)]
        if len(heads) < 3:
            return (f"the chain from joint {_label(sk, chain[0])} has {len(heads)} "
                    f"segment(s); a limb needs a {first}, a {second} and a {end}")
        bone = np.linalg.norm(np.diff(sk.positions[heads], axis=0), axis=1)
        i = int(np.argmax(bone[:-1] + bone[1:]))
    out = {first: heads[i], second: heads[i + 1], end: heads[i + 2]}
    if arm and i >= 1:
        out["clavicle"] = heads[i - 1]
    if not arm and i + 3 < len(heads):
        out["toe"] = heads[i + 3]
    return out


def _label(sk: _Skeleton, j: int) -> str:
    return f"{j} ({sk.names[j]!r})" if sk.names[j] else str(j)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def _pair(sk: _Skeleton, base: int, cands: list[int], axis: np.ndarray, lowest: bool
          ) -> list[int]:
    """Two of `cands` (children of `base`): the two whose tips reach furthest against `axis`
    (legs, lowest=True) or the two pointing most oppositely across `axis` (arms)."""
    if len(cands) == 2:
        return cands
    tips = np.array([sk.tip(base, c) - sk.positions[base] for c in cands])
    if lowest:
        order = np.argsort(tips @ axis)
        return [cands[int(order[0])], cands[int(order[1])]]
    across = tips - np.outer(tips @ axis, axis)
    across /= np.maximum(np.linalg.norm(across, axis=1, keepdims=True), 1e-12)
    cos = across @ across.T
    a, b = np.unravel_index(int(np.argmin(cos)), cos.shape)
    return [cands[int(a)], cands[int(b)]]


def _detect(sk: _Skeleton) -> _Body:
    """Find the roles from topology and geometry; RigError listing what is missing and why."""
    j = len(sk.parents)
    long_kids = [sk.long_children(k) for k in range(j)]
    branch = {k for k in range(j) if len(long_kids[k]) >= 2}

    def chest_in(k: int) -> int | None:
        # The joint nearest to k down its subtree where two long chains branch.
        found = [d for d in sk.subtree[k].tolist() if d in branch]
        return min(found, key=lambda d: sk.depth[d]) if found else None

    pelvis = chest = spine_child = None
    for k in sorted(range(j), key=lambda k: sk.depth[k]):
        if len(long_kids[k]) < 3:
            continue
        for c in long_kids[k]:
            found = chest_in(c)
            if found is not None:
                pelvis, chest, spine_child = k, found, c
                break
        if pelvis is not None:
            break
    if pelvis is None:
        many = [k for k in range(j) if len(long_kids[k]) >= 3]
        why = ("no joint has three long child chains (two legs and a spine)" if not many else
               "joints " + ", ".join(_label(sk, k) for k in many) + " branch into three "
               "chains, but none of those chains branches again into two arms")
        raise RigError(sk.name, f"not a humanoid skeleton ({j} joints); these roles could "
                                "not be found:",
                       {"pelvis": why, **{r: "found from the pelvis" for r in REQUIRED_ROLES
                                          if r != "pelvis"}})
    missing: dict[str, str] = {}
    spine_dir = _unit(sk.positions[chest] - sk.positions[pelvis])

    # The neck chain: the chest's child that best continues the spine's direction.
    def along_spine(c: int) -> float:
        return float(_unit(sk.tip(chest, c) - sk.positions[chest]) @ spine_dir)

    neck_child = max(sk.children[chest], key=along_spine)
    arm_cands = [c for c in long_kids[chest] if c != neck_child]
    spine = _path(sk, spine_child, chest)
    neck = head = -1
    if along_spine(neck_child) <= 0.0 or len(arm_cands) < 2:
        arm_cands = long_kids[chest]
        missing["neck"] = missing["head"] = (f"no child of the chest {_label(sk, chest)} "
                                             "besides the two arms continues the spine upwards")
    else:
        chain = _follow(sk, neck_child)
        # A bone that turns back down (a jaw hanging off the head) is not the neck chain.
        rise = np.diff(sk.positions[[chest] + chain], axis=0) @ spine_dir
        if (rise < 0).any():
            chain = chain[:int(np.argmax(rise < 0))] or chain[:1]
        hints = [name_hint(sk.names[k])[0] for k in chain]
        h = len(chain) - 1
        if hints.count("head") == 1 and hints.index("head") >= 1 \
                and hints[hints.index("head") - 1] == "neck":
            h = hints.index("head")  # the names agree on a neck right below the head
        if h == 0:
            missing["neck"] = (f"the head {_label(sk, chain[0])} sits directly on the chest "
                               f"{_label(sk, chest)}")
        else:
            neck, head = chain[0], chain[h]
    arms = []
    for c in _pair(sk, chest, arm_cands, spine_dir, lowest=False):
        got = _split_limb(sk, _follow(sk, c), arm=True)
        if isinstance(got, str):
            for r in ARM_ROLES[1:]:
                missing.setdefault(f"{r}_l", got)
                missing.setdefault(f"{r}_r", got)
        else:
            arms.append(got)
    leg_cands = [c for c in long_kids[pelvis] if c != spine_child]
    if len(leg_cands) < 2:
        for r in LEG_ROLES[:3]:
            missing[f"{r}_l"] = missing[f"{r}_r"] = (f"the pelvis {_label(sk, pelvis)} has "
                                                      f"{len(leg_cands)} leg chain(s), not 2")
    else:
        legs = []
        for c in _pair(sk, pelvis, leg_cands, spine_dir, lowest=True):
            got = _split_limb(sk, _follow(sk, c), arm=False)
            if isinstance(got, str):
                for r in LEG_ROLES[:3]:
                    missing.setdefault(f"{r}_l", got)
                    missing.setdefault(f"{r}_r", got)
            else:
                legs.append(got)
    if missing:
        raise RigError(sk.name, f"not a humanoid skeleton ({j} joints); these roles could "
                                "not be found:", missing)
    return _Body(pelvis, spine, neck, head, arms, legs)


def _path(sk: _Skeleton, start: int, end: int) -> list[int]:
    """Joints from `start` down to its descendant `end`, both included."""
    out = [end]
    while out[-1] != start:
        out.append(int(sk.parents[out[-1]]))
    return out[::-1]


# --- orientation --------------------------------------------------------------------------

def _forward_offset(sk: _Skeleton, template: Template, feet: list[int], toes: list[int]
                    ) -> np.ndarray | None:
    """(3,) mean offset from the ankles of the vertices that follow the feet (and toes), or of
    the toe joints when no vertex does; None when neither exists."""
    offsets = []
    for f in feet:
        follow = np.isin(sk.top, sk.subtree[f])
        if follow.any():
            offsets.append(template.positions[follow].astype(np.float64).mean(axis=0)
                           - sk.positions[f])
    if len(offsets) == len(feet):
        return np.mean(offsets, axis=0)
    if toes:
        return np.mean([sk.positions[t] - sk.positions[f] for f, t in zip(feet, toes,
                                                                           strict=True)], axis=0)
    return None


def _orient(sk: _Skeleton, template: Template, roles: dict[str, int]
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Body axes from roles labelled l/r (possibly the wrong way round).

    Returns up, front, left and whether the labels are mirrored (what is labelled left lies on
    the body's right).
    """
    p = sk.positions
    feet = [roles["foot_l"], roles["foot_r"]]
    up = _unit(p[roles["head"]] - p[feet].mean(axis=0))
    lat = (p[roles["thigh_l"]] - p[roles["thigh_r"]]
           + p[roles["upper_arm_l"]] - p[roles["upper_arm_r"]])
    lat = _unit(lat - (lat @ up) * up)
    if not np.linalg.norm(lat) > 0.5:
        raise RigError(sk.name, "the left and right limbs coincide; cannot tell left from right")
    toes = [roles[t] for t in ("toe_l", "toe_r") if t in roles]
    fwd = _forward_offset(sk, template, feet, toes if len(toes) == 2 else [])
    front = np.cross(lat, up)  # the front if lat points to the body's left
    ahead = None if fwd is None else float(fwd @ front)
    if ahead is None or abs(ahead) < 1e-3 * sk.size:
        raise RigError(sk.name, "cannot tell the body's front from its back: the feet have "
                                "neither vertices nor toe joints reaching ahead of the ankles")
    mirrored = ahead < 0
    if mirrored:
        front = -front
    return up, front, np.cross(up, front), mirrored


def _sided(body: _Body, sk: _Skeleton, template: Template
           ) -> tuple[dict[str, int], np.ndarray, np.ndarray, np.ndarray]:
    """Roles with l/r given by geometry, and the body axes."""
    roles = {"pelvis": body.pelvis, "neck": body.neck, "head": body.head}
    roles.update({f"spine_{i + 1}": k for i, k in enumerate(body.spine)})
    for limbs in (body.arms, body.legs):
        for side, limb in zip(SIDES, limbs, strict=True):
            roles.update({f"{r}_{side}": k for r, k in limb.items()})
    # Pair the arms' labels with the legs' before the front decides which side is which.
    lat_legs = sk.positions[roles["thigh_l"]] - sk.positions[roles["thigh_r"]]
    lat_arms = sk.positions[roles["upper_arm_l"]] - sk.positions[roles["upper_arm_r"]]
    if lat_legs @ lat_arms < 0:
        roles = _swap_sides(roles, ARM_ROLES)
    up, front, left, mirrored = _orient(sk, template, roles)
    if mirrored:
        roles = _swap_sides(_swap_sides(roles, ARM_ROLES), LEG_ROLES)
    return roles, up, front, left


def _swap_sides(roles: dict[str, int], limb: tuple[str, ...]) -> dict[str, int]:
    out = dict(roles)
    for r in limb:
        a, b = roles.get(f"{r}_l"), roles.get(f"{r}_r")
        out.pop(f"{r}_l", None)
        out.pop(f"{r}_r", None)
        if b is not None:
            out[f"{r}_l"] = b
        if a is not None:
            out[f"{r}_r"] = a
    return out


# --- frames -------------------------------------------------------------------------------

def _role_chains(roles: dict[str, int]) -> tuple[dict[int, int], dict[int, int]]:
    """Along the role chains (pelvis..head, clavicle..hand, thigh..toe): joint -> the joint
    its bone points to, and joint -> the previous joint, as skin indices."""
    chains = [["pelvis"] + [f"spine_{i + 1}" for i in range(len(_spine(roles)))]
              + ["neck", "head"]]
    for s in SIDES:
        chains.append([f"{r}_{s}" for r in ARM_ROLES if f"{r}_{s}" in roles])
        chains.append([f"{r}_{s}" for r in LEG_ROLES if f"{r}_{s}" in roles])
    child, prev = {}, {}
    for chain in chains:
        idx = [roles[r] for r in chain]
        for a, b in zip(idx, idx[1:], strict=False):
            child[a] = b
            prev[b] = a
    return child, prev


def _spine(roles: dict[str, int]) -> list[int]:
    out = []
    while f"spine_{len(out) + 1}" in roles:
        out.append(roles[f"spine_{len(out) + 1}"])
    return out


def _bone_axes(positions: np.ndarray, child: np.ndarray, source: np.ndarray,
               up: np.ndarray) -> np.ndarray:
    """(J, 3) unit +X of every LCS: towards `child` (J,), or where that is -1 or coincides
    with the joint, the +X of `source` (J,) (chain or skeleton parent; -1: `up`)."""
    j = positions.shape[0]
    eps = 1e-9 * max(1.0, float(np.abs(positions).max()))
    axes = np.zeros((j, 3))
    known = np.zeros(j, dtype=bool)
    for k in range(j):
        if child[k] >= 0:
            d = positions[child[k]] - positions[k]
            n = float(np.linalg.norm(d))
            if n > eps:
                axes[k], known[k] = d / n, True
    for k in range(j):
        path, cur = [], k
        # Walk to the nearest joint with a direction; a loop (only a contrived mapping makes
        # one) or the root falls back to the body's up.
        while not known[cur] and source[cur] >= 0 and cur not in path:
            path.append(cur)
            cur = int(source[cur])
        axes[path] = axes[cur] if known[cur] else up
        known[path] = True
        if not known[cur]:
            axes[cur], known[cur] = up, True
    return axes


def lcs_matrices(axes: np.ndarray, positions: np.ndarray, up: np.ndarray, front: np.ndarray
            ) -> np.ndarray:
    """(J, 4, 4) float64 skin space -> LCS from +X axes (J, 3) and joint positions (J, 3)."""
    z = front[None] - (axes @ front)[:, None] * axes                     # front, made ⟂ X
    zn = np.linalg.norm(z, axis=1)
    near = zn < np.sin(np.radians(PARALLEL_DEG))
    y_up = up[None] - (axes @ up)[:, None] * axes                        # up, made ⟂ X
    y_up /= np.maximum(np.linalg.norm(y_up, axis=1, keepdims=True), 1e-12)
    z = np.where(near[:, None], np.cross(axes, y_up), z / np.maximum(zn, 1e-12)[:, None])
    y = np.cross(z, axes)
    rot = np.stack([axes, y, z], axis=1)                                 # (J, 3, 3) rows X, Y, Z
    m = np.zeros((axes.shape[0], 4, 4))
    m[:, :3, :3] = rot
    m[:, :3, 3] = -np.einsum("jab,jb->ja", rot, positions)               # -R p
    m[:, 3, 3] = 1.0
    return m


# --- the mapping file and the public entry point -------------------------------------------

def load_mapping(path: str | Path) -> dict[str, str]:
    """Read a TOML role mapping: `role = "joint name"` lines, spine joints either as
    `spine_1 = ...`, `spine_2 = ...` or as `spine = ["...", "..."]` (pelvis side first).

    Returns role -> joint name. RigError naming the file and key for anything else.
    """
    path = Path(path)
    text = read_text_input(path, lambda why: RigError(str(path), why))
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigError(str(path), f"not valid TOML: {exc}") from exc
    except RecursionError:
        raise RigError(str(path), "nested too deeply to be a role mapping") from None
    out: dict[str, str] = {}
    for key, value in doc.items():
        if key == "spine" and isinstance(value, list) and all(isinstance(v, str) for v in value):
            out.update({f"spine_{i + 1}": v for i, v in enumerate(value)})
        elif isinstance(value, str) and (key in ROLES or re.fullmatch(r"spine_[1-9]\d*", key)):
            out[key] = value
        elif isinstance(value, str):
            raise RigError(str(path), f"key {key!r} is not a role; roles: "
                                      f"{', '.join(ROLES)}, spine_1..spine_n (or spine = [...])")
        else:
            raise RigError(str(path), f"key {key!r}: expected a joint name (string)"
                                      + (" or a list of names" if key == "spine" else "")
                                      + f", got {type(value).__name__}")
    return out


def _resolve(sk: _Skeleton, mapping: dict[str, str], source: str) -> dict[str, int]:
    index = {}
    for j, n in enumerate(sk.names):
        index.setdefault(n, j)
    out = {}
    for role, name in mapping.items():
        if name not in index:
            close = difflib.get_close_matches(name, [n for n in sk.names if n], n=3)
            raise RigError(source, f"{role} = {name!r}: {sk.name} has no joint of that name"
                                   + (f" (did you mean {', '.join(map(repr, close))}?)"
                                      if close else ""))
        out[role] = index[name]
    spine = sorted(int(r[6:]) for r in out if r.startswith("spine_"))
    if spine != list(range(1, len(spine) + 1)):
        raise RigError(source, f"spine joints must be numbered spine_1..spine_n without gaps; "
                               f"got {', '.join(f'spine_{i}' for i in spine)}")
    seen: dict[int, str] = {}
    for role, j in out.items():
        if j in seen:
            raise RigError(source, f"{role} and {seen[j]} are both {sk.names[j]!r}")
        seen[j] = role
    return out


def find_rig(template: Template, mapping: str | Path | dict[str, str] | None = None) -> Rig:
    """Roles, bind positions and LCS frames of a template's skeleton.

    mapping : optional role -> joint-name overrides (a dict, or a TOML file as `load_mapping`
        reads). Roles it names replace what detection finds; when it names every required role
        detection is skipped, so a skeleton detection cannot read still works.
    Raises RigError listing the roles that could not be found and why.
    """
    sk = _skeleton(template)
    source = template.name
    overrides: dict[str, int] = {}
    if mapping is not None:
        if not isinstance(mapping, dict):
            source = str(mapping)
            mapping = load_mapping(mapping)
        overrides = _resolve(sk, mapping, source)
    complete = all(r in overrides for r in REQUIRED_ROLES)
    notes: list[str] = []
    if complete:
        roles = dict(overrides)
        up, front, left, mirrored = _orient(sk, template, roles)
        if mirrored:
            notes.append(f"{source}: the joints mapped as left lie on the body's right")
    else:
        try:
            body = _detect(sk)
        except RigError as exc:
            if overrides:
                raise RigError(sk.name, "not a humanoid skeleton, and the mapping "
                               f"{source} does not name every required role; missing:",
                               {r: exc.missing.get(r, "not in the mapping")
                                for r in REQUIRED_ROLES if r not in overrides}) from exc
            raise
        roles, up, front, left = _sided(body, sk, template)
        if overrides:
            # A mapped spine replaces the found one whole: numbering must stay contiguous.
            if any(r.startswith("spine_") for r in overrides):
                roles = {r: k for r, k in roles.items() if not r.startswith("spine_")}
            taken = set(overrides.values())
            roles = {r: k for r, k in roles.items() if k not in taken}
            roles.update(overrides)
            lost = [r for r in REQUIRED_ROLES if r not in roles]
            if lost:
                raise RigError(source, "the mapping took joints that detection had given "
                               "other roles, which are now missing:",
                               {r: "its joint is mapped to another role" for r in lost})
    roles = _canonical(roles)
    notes += _name_notes(sk, roles)
    child_of, prev_of = _role_chains(roles)
    j = len(sk.parents)
    child = np.full(j, -1, dtype=np.int32)
    follows = sk.parents.astype(np.int32)  # whose +X a joint without a bone continues
    role_joints = set(roles.values())
    for k in range(j):
        if k in role_joints:
            child[k] = child_of.get(k, -1)
            follows[k] = prev_of.get(k, sk.parents[k])
        elif sk.children[k]:
            child[k] = max(sk.children[k], key=lambda c, k=k: sk.reach(k, c))
    axes = _bone_axes(sk.positions, child, follows, up)
    return Rig(roles=roles, parents=sk.parents, positions=sk.positions, child=child,
               lcs=lcs_matrices(axes, sk.positions, up, front), up=up, front=front, left=left,
               name=template.name, notes=tuple(notes))


def _canonical(roles: dict[str, int]) -> dict[str, int]:
    """Roles in a fixed order: pelvis, spine_1..n, neck, head, left arm, right arm, legs."""
    order = (["pelvis"] + [f"spine_{i + 1}" for i in range(len(_spine(roles)))]
             + ["neck", "head"] + [f"{r}_{s}" for s in SIDES for r in ARM_ROLES]
             + [f"{r}_{s}" for s in SIDES for r in LEG_ROLES])
    return {r: roles[r] for r in order if r in roles}


def _name_notes(sk: _Skeleton, roles: dict[str, int]) -> list[str]:
    """Roles whose joint's name says another side, or clearly another role."""
    out = []
    for role, j in roles.items():
        hint, side = name_hint(sk.names[j])
        sided = role[-2:] in ("_l", "_r")
        base = role[:-2] if sided else ("spine" if role.startswith("spine_") else role)
        if sided and side and side != role[-1]:
            out.append(f"joint {sk.names[j]!r} is named for the {_SIDE_WORD[side]} side but "
                       f"lies on the body's {_SIDE_WORD[role[-1]]} ({role})")
        elif hint and hint != base and {hint, base} != {"spine", "pelvis"}:
            out.append(f"joint {sk.names[j]!r} is named like a {hint} but is the {role}")
    return out
