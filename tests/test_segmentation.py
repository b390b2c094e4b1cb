"""Segmentation (crowd.analysis.segmentation, paper §3.2.3-3.2.5): every vertex in exactly one
plausible segment, the same segments for the same body bound in A-pose and in T-pose, moved,
re-framed or renamed, welded seams in one piece, defected weights harmless; and the
`crowd segment` command.

The models live in ../shared/models; tests that need them skip with a reason without it.
"""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np
import pytest
from rig_changes import CHANGES, SERIES, load

from crowd.analysis.rig import find_rig
from crowd.analysis.segmentation import REGION_ID, REGIONS, SEGMENT_COLORS, SEGMENTS, segment
from crowd.app.cli import main
from crowd.exchange import gltf_io
from crowd.exchange.png import read_png
from crowd.exchange.resources import default_template_path
from crowd.mesh import weld_map
from crowd.motion.animation import rest_pose
from crowd.motion.skinning import global_matrices, local_matrices, pose_template
from crowd.template import Template
from crowd.transforms import decompose_trs, quat_from_axis_angle, quat_to_matrix

MAKEHUMAN = ["makehuman/makehuman_female.glb", "makehuman/makehuman_male.glb"]
ALL = MAKEHUMAN + ["khronos/CesiumMan.glb", "khronos/RiggedFigure.glb"]
LIMB_PARTS = ("upper_arm", "forearm", "hand", "thigh", "calf", "foot")
POSTURE_AGREEMENT = 0.995  # the bar: A-pose and T-pose labels agree on 99.5 %


def agreement(a, b) -> float:
    return float(np.mean(a.labels == b.labels))


def areas(tpl: Template) -> np.ndarray:
    """(V,) float64 a third of the area of each triangle around each vertex (m²)."""
    p = tpl.positions.astype(np.float64)
    tri = tpl.triangles.astype(np.int64)
    a = 0.5 * np.linalg.norm(np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]),
                             axis=1)
    return np.bincount(tri.ravel(), weights=np.repeat(a / 3, 3), minlength=len(p))


def rebound_in_t_pose(tpl: Template) -> Template:
    """The same body, vertex order and weights, bound with its upper arms horizontal: the arms
    are raised about the front axis through the shoulders by the rest pose's node transforms,
    skinned with crowd.motion.skinning, and the result taken as the new bind pose (inverse bind
    matrices from the new joint world matrices)."""
    rig = find_rig(tpl)
    local = local_matrices(rest_pose(tpl))[0]
    world = global_matrices(local[None], tpl.node_parents)[0]
    trans, rots, scales = (a.copy() for a in (tpl.node_translations, tpl.node_rotations,
                                              tpl.node_scales))
    for s, outward in (("l", rig.left), ("r", -rig.left)):
        shoulder = rig.positions[rig.roles[f"upper_arm_{s}"]]
        bone = rig.positions[rig.roles[f"forearm_{s}"]] - shoulder
        lift = np.arctan2(bone @ rig.up, bone @ outward)
        turn = np.eye(4)
        turn[:3, :3] = quat_to_matrix(quat_from_axis_angle(rig.front, -lift if s == "l"
                                                           else lift))
        about = np.eye(4)
        about[:3, 3] = shoulder
        delta = about @ turn @ np.linalg.inv(about)               # world-space turn
        node = int(tpl.skin_joints[rig.roles[f"upper_arm_{s}"]])
        parent = world[tpl.node_parents[node]]
        new_local = np.linalg.inv(parent) @ delta @ parent @ local[node]
        t, q, sc = decompose_trs(new_local)
        trans[node], rots[node], scales[node] = t, q, sc
    raised = dataclasses.replace(tpl, node_translations=trans, node_rotations=rots,
                                 node_scales=scales)
    posed = pose_template(raised, None, [0.0])
    ibm = np.linalg.inv(posed.world[0][tpl.skin_joints])
    return dataclasses.replace(raised, positions=posed.positions[0].astype(np.float32),
                               normals=posed.normals[0].astype(np.float32),
                               inverse_bind=ibm.astype(np.float32), name=f"{tpl.name} (T)")


@pytest.mark.parametrize("rel", ALL)
def test_every_vertex_has_exactly_one_segment(models_dir, rel):
    tpl = load(models_dir, rel)
    seg = segment(tpl)
    v = tpl.num_vertices
    assert seg.labels.shape == (v,) and seg.labels.dtype == np.uint8
    assert seg.regions.shape == (v,) and seg.regions.dtype == np.uint8
    assert seg.joint.shape == (v,) and seg.joint.dtype == np.int32
    assert seg.t_pose.shape == (v, 3) and seg.t_pose.dtype == np.float64
    assert int(seg.labels.max()) < len(SEGMENTS) and int(seg.regions.max()) < len(REGIONS)
    counts = seg.counts()
    assert list(counts) == list(SEGMENTS) and sum(counts.values()) == v
    assert min(counts.values()) > 0, counts
    # Each segment comes from one region: head / arm / leg / torso.
    region_of = {"head": "head", "neck": "torso", "chest": "torso", "abdomen": "torso",
                 "pelvis": "torso", **{f"{p}_{s}": f"{'arm' if p in LIMB_PARTS[:3] else 'leg'}"
                                       f"_{s}" for p in LIMB_PARTS for s in "lr"}}
    for name, region in region_of.items():
        assert np.all(seg.regions[seg.mask(name)] == REGION_ID[region]), name


@pytest.mark.parametrize("rel", MAKEHUMAN)
def test_makehuman_segments_are_symmetric_and_plausible(models_dir, rel):
    tpl = load(models_dir, rel)
    rig = find_rig(tpl)
    seg = segment(tpl, rig)
    counts = seg.counts()
    for part in LIMB_PARTS:
        left, right = counts[f"{part}_l"], counts[f"{part}_r"]
        assert abs(left - right) <= 0.03 * max(left, right), (part, left, right)
    # Shares of the skin's area, not vertex counts (the face and hands are finely meshed).
    share = np.bincount(seg.labels, weights=areas(tpl), minlength=len(SEGMENTS))
    share = dict(zip(SEGMENTS, share / share.sum(), strict=True))
    bounds = {"head": (0.05, 0.14), "upper_arm_l": (0.02, 0.07), "forearm_l": (0.015, 0.05),
              "hand_l": (0.01, 0.04), "thigh_l": (0.07, 0.14), "calf_l": (0.04, 0.10),
              "foot_l": (0.015, 0.05)}
    for name, (lo, hi) in bounds.items():
        assert lo <= share[name] <= hi, (name, share[name])
    torso = sum(share[n] for n in ("neck", "chest", "abdomen", "pelvis"))
    assert 0.25 <= torso <= 0.40, torso
    # Each segment lies where its joints are: left parts left of the pelvis, the head above
    # the neck's base, limb segments along their bones.
    pos = tpl.positions.astype(np.float64)
    lateral = (pos - rig.positions[rig.roles["pelvis"]]) @ rig.left
    for part in LIMB_PARTS:
        assert np.all(lateral[seg.mask(f"{part}_l")] > 0) and \
            np.all(lateral[seg.mask(f"{part}_r")] < 0), part
    height = pos @ rig.up
    assert height[seg.mask("head")].min() > rig.positions[rig.roles["neck"]] @ rig.up - 0.01
    for part, child in (("thigh", "calf"), ("calf", "foot"), ("upper_arm", "forearm"),
                        ("forearm", "hand")):
        j, c = rig.roles[f"{part}_l"], rig.roles[f"{child}_l"]
        x = rig.to_local(j, pos[seg.mask(f"{part}_l")])[:, 0]
        length = rig.to_local(j, rig.positions[c])[0]
        lo, hi = np.percentile(x, [5, 95])
        assert -0.15 * length < lo and hi < 1.1 * length, (part, lo, hi, length)


@pytest.mark.parametrize("rel", MAKEHUMAN)
def test_makehuman_rebound_in_t_pose_gets_the_same_segments(models_dir, rel):
    a_pose = load(models_dir, rel)
    t_pose = rebound_in_t_pose(a_pose)
    rig_t = find_rig(t_pose)
    # The re-binding really raised the arms: the upper arms are now horizontal.
    for s in "lr":
        bone = rig_t.positions[rig_t.roles[f"forearm_{s}"]] - \
            rig_t.positions[rig_t.roles[f"upper_arm_{s}"]]
        assert abs(bone @ rig_t.up) < 1e-4 * np.linalg.norm(bone)
    seg_a, seg_t = segment(a_pose), segment(t_pose, rig_t)
    assert agreement(seg_a, seg_t) >= POSTURE_AGREEMENT
    # Both bindings reach the same T posture, though one was re-bound through the skinning
    # module's node transforms and the other is raised by segmentation's own LBS: exactly
    # (0.01 mm) where a vertex follows one joint; where it blends several, within 5 mm for
    # 99 % and 1.5 cm for all, since skinning a skinned blend is not one blend and an arm
    # weight below DEFECT_WEIGHT moved the re-bound vertex but does not move it back.
    gap = np.linalg.norm(seg_a.t_pose - seg_t.t_pose, axis=1)
    rigid = a_pose.weights.max(axis=1) > 0.999
    assert gap[rigid].max() < 1e-5
    assert np.percentile(gap, 99) < 5e-3 and gap.max() < 1.5e-2


def test_mannequin_a_and_t_pose_get_the_same_segments():
    paths = [default_template_path("female", pose) for pose in ("a", "t")]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        pytest.skip(f"shipped mannequin(s) not generated yet: {', '.join(missing)} "
                    "(crowd mannequin --all writes them)")
    a_pose, t_pose = (gltf_io.load(p) for p in paths)
    assert a_pose.num_vertices == t_pose.num_vertices
    assert agreement(segment(a_pose), segment(t_pose)) >= POSTURE_AGREEMENT


@pytest.mark.parametrize("change", list(CHANGES))
def test_moved_reframed_or_renamed_template_gets_the_same_segments(models_dir, change):
    base = load(models_dir, "makehuman/makehuman_female.glb")
    # Vertices exactly on a cut plane may fall either way under float32 rounding.
    assert agreement(segment(base), segment(CHANGES[change](base))) >= 0.999


@pytest.mark.parametrize("change", list(SERIES))
@pytest.mark.parametrize("sex", ["female", "male"])
def test_joints_along_a_chain_or_a_pelvis_off_the_body_change_no_segment(models_dir, sex,
                                                                          change):
    """Split limb bones, a three-joint neck, Blender frames, and the pelvis joint 6 cm behind
    the body (the legs are cut at the hip joints' level, the pelvis's bone counts as up)."""
    base = load(models_dir, f"makehuman/makehuman_{sex}.glb")
    assert agreement(segment(base), segment(SERIES[change](base))) >= 0.999


def test_welded_copies_share_a_segment(models_dir):
    """Split a third of the triangles off onto copies of their vertices (what exporters do at
    UV seams) and give the copies scrambled weights: every copy still gets its original's
    segment."""
    tpl = load(models_dir, "makehuman/makehuman_female.glb")
    rng = np.random.default_rng(7)
    v = tpl.num_vertices
    cut = rng.random(len(tpl.triangles)) < 1 / 3
    corners = np.unique(tpl.triangles[cut])
    copy_of = np.full(v, -1, dtype=np.int64)
    copy_of[corners] = v + np.arange(len(corners))
    tri = tpl.triangles.astype(np.int64).copy()
    tri[cut] = copy_of[tri[cut]]
    scrambled = rng.permuted(tpl.weights[corners], axis=1)
    split = dataclasses.replace(
        tpl, positions=np.concatenate([tpl.positions, tpl.positions[corners]]),
        normals=np.concatenate([tpl.normals, tpl.normals[corners]]),
        triangles=tri.astype(np.uint32),
        joints=np.concatenate([tpl.joints, tpl.joints[corners]]),
        weights=np.concatenate([tpl.weights, scrambled]))
    seg = segment(split)
    np.testing.assert_array_equal(seg.labels[v:], seg.labels[corners])
    rep = weld_map(split.positions)
    np.testing.assert_array_equal(seg.labels, seg.labels[rep])
    assert agreement(segment(tpl), dataclasses.replace(seg, labels=seg.labels[:v])) > 0.999


def test_defected_weights_do_not_pull_vertices_into_a_limb(models_dir):
    """Give every vertex the left arm has no weight on a stray 8 % on the left hand, the kind
    of near-zero weight hand painting leaves on other limbs (§3.2.1): none of them joins the
    left arm, and the segments barely move (a vertex that loses 8 % of its other weights may
    cross a majority)."""
    tpl = load(models_dir, "makehuman/makehuman_female.glb")
    rig = find_rig(tpl)
    clean = segment(tpl, rig)
    left_arm_joints = [j for j in range(tpl.num_joints)
                       if _descends(rig.parents, j, rig.roles["upper_arm_l"])]
    free = ~np.isin(tpl.joints, left_arm_joints).any(axis=1)
    joints, weights = tpl.joints.copy(), tpl.weights.astype(np.float64).copy()
    slot = np.argmin(weights, axis=1)                 # the smallest influence makes room
    rows = np.nonzero(free)[0]
    weights[rows, slot[rows]] = 0.0
    weights[rows] *= 0.92 / weights[rows].sum(axis=1, keepdims=True)
    weights[rows, slot[rows]] = 0.08
    joints[rows, slot[rows]] = rig.roles["hand_l"]
    seg = segment(dataclasses.replace(tpl, joints=joints, weights=weights.astype(np.float32)),
                  rig)
    assert free.mean() > 0.8  # most of the body now carries some left-hand weight
    left_arm = [SEGMENTS.index(f"{p}_l") for p in ("upper_arm", "forearm", "hand")]
    assert not np.isin(seg.labels[free], left_arm).any()
    assert agreement(clean, seg) >= 0.995


def _descends(parents: np.ndarray, j: int, root: int) -> bool:
    while j >= 0 and j != root:
        j = int(parents[j])
    return j == root


def test_analysis_of_a_27k_vertex_template_is_fast(models_dir):
    """Roles, frames and segments of a 26 760-vertex template (the MakeHuman body twice over,
    every vertex welded to a twin: the weld map's worst case) well under 2 s."""
    tpl = load(models_dir, "makehuman/makehuman_male.glb")
    v = tpl.num_vertices
    twice = dataclasses.replace(
        tpl, positions=np.concatenate([tpl.positions] * 2),
        normals=np.concatenate([tpl.normals] * 2),
        triangles=np.concatenate([tpl.triangles, tpl.triangles + v]).astype(np.uint32),
        joints=np.concatenate([tpl.joints] * 2), weights=np.concatenate([tpl.weights] * 2))
    start = time.perf_counter()
    seg = segment(twice, find_rig(twice))
    elapsed = time.perf_counter() - start
    assert elapsed < 2.0, f"{elapsed:.2f} s"
    np.testing.assert_array_equal(seg.labels[:v], seg.labels[v:])


# --- `crowd segment` ---------------------------------------------------------------------

def test_cli_json_and_picture(models_dir, tmp_path, capsys):
    path = models_dir / "makehuman" / "makehuman_female.glb"
    out = tmp_path / "seg.png"
    assert main(["segment", str(path), "--out", str(out), "--size", "160x240", "--json"]) == 0
    captured = capsys.readouterr()
    doc = json.loads(captured.out)
    assert doc["template"] == str(path) and doc["vertices"] == 13380
    assert list(doc["segments"]) == list(SEGMENTS)
    assert sum(doc["segments"].values()) == 13380
    assert f"wrote {out}" in captured.err
    img = read_png(out)
    assert img.shape == (240, 320, 3)
    # Both views show the body in many of the segment colours (lit, so compare hues loosely).
    srgb = np.round(255 * np.clip(SEGMENT_COLORS, 0, 1) ** (1 / 2.2)).astype(int)
    for half in (img[:, :160], img[:, 160:]):
        px = half.reshape(-1, 3).astype(int)
        dist = np.abs(px[:, None, :] - srgb[None]).sum(axis=2)
        seen = np.unique(np.argmin(dist, axis=1)[dist.min(axis=1) < 60])
        assert len(seen) >= 8, seen


def test_cli_table(models_dir, capsys):
    path = models_dir / "khronos" / "CesiumMan.glb"
    with pytest.warns(UserWarning, match="renormalised"):
        assert main(["segment", str(path), "--out", ""]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "CesiumMan.glb: 3273 vertices"
    rows = {line.split()[0]: int(line.split()[1]) for line in lines[2:]}
    assert list(rows) == list(SEGMENTS) and sum(rows.values()) == 3273


def test_cli_refuses_a_non_humanoid(models_dir, capsys):
    path = models_dir / "khronos" / "RiggedSimple.glb"
    assert main(["segment", str(path), "--out", ""]) == 2
    err = capsys.readouterr().err
    assert "crowd segment: error: RiggedSimple.glb: not a humanoid skeleton" in err
    assert "pelvis" in err
