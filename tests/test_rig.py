"""Joint roles and bone frames (crowd.analysis.rig) on the sample models, and on those models moved,
renamed and re-framed the ways a user's rig may differ: Mixamo names, a Z-up or turned body
off the origin, joint frames in arbitrary orientations, mirrored names, no names at all.

The models live in ../shared/models; tests that need them skip with a reason without it.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pygltflib
import pytest
from rig_changes import CHANGES, MIXAMO, MOTION, SERIES, load, mixamo, renamed

from crowd.analysis.rig import (
    REQUIRED_ROLES,
    ROLES,
    Rig,
    RigError,
    find_rig,
    lcs_matrices,
    load_mapping,
    name_hint,
)
from crowd.errors import CrowdError
from crowd.exchange import gltf_io
from crowd.motion.skinning import pose_template
from crowd.template import Template
from helpers import cylinder_chain

# The roles of the MakeHuman bodies, by joint name.
MAKEHUMAN_ROLES = {
    "pelvis": "pelvis", "spine_1": "spine_01", "spine_2": "spine_02", "spine_3": "spine_03",
    "neck": "neck_01", "head": "head",
    **{f"{r}_{s}": f"{n}_{s}" for s in "lr"
       for r, n in (("clavicle", "clavicle"), ("upper_arm", "upperarm"),
                    ("forearm", "lowerarm"), ("hand", "hand"), ("thigh", "thigh"),
                    ("calf", "calf"), ("foot", "foot"), ("toe", "ball"))},
}

# CesiumMan / RiggedFigure joint names (from the sidecar) -> role.
CESIUM_ROLES = {
    "pelvis": "torso_joint_1", "spine_1": "torso_joint_2", "spine_2": "torso_joint_3",
    "neck": "neck_joint_1", "head": "neck_joint_2",
    **{f"{r}_{s}": f"{limb}_joint_{s.upper()}_{i}" for s in "lr"
       for r, limb, i in (("upper_arm", "arm", 1), ("forearm", "arm", 2), ("hand", "arm", 3),
                          ("thigh", "leg", 1), ("calf", "leg", 2), ("foot", "leg", 3),
                          ("toe", "leg", 5))},
}


def with_cesium_names(models_dir, rel: str) -> Template:
    """A Khronos figure with the sidecar's joint names (its file has none)."""
    tpl = load(models_dir, rel)
    names = json.loads((models_dir / "khronos" / "joint_names.json").read_text())["nodes"]
    # Template skin order is the file's skins[0].joints order: name the joints through it.
    file_joints = pygltflib.GLTF2().load(str(models_dir / rel)).skins[0].joints
    node_names = list(tpl.node_names)
    for j, file_node in enumerate(file_joints):
        node_names[tpl.skin_joints[j]] = names[str(file_node)]
    return dataclasses.replace(tpl, node_names=node_names)


def names_of(tpl: Template, rig: Rig) -> dict[str, str]:
    return {role: tpl.joint_names()[j] for role, j in rig.roles.items()}


# --- the sample models -------------------------------------------------------------------

@pytest.mark.parametrize("sex", ["female", "male"])
def test_makehuman_roles_and_axes(models_dir, sex):
    tpl = load(models_dir, f"makehuman/makehuman_{sex}.glb")
    rig = find_rig(tpl)
    assert names_of(tpl, rig) == MAKEHUMAN_ROLES
    # The body stands along +Y facing +Z (glTF): up, front and left within 2 degrees.
    for axis, want in ((rig.up, (0, 1, 0)), (rig.front, (0, 0, 1)), (rig.left, (1, 0, 0))):
        assert axis @ np.asarray(want) > np.cos(np.radians(2.0)), axis
    assert rig.notes == ()


@pytest.mark.parametrize("rel", ["khronos/CesiumMan.glb", "khronos/RiggedFigure.glb"])
def test_khronos_figures_found_without_names(models_dir, rel):
    """No names in the files: the roles come from topology and geometry alone, and match the
    sidecar's names (which are only attached afterwards, for the comparison)."""
    rig = find_rig(load(models_dir, rel))
    named = with_cesium_names(models_dir, rel)
    assert names_of(named, rig) == CESIUM_ROLES
    p = rig.positions
    assert (p[rig.roles["head"]] - p[rig.roles["foot_l"]]) @ rig.up > 1.0  # metres
    assert (p[rig.roles["toe_l"]] - p[rig.roles["foot_l"]]) @ rig.front > 0.02


def test_hints_do_not_override_geometry_for_misleading_names(models_dir):
    """The sidecar calls every leg joint 'leg_joint_*' (a calf, by its name): the names do not
    name thigh, calf and foot once each, so the bone lengths decide and nothing changes."""
    named = with_cesium_names(models_dir, "khronos/CesiumMan.glb")
    rig = find_rig(named)
    assert names_of(named, rig) == CESIUM_ROLES
    assert any("leg_joint_L_1" in n and "thigh_l" in n for n in rig.notes)


@pytest.mark.parametrize("change", list(CHANGES))
def test_roles_and_frames_survive_a_changed_rig(models_dir, change):
    base = load(models_dir, "makehuman/makehuman_female.glb")
    changed = CHANGES[change](base)
    # The change itself is sound: the bind pose still reproduces the mesh.
    posed = pose_template(changed, None, [0.0]).positions[0]
    assert np.abs(posed - changed.positions).max() < 1e-4
    rig0, rig1 = find_rig(base), find_rig(changed)
    assert rig1.roles == rig0.roles  # added joints come after the body's own
    rot = MOTION.get(change, np.eye(3))
    for a0, a1 in ((rig0.up, rig1.up), (rig0.front, rig1.front), (rig0.left, rig1.left)):
        np.testing.assert_allclose(a1, rot @ a0, atol=1e-5)
    # Every joint's LCS sees every vertex where it did before, within 0.05 mm: float32 bind
    # matrices metres from the origin move a joint by ~1 µm, which turns a 7 cm bone (the
    # pelvis's) by ~15 µrad.
    for j in rig0.roles.values():
        np.testing.assert_allclose(rig1.to_local(j, changed.positions),
                                   rig0.to_local(j, base.positions), atol=5e-5)


@pytest.mark.parametrize("change", list(SERIES))
def test_joints_added_along_a_chain_keep_the_roles_where_they_were(models_dir, change):
    """Limb bones split in series (named as MPFB does, or not named), a neck of three joints,
    the pelvis joint off the body, Blender frames: every role sits where it did (the first
    joint of a split bone, the neck's lowest joint), the body axes are the original's."""
    base = load(models_dir, "makehuman/makehuman_male.glb")
    changed = SERIES[change](base)
    rig0, rig1 = find_rig(base), find_rig(changed)
    assert set(rig1.roles) == set(rig0.roles)
    rot = MOTION.get(change, np.eye(3))
    shift = changed.positions[0] - base.positions[0] @ rot.T
    for role, j in rig0.roles.items():
        if role == "pelvis" and change in ("root_behind", "all_at_once"):
            continue  # the one joint that moved
        np.testing.assert_allclose(rig1.positions[rig1.roles[role]],
                                   rig0.positions[j] @ rot.T + shift, atol=1e-5, err_msg=role)
    for a0, a1 in ((rig0.up, rig1.up), (rig0.front, rig1.front)):
        np.testing.assert_allclose(a1, rot @ a0, atol=1e-5)


def test_mirrored_names_lose_to_geometry_and_are_noted(models_dir):
    base = load(models_dir, "makehuman/makehuman_female.glb")
    swap = {n: n[:-2] + {"_l": "_r", "_r": "_l"}[n[-2:]] for n in base.node_names
            if n[-2:] in ("_l", "_r")}
    rig = find_rig(renamed(base, swap))
    assert rig.roles == find_rig(base).roles
    assert any("'thigh_r' is named for the right side but lies on the body's left" in n
               for n in rig.notes)


def test_lcs_puts_the_joint_at_the_origin_and_the_bone_on_x(models_dir):
    tpl = CHANGES["tilted"](load(models_dir, "makehuman/makehuman_male.glb"))
    rig = find_rig(tpl)
    rot = rig.lcs[:, :3, :3]
    np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2), np.tile(np.eye(3), (len(rot), 1, 1)),
                               atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-9)
    for j in range(tpl.num_joints):
        np.testing.assert_allclose(rig.to_local(j, rig.positions[j]), 0.0, atol=1e-9)
        if rig.child[j] >= 0:
            c = rig.to_local(j, rig.positions[rig.child[j]])
            assert c[0] > 0 and np.hypot(c[1], c[2]) < 1e-9
    # +Z is the front made orthogonal to the bone: it leans forward and has no sideways part
    # the front lacks. The thigh runs down, so its +Z is nearly the front itself.
    thigh = rig.lcs[rig.roles["thigh_l"], 2, :3]
    assert thigh @ rig.front > 0.99
    # Along the role chains: thigh -> calf -> foot -> toe; leaf joints continue the parent.
    r = rig.roles
    assert rig.child[r["thigh_l"]] == r["calf_l"] and rig.child[r["foot_l"]] == r["toe_l"]
    assert rig.child[r["spine_3"]] == r["neck"] and rig.child[r["neck"]] == r["head"]
    for leaf, parent in (("head", "neck"), ("hand_l", "forearm_l"), ("toe_r", "foot_r")):
        assert rig.child[r[leaf]] == -1
        np.testing.assert_allclose(rig.lcs[r[leaf], 0, :3], rig.lcs[r[parent], 0, :3],
                                   atol=1e-12)


def test_lcs_of_a_bone_along_the_front_uses_up():
    up, front = np.array([0.0, 1, 0]), np.array([0.0, 0, 1])
    axes = np.array([front, [0, -0.6, 0.8], [0.05, 0.0, 1.0] / np.linalg.norm([0.05, 0, 1])])
    m = lcs_matrices(axes, np.zeros((3, 3)), up, front)
    assert m.shape == (3, 4, 4) and m.dtype == np.float64
    # Exactly forward: +Y is up, so +Z = X x Y is the body's right (-X here).
    np.testing.assert_allclose(m[0, :3, :3], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)
    # A foot bone (forward and down) is far enough from the front: +Z is the front made
    # orthogonal to it, leaning up.
    np.testing.assert_allclose(m[1, 2, :3], [0, 0.8, 0.6], atol=1e-12)
    # 2.9 degrees from the front (within PARALLEL_DEG): up decides, +Y stays up.
    np.testing.assert_allclose(m[2, 1, :3], up, atol=1e-12)


def test_rig_shapes_and_dtypes(models_dir):
    tpl = load(models_dir, "khronos/CesiumMan.glb")
    rig = find_rig(tpl)
    j = tpl.num_joints
    assert rig.parents.shape == (j,) and rig.parents.dtype == np.int32
    assert rig.positions.shape == (j, 3) and rig.positions.dtype == np.float64
    assert rig.child.shape == (j,) and rig.child.dtype == np.int32
    assert rig.lcs.shape == (j, 4, 4) and rig.lcs.dtype == np.float64
    assert all(a.shape == (3,) for a in (rig.up, rig.front, rig.left))
    np.testing.assert_allclose(np.cross(rig.up, rig.front), rig.left, atol=1e-12)
    assert set(REQUIRED_ROLES) <= set(rig.roles) <= set(ROLES) | {"spine_1", "spine_2"}
    assert rig.spine == [rig.roles["spine_1"], rig.roles["spine_2"]]
    frame = rig.body_frame()
    np.testing.assert_allclose(frame.T @ rig.up, [0, 1, 0], atol=1e-12)
    with pytest.raises(RigError, match="no joint has the role 'clavicle_l'"):
        rig.joint("clavicle_l")


# --- what is not a humanoid --------------------------------------------------------------

@pytest.mark.parametrize("rel", ["khronos/RiggedSimple.glb", "khronos/SimpleSkin.gltf"])
def test_non_humanoid_sample_is_refused_with_the_missing_roles(models_dir, rel):
    with pytest.raises(RigError) as info:
        find_rig(load(models_dir, rel))
    err = info.value
    assert isinstance(err, CrowdError)
    assert set(err.missing) == set(REQUIRED_ROLES)
    text = str(err)
    assert rel.split("/")[-1] in text and "not a humanoid skeleton" in text
    assert "pelvis: no joint has three long child chains" in text


def test_tube_in_code_is_refused():
    with pytest.raises(RigError, match="pelvis"):
        find_rig(cylinder_chain(lengths=(0.4, 0.4, 0.4)))


# --- names and mapping files ---------------------------------------------------------------

@pytest.mark.parametrize("name, hint", [
    ("mixamorig:LeftUpLeg", ("thigh", "l")), ("mixamorig:RightLeg", ("calf", "r")),
    ("mixamorig:LeftArm", ("upper_arm", "l")), ("mixamorig:RightForeArm", ("forearm", "r")),
    ("mixamorig:LeftShoulder", ("clavicle", "l")), ("mixamorig:Hips", ("pelvis", None)),
    ("mixamorig:Spine2", ("spine", None)), ("mixamorig:LeftToeBase", ("toe", "l")),
    ("mixamorig:LeftHandIndex1", (None, "l")), ("mixamorig:HeadTop_End", (None, None)),
    ("upperarm_l", ("upper_arm", "l")), ("lowerarm_r", ("forearm", "r")),
    ("upperarm_twist_01_l", (None, "l")), ("ball_r", ("toe", "r")), ("neck_01", ("neck", None)),
    ("upper_arm_l", ("upper_arm", "l")), ("toe_r", ("toe", "r")), ("spine_3", ("spine", None)),
    ("DEF-thigh.L", ("thigh", "l")), ("Bip01 R Calf", ("calf", "r")), ("L_Hip", ("thigh", "l")),
    ("hip", ("pelvis", None)), ("leg_joint_R_2", ("calf", "r")), ("", (None, None)),
])
def test_name_hints(name, hint):
    assert name_hint(name) == hint


def write(tmp_path, text: str):
    path = tmp_path / "roles.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_complete_mapping_file(models_dir, tmp_path):
    tpl = mixamo(load(models_dir, "makehuman/makehuman_female.glb"))
    lines = [f'{role} = "mixamorig:{MIXAMO[name]}"' for role, name in MAKEHUMAN_ROLES.items()
             if not role.startswith("spine_")]
    lines.append('spine = ["mixamorig:Spine", "mixamorig:Spine1", "mixamorig:Spine2"]')
    path = write(tmp_path, "\n".join(lines) + "\n")
    assert load_mapping(path)["spine_3"] == "mixamorig:Spine2"
    assert find_rig(tpl, path).roles == find_rig(tpl).roles


def test_partial_mapping_overrides_one_role(models_dir, tmp_path):
    tpl = load(models_dir, "makehuman/makehuman_female.glb")
    rig = find_rig(tpl, write(tmp_path, 'hand_l = "middle_01_l"\n'))
    names = tpl.joint_names()
    assert names[rig.roles["hand_l"]] == "middle_01_l"
    assert "hand_l" not in [r for r, j in rig.roles.items() if names[j] == "hand_l"]
    # The forearm's bone now points at the overriding joint.
    assert rig.child[rig.roles["forearm_l"]] == names.index("middle_01_l")
    assert names_of(tpl, rig)["hand_r"] == "hand_r"


@pytest.mark.parametrize("text, match", [
    ('hnad_l = "hand_l"\n', r"roles\.toml: key 'hnad_l' is not a role"),
    ('hand_l = "hnad_l"\n', r"hand_l = 'hnad_l'.*no joint of that name.*did you mean 'hand_l'"),
    ("hand_l = 3\n", r"key 'hand_l': expected a joint name \(string\), got int"),
    ('hand_l = "hand_l"\nhand_r = "hand_l"\n', r"hand_r and hand_l are both 'hand_l'"),
    ('hand_l = "hand_l\n', r"roles\.toml: not valid TOML"),
    ('spine_2 = "spine_02"\n', r"numbered spine_1\.\.spine_n without gaps; got spine_2"),
])
def test_bad_mapping_files(models_dir, tmp_path, text, match):
    tpl = load(models_dir, "makehuman/makehuman_female.glb")
    with pytest.raises(RigError, match=match):
        find_rig(tpl, write(tmp_path, text))


def test_mapping_cannot_rescue_a_tube(tmp_path):
    with pytest.raises(RigError, match="does not name every required role") as info:
        find_rig(cylinder_chain(), {"pelvis": "bone_0", "spine_1": "bone_1"})
    assert "pelvis" not in info.value.missing and "head" in info.value.missing


# --- our own mannequins ------------------------------------------------------------------

def test_mannequin_roles_are_its_joint_names():
    from crowd.exchange.resources import default_template_path

    path = default_template_path("female")
    if not path.is_file():
        pytest.skip(f"{path} not generated yet (crowd mannequin --all writes it)")
    tpl = gltf_io.load(path)
    rig = find_rig(tpl)
    names = names_of(tpl, rig)
    same = {r: n for r, n in names.items() if not r.startswith("spine_")}
    assert same == {r: r for r in same}, names
    assert [names[f"spine_{i + 1}"] for i in range(len(rig.spine))] == \
        [f"spine_{i + 1}" for i in range(len(rig.spine))]
    assert rig.notes == ()
