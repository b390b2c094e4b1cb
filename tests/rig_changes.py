"""Ways to change a rig without changing the body, for the tests of roles, segments and
measurements: the whole character moved or turned, joint frames re-oriented (at random, or as
Blender's bone-roll frames), Mixamo names, end sites, twist bones as side branches, limb bones
split in series (MPFB's `upperarm01.L`, `upperarm02.L`), a neck of three joints, the pelvis
joint moved off the body, and the body re-bound in T-pose. Each returns a new Template whose
bind pose still reproduces its mesh (for the T-pose, the mesh skinned into it).
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from crowd.exchange import gltf_io
from crowd.motion.animation import rest_pose
from crowd.motion.skinning import global_matrices, linear_blend_skin, local_matrices
from crowd.template import Template
from crowd.transforms import decompose_trs, quat_from_axis_angle, quat_to_matrix

# MakeHuman (Unreal-style) joint names -> Mixamo's.
MIXAMO = {
    "pelvis": "Hips", "spine_01": "Spine", "spine_02": "Spine1", "spine_03": "Spine2",
    "neck_01": "Neck", "head": "Head",
    **{f"{a}_{s}": f"{side}{b}" for s, side in (("l", "Left"), ("r", "Right"))
       for a, b in (("clavicle", "Shoulder"), ("upperarm", "Arm"), ("lowerarm", "ForeArm"),
                    ("hand", "Hand"), ("thigh", "UpLeg"), ("calf", "Leg"), ("foot", "Foot"),
                    ("ball", "ToeBase"))},
    **{f"{f}_0{i}_{s}": f"{side}Hand{f.capitalize()}{i}" for s, side in (("l", "Left"),
                                                                          ("r", "Right"))
       for f in ("thumb", "index", "middle", "ring", "pinky") for i in (1, 2, 3)},
}


# --- ways to change a model without changing the body --------------------------------------

def load(models_dir, rel: str) -> Template:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the Cesium samples' weights need renormalising
        return gltf_io.load(models_dir / rel)


def renamed(tpl: Template, names: dict[str, str]) -> Template:
    return dataclasses.replace(tpl, node_names=[names.get(n, n) for n in tpl.node_names])


def mixamo(tpl: Template) -> Template:
    return renamed(tpl, {k: f"mixamorig:{v}" for k, v in MIXAMO.items()})


def rigid(tpl: Template, rot: np.ndarray, shift) -> Template:
    """The whole character moved by x -> rot @ x + shift: mesh, bind matrices and the roots'
    rest transforms, so the bind pose still reproduces the mesh."""
    a = np.eye(4)
    a[:3, :3], a[:3, 3] = rot, shift
    local = local_matrices(rest_pose(tpl))[0]
    roots = tpl.node_parents < 0
    local[roots] = a @ local[roots]
    t, q, s = decompose_trs(local)
    return dataclasses.replace(
        tpl, positions=(tpl.positions @ rot.T + shift).astype(np.float32),
        normals=(tpl.normals @ rot.T).astype(np.float32),
        inverse_bind=(tpl.inverse_bind.astype(np.float64) @ np.linalg.inv(a)).astype(np.float32),
        node_translations=t.astype(np.float32), node_rotations=q.astype(np.float32),
        node_scales=s.astype(np.float32))


def random_frames(tpl: Template, seed: int = 0) -> Template:
    """Every joint's frame turned by a random rotation about its own origin (world bind
    positions kept): node rest transforms and inverse bind matrices both change."""
    rng = np.random.default_rng(seed)
    world = global_matrices(local_matrices(rest_pose(tpl)), tpl.node_parents)[0]
    turn = np.tile(np.eye(4), (tpl.num_nodes, 1, 1))
    q = rng.normal(size=(tpl.num_joints, 4))
    turn[tpl.skin_joints, :3, :3] = quat_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))
    new_world = world @ turn
    local = new_world.copy()
    for m, p in enumerate(tpl.node_parents):
        if p >= 0:
            local[m] = np.linalg.inv(new_world[p]) @ new_world[m]
    t, q, s = decompose_trs(local)
    ibm = np.linalg.inv(turn[tpl.skin_joints]) @ tpl.inverse_bind.astype(np.float64)
    return dataclasses.replace(tpl, node_translations=t.astype(np.float32),
                               node_rotations=q.astype(np.float32),
                               node_scales=s.astype(np.float32),
                               inverse_bind=ibm.astype(np.float32))


def add_joint(tpl: Template, parent: str, name: str, toward: str | None = None,
              fraction: float = 0.5) -> Template:
    """A new skin joint under joint `parent`, `fraction` of the way to joint `toward` (or, for
    an end site, that far again along the parent's own bone), weighting no vertex yet."""
    names = tpl.joint_names()
    world = global_matrices(local_matrices(rest_pose(tpl)), tpl.node_parents)[0]
    p_node = tpl.skin_joints[names.index(parent)]
    p_pos = world[p_node, :3, 3]
    if toward is not None:
        target = world[tpl.skin_joints[names.index(toward)], :3, 3]
    else:
        target = 2 * p_pos - world[tpl.node_parents[p_node], :3, 3]
    new_world = world[p_node].copy()
    new_world[:3, 3] = p_pos + fraction * (target - p_pos)
    t, q, sc = decompose_trs(np.linalg.inv(world[p_node]) @ new_world)
    return dataclasses.replace(
        tpl, node_names=tpl.node_names + [name],
        node_parents=np.append(tpl.node_parents, p_node).astype(np.int32),
        node_translations=np.vstack([tpl.node_translations, t]).astype(np.float32),
        node_rotations=np.vstack([tpl.node_rotations, q]).astype(np.float32),
        node_scales=np.vstack([tpl.node_scales, sc]).astype(np.float32),
        skin_joints=np.append(tpl.skin_joints, tpl.num_nodes).astype(np.int32),
        inverse_bind=np.concatenate([tpl.inverse_bind,
                                     np.linalg.inv(new_world)[None].astype(np.float32)]))


def end_sites(tpl: Template) -> Template:
    """Mixamo-style end joints no vertex follows: HeadTop_End, toe ends, fingertip ends."""
    tips = ["head", "ball_l", "ball_r"] + [f"{f}_03_{s}" for f in ("thumb", "index", "middle",
                                                                   "ring", "pinky")
                                           for s in "lr"]
    for tip in tips:
        tpl = add_joint(tpl, tip, f"{tip}_end", fraction=0.6)
    return tpl


def twist_bones(tpl: Template) -> Template:
    """Unreal-style twist joints halfway down the long bones, as siblings of the next joint,
    carrying the weight of the far half of their parent's vertices."""
    for bone, nxt in (("upperarm", "lowerarm"), ("lowerarm", "hand"), ("thigh", "calf"),
                      ("calf", "foot")):
        for s in "lr":
            tpl = add_joint(tpl, f"{bone}_{s}", f"{bone}_twist_01_{s}", f"{nxt}_{s}", 0.5)
            names = tpl.joint_names()
            a, b, twist = (names.index(n) for n in (f"{bone}_{s}", f"{nxt}_{s}",
                                                    f"{bone}_twist_01_{s}"))
            ends = np.linalg.inv(tpl.inverse_bind[[a, b]].astype(np.float64))[:, :3, 3]
            along = (tpl.positions - ends[0]) @ (ends[1] - ends[0]) / np.sum(
                (ends[1] - ends[0]) ** 2)
            joints = tpl.joints.copy()
            joints[(joints == a) & (along[:, None] > 0.5)] = twist
            tpl = dataclasses.replace(tpl, joints=joints)
    return tpl


def rot_x(deg: float) -> np.ndarray:
    return quat_to_matrix(quat_from_axis_angle(np.array([1.0, 0, 0]), np.radians(deg)))


def rot_y(deg: float) -> np.ndarray:
    return quat_to_matrix(quat_from_axis_angle(np.array([0, 1.0, 0]), np.radians(deg)))


def tilted() -> np.ndarray:
    """An odd rotation about no particular axis (axis-aligned luck cannot hide a bug)."""
    return quat_to_matrix(quat_from_axis_angle(np.array([0.3, -0.8, 0.52]), np.radians(71.0)))


CHANGES = {
    "z_up": lambda t: rigid(t, rot_x(90.0), (0.0, 0.0, 0.0)),
    "turned_and_moved": lambda t: rigid(t, rot_y(37.0), (3.0, 0.5, -2.0)),
    "tilted": lambda t: rigid(t, tilted(), (-1.2, 4.0, 0.7)),
    "random_frames": random_frames,
    "mixamo_names": mixamo,
    "end_sites": end_sites,
    "twist_bones": twist_bones,
    "all_at_once": lambda t: rigid(random_frames(mixamo(end_sites(t)), seed=3), tilted(),
                                   (0.4, -2, 5)),
}
# Changes that move no skin but add joints along a chain or move the pelvis joint: the roles
# keep the body's joints, not necessarily their indices.
SERIES = {
    "split_limbs": lambda t: split_limbs(t),
    "neck_joints": lambda t: neck_joints(t),
    "root_behind": lambda t: root_behind(t),
    "blender_frames": lambda t: blender_frames(t),
    "split_unnamed": lambda t: nameless(split_limbs(t)),
    "all_at_once": lambda t: rigid(blender_frames(root_behind(neck_joints(split_limbs(t)))),
                                   tilted(), (0.4, -2, 5)),
}
MOTION = {"z_up": rot_x(90.0), "turned_and_moved": rot_y(37.0), "tilted": tilted(),
          "all_at_once": tilted()}


def _world(tpl: Template) -> np.ndarray:
    return global_matrices(local_matrices(rest_pose(tpl)), tpl.node_parents)[0]


def _with_world(tpl: Template, world: np.ndarray, **changes) -> Template:
    """`tpl` with node rest transforms and inverse binds that put its nodes at `world`."""
    parents = changes.get("node_parents", tpl.node_parents)
    local = world.copy()
    for m, p in enumerate(parents):
        if p >= 0:
            local[m] = np.linalg.inv(world[p]) @ world[m]
    t, q, sc = decompose_trs(local)
    skin = changes.get("skin_joints", tpl.skin_joints)
    return dataclasses.replace(
        tpl, node_translations=t.astype(np.float32), node_rotations=q.astype(np.float32),
        node_scales=sc.astype(np.float32),
        inverse_bind=np.linalg.inv(world[skin]).astype(np.float32), **changes)


def insert_joint(tpl: Template, parent: str, child: str, name: str, fraction: float,
                 blend: float = 0.15) -> Template:
    """A new skin joint in series between joint `parent` and its child `child`, `fraction` of
    the way along the bone, in the parent's frame: the child hangs from it, and the parent's
    weight on the vertices past it moves over, blended over `blend` of the bone on either
    side where a vertex has a free influence (a hard split where it has none)."""
    names = tpl.joint_names()
    a, b = names.index(parent), names.index(child)
    pa, pb = int(tpl.skin_joints[a]), int(tpl.skin_joints[b])
    world = _world(tpl)
    new = world[pa].copy()
    ends = world[[pa, pb], :3, 3]
    new[:3, 3] = ends[0] + fraction * (ends[1] - ends[0])
    n = pa + 1  # right after its parent, so that parents still come first
    shift = np.arange(tpl.num_nodes)
    shift[shift >= n] += 1
    parents = np.where(tpl.node_parents >= 0, shift[tpl.node_parents], -1)
    parents = np.insert(parents, n, pa)
    parents[shift[pb]] = n
    clips = [dataclasses.replace(c, channels=[dataclasses.replace(ch, node=int(shift[ch.node]))
                                              for ch in c.channels]) for c in tpl.clips]
    along = (tpl.positions - ends[0]) @ (ends[1] - ends[0]) / np.sum((ends[1] - ends[0]) ** 2)
    share = np.clip((along - fraction + blend) / (2 * blend), 0.0, 1.0)
    share = share * share * (3 - 2 * share)
    joints, weights = tpl.joints.copy(), tpl.weights.copy()
    j_new = tpl.num_joints
    for v in np.nonzero((joints == a).any(axis=1) & (share > 0))[0]:
        slot = int(np.nonzero(joints[v] == a)[0][0])
        free = np.nonzero(weights[v] == 0)[0]
        free = free[free != slot]
        if share[v] >= 1 or not free.size:
            if share[v] >= 0.5:
                joints[v, slot] = j_new
            continue
        w = weights[v, slot]
        joints[v, free[0]], weights[v, free[0]] = j_new, w * share[v]
        weights[v, slot] = w * (1 - share[v])
    return _with_world(
        tpl, np.insert(world, n, new, axis=0), node_parents=parents.astype(np.int32),
        node_names=tpl.node_names[:n] + [name] + tpl.node_names[n:],
        skin_joints=np.append(shift[tpl.skin_joints], n).astype(np.int32),
        joints=joints, weights=weights, clips=clips)


MPFB_LIMBS = (("upperarm", "lowerarm", "upperarm"), ("lowerarm", "hand", "lowerarm"),
              ("thigh", "calf", "upperleg"), ("calf", "foot", "lowerleg"))


def split_limbs(tpl: Template) -> Template:
    """Every long limb bone split in two in series, as MPFB's default rig has them: `thigh_l`
    becomes `upperleg01.L` and `upperleg02.L`, sharing its weights."""
    for bone, nxt, mpfb in MPFB_LIMBS:
        for s in "lr":
            tpl = insert_joint(tpl, f"{bone}_{s}", f"{nxt}_{s}", f"{mpfb}02.{s.upper()}", 0.45)
    rename = {f"{bone}_{s}": f"{mpfb}01.{s.upper()}" for bone, _, mpfb in MPFB_LIMBS
              for s in "lr"}
    return renamed(tpl, rename)


def nameless(tpl: Template) -> Template:
    """Every joint named `Bone.001`, `Bone.002`, ... (names that suggest no role)."""
    return dataclasses.replace(tpl, node_names=[f"Bone.{i:03d}" for i in range(tpl.num_nodes)])


def neck_joints(tpl: Template) -> Template:
    """The neck bone split into three joints in series (`neck01` .. `neck03`)."""
    tpl = insert_joint(tpl, "neck_01", "head", "neck02", 1 / 3)
    tpl = insert_joint(tpl, "neck02", "head", "neck03", 0.5)
    return renamed(tpl, {"neck_01": "neck01"})


def root_behind(tpl: Template, back: float = 0.06) -> Template:
    """The pelvis joint (where the legs and the spine branch) moved `back` metres behind the
    body, so that its bone to the spine leans forward; its children stay where they were."""
    world = _world(tpl)
    m = tpl.node_names.index("pelvis")
    world[m, :3, 3] -= back * np.array([0.0, 0.0, 1.0])  # the MakeHuman bodies face +Z
    return _with_world(tpl, world)


def blender_frames(tpl: Template, seed: int = 1) -> Template:
    """Every joint's frame as Blender exports a bone's: +Y along the bone towards the child
    that reaches furthest (a leaf continues its parent), turned about it by a random roll."""
    rng = np.random.default_rng(seed)
    world = _world(tpl)
    pos = world[:, :3, 3]
    kids: dict[int, list[int]] = {}
    for m, p in enumerate(tpl.node_parents):
        kids.setdefault(int(p), []).append(m)
    new = world.copy()
    for m in range(tpl.num_nodes):
        c = kids.get(m)
        if c:
            y = pos[max(c, key=lambda k: np.linalg.norm(pos[k] - pos[m]))] - pos[m]
        else:
            p = tpl.node_parents[m]
            y = pos[m] - pos[p] if p >= 0 else np.array([0.0, 1.0, 0.0])
        y = y / np.linalg.norm(y)
        helper = np.array([0.0, 0.0, 1.0]) if abs(y[2]) < 0.9 else np.array([1.0, 0, 0])
        x = np.cross(y, helper)
        x /= np.linalg.norm(x)
        frame = np.stack([x, y, np.cross(x, y)], axis=1)
        roll = quat_to_matrix(quat_from_axis_angle(y, rng.uniform(-np.pi, np.pi)))
        new[m, :3, :3] = roll @ frame
    return _with_world(tpl, new)


def t_pose(tpl: Template) -> Template:
    """The body re-bound in T-pose (`arms_at` 0 degrees)."""
    return arms_at(tpl, 0.0)


def arms_at(tpl: Template, below: float) -> Template:
    """The body re-bound with its arms `below` degrees under the horizontal: each upper arm
    (MakeHuman names) turned about the body's front axis at the shoulder joint until its bone
    is there, the mesh skinned into that posture by linear blend skinning, and the result
    made the bind pose."""
    world = _world(tpl)
    names = tpl.node_names
    kids = [[] for _ in names]
    for m, p in enumerate(tpl.node_parents):
        if p >= 0:
            kids[p].append(m)
    for s in "lr":
        u, f = names.index(f"upperarm_{s}"), names.index(f"lowerarm_{s}")
        q = world[u, :3, 3].copy()
        d = world[f, :3, 3] - q
        angle = (np.arctan2(-d[1], abs(d[0])) - np.radians(below)) * np.sign(d[0])  # about +Z
        turn = np.eye(4)
        turn[:3, :3] = quat_to_matrix(quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), angle))
        turn[:3, 3] = q - turn[:3, :3] @ q
        stack = [u]
        while stack:
            m = stack.pop()
            world[m] = turn @ world[m]
            stack += kids[m]
    palette = world[None, tpl.skin_joints] @ tpl.inverse_bind.astype(np.float64)
    pos, nrm = linear_blend_skin(tpl.positions, tpl.normals, tpl.joints, tpl.weights, palette)
    return _with_world(tpl, world, positions=pos[0].astype(np.float32),
                       normals=nrm[0].astype(np.float32))
