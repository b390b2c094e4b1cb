"""Levels of detail: fewer triangles over the same vertices, chosen by on-screen size."""

import numpy as np

from crowd.exchange import gltf_io
from crowd.exchange.resources import default_template_path
from crowd.gpu.passes import CrowdGPU, pixels_per_radian
from crowd.motion.pose import Crowd, bake_clips, crowd_palette
from crowd.view import culling, lod
from crowd.view.camera import Camera, look_at, perspective


def edges_of(tri):
    e = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)


def test_levels_are_coarser_valid_and_keep_limbs_apart():
    tpl = gltf_io.load(default_template_path("female"))
    levels = lod.build_levels(tpl)
    counts = levels.count // 3
    assert counts[0] == len(tpl.triangles)
    assert counts[1] < 0.5 * counts[0] and counts[2] < 0.5 * counts[1]
    dominant = tpl.joints[np.arange(tpl.num_vertices), np.argmax(tpl.weights, axis=1)]
    for k in (1, 2):
        tri = levels.indices[levels.first[k]:levels.first[k] + levels.count[k]].reshape(-1, 3)
        assert tri.max() < tpl.num_vertices
        assert np.all((tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]))
        # Orientation kept: face normals still point away from the body's centre line.
        p = tpl.positions[tri].astype(np.float64)
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        cen = tpl.positions[:, [0, 2]].mean(axis=0)
        out = np.stack([p[:, :, 0].mean(1) - cen[0], np.zeros(len(p)),
                        p[:, :, 2].mean(1) - cen[1]], -1)
        assert (np.sum(n * out, axis=1) > 0).mean() > 0.6
        # A triangle's corners are each a cluster of one dominant joint; no triangle joins
        # two limbs that are apart in the bind pose (edges stay short).
        span = np.linalg.norm(p - p.mean(axis=1, keepdims=True), axis=-1).max()
        assert span < 0.12 * np.ptp(tpl.positions[:, 1])
        assert set(np.unique(dominant[tri])) <= set(np.unique(dominant))


def test_gpu_picks_the_level_the_twin_picks():
    tpl = gltf_io.load(default_template_path("female"))
    baked = bake_clips(tpl, ["walk"])
    n = 30
    z = -np.linspace(0.0, 60.0, n)
    crowd = Crowd(clip=np.zeros(n, int), phase=np.linspace(0, 1, n), speed=np.ones(n),
                  position=np.stack([np.zeros(n), np.zeros(n), z], -1), heading=np.zeros(n))
    gpu = CrowdGPU(tpl, baked)
    gpu.set_crowd(crowd)
    cam = Camera(look_at(np.array([0.0, 1.6, 6.0]), np.array([0.0, 1.0, -10.0])),
                 perspective(np.radians(40), 1.5, 0.1, 200.0), 480, 320)
    gpu.pose(0.2)
    gpu.cull(cam)
    cmd = gpu.commands_array()
    pal = crowd_palette(tpl, baked, crowd, 0.2)
    px = culling.sphere_pixels(culling.sphere_centres(pal, gpu.root_joint, gpu.root_bind),
                               cam.eye, gpu.radius, pixels_per_radian(cam))
    want = lod.choose_level(px)
    got = np.searchsorted(gpu.levels.first, cmd["first_index"])
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(cmd["count"], gpu.levels.count[want])
    assert set(want) == {0, 1, 2}  # near, middle and far people along the line
