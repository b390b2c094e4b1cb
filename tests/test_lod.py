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


def test_a_full_level_sends_people_on_to_the_next_and_each_is_skinned_once(female):
    """Level caps (`level_people`): with room for 2 people at level 0 and 3 at level 1, a
    crowd wanting more takes the next coarser level, in the numbers the twin says; every
    person in view is still skinned exactly once, at the level drawn, as numpy skins them,
    and the output buffers hold only the slots."""
    tpl, _ = female
    baked = bake_clips(tpl, ["walk"])
    n = 12
    x = np.linspace(-1.5, 1.5, n)
    crowd = Crowd(clip=np.zeros(n, int), phase=np.linspace(0, 1, n), speed=np.ones(n),
                  position=np.stack([x, np.zeros(n), -np.abs(x) * 2], -1),
                  heading=np.zeros(n))
    cam = Camera(look_at(np.array([0.0, 1.6, 3.5]), np.array([0.0, 1.0, -10.0])),
                 perspective(np.radians(60), 1.5, 0.1, 200.0), 480, 320)
    full = CrowdGPU(tpl, baked)
    capped = CrowdGPU(tpl, baked, level_people=(2, 3))
    for gpu in (full, capped):
        gpu.set_crowd(crowd)
        gpu.pose(0.2)
        gpu.cull(cam)
        gpu.skin()
    wanted = full.level_of()[full.visible()]
    assert (wanted == 0).sum() >= 5
    got = capped.level_of()[capped.visible()]
    slots = capped.chunks()[0].slots
    assert slots[:2] == (2, 3)
    np.testing.assert_array_equal(np.bincount(got, minlength=4),
                                  lod.level_counts(np.bincount(wanted, minlength=4), slots))
    np.testing.assert_array_equal(capped.visible(), full.visible())
    assert (got >= wanted).all()                  # nobody gets a finer level than wanted
    assert capped.output_entries() < full.output_entries()
    cmd = capped.commands_array()
    base = cmd["base_vertex"][capped.visible()]
    assert np.unique(base).size == base.size      # one slot each
    pal = crowd_palette(tpl, baked, crowd, 0.2)
    ref, _ = linear_blend_skin(tpl.positions, tpl.normals, tpl.joints, tpl.weights, pal)
    p = capped.positions()
    level = capped.level_of()
    for i in np.nonzero(capped.visible())[0]:
        ids = capped.levels.vertices[level[i]]
        assert np.linalg.norm(p[i, ids] - ref[i, ids], axis=-1).max() < 1e-4
    # The old path needs room for everyone at level 0: refused, not overrun.
    with pytest.raises(ValueError, match="level_people"):
        capped.cull(None)
    for gpu in (full, capped):
        gpu.release()


def test_level_counts_cascade():
    np.testing.assert_array_equal(lod.level_counts(np.array([5, 1, 0, 2]), (2, 3, 12, 12)),
                                  [2, 3, 1, 2])
    np.testing.assert_array_equal(lod.level_counts(np.array([1, 1, 1, 1]), (2, 3, 12, 12)),
                                  [1, 1, 1, 1])
    with pytest.raises(ValueError, match="no slot"):
        lod.level_counts(np.array([9, 0]), (2, 3))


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
    for scale in (0.97, 0.96, 1.04, 0.97, 1.03, 1.15, 1.0, 0.96, 0.85, 1.0):
        eye = centre + np.array([0.0, 0.0, at_switch * scale])
        cam = Camera(look_at(eye, centre), proj, 480, 320)
        gpu.cull(cam)
        px = culling.sphere_pixels(centre[None], cam.eye, gpu.radius, pixels_per_radian(cam))
        last = lod.choose_level(px, gpu.switch, last)
        np.testing.assert_array_equal(gpu.level_of(), last)
        seen.append(int(last[0]))
    assert seen == [0, 0, 0, 0, 0, 1, 1, 1, 0, 0], seen


NEAR_FAR_SCENE = """
[scene]
name = "near and far"
count = 40
seed = 3

[templates]
female = "mannequin_female.glb"

[population]
source = "ansur2"
female_fraction = 1.0

[layout]
kind = "paths"
lanes = [[0.0, 3.0, 0.0, -60.0]]
lane_width = 4.0

[motion]
clips = ["walk"]
weights = [1.0]
phase = "random"

[camera]
eye = [0.0, 1.7, 5.5]
target = [0.0, 1.0, -20.0]
fov = 40.0
"""


def _frame(pipelines, camera, compact, use_lod):
    """One frame into a single-sample target (exact depth at every pixel): its RGB, and the
    world point each pixel shows ((H, W, 3), row 0 at the bottom as GL reads it)."""
    from crowd.gpu.passes import draw_frame

    ctx = pipelines[0].ctx
    w, h = camera.width, camera.height
    # Not released after: as in offscreen.py, releasing a bound framebuffer trips the next.
    fbo = ctx.framebuffer([ctx.renderbuffer((w, h), 4)], ctx.depth_renderbuffer((w, h)))
    for p in pipelines:
        p.compact, p.use_lod = compact, use_lod
    draw_frame(pipelines, 2.0, camera, fbo)
    rgb = np.frombuffer(fbo.read(components=3, alignment=1), np.uint8).reshape(h, w, 3)
    z = np.frombuffer(fbo.read(components=1, attachment=-1, dtype="f4"),
                      np.float32).reshape(h, w)
    y, x = np.mgrid[0:h, 0:w]
    ndc = np.stack([(2 * x + 1) / w - 1, (2 * y + 1) / h - 1, 2.0 * z - 1, np.ones_like(z)],
                   -1).astype(np.float64)
    world = ndc @ np.linalg.inv(camera.view_proj).T
    return rgb, world[..., :3] / world[..., 3:]


def test_near_people_are_pixel_identical_with_levels_on(tmp_path):
    """People nearer than the first switch are drawn at level 0 from the same skinned
    vertices either way, so every pixel showing something nearer than that (less a body's
    radius, so no coarser person can reach it) is equal to the bit with levels on and off;
    the whole frame is within 2 grey levels on average."""
    from crowd.gpu.passes import pipelines_for
    from crowd.scene.files import load_scene
    from crowd.scene.people import build_groups, scene_camera

    path = tmp_path / "near_far.toml"
    path.write_text(NEAR_FAR_SCENE)
    sc = load_scene(path)
    templates = {sex: gltf_io.load(p) for sex, p in sc.templates.items()}
    pipelines = pipelines_for(build_groups(sc, templates, None, log=lambda *a: None))
    cam = scene_camera(sc, 640, 360)
    try:
        off, world_off = _frame(pipelines, cam, False, False)
        on, world_on = _frame(pipelines, cam, True, True)
        p = pipelines[0]
        levels = p.level_of()[p.visible()]
    finally:
        for q in pipelines:
            q.release()
    assert (levels == 0).sum() >= 3 and (levels >= 2).sum() >= 3, np.bincount(levels)
    # Level 1 is used once the body's sphere (radius r) spans fewer than switch[0] pixels,
    # i.e. beyond the distance r * ppr / (switch[0] / 2).
    first_switch = p.radius * pixels_per_radian(cam) / (p.switch[0] / 2)
    reach = first_switch - p.radius
    near = ((np.linalg.norm(world_off - cam.eye, axis=-1) < reach)
            & (np.linalg.norm(world_on - cam.eye, axis=-1) < reach))
    people = near & (world_off[..., 1] > 0.05)     # above the floor: a person
    assert people.sum() > 2000, people.sum()
    np.testing.assert_array_equal(on[near], off[near])
    assert np.abs(on.astype(int) - off.astype(int)).mean() < 2.0
    assert (on != off).any()   # the far people are drawn at their levels
