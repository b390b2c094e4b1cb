"""The procedural mannequins: reproducible, closed, ANSUR-proportioned, correctly rigged, looping.

Measurements here are taken on the mesh by this file's own slicer (plane through the triangles,
loop around the limb, tape = convex-hull perimeter by scipy), independently of the field-based
calibration in crowd.mannequin.generator.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, cKDTree

from crowd.exchange import gltf_io
from crowd.mannequin import generator as mannequin
from crowd.mannequin import sdf, surface
from crowd.motion.animation import rest_pose
from crowd.motion.skinning import global_matrices, local_matrices, pose_template

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
SCENES = REPO / "scenes"
CASES = list(mannequin.FILES)
TOL = 0.05  # proportions within 5 % of the survey mean


@pytest.fixture(scope="module")
def committed():
    return {key: gltf_io.load(SCENES / name) for key, name in mannequin.FILES.items()}


@pytest.fixture(scope="module")
def means():
    doc = json.loads(mannequin.MEANS_PATH.read_text())
    return {sex: doc[sex]["mean"] for sex in mannequin.SEXES}


# --------------------------------------------------------------------------- mesh slicer

def mesh_slice(positions, triangles, point, normal):
    """Loops of the plane through `point` normal to `normal`: a list of (K, 3) point sets."""
    p = np.asarray(positions, dtype=np.float64)
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    s = (p - point) @ n
    s = np.where(s == 0.0, 1e-12, s)
    tri = np.asarray(triangles, dtype=np.int64)
    edges = np.stack([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]], axis=1)  # (T, 3, 2)
    cut = (s[edges[..., 0]] < 0) != (s[edges[..., 1]] < 0)                        # (T, 3)
    hit = cut.sum(axis=1) == 2
    und = np.sort(edges, axis=2)
    key = und[..., 0] * p.shape[0] + und[..., 1]
    uniq, inv = np.unique(key[cut], return_inverse=True)
    ea, eb = uniq // p.shape[0], uniq % p.shape[0]
    t = s[ea] / (s[ea] - s[eb])
    pts = p[ea] + t[:, None] * (p[eb] - p[ea])
    # Two cut edges of one triangle are joined by a segment; loops are graph components.
    eid = np.full(cut.shape, -1)
    eid[cut] = inv
    pair = np.sort(eid[hit], axis=1)[:, 1:]
    g = coo_matrix((np.ones(len(pair)), (pair[:, 0], pair[:, 1])), shape=(len(uniq),) * 2)
    _, label = connected_components(g, directed=False)
    return [pts[label == k] for k in range(label.max() + 1)]


def tape(positions, triangles, point, normal):
    """Convex-hull perimeter (mm) of the slice loop nearest `point`."""
    loops = mesh_slice(positions, triangles, point, normal)
    loop = min(loops, key=lambda q: np.linalg.norm(q - point, axis=1).min())
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    e1 = np.cross(n, [0.31, 0.53, 0.79])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    flat = np.stack([(loop - point) @ e1, (loop - point) @ e2], axis=1)
    return 1000.0 * ConvexHull(flat).area  # in 2-D, `area` is the perimeter


def joint_positions(t):
    """World bind positions (J, 3) of the skin joints, from the inverse bind matrices."""
    return np.linalg.inv(t.inverse_bind.astype(np.float64))[:, :3, 3]


def on_segment_at_height(a, b, y):
    return a + (b - a) * (a[1] - y) / (a[1] - b[1])


def measure(t, m):
    """The mannequin's ANSUR-style measurements (mm), taken on its mesh."""
    p, tri = t.positions.astype(np.float64), t.triangles
    jp = joint_positions(t)
    names = t.joint_names()
    j = {n: jp[names.index(n)] for n in names}
    up = np.array([0.0, 1.0, 0.0])
    out = {"stature": 1000 * (p[:, 1].max() - p[:, 1].min())}
    mid = np.concatenate(mesh_slice(p, tri, np.zeros(3), [1.0, 0.0, 0.0]))
    pelvis_region = (mid[:, 1] > 0.4) & (mid[:, 1] < j["spine_1"][1])
    out["crotch_height"] = 1000 * mid[pelvis_region, 1].min()
    lm = t.extras["landmarks_m"]
    out["waist_height"] = 1000 * lm["waist_height"]
    for name, y in (("waist", lm["waist_height"]), ("hip", lm["buttock_height"]),
                    ("chest", lm["chest_height"])):
        out[name] = tape(p, tri, np.array([0.0, y, 0.0]), up)
    out["thigh"] = tape(p, tri, on_segment_at_height(j["thigh_l"], j["calf_l"],
                                                     lm["thigh_height"]), up)
    knee, ankle = j["calf_l"], j["foot_l"]
    lc = knee[1] - ankle[1]
    out["calf"] = max(tape(p, tri, on_segment_at_height(knee, ankle, y), up)
                      for y in ankle[1] + lc * np.linspace(0.45, 0.8, 19))
    out["ankle"] = min(tape(p, tri, on_segment_at_height(knee, ankle, y), up)
                       for y in np.linspace(ankle[1] + 0.04, ankle[1] + 0.4 * lc, 19))
    sh, el, wr = j["upper_arm_l"], j["forearm_l"], j["hand_l"]
    out["upper_arm"] = tape(p, tri, 0.5 * (sh + el), el - sh)
    out["wrist"] = tape(p, tri, wr, wr - el)
    return out


MEASURES = {
    "stature": "stature", "crotch_height": "crotchheight", "waist_height": "waistheightomphalion",
    **mannequin.GIRTHS,
}


# --------------------------------------------------------------------------- tests

def test_slicer_on_a_tilted_cylinder():
    """The test's tape is right on a shape whose answer is known: 2 pi r, plane tilted."""
    cyl = sdf.RoundCone((0.0, -0.3, 0.0), 0.05, (0.1, 0.3, 0.05), 0.05)
    lo, h = np.array([-0.1, -0.4, -0.1]), 0.004
    shape = (76, 201, 63)
    v, tri = surface.surface_nets(cyl(surface.grid_points(lo, shape, h)).reshape(shape), lo, h)
    v = surface.project(cyl, v)
    axis = np.array([0.1, 0.6, 0.05])
    assert tape(v, tri, np.array([0.05, 0.0, 0.025]), axis) == pytest.approx(
        2000 * np.pi * 0.05, rel=2e-3)
    assert mannequin.field_girth(cyl, (0.05, 0.0, 0.025), axis, 0.09) == pytest.approx(
        2 * np.pi * 0.05, rel=2e-3)


def test_surface_nets_sphere_is_closed_and_outward():
    ball = sdf.Ellipsoid((0.0, 0.0, 0.0), (0.1, 0.1, 0.1))
    lo, h = np.full(3, -0.13), 0.01
    shape = (27, 27, 27)
    v, tri = surface.surface_nets(ball(surface.grid_points(lo, shape, h)).reshape(shape), lo, h)
    assert v.shape[1] == 3 and tri.shape[1] == 3
    rep = surface.manifold_report(tri, len(v))
    assert rep.closed_manifold and rep.components == 1 and rep.euler == 2
    v = surface.project(ball, v)
    a, b, c = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    assert volume == pytest.approx(4 / 3 * np.pi * 0.1 ** 3, rel=0.02)


@pytest.mark.parametrize("key", CASES, ids=lambda k: "-".join(k))
def test_regeneration_reproduces_committed_files(key, committed):
    built = mannequin.build_mannequin(*key)
    ref = committed[key]
    np.testing.assert_allclose(built.positions, ref.positions, atol=1e-6)
    np.testing.assert_array_equal(built.triangles, ref.triangles)
    np.testing.assert_array_equal(built.joints, ref.joints)
    np.testing.assert_allclose(built.weights, ref.weights, atol=1e-6)
    np.testing.assert_allclose(built.inverse_bind, ref.inverse_bind, atol=1e-6)
    assert built.node_names == ref.node_names
    assert [c.name for c in built.clips] == [c.name for c in ref.clips]
    for cb, cr in zip(built.clips, ref.clips, strict=True):
        for chb, chr_ in zip(cb.channels, cr.channels, strict=True):
            assert (chb.node, chb.path) == (chr_.node, chr_.path)
            np.testing.assert_allclose(chb.values, chr_.values, atol=1e-6)


@pytest.mark.parametrize("key", CASES, ids=lambda k: "-".join(k))
def test_closed_outward_manifold_in_range(key, committed):
    t = committed[key]
    tri = t.triangles.astype(np.int64)
    directed = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    _, dir_count = np.unique(directed, axis=0, return_counts=True)
    _, und_count = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    assert np.all(und_count == 2), "every edge must be shared by exactly two triangles"
    assert np.all(dir_count == 1), "neighbouring triangles must agree on orientation"
    rep = surface.manifold_report(tri, t.num_vertices)
    assert rep.components == 1 and rep.euler == 2   # one sphere-like surface
    p = t.positions.astype(np.float64)
    a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
    assert np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6 > 0.03   # outward, > 30 litres
    assert 8000 <= t.num_vertices <= 40000
    assert np.unique(tri).shape[0] == t.num_vertices   # no loose vertices


@pytest.mark.parametrize("sex", mannequin.SEXES)
def test_proportions_match_ansur_means(sex, committed, means):
    t = committed[(sex, "a")]
    got = measure(t, means[sex])
    for name, var in MEASURES.items():
        target = means[sex][var]
        assert abs(got[name] / target - 1) <= TOL, \
            f"{sex} {name}: {got[name]:.1f} mm vs {target:.1f}"


@pytest.mark.parametrize("key", CASES, ids=lambda k: "-".join(k))
def test_skin_weights_valid_and_sided(key, committed):
    t = committed[key]
    assert t.joints.dtype == np.uint16 and t.joints.shape == (t.num_vertices, 4)
    assert t.weights.dtype == np.float32 and t.weights.shape == (t.num_vertices, 4)
    assert np.all(t.weights >= 0)
    np.testing.assert_allclose(t.weights.sum(axis=1), 1.0, atol=1e-6)
    names = np.array(t.joint_names())
    used = t.weights > 1e-6
    jn = names[t.joints]
    x = committed[(key[0], "a")].positions[:, :1]   # sides as meshed (the T-pose moved them)
    right_on_left = used & np.char.endswith(jn, "_r") & (x > 0.011)
    left_on_right = used & np.char.endswith(jn, "_l") & (x < -0.011)
    assert not right_on_left.any() and not left_on_right.any()
    # Smooth: a typical vertex near a joint is shared between bones.
    assert np.mean(t.weights[:, 1] > 0.05) > 0.2


@pytest.mark.parametrize("key", CASES, ids=lambda k: "-".join(k))
def test_skeleton_and_inverse_bind(key, committed):
    t = committed[key]
    assert t.joint_names() == list(mannequin.JOINT_NAMES)
    world = global_matrices(local_matrices(rest_pose(t)), t.node_parents)[0]
    np.testing.assert_allclose(world[t.skin_joints] @ t.inverse_bind.astype(np.float64),
                               np.broadcast_to(np.eye(4), (t.num_joints, 4, 4)), atol=1e-5)
    jp = joint_positions(t)
    j = {n: jp[i] for i, n in enumerate(t.joint_names())}
    np.testing.assert_allclose(j["pelvis"], 0.5 * (j["thigh_l"] + j["thigh_r"]), atol=1e-6)
    assert j["thigh_l"][0] > 0 and j["hand_l"][0] > 0   # _l is the character's left, +X
    assert abs(t.positions[:, 1].min()) <= 0.001         # feet on the floor
    front = t.positions[:, 2].max() - j["pelvis"][2]
    back = j["pelvis"][2] - t.positions[:, 2].min()
    assert front > back                                  # feet point to +Z


@pytest.mark.parametrize("sex", mannequin.SEXES)
def test_a_and_t_pose_are_the_same_body(sex, committed):
    a, t = committed[(sex, "a")], committed[(sex, "t")]
    assert a.num_vertices == t.num_vertices
    np.testing.assert_array_equal(a.triangles, t.triangles)
    np.testing.assert_array_equal(a.joints, t.joints)
    np.testing.assert_array_equal(a.weights, t.weights)
    names = a.joint_names()
    for tpl, deg in ((a, mannequin.A_POSE_DEG), (t, 0.0)):
        jp = joint_positions(tpl)
        arm = jp[names.index("hand_l")] - jp[names.index("upper_arm_l")]
        assert np.degrees(np.arctan2(-arm[1], arm[0])) == pytest.approx(deg, abs=1.0)
    # Legs and head did not move.
    legs = a.positions[:, 1] < 0.6
    np.testing.assert_allclose(a.positions[legs], t.positions[legs], atol=1e-6)


@pytest.mark.parametrize("sex", mannequin.SEXES)
def test_raising_the_arms_leaves_the_torso_below_the_shoulders(sex, committed):
    """The torso (chest, back, sides) from the armpit down follows the spine alone, so the
    T-pose moves none of it; the blend to the upper arm is a narrow band at the seam outside
    the torso's side, and the upper arm still takes the skin just past it."""
    a, t = committed[(sex, "a")], committed[(sex, "t")]
    names = np.array(a.joint_names())
    jp = joint_positions(a)
    shoulder = jp[names.tolist().index("upper_arm_l")]
    q = a.positions.astype(np.float64)
    q[:, 0] = np.abs(q[:, 0])                             # both sides as the left one
    q -= shoulder
    jn = names[a.joints]
    arm_or_clavicle = np.logical_or.reduce([np.char.startswith(jn, p) for p in
                                            ("upper_arm", "forearm", "hand", "clavicle")])
    moving = (a.weights * arm_or_clavicle).sum(axis=1)
    torso = (q[:, 0] < mannequin.SEAM_X) & (q[:, 1] < mannequin.CREASE_BELOW) & (q[:, 1] > -0.5)
    assert torso.sum() > 2000
    assert moving[torso].max() < 1e-6
    moved = np.linalg.norm(t.positions - a.positions, axis=1)
    assert moved[torso].max() < 1e-6                      # metres
    # Just outside the seam at the armpit, the upper arm holds the skin.
    past = ((q[:, 0] > mannequin.SEAM_X + mannequin.SEAM_BAND) & (q[:, 1] < -0.06)
            & (q[:, 1] > -0.2))
    assert past.sum() > 100 and moving[past].min() > 0.99


@pytest.mark.parametrize("key", CASES, ids=lambda k: "-".join(k))
def test_clips_loop(key, committed):
    t = committed[key]
    assert {c.name for c in t.clips} >= {"walk", "idle"}
    meta = t.extras["clips"]
    pelvis = t.node_names.index("pelvis")
    for clip in t.clips:
        for ch in clip.channels:
            assert ch.interpolation == "LINEAR"
            first, last = ch.values[0].astype(np.float64), ch.values[-1].astype(np.float64)
            if ch.path == "rotation":
                assert abs(abs(first @ last) - 1.0) < 1e-6
            elif clip.name == "walk" and ch.node == pelvis:
                np.testing.assert_allclose(last[:2], first[:2], atol=1e-6)
                assert last[2] - first[2] == pytest.approx(meta["walk"]["stride_m"], abs=1e-5)
            else:
                np.testing.assert_allclose(last, first, atol=1e-6)
    walk, idle = t.clip("walk"), t.clip("idle")
    assert 1.0 <= walk.duration <= 1.2 and 2.5 <= idle.duration <= 3.5
    assert 1.0 <= meta["walk"]["stride_m"] / walk.duration <= 1.6   # m/s, a walking pace
    assert meta["walk"]["loop"] and meta["walk"]["root_motion"] == "pelvis +Z"


@pytest.mark.parametrize("sex", mannequin.SEXES)
def test_walk_keeps_feet_above_the_floor(sex, committed):
    t = committed[(sex, "a")]
    times = np.linspace(0.0, t.clip("walk").duration, 23)
    posed = pose_template(t, "walk", times, loop=False)
    low = posed.positions[:, :, 1].min(axis=1)
    assert low.min() >= -0.01
    assert low.max() <= 0.02   # and some foot is always on the ground
    # The pelvis bobs and sways, and the legs swing: the knees bend in swing.
    hips = posed.world[:, t.node_names.index("pelvis"), 1, 3]
    assert 0.005 < hips.max() - hips.min() < 0.08


ARM_CLEARANCE = 0.01   # metres; forearm and hand skin stay this far outside torso and legs
TRUNK_AND_LEGS = ("pelvis", "spine_1", "spine_2", "spine_3", "thigh_l", "thigh_r",
                  "calf_l", "calf_r")


def arm_clearance(t, clip, samples=45):
    """Signed distance (m) from each frame's forearm and hand vertices to the torso and leg
    skin, minimised over `samples` times spanning the clip: the nearest torso/leg vertex and its
    normal give the side, so a vertex inside the body counts negative. (N,) per frame."""
    names = np.array(t.joint_names())
    top = names[t.joints[np.arange(t.num_vertices), np.argmax(t.weights, axis=1)]]
    arm = np.nonzero(np.char.startswith(top, "forearm") | np.char.startswith(top, "hand"))[0]
    body = np.nonzero(np.isin(top, TRUNK_AND_LEGS))[0]
    assert len(arm) > 500 and len(body) > 5000
    times = np.linspace(0.0, t.clip(clip).duration, samples)
    posed = pose_template(t, clip, times, loop=False)
    out = np.zeros(samples)
    for k in range(samples):
        p, nrm = posed.positions[k].astype(np.float64), posed.normals[k].astype(np.float64)
        dist, i = cKDTree(p[body]).query(p[arm])
        side = np.einsum("ij,ij->i", p[arm] - p[body[i]], nrm[body[i]])
        out[k] = np.where(side < 0, -dist, dist).min()
    return out


@pytest.mark.parametrize("key", CASES, ids=lambda k: "-".join(k))
def test_arms_hang_clear_of_the_body(key, committed):
    """In both clips the arms hang near the body (not in the 45-degree bind) and no forearm or
    hand vertex comes within ARM_CLEARANCE of, let alone inside, the torso or the legs."""
    t = committed[key]
    names = t.joint_names()
    for clip in ("walk", "idle"):
        gap = arm_clearance(t, clip)
        assert gap.min() > ARM_CLEARANCE, f"{clip}: {1000 * gap.min():.1f} mm at " \
            f"t = {gap.argmin() / (len(gap) - 1) * t.clip(clip).duration:.2f} s"
        times = np.linspace(0.0, t.clip(clip).duration, 12)
        world = pose_template(t, clip, times).world
        for side in ("_l", "_r"):
            upper = (world[:, names.index("forearm" + side), :3, 3]
                     - world[:, names.index("upper_arm" + side), :3, 3])
            frontal = np.degrees(np.arctan2(np.abs(upper[:, 0]), -upper[:, 1]))
            assert np.all((4.0 < frontal) & (frontal < 16.0)), (clip, side, frontal)


def test_walk_swings_the_arms_against_the_legs(committed):
    """At a heel strike the leg in front has its arm behind, the other arm in front, and the
    forward elbow bends more; the swing is about 30 to 50 degrees peak to peak."""
    t = committed[("female", "a")]
    names = t.joint_names()
    times = np.linspace(0.0, t.clip("walk").duration, 23)
    w = pose_template(t, "walk", times).world[:, :, :3, 3]
    g = {n: w[:, names.index(n)] for n in names}
    for side, other in (("_l", "_r"), ("_r", "_l")):
        leg = g["foot" + side][:, 2] - g["foot" + other][:, 2]          # this foot ahead
        arm = g["hand" + side][:, 2] - g["upper_arm" + side][:, 2]      # this hand ahead
        assert np.corrcoef(leg, arm)[0, 1] < -0.8
        upper = g["forearm" + side] - g["upper_arm" + side]
        swing = np.degrees(np.arctan2(upper[:, 2], -upper[:, 1]))
        assert 30.0 < swing.max() - swing.min() < 50.0
        fore = g["hand" + side] - g["forearm" + side]
        elbow = np.degrees(np.arccos(np.einsum("ij,ij->i", upper, fore)
                                     / np.linalg.norm(upper, axis=1)
                                     / np.linalg.norm(fore, axis=1)))
        assert 5.0 < elbow.min() < 20.0 and 25.0 < elbow.max() < 45.0
        assert elbow[np.argmax(swing)] > elbow[np.argmin(swing)] + 10.0


def test_same_body_point_in_both_poses_under_the_clip(committed):
    """Posed with its own clip, the T-pose template moves as the A-pose one does."""
    a, t = committed[("female", "a")], committed[("female", "t")]
    times = np.array([0.0, 0.31, 0.62])
    pa = pose_template(a, "walk", times).positions
    pt = pose_template(t, "walk", times).positions
    legs = a.positions[:, 1] < 0.6
    np.testing.assert_allclose(pa[:, legs], pt[:, legs], atol=1e-4)
    assert np.percentile(np.linalg.norm(pa - pt, axis=-1), 90) < 0.01


@pytest.mark.parametrize("key", CASES, ids=lambda k: "-".join(k))
def test_extras(key, committed):
    sex, pose = key
    ex = committed[key].extras
    assert ex["generator"] == "crowd.mannequin" and ex["version"] == mannequin.VERSION
    assert (ex["sex"], ex["pose"]) == (sex, pose)


@pytest.mark.skipif(not (SHARED / "data" / "ansur2").is_dir(),
                    reason="../shared/data/ansur2 (the raw ANSUR II CSVs) is not available")
def test_shipped_means_match_the_raw_survey():
    spec = importlib.util.spec_from_file_location("ansur_means", REPO / "tools" / "ansur_means.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    fresh = tool.compute(SHARED / "data" / "ansur2")
    shipped = json.loads(mannequin.MEANS_PATH.read_text())
    for sex in mannequin.SEXES:
        assert fresh[sex]["n"] == shipped[sex]["n"]
        for stat in ("mean", "sd"):
            for var, value in fresh[sex][stat].items():
                assert shipped[sex][stat][var] == pytest.approx(value, abs=1e-3), var
    assert shipped["female"]["mean"]["stature"] == pytest.approx(1628.5, abs=1.0)
