"""Ways to change a rig without changing the body, for the tests of roles, segments and
measurements: the whole character moved or turned, joint frames re-oriented, Mixamo names, end
sites, twist bones. Each returns a new Template whose bind pose still reproduces the mesh.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from crowd import gltf_io
from crowd.animation import rest_pose
from crowd.skinning import global_matrices, local_matrices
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
MOTION = {"z_up": rot_x(90.0), "turned_and_moved": rot_y(37.0), "tilted": tilted(),
          "all_at_once": tilted()}
