"""Levels of detail: meshes of their own over template vertices, sized like level 0, chosen by
their error on screen, skinned on the GPU as numpy skins them."""

import numpy as np
import pytest
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull

from crowd.exchange import gltf_io
from crowd.exchange.resources import default_template_path
from crowd.gpu.passes import CrowdGPU, pixels_per_radian
from crowd.motion.pose import Crowd, bake_clips, crowd_palette
from crowd.motion.skinning import linear_blend_skin
from crowd.sizing.body import build_model, deform
from crowd.sizing.fit import fit
from crowd.view import culling, lod
from crowd.view.camera import Camera, look_at, perspective


@pytest.fixture(scope="module")
def female():
    tpl = gltf_io.load(default_template_path("female"))
    return tpl, lod.levels_for(tpl)


def test_levels_are_meshes_of_their_own_over_template_vertices(female):
    tpl, levels = female
    v = tpl.num_vertices
    shares = [ids.size / v for ids in levels.vertices]
    np.testing.assert_allclose(shares, (1.0, *lod.LOD_KEEP), rtol=0.1)
    assert (np.diff(levels.error) > 0).all() and levels.error[0] == 0
    switch = lod.switch_pixels(levels, culling.reach_radius(tpl))
    assert all(a > b for a, b in zip(switch, switch[1:], strict=False))
    cen = tpl.positions[:, [0, 2]].mean(axis=0)
    for k in range(1, len(levels.count)):
        tri = levels.indices[levels.first[k]:levels.first[k] + levels.count[k]].reshape(-1, 3)
        ids = levels.vertices[k]
        np.testing.assert_array_equal(np.unique(tri), ids)     # exactly its own vertices
        local = levels.local_indices(k).reshape(-1, 3)
        np.testing.assert_array_equal(ids[local], tri)
        assert np.all((tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2])
                      & (tri[:, 0] != tri[:, 2]))
        canon = np.sort(tri, axis=1)
        assert np.unique(canon, axis=0).shape[0] == tri.shape[0]
        # Orientation kept: face normals point away from the body's centre line.
        p = tpl.positions[tri].astype(np.float64)
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        out = np.stack([p[:, :, 0].mean(1) - cen[0], np.zeros(len(p)),
                        p[:, :, 2].mean(1) - cen[1]], -1)
        assert (np.sum(n * out, axis=1) > 0).mean() > 0.6
        # The error bounds every template vertex's distance to the level (checked on some
        # against all its triangles).
        a, b, c = (p[:, i] for i in range(3))
        for vertex in np.random.default_rng(k).choice(v, 40, replace=False):
            q = np.broadcast_to(tpl.positions[vertex].astype(np.float64), a.shape)
            assert lod._closest_distance(q, a, b, c).min() <= levels.error[k] + 1e-9


def _tape(positions, triangles, height, around):
    """An independent tape: the convex-hull perimeter (m) of the mesh's horizontal section
    at `height` (trimesh's segments, joined into loops by their shared ends), of the loop
    that goes round the point `around` (x, z): a ray from it crosses that loop an odd number
    of times."""
    mesh = trimesh.Trimesh(positions, triangles, process=False)
    seg = trimesh.intersections.mesh_plane(mesh, [0.0, 1.0, 0.0], [0.0, height, 0.0])
    xz = seg[:, :, [0, 2]]                                            # (S, 2, 2)
    _, end = np.unique(np.round(xz.reshape(-1, 2), 9), axis=0, return_inverse=True)
    end = end.reshape(-1, 2)
    graph = coo_matrix((np.ones(len(end)), (end[:, 0], end[:, 1])),
                       shape=(end.max() + 1,) * 2)
    _, part = connected_components(graph, directed=False)
    loop = part[end[:, 0]]
    a, b = xz[:, 0] - around, xz[:, 1] - around
    # Crossings of the ray from `around` along +x: a segment straddling z = 0 right of it.
    straddle = (a[:, 1] > 0) != (b[:, 1] > 0)
    x = a[:, 0] + (b[:, 0] - a[:, 0]) * (-a[:, 1]) / np.where(straddle, b[:, 1] - a[:, 1], 1.0)
    crossing = straddle & (x > 0)
    for k in np.unique(loop):
        if np.count_nonzero(crossing & (loop == k)) % 2:
            pts = xz[loop == k].reshape(-1, 2)
            hull = pts[ConvexHull(pts).vertices]
            return float(np.linalg.norm(hull - np.roll(hull, -1, axis=0), axis=1).sum())
    raise AssertionError(f"no section loop round {around} at {height}")


def test_a_fitted_body_keeps_its_size_at_level_1(female):
    """Girths of a fitted body taped on level 1 within 2% of level 0, its height within 1%."""
    tpl, levels = female
    model = build_model(tpl)
    base = dict(zip(model.measurer.keys, model.measurer.values, strict=True))
    f = fit(model, {"waist_girth": base["waist_girth"] * 1.15,
                    "hip_girth": base["hip_girth"] * 1.08,
                    "thigh_girth": base["thigh_girth"] * 1.1,
                    "body_height": base["body_height"] * 0.96})
    p = deform(model, f.params).positions[0].astype(np.float64)
    full = np.asarray(tpl.triangles, np.int64)
    coarse = levels.indices[levels.first[1]:levels.first[1] + levels.count[1]].reshape(-1, 3)
    coarse = coarse.astype(np.int64)
    lo, hi = p[:, 1].min(), p[:, 1].max()
    height = np.ptp(p[levels.vertices[1], 1]) / (hi - lo)
    assert abs(height - 1.0) < 0.01
    joints = dict(zip(model.measurer.joint_names,
                      model.rig.positions[model.measurer.joints], strict=True))
    torso = joints["pelvis"][[0, 2]] if "pelvis" in joints else p[:, [0, 2]].mean(axis=0)
    thigh = joints["thigh_l"][[0, 2]]
    for around, frac in ((torso, 0.52), (torso, 0.58), (torso, 0.68), (thigh, 0.40)):
        h = lo + frac * (hi - lo)
        a, b = _tape(p, full, h, around), _tape(p, coarse, h, around)
        assert abs(b / a - 1.0) < 0.02, (frac, a, b)


def test_gpu_picks_the_level_the_twin_picks_and_skins_it_as_numpy(female):
    tpl, _ = female
    baked = bake_clips(tpl, ["walk"])
    n = 30
    z = np.concatenate([[4.0], -np.linspace(0.0, 80.0, n - 1)])   # the first 2 m away
    crowd = Crowd(clip=np.zeros(n, int), phase=np.linspace(0, 1, n), speed=np.ones(n),
                  position=np.stack([np.zeros(n), np.zeros(n), z], -1), heading=np.zeros(n))
    gpu = CrowdGPU(tpl, baked)
    gpu.set_crowd(crowd)
    cam = Camera(look_at(np.array([0.0, 1.6, 6.0]), np.array([0.0, 1.0, -10.0])),
                 perspective(np.radians(40), 1.5, 0.1, 200.0), 480, 320)
    gpu.pose(0.2)
    gpu.cull(cam)
    gpu.skin()
    cmd = gpu.commands_array()
    pal = crowd_palette(tpl, baked, crowd, 0.2)
    px = culling.sphere_pixels(culling.sphere_centres(pal, gpu.root_joint, gpu.root_bind),
                               cam.eye, gpu.radius, pixels_per_radian(cam))
    want = lod.choose_level(px, gpu.switch)
    got = gpu.level_of()
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(cmd["count"], gpu.levels.count[want])
    assert set(want) == {0, 1, 2, 3}  # near, middle, far and farthest people along the line
    ref, _ = linear_blend_skin(tpl.positions, tpl.normals, tpl.joints, tpl.weights, pal)
    p = gpu.positions()
    for i in range(n):
        ids = gpu.levels.vertices[want[i]]
        assert np.isfinite(p[i, ids]).all()
        assert np.isnan(np.delete(p[i], ids, axis=0)).all()
        assert np.linalg.norm(p[i, ids] - ref[i, ids], axis=-1).max() < 1e-4


def test_a_size_that_wobbles_about_a_switch_keeps_its_level(female):
    """Hysteresis: a person whose size on screen wobbles 4% about the first switch keeps
    the level it had; 15% past it, the level changes, on the GPU as in the numpy twin."""
    tpl, _ = female
    baked = bake_clips(tpl, ["walk"])
    crowd = Crowd(clip=np.zeros(1, int), phase=np.zeros(1), speed=np.ones(1),
                  position=np.zeros((1, 3)), heading=np.zeros(1))
    gpu = CrowdGPU(tpl, baked)
    gpu.set_crowd(crowd)
    gpu.pose(0.0)
    pal = crowd_palette(tpl, baked, crowd, 0.0)
    centre = culling.sphere_centres(pal, gpu.root_joint, gpu.root_bind)[0]
    proj = perspective(np.radians(40), 1.5, 0.1, 500.0)
    ppr = 320 / 2 * float(proj[1, 1])
    at_switch = 2.0 * gpu.radius * ppr / gpu.switch[0]       # distance of the first switch
    last = None
    seen = []
    for scale in (1.0, 0.96, 1.04, 0.97, 1.03, 1.15, 1.0, 0.96, 0.85, 1.0):
        eye = centre + np.array([0.0, 0.0, at_switch * scale])
        cam = Camera(look_at(eye, centre), proj, 480, 320)
        gpu.cull(cam)
        px = culling.sphere_pixels(centre[None], cam.eye, gpu.radius, pixels_per_radian(cam))
        last = lod.choose_level(px, gpu.switch, last)
        np.testing.assert_array_equal(gpu.level_of(), last)
        seen.append(int(last[0]))
    assert seen == [0, 0, 0, 0, 0, 1, 1, 1, 0, 0], seen
