"""The GPU pose and skin passes against their numpy twins (crowd.motion.pose +
crowd.motion.skinning).

Tolerances are physical: positions within 0.1 mm, normals within 1 degree.
"""

import warnings

import numpy as np
import pytest

from conftest import MODELS, MODELS_MISSING
from crowd.exchange import gltf_io
from crowd.gpu import layout
from crowd.gpu.passes import LOD_MAX, SKIN_PEOPLE, CrowdGPU, render_frame
from crowd.motion.pose import Crowd, bake_clips, bake_error, crowd_palette, sample_baked
from crowd.motion.skinning import linear_blend_skin
from helpers import cylinder_chain

POS_TOL = 1e-4  # m
NORMAL_TOL_DEG = 1.0


def random_crowd(n, clips, rng, spread=5.0):
    return Crowd(clip=rng.integers(0, clips, n), phase=rng.uniform(0, 3, n),
                 speed=rng.uniform(0.5, 1.5, n),
                 position=np.stack([rng.uniform(-spread, spread, n), np.zeros(n),
                                    rng.uniform(-spread, spread, n)], -1),
                 heading=rng.uniform(-np.pi, np.pi, n))


def walking_tube(travel: float, over: float):
    """A one-bone tube whose 2 s bend clip also moves the root `travel` m along +Z in the
    first `over` s: root motion of one stride per loop."""
    from crowd.template import Channel

    tpl = cylinder_chain(lengths=(0.5,))
    times = np.array([0.0, over], np.float32)
    tpl.clips[0].channels.append(Channel(0, "translation", "LINEAR", times, np.array(
        [[0, 0, 0], [0, 0, travel]], np.float32)))
    return tpl


def compare(tpl, baked, crowd, time, gpu):
    gpu.set_crowd(crowd)
    gpu.pose(time)
    gpu.skin()
    pal = crowd_palette(tpl, baked, crowd, time)
    np.testing.assert_allclose(gpu.palettes(), pal, atol=2e-5)
    ref_p, ref_n = linear_blend_skin(tpl.positions, tpl.normals, tpl.joints, tpl.weights, pal)
    err = np.linalg.norm(gpu.positions() - ref_p, axis=-1).max()
    assert err < POS_TOL, f"positions off by {err * 1000:.4f} mm"
    cos = np.clip(np.sum(gpu.normals() * ref_n, axis=-1), -1, 1)
    assert np.degrees(np.arccos(cos)).max() < NORMAL_TOL_DEG


def test_structs_match_std430_sizes():
    assert layout.DRAW_COMMAND.dtype.itemsize == 20   # what glDrawElementsIndirect reads
    assert layout.VERTEX.dtype.itemsize == 64
    assert layout.INSTANCE.dtype.itemsize == 64
    assert layout.NODE_TRS.dtype.itemsize == 48
    assert layout.CLIP_INFO.dtype.itemsize == 64
    assert "struct Instance {" in layout.glsl_header()
    # The draw reads an instance's colour past its placement and timing, skipping the rest.
    assert layout.INSTANCE.attribute("color") == "32x 4f 16x/i"


@pytest.mark.parametrize("struct", layout.STRUCTS, ids=lambda s: s.name)
def test_probe_kernel_reads_every_field_where_numpy_put_it(struct):
    """A kernel reads records of the generated GLSL struct from a buffer packed by the numpy
    dtype and writes every field back, in declaration order, as raw 32-bit words: the GLSL
    offsets and stride are numpy's."""
    from crowd.gpu import context

    n = 3
    words = struct.dtype.itemsize // 4
    raw = np.random.default_rng(7).integers(1, 2**20, (n, words)).astype(np.uint32)
    writes = []
    for name, glsl, _ in struct.fields:
        base, _, count = glsl.partition("[")
        items = ([f"r.{name}[{i}]" for i in range(int(count.rstrip("]")))] if count
                 else [f"r.{name}"])
        if base == "mat4":
            cols = [f"{item}[{c}][{k}]" for item in items for c in range(4) for k in range(4)]
        elif base.endswith("vec4"):
            cols = [f"{item}[{k}]" for item in items for k in range(4)]
        else:
            cols = items
        for col in cols:
            bits = (col if base.startswith("u") else f"uint({col})" if base.startswith("i")
                    else f"floatBitsToUint({col})")
            writes.append(f"    words_out[o + {len(writes)}u] = {bits};")
    assert len(writes) == words
    src = "\n".join([
        "#version 430", "layout(local_size_x = 1) in;", layout.glsl_header(),
        f"layout(std430, binding = 0) readonly buffer In {{ {struct.name} recs[]; }};",
        "layout(std430, binding = 1) writeonly buffer Out { uint words_out[]; };",
        "void main() {", f"    {struct.name} r = recs[gl_GlobalInvocationID.x];",
        f"    uint o = gl_GlobalInvocationID.x * {words}u;", *writes, "}"])
    ctx = context.headless()
    inp, out = ctx.buffer(raw.tobytes()), ctx.buffer(reserve=raw.nbytes)
    inp.bind_to_storage_buffer(0)
    out.bind_to_storage_buffer(1)
    ctx.compute_shader(src).run(group_x=n)
    recs = raw.reshape(n, -1).view(struct.dtype)[:, 0]
    want = np.concatenate([np.ascontiguousarray(recs[f]).reshape(n, -1).view(np.uint32)
                           for f, _, _ in struct.fields], axis=1)
    np.testing.assert_array_equal(np.frombuffer(out.read(), np.uint32).reshape(n, -1), want)


def test_chain_crowd_matches_numpy():
    tpl = cylinder_chain(lengths=(0.3, 0.4, 0.5))
    baked = bake_clips(tpl)
    rng = np.random.default_rng(1)
    compare(tpl, baked, random_crowd(37, 1, rng), 0.83, CrowdGPU(tpl, baked))


def test_chunking_through_small_storage_blocks():
    """With a 64 KiB block limit the 200 people take several chunks; results are unchanged."""
    tpl = cylinder_chain(lengths=(0.3, 0.4))
    baked = bake_clips(tpl)
    gpu = CrowdGPU(tpl, baked, max_block_bytes=64 * 1024)
    crowd = random_crowd(200, 1, np.random.default_rng(2))
    gpu.set_crowd(crowd)
    assert len(gpu.chunks()) > 3
    compare(tpl, baked, crowd, 1.7, gpu)


def test_root_motion_accumulates_per_loop():
    """A clip whose root translation gains a stride per loop keeps travelling."""
    baked = bake_clips(walking_tube(travel=2.0, over=1.0))
    np.testing.assert_allclose(baked.stride[0], [0, 0, 2.0])
    crowd = Crowd(clip=np.zeros(3, int), phase=np.array([0.5, 2.5, 4.5]), speed=np.ones(3),
                  position=np.zeros((3, 3)), heading=np.zeros(3))
    tr, _, _ = sample_baked(baked, crowd, 0.0)
    # The clip lasts 2 s (the bend), the root covers 2 m per 1 s then holds: 2 m per loop.
    np.testing.assert_allclose(tr[:, 0, 2], [1.0, 3.0, 5.0], atol=1e-5)


def test_a_clip_that_loops_in_place_has_no_stride():
    """The mannequins' idle ends where it starts up to rounding (about 1e-18 m): that must
    not read as a walk, or a lane would give its players a lap time of 1e11 s."""
    from crowd.exchange.resources import default_template_path

    baked = bake_clips(gltf_io.load(default_template_path("female")), ["walk", "idle"])
    assert baked.stride[0, 2] > 1.0
    assert np.all(baked.stride[1] == 0.0)
    tube = walking_tube(travel=5e-5, over=1.0)
    assert np.all(bake_clips(tube).stride[0] == 0.0)


@pytest.mark.skipif(not MODELS.is_dir(), reason=MODELS_MISSING)
def test_makehuman_crowd_64_random_people():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tpl = gltf_io.load(MODELS / "makehuman/makehuman_female.glb")
    baked = bake_clips(tpl)
    # Baking at 60 fps costs well under a millimetre against exact glTF sampling.
    assert bake_error(tpl, baked, samples=40) < 1e-3
    compare(tpl, baked, random_crowd(64, 1, np.random.default_rng(3)), 12.34, CrowdGPU(tpl, baked))


def test_culling_never_drops_a_visible_person():
    """Against a CPU test on the skinned vertices themselves: anyone with a vertex inside the
    frustum is kept; the GPU's verdicts equal the numpy twin's; and culling does cull."""
    from crowd.view import culling
    from crowd.view.camera import Camera, look_at, perspective

    tpl = cylinder_chain(lengths=(0.4, 0.4, 0.4))
    baked = bake_clips(tpl)
    crowd = random_crowd(300, 1, np.random.default_rng(4), spread=12.0)
    gpu = CrowdGPU(tpl, baked)
    gpu.set_crowd(crowd)
    cam = Camera(look_at(np.array([1.0, 2.0, 9.0]), np.array([0.3, 0.5, 0.0])),
                 perspective(np.radians(35), 1.5, 0.5, 30.0), 300, 200)
    gpu.pose(0.6)
    gpu.skin()                  # no cull since the pose: everyone, to test the verdicts on
    p = gpu.positions()
    gpu.cull(cam)
    kept = gpu.visible()
    planes = culling.frustum_planes(cam.view_proj)
    inside = np.all(p @ planes[:, :3].T + planes[:, 3] >= 0, axis=-1).any(axis=1)
    assert inside.any() and not inside.all()
    assert np.all(kept[inside]), "a person in view was culled"
    assert (~kept).sum() > 50, "nothing was culled"
    pal = crowd_palette(tpl, baked, crowd, 0.6)
    twin = culling.visible(pal, gpu.root_joint, gpu.root_bind, gpu.radius, planes)
    np.testing.assert_array_equal(kept, twin)


@pytest.mark.parametrize("block", [None, 64 * 1024], ids=["one chunk", "chunks"])
def test_the_skin_pass_skins_the_people_in_view_once_each(block):
    """Cull before skin: the skin list of each chunk holds every person the cull pass kept,
    once (the numpy twin's verdicts), their slots are the chunk's first ones, and the output
    in each slot is that person's numpy skinning; people out of view are not skinned. With
    `compact` off everyone is skinned and the draw still culls."""
    from crowd.view import culling
    from crowd.view.camera import Camera, look_at, perspective

    tpl = cylinder_chain(lengths=(0.4, 0.4, 0.4))
    baked = bake_clips(tpl)
    crowd = random_crowd(300, 1, np.random.default_rng(14), spread=12.0)
    gpu = CrowdGPU(tpl, baked, max_block_bytes=block)
    gpu.set_crowd(crowd)
    cam = Camera(look_at(np.array([1.0, 2.0, 9.0]), np.array([0.3, 0.5, 0.0])),
                 perspective(np.radians(35), 1.5, 0.5, 30.0), 300, 200)
    gpu.pose(0.6)
    gpu.cull(cam)
    gpu.skin()
    pal = crowd_palette(tpl, baked, crowd, 0.6)
    seen = culling.visible(pal, gpu.root_joint, gpu.root_bind, gpu.radius,
                           culling.frustum_planes(cam.view_proj))
    assert 0 < seen.sum() < 300 - 50
    np.testing.assert_array_equal(gpu.visible(), seen)
    np.testing.assert_array_equal(gpu.skinned(), seen)
    chunks = gpu.chunks()
    assert (len(chunks) > 1) == (block is not None)
    batches = np.frombuffer(gpu.batches.read(), layout.SKIN_BATCH.dtype).reshape(-1, LOD_MAX)
    order = np.frombuffer(gpu.skin_list.read(), np.uint32)
    cmd = gpu.commands_array()
    level = gpu.level_of(cmd)
    levels = len(gpu.strides)
    for c, chunk in enumerate(chunks):
        mine = np.arange(chunk.start, chunk.start + chunk.count)
        for k in range(levels):
            here = mine[seen[mine] & (level[mine] == k)]
            kept = int(batches["kept"][c, k, 0])
            assert kept == here.size
            assert batches["dispatch"][c, k, 1] == -(-kept // SKIN_PEOPLE)
            start = chunk.start * levels + k * chunk.count
            listed = chunk.start + order[start:start + kept]
            np.testing.assert_array_equal(np.sort(listed), here)
            slot = (cmd["base_vertex"][listed] - chunk.out_base[k]) // gpu.strides[k]
            np.testing.assert_array_equal(slot, np.arange(kept))
    ref, _ = linear_blend_skin(tpl.positions, tpl.normals, tpl.joints, tpl.weights, pal)
    p = gpu.positions()
    assert np.isnan(p[~seen]).all()
    for i in np.nonzero(seen)[0]:   # each at its level's vertices, as numpy skins them
        ids = gpu.levels.vertices[level[i]]
        assert np.isfinite(p[i, ids]).all() and np.isfinite(p[i]).all(axis=1).sum() == ids.size
        assert np.linalg.norm(p[i, ids] - ref[i, ids], axis=-1).max() < 1e-4
    gpu.compact = False
    gpu.pose(0.6)
    gpu.cull(cam)
    gpu.skin()
    np.testing.assert_array_equal(gpu.visible(), seen)
    assert gpu.skinned().all()
    batches = np.frombuffer(gpu.batches.read(), layout.SKIN_BATCH.dtype).reshape(-1, LOD_MAX)
    counts = np.array([c.count for c in chunks])
    np.testing.assert_array_equal(batches["dispatch"][:len(chunks), 0, 1],
                                  -(-counts // SKIN_PEOPLE))
    assert np.linalg.norm(gpu.positions() - ref, axis=-1).max() < 1e-4


def test_reach_radius_holds_every_pose():
    from crowd.view import culling

    tpl = cylinder_chain(lengths=(0.4, 0.4, 0.4))
    baked = bake_clips(tpl)
    r = culling.reach_radius(tpl)
    crowd = random_crowd(50, 1, np.random.default_rng(5), spread=0.0)
    pal = crowd_palette(tpl, baked, crowd, 0.0)
    p, _ = linear_blend_skin(tpl.positions, tpl.normals, tpl.joints, tpl.weights, pal)
    centre = pal[:, 0, :3, 3]  # the root joint sits at the origin in the bind pose
    assert np.linalg.norm(p - centre[:, None], axis=-1).max() <= r


def test_crowd_frame_draws_each_person_where_numpy_puts_it():
    """A small crowd drawn by the indirect multi-draw: the picture's silhouette is the union
    of the people's projected vertices (bounding box within 2 px), in their own colours."""
    from crowd.gpu.offscreen import BACKGROUND
    from crowd.view.camera import Camera

    tpl = cylinder_chain(lengths=(0.4, 0.4, 0.4))
    baked = bake_clips(tpl)
    crowd = random_crowd(6, 1, np.random.default_rng(6), spread=1.5)
    colors = np.eye(3)[np.arange(6) % 3] * 0.8 + 0.1
    gpu = CrowdGPU(tpl, baked)
    gpu.set_crowd(crowd, colors)
    gpu.pose(0.4)
    gpu.skin()
    cam = Camera.framing(gpu.positions().reshape(-1, 3), 320, 240, view="three_quarter")
    img = render_frame([gpu], 0.4, cam, floor=False)
    bg = np.round(np.asarray(BACKGROUND) * 255)
    drawn = np.abs(img.astype(float) - bg).max(axis=-1) > 3
    ys, xs = np.nonzero(drawn)
    # The frame drew each person at its level of detail: their vertices at that level.
    p = gpu.positions().reshape(-1, 3)
    px = cam.project(p[np.isfinite(p).all(axis=1)])
    np.testing.assert_allclose([xs.min(), ys.min()], px[:, :2].min(axis=0), atol=2.0)
    np.testing.assert_allclose([xs.max() + 1, ys.max() + 1], px[:, :2].max(axis=0), atol=2.0)
    dominant = np.argmax(img[drawn].astype(int), axis=1)
    assert all((dominant == c).sum() > 30 for c in range(3))


def test_lane_walkers_wrap_on_gpu_as_in_numpy():
    tpl = walking_tube(travel=3.0, over=2.0)
    baked = bake_clips(tpl)
    n = 40
    rng = np.random.default_rng(8)
    crowd = random_crowd(n, 1, rng)
    crowd.phase = rng.uniform(0, 30, n)
    crowd.lane_length = np.where(rng.random(n) < 0.5, 7.0, 0.0)
    tr, _, _ = sample_baked(baked, crowd, 5.0)
    wrapped = crowd.lane_length > 0
    assert np.all((tr[wrapped, 0, 2] >= 0) & (tr[wrapped, 0, 2] < 7.0))
    assert tr[~wrapped, 0, 2].max() > 7.0
    compare(tpl, baked, crowd, 5.0, CrowdGPU(tpl, baked))


def test_vertex_colours_replace_person_colours():
    from crowd.view.camera import Camera

    tpl = cylinder_chain(lengths=(0.4, 0.4))
    baked = bake_clips(tpl)
    gpu = CrowdGPU(tpl, baked)
    gpu.set_crowd(random_crowd(3, 1, np.random.default_rng(9), spread=1.0),
                  np.full((3, 3), 0.5))
    gpu.pose(0.0)
    gpu.skin()
    cam = Camera.framing(gpu.positions().reshape(-1, 3), 200, 160)
    grey = render_frame([gpu], 0.0, cam, floor=False)
    lower = tpl.positions[:, 1] < 0.4
    gpu.set_vertex_colors(np.where(lower[:, None], [0.9, 0.05, 0.05], [0.05, 0.05, 0.9]))
    split = render_frame([gpu], 0.0, cam, floor=False)
    drawn = np.abs(grey.astype(int) - grey[0, 0].astype(int)).max(axis=-1) > 10
    red = (split[..., 0].astype(int) - split[..., 2] > 60) & drawn
    blue = (split[..., 2].astype(int) - split[..., 0] > 60) & drawn
    assert red.sum() > 100 and blue.sum() > 100
    assert np.abs(grey[drawn].astype(int)[:, 0] - grey[drawn][:, 2]).max() < 40


def test_each_persons_silhouette_matches_its_own_vertices():
    """Four people apart from each other, each in its own hue: the pixels of each hue near a
    person (its projected box grown by 12 px; the people stand further apart) span that
    person's projected vertices within 2 px."""
    from crowd.view.camera import Camera

    tpl = cylinder_chain(lengths=(0.4, 0.4, 0.4))
    baked = bake_clips(tpl)
    crowd = Crowd(clip=np.zeros(4, int), phase=np.array([0.1, 0.5, 0.9, 1.3]),
                  speed=np.ones(4), position=np.array([[-3.0, 0, 0], [-1.0, 0, 0.5],
                                                       [1.0, 0, -0.5], [3.0, 0, 0]]),
                  heading=np.array([0.0, 0.7, -0.4, 2.0]))
    hues = np.array([[0.9, 0.05, 0.05], [0.05, 0.8, 0.05], [0.05, 0.1, 0.9], [0.8, 0.8, 0.05]])
    gpu = CrowdGPU(tpl, baked)
    gpu.set_crowd(crowd, hues)
    gpu.pose(0.0)
    gpu.skin()
    pos = gpu.positions()
    cam = Camera.framing(pos.reshape(-1, 3), 400, 240, view="front")
    img = render_frame([gpu], 0.0, cam, floor=False).astype(float)
    drawn = np.abs(img - img[0, 0]).max(axis=-1) > 25
    chroma = img / np.maximum(img.sum(axis=-1, keepdims=True), 1)
    ref = hues / hues.sum(axis=1, keepdims=True)
    who = np.argmin(np.linalg.norm(chroma[..., None, :] - ref, axis=-1), axis=-1)
    yy, xx = np.mgrid[0:240, 0:400]
    for k in range(4):
        px = cam.project(pos[k])
        lo, hi = px[:, :2].min(axis=0) - 12, px[:, :2].max(axis=0) + 12
        near = (xx >= lo[0]) & (xx <= hi[0]) & (yy >= lo[1]) & (yy <= hi[1])
        ys, xs = np.nonzero(drawn & (who == k) & near)
        np.testing.assert_allclose([xs.min(), ys.min()], px[:, :2].min(axis=0), atol=2.0)
        np.testing.assert_allclose([xs.max() + 1, ys.max() + 1], px[:, :2].max(axis=0),
                                   atol=2.0)



def test_output_split_into_banks_draws_and_reads_back_the_same(monkeypatch):
    """A crowd whose skinned output exceeds one bank (`OUTPUT_BANK_BYTES`, forced small here)
    gets several output buffers, one multi-draw each: the picture and every person's
    vertices are those of the one-buffer crowd."""
    from crowd.gpu import passes
    from crowd.view.camera import Camera, look_at, perspective

    tpl = cylinder_chain(lengths=(0.4, 0.4, 0.4))
    baked = bake_clips(tpl)
    crowd = random_crowd(300, 1, np.random.default_rng(5), spread=6.0)
    cam = Camera(look_at(np.array([1.0, 3.0, 12.0]), np.array([0.0, 0.5, 0.0])),
                 perspective(np.radians(45), 1.5, 0.5, 40.0), 240, 160)
    one = CrowdGPU(tpl, baked)
    one.set_crowd(crowd)
    assert len(one.banks()) == 1
    monkeypatch.setattr(passes, "OUTPUT_BANK_BYTES", 1 << 20)
    split = CrowdGPU(tpl, baked)
    split.set_crowd(crowd)
    banks = split.banks()
    assert len(one.banks()) == 1 and len(banks) > 3
    assert sum(people for _, people, _ in banks) == 300
    assert all(e * layout.VEC4_BYTES <= 1 << 20 for _, _, e in banks)
    pictures = [render_frame([g], 0.4, cam) for g in (one, split)]
    assert (pictures[0] != pictures[0][0, 0]).any(axis=-1).sum() > 500   # people drawn
    np.testing.assert_array_equal(pictures[1], pictures[0])
    seen = one.visible()
    np.testing.assert_array_equal(split.visible(), seen)
    p1, p2 = one.positions(), split.positions()
    np.testing.assert_array_equal(np.isnan(p2), np.isnan(p1))
    np.testing.assert_allclose(p2[seen], p1[seen], atol=1e-6)
    for g in (one, split):
        g.release()
