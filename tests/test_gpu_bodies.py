"""Sized bodies on the GPU: the deform-and-skin pass against crowd.sizing.body (the numpy
reference).

Tolerances are physical: positions within 0.1 mm, normals within 1 degree.
"""

import numpy as np
from test_gpu_crowd import NORMAL_TOL_DEG, POS_TOL, random_crowd

from crowd.exchange import gltf_io
from crowd.gpu.passes import CrowdGPU
from crowd.motion.pose import bake_clips, crowd_palette
from crowd.motion.skinning import linear_blend_skin


def test_sized_bodies_on_gpu_match_the_numpy_deformation():
    """64 people of random sizes at random times: the GPU's deform-and-skin equals
    crowd.sizing.body.deform (the numpy reference) followed by LBS with each body's adapted
    skeleton, within 0.1 mm and 1 degree; the adapted skeleton's palettes match too."""
    from crowd.exchange.resources import default_template_path
    from crowd.sizing.body import PARAMS, build_model, coefficients, deform

    tpl = gltf_io.load(default_template_path("female"))
    model = build_model(tpl)
    baked = bake_clips(tpl, ["walk", "idle"])
    rng = np.random.default_rng(21)
    n = 64
    params = np.exp(rng.normal(0.0, 0.07, (n, len(PARAMS))))
    bodies = deform(model, params)
    crowd = random_crowd(n, 2, rng)
    crowd.node_delta = bodies.node_translations - tpl.node_translations[None]
    crowd.root_scale = bodies.leg_ratio
    crowd.inverse_bind = bodies.inverse_bind
    gpu = CrowdGPU(tpl, baked, model=model)
    gpu.set_crowd(crowd, None, coefficients(model, params))
    gpu.pose(3.21)
    gpu.skin()
    pal = crowd_palette(tpl, baked, crowd, 3.21)
    np.testing.assert_allclose(gpu.palettes(), pal, atol=2e-5)
    ref_p, ref_n = linear_blend_skin(bodies.positions, bodies.normals, tpl.joints,
                                     tpl.weights, pal)
    err = np.linalg.norm(gpu.positions() - ref_p, axis=-1).max()
    assert err < POS_TOL, f"positions off by {err * 1000:.4f} mm"
    cos = np.clip(np.sum(gpu.normals() * ref_n, axis=-1), -1, 1)
    assert np.degrees(np.arccos(cos)).max() < NORMAL_TOL_DEG
    # The bodies really differ: the deformation moved vertices by centimetres.
    assert np.linalg.norm(bodies.positions - tpl.positions[None], axis=-1).max() > 0.02


def test_gpu_basis_is_the_numpy_basis_kept_sparse():
    """deform_basis.comp (the closed form, one unit coefficient at a time) gives crowd.sizing.body's
    basis: on sampled vertices every coefficient that moves the vertex or its Jacobian is
    kept, with its displacement and (J - I) t_a, (J - I) t_b; no other is."""
    from crowd.exchange.resources import default_template_path
    from crowd.gpu import context
    from crowd.gpu.passes import template_basis
    from crowd.sizing.body import build_model

    tpl = gltf_io.load(default_template_path("male"))
    model = build_model(tpl)
    ctx = context.headless()
    bv, terms = template_basis(ctx, model, context.max_storage_block_bytes(ctx))
    idx = np.random.default_rng(3).choice(tpl.num_vertices, 400, replace=False)
    disp, jac = model.basis(idx, jacobian=True)          # (C, n, 3), (C, n, 3, 3)
    for k, v in enumerate(idx):
        first, count = bv["terms"][v, :2]
        t = terms[first:first + count]
        ci = t["disp"][:, 3].astype(int)
        moving = np.nonzero((np.abs(disp[:, k]).max(1) > 1e-9)
                            | (np.abs(jac[:, k]).reshape(-1, 9).max(1) > 1e-9))[0]
        assert set(moving) <= set(ci), f"vertex {v}: coefficients dropped"
        ta, tb = bv["tangent_a"][v, :3], bv["tangent_b"][v, :3]
        np.testing.assert_allclose(np.cross(ta, tb), tpl.normals[v], atol=1e-6)
        np.testing.assert_allclose(t["disp"][:, :3], disp[ci, k], atol=2e-6)
        np.testing.assert_allclose(t["ja"][:, :3], jac[ci, k] @ ta, atol=2e-5)
        np.testing.assert_allclose(t["jb"][:, :3], jac[ci, k] @ tb, atol=2e-5)
    # Sparse: a vertex depends on a small part of the coefficient row.
    assert bv["terms"][:, 1].mean() < 0.3 * model.layout.size
