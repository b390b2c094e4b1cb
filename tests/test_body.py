"""The size deformation (crowd.sizing.body): layout and shapes, the template as the identity, the
two evaluation paths against each other, bone lengths and girth multipliers doing what they say,
the adapted skeleton reproducing the deformed body, and seams staying welded."""

import numpy as np
import pytest

from crowd.analysis.landmarks import KEYS
from crowd.exchange import gltf_io
from crowd.exchange.resources import default_template_path
from crowd.mesh import weld_map
from crowd.motion.animation import rest_pose
from crowd.motion.skinning import global_matrices, joint_palette, linear_blend_skin, local_matrices
from crowd.sizing.body import (
    CROTCH_CLIMB,
    DIRECT_BELOW,
    LENGTH_CHAINS,
    PARAM_ID,
    PARAMS,
    BodyError,
    build_model,
    coefficients,
    deform,
    displacement,
    joint_basis,
)
from crowd.template import Template

POS_TOL = 1e-7  # metres: 0.1 um, float64 arithmetic on the same numbers by two routes


@pytest.fixture(scope="module")
def female():
    tpl = gltf_io.load(default_template_path("female"))
    return tpl, build_model(tpl)


def params_with(**kw) -> np.ndarray:
    p = np.ones((1, len(PARAMS)))
    for k, v in kw.items():
        p[0, PARAM_ID[k]] = v
    return p


def joint_positions(tpl: Template, inverse_bind: np.ndarray) -> np.ndarray:
    """(J, 3) bind-pose joint positions from inverse bind matrices (J, 4, 4)."""
    return np.linalg.inv(inverse_bind)[:, :3, 3]


def test_shapes_follow_the_docstrings(female):
    tpl, model = female
    lay = model.layout
    rng = np.random.default_rng(0)
    p = rng.uniform(0.9, 1.1, (3, len(PARAMS)))
    c = coefficients(model, p)
    assert c.shape == (3, lay.size) and c.dtype == np.float64
    blocks = [lay.root, lay.k, lay.radial, slice(lay.head, lay.head + 1), lay.alpha, lay.beta,
              lay.lower, lay.cross, slice(lay.floor, lay.floor + 1)]
    assert [b.start for b in blocks[1:]] == [b.stop for b in blocks[:-1]]
    assert lay.root.stop - lay.root.start == 3 * len(LENGTH_CHAINS)
    d, j = displacement(model, c, np.arange(10), jacobian=True)
    assert d.shape == (3, 10, 3) and j.shape == (3, 10, 3, 3)
    b = deform(model, p)
    v, m, nj = tpl.num_vertices, tpl.num_nodes, tpl.num_joints
    assert b.positions.shape == b.normals.shape == (3, v, 3)
    assert b.node_translations.shape == (3, m, 3)
    assert b.inverse_bind.shape == (3, nj, 4, 4)
    assert b.floor_shift.shape == b.leg_ratio.shape == (3,)
    assert np.allclose(np.linalg.norm(b.normals, axis=-1), 1.0)
    assert model.vertex_bone.shape == model.vertex_weight.shape == (v, 4)
    assert model.vertex_grad.shape == (v, 4, 3)
    assert np.allclose(model.vertex_weight.sum(axis=1), 1.0)


def test_multipliers_of_one_give_back_the_template(female):
    tpl, model = female
    b = deform(model, np.ones(len(PARAMS)))
    assert np.abs(b.positions[0] - tpl.positions).max() < POS_TOL
    assert np.degrees(np.arccos(np.clip((b.normals[0] * tpl.normals).sum(1), -1, 1))).max() < 0.05
    assert np.abs(b.inverse_bind[0] - tpl.inverse_bind).max() < 1e-6
    assert np.abs(b.node_translations[0] - tpl.node_translations).max() < 1e-7
    assert b.leg_ratio[0] == pytest.approx(1.0)
    got = model.measurer.measure(b.positions[0], b.joints[0])
    assert np.abs(got - model.measurer.values).max() < 1e-6


def test_basis_route_equals_the_formula(female):
    """Enough bodies for deform to take the matrix-product route: same positions and normals as
    the per-vertex formula evaluated directly."""
    tpl, model = female
    n = int(np.ceil(DIRECT_BELOW * model.layout.size)) + 1
    p = np.random.default_rng(1).uniform(0.85, 1.2, (n, len(PARAMS)))
    b = deform(model, p)
    idx = np.arange(0, tpl.num_vertices, 97)
    d, jac = displacement(model, coefficients(model, p), idx, jacobian=True)
    assert np.abs(b.positions[:, idx] - tpl.positions[idx] - d).max() < POS_TOL
    few = deform(model, p[:2])                       # the direct route
    assert np.abs(few.positions - b.positions[:2]).max() < POS_TOL
    assert np.abs(few.normals - b.normals[:2]).max() < 1e-9


def test_the_adapted_skeleton_is_linear_in_the_coefficients(female):
    """joint_basis gives every skin joint of the adapted skeleton in closed form, as the fit
    measures joint-to-joint lengths: rig joints + coefficients @ basis are the bodies' joints
    (joint_displacements, the crotch depth's climb of the legs included)."""
    tpl, model = female
    p = np.random.default_rng(4).uniform(0.8, 1.25, (6, len(PARAMS)))
    b = deform(model, p, normals=False)
    got = model.rig.positions + np.einsum("nc,cjd->njd", coefficients(model, p),
                                          joint_basis(model))
    assert np.abs(got - b.joints).max() < 1e-12
    assert np.abs(b.inverse_bind[:, :, :3, 3] - tpl.inverse_bind[None, :, :3, 3]).max() > 0.01
    # The crotch depth lifts the legs' roots: the hip joints rise above the crotch.
    deep = deform(model, params_with(crotch_depth=1.5), normals=False)
    hip = model.rig.roles["thigh_r"]
    up = model.trunk.up
    crotch = KEYS.index("inside_leg")
    before = (model.rig.positions[hip] @ up - model.floor) * 1000 - model.measurer.values[crotch]
    after = ((deep.joints[0, hip] @ up - model.floor) * 1000
             - model.measurer.measure(deep.positions[0], deep.joints[0])[crotch])
    assert after - before == pytest.approx(CROTCH_CLIMB * 0.5 * model.crotch_depth * 1000, rel=0.15)


def test_bad_parameters_are_named(female):
    _, model = female
    with pytest.raises(BodyError, match=r"\(N, 21\)"):
        deform(model, np.ones((2, 20)))
    p = np.ones((2, len(PARAMS)))
    p[1, PARAM_ID["waist_girth"]] = np.nan
    p[0, PARAM_ID["thigh_length"]] = 20.0
    with pytest.raises(BodyError, match="thigh_length, waist_girth"):
        deform(model, p)


def test_a_longer_thigh_moves_its_children_and_the_pelvis_but_not_the_feet(female):
    """§3.4: thigh x1.2 lengthens the hip-knee bone by exactly 20 %, shifts knee, ankle and toes
    alike (the calf and foot bones keep their vectors), moves the pelvis up by the stretch's
    vertical part and leaves the soles on the floor."""
    tpl, model = female
    b = deform(model, params_with(thigh_length=1.2))
    q0 = joint_positions(tpl, tpl.inverse_bind.astype(np.float64))
    q1 = joint_positions(tpl, b.inverse_bind[0])
    r = model.rig.roles
    for s in ("l", "r"):
        hip, knee, ankle, toe = (r[f"{n}_{s}"] for n in ("thigh", "calf", "foot", "toe"))
        assert np.linalg.norm(q1[knee] - q1[hip]) == pytest.approx(
            1.2 * np.linalg.norm(q0[knee] - q0[hip]), rel=1e-9)
        assert np.abs((q1[ankle] - q1[knee]) - (q0[ankle] - q0[knee])).max() < 1e-9
        assert np.abs((q1[toe] - q1[ankle]) - (q0[toe] - q0[ankle])).max() < 1e-9
    up = model.trunk.up
    rise = 0.2 * (q0[r["thigh_r"]] - q0[r["calf_r"]]) @ up
    assert (q1[r["pelvis"]] - q0[r["pelvis"]]) @ up == pytest.approx(rise, rel=1e-6)
    feet = model.segmentation.mask("foot_l") | model.segmentation.mask("foot_r")
    assert abs((b.positions[0, feet] @ up).min() - model.floor) < 1e-9
    hip = (q0[r["thigh_l"]] + q0[r["thigh_r"]]) / 2 @ up - model.floor
    assert b.leg_ratio[0] == pytest.approx((hip + rise) / hip, rel=1e-9)


@pytest.mark.parametrize("param,key,value", [("calf_girth", "calf_girth", 1.15),
                                             ("ankle_girth", "ankle_girth", 0.85),
                                             ("hip_girth", "hip_girth", 1.1),
                                             ("waist_girth", "waist_girth", 0.9),
                                             ("upper_arm_girth", "upper_arm_girth", 1.2)])
def test_a_girth_multiplier_holds_on_its_slice(female, param, key, value):
    """The profiles have zero slope at their knots, so a landmark's own multiplier scales a
    slice whose skin all follows the profile's bones exactly (a tape girth scales with a
    uniform radial scaling). Not so the thigh's: its inner side near the crotch follows the
    pelvis, and the fit makes up for that; nor wholly the hip's, taken 23% of the way from the
    crotch to the waist, where the tops of the thighs (1 mm of the 1.1 x hip's 1,137)."""
    _, model = female
    b = deform(model, params_with(**{param: value}), normals=False)
    j = KEYS.index(key)
    got = model.measurer.measure(b.positions[0], b.joints[0])[j]
    assert got == pytest.approx(value * model.measurer.values[j],
                                abs=1.0 if key == "hip_girth" else 0.5)


def test_the_adapted_skeleton_skins_the_body_it_was_made_for(female):
    """LBS of the deformed bind mesh with the adapted skeleton in its rest pose returns the
    deformed mesh: joints and skin agree (the rest pose of the mannequin is its bind pose)."""
    tpl, model = female
    p = np.random.default_rng(3).uniform(0.85, 1.2, (2, len(PARAMS)))
    b = deform(model, p)
    for i in range(2):
        pose = rest_pose(tpl)
        pose.translations[0] = b.node_translations[i]
        world = global_matrices(local_matrices(pose), tpl.node_parents)
        body = Template(**{**tpl.__dict__, "inverse_bind": b.inverse_bind[i].astype(np.float32)})
        pos, _ = linear_blend_skin(b.positions[i], b.normals[i], tpl.joints, tpl.weights,
                                   joint_palette(body, world))
        assert np.abs(pos[0] - b.positions[i]).max() < 1e-5


def test_seams_stay_welded():
    """A copy of the mannequin with its left half's vertices split off along the midline (a UV
    seam): every copy of a welded vertex moves exactly as its twin."""
    tpl = gltf_io.load(default_template_path("female"))
    tri = tpl.triangles.astype(np.int64)
    left = tpl.positions[tri].mean(axis=1)[:, 0] > 0
    shared = np.intersect1d(tri[left].ravel(), tri[~left].ravel())
    copy = {int(v): tpl.num_vertices + k for k, v in enumerate(shared)}
    new_tri = tri.copy()
    new_tri[left] = np.vectorize(lambda v: copy.get(int(v), v))(tri[left])

    def extend(a):
        return np.concatenate([a, a[shared]])

    seamed = Template(positions=extend(tpl.positions), normals=extend(tpl.normals),
                      triangles=new_tri.astype(np.uint32), joints=extend(tpl.joints),
                      weights=extend(tpl.weights), node_names=tpl.node_names,
                      node_parents=tpl.node_parents, node_translations=tpl.node_translations,
                      node_rotations=tpl.node_rotations, node_scales=tpl.node_scales,
                      skin_joints=tpl.skin_joints, inverse_bind=tpl.inverse_bind,
                      clips=tpl.clips, name="seamed mannequin")
    seamed.check()
    model = build_model(seamed)
    rep = weld_map(seamed.positions)
    assert (rep != np.arange(rep.size)).sum() == shared.size
    p = np.random.default_rng(4).uniform(0.8, 1.25, (4, len(PARAMS)))
    b = deform(model, p)
    twin = np.nonzero(rep != np.arange(rep.size))[0]
    assert np.abs(b.positions[:, twin] - b.positions[:, rep[twin]]).max() == 0.0


@pytest.mark.parametrize("rel", ["makehuman/makehuman_female.glb", "khronos/CesiumMan.glb"])
def test_other_rigs_deform_without_folding(models_dir, rel):
    """A MakeHuman body (53 joints, fingers) and CesiumMan (no clavicles, which the model
    notes): random bodies keep every triangle the right way out and the soles down."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tpl = gltf_io.load(models_dir / rel)
    model = build_model(tpl)
    if "CesiumMan" in rel:
        assert any("clavicle_length" in n for n in model.notes)
    p = np.random.default_rng(6).uniform(0.85, 1.2, (6, len(PARAMS)))
    b = deform(model, p)
    tri = tpl.triangles.astype(np.int64)
    p0 = tpl.positions.astype(np.float64)

    def faces(q):
        return np.cross(q[..., tri[:, 1], :] - q[..., tri[:, 0], :],
                        q[..., tri[:, 2], :] - q[..., tri[:, 0], :])

    assert (np.einsum("ntd,td->nt", faces(b.positions), faces(p0)) > 0).all()
    feet = model.segmentation.mask("foot_l") | model.segmentation.mask("foot_r")
    up = model.trunk.up
    assert np.abs((b.positions[:, feet] @ up).min(axis=1) - model.floor).max() < 1e-3
