"""`crowd bench`: the crowd's GPU passes timed side by side with the CPU references, and a
scene's frames timed the way they are drawn.

`run_bench(template, sizes)`, per crowd size N: the time of each pass, the wall time of a
whole frame (pose, cull, skin, draw, finish), the people the cull pass kept for skinning,
the skin pass's vertex throughput (over the vertices it skinned, each person at its level of
detail), and in the same run the numpy reference skinning and a dense SMPL-style LBS in
PyTorch (every vertex blends all J joint matrices through a dense (V, J) weight matrix, the
formulation of smplx's `lbs`; optional — torch need not be installed) on the same template,
plus the largest distance between the GPU's vertices and the numpy reference's.

`run_scene_bench(scene, modes)`: a scene file's frames (its people, layout and camera), per
frame and per mode ("on": cull first, each person at its level of detail; "off": everyone
skinned at level 0 before culling, the old path kept as the baseline): people, people in view
per level, vertices skinned, pose / cull / skin / draw times and the frame's time; every mode
after the first against it: the ratio of their best frames, the pictures' mean absolute
difference.

Pass times are GL timer queries (GL_TIME_ELAPSED) on a hardware driver. llvmpipe runs compute
dispatches lazily, so its timer queries credit one pass's work to a later one; there each pass
is timed alone between two glFinish calls instead (the `timing` field says which).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from ..motion.pose import Crowd, bake_clips, crowd_palette
from ..motion.skinning import linear_blend_skin
from ..template import Template

CHECK_PEOPLE = 16     # people whose GPU vertices are compared with numpy at each N
CPU_PEOPLE = 8        # people skinned per CPU-reference timing run
TORCH_RUNS = 5        # timed torch runs; the best counts


@dataclass
class Run:
    instances: int
    skinned: int
    frame_ms: float
    pose_ms: float
    skin_ms: float
    cull_ms: float
    draw_ms: float
    skin_verts_per_s: float
    numpy_verts_per_s: float
    torch_lbs_verts_per_s: float | None
    max_abs_err_m: float


def bench_crowd(n: int, rng: np.random.Generator, spread: float) -> Crowd:
    """n walkers in a square, at random phases and headings."""
    side = spread * np.sqrt(n)
    return Crowd(clip=np.zeros(n, int), phase=rng.uniform(0, 10, n),
                 speed=rng.uniform(0.9, 1.1, n),
                 position=np.stack([rng.uniform(-side, side, n), np.zeros(n),
                                    rng.uniform(-side, side, n)], -1),
                 heading=rng.uniform(-np.pi, np.pi, n))


def numpy_throughput(template: Template, palette: np.ndarray) -> float:
    """Vertices per second of the numpy reference LBS on palette's people."""
    t0 = time.perf_counter()
    linear_blend_skin(template.positions, template.normals, template.joints, template.weights,
                      palette)
    return palette.shape[0] * template.num_vertices / (time.perf_counter() - t0)


def torch_throughput(template: Template, palette: np.ndarray) -> float | None:
    """Vertices per second of a dense SMPL-style LBS in PyTorch, or None without torch."""
    try:
        import torch
    except ImportError:
        return None
    v = template.num_vertices
    dense = np.zeros((v, template.num_joints), np.float32)
    np.put_along_axis(dense, template.joints.astype(np.int64), template.weights, axis=1)
    w = torch.from_numpy(dense)
    a = torch.from_numpy(palette.astype(np.float32))                    # (B, J, 4, 4)
    rest = torch.from_numpy(np.concatenate([template.positions, np.ones((v, 1), np.float32)],
                                           axis=1))                     # (V, 4)
    with torch.no_grad():
        def run():
            t = torch.matmul(w, a.reshape(a.shape[0], -1, 16)).reshape(-1, v, 4, 4)
            return torch.matmul(t, rest[None, :, :, None])[..., :3, 0]
        run()  # warm-up: first calls allocate
        best = float("inf")
        for _ in range(TORCH_RUNS):  # its first runs after the warm-up are still slow
            t0 = time.perf_counter()
            run()
            best = min(best, time.perf_counter() - t0)
        return palette.shape[0] * v / best


def random_bodies(model, crowd: Crowd, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Give the crowd bodies of random sizes (multipliers ~ lognormal, 5% SD); returns their
    parameters (N, P) and deformation coefficient rows (N, C)."""
    from ..sizing.body import PARAMS, adapt_skeleton, coefficients

    params = np.exp(rng.normal(0.0, 0.05, (len(crowd), len(PARAMS))))
    trans, ibm, _, _, ratio = adapt_skeleton(model, params)
    crowd.node_delta = trans - model.template.node_translations[None]
    crowd.root_scale = ratio
    crowd.inverse_bind = ibm
    return params, coefficients(model, params)


def run_bench(template: Template, sizes: list[int], size: tuple[int, int] = (640, 360),
              frames: int = 3, seed: int = 0, bodies: bool = True, log=print) -> dict:
    """Benchmark every crowd size; returns the JSON-able report. With `bodies`, every person
    has a body of its own and the skin pass deforms it (the product's path); without, the
    skin pass only skins the template."""

    from ..gpu import context
    from ..gpu.passes import CrowdGPU, draw_people, frame_targets
    from ..sizing.body import build_model, deform
    from ..view.camera import Camera, look_at, perspective

    ctx = context.headless()
    renderer = context.renderer_name(ctx)
    lazy = context.is_software(ctx)
    baked = bake_clips(template, ["walk"] if "walk" in [c.name for c in template.clips]
                       else None)
    rng = np.random.default_rng(seed)
    model = build_model(template) if bodies else None
    runs = []
    for n in sizes:
        crowd = bench_crowd(n, rng, spread=1.2)
        gpu = CrowdGPU(template, baked, ctx=ctx, model=model)
        params, coef = random_bodies(model, crowd, rng) if bodies else (None, None)
        gpu.set_crowd(crowd, None, coef)
        half = 1.2 * np.sqrt(n)
        cam = Camera(look_at(np.array([0.0, half, 2.2 * half + 5]), np.zeros(3)),
                     perspective(np.radians(45), size[0] / size[1], 0.5, 10 * half + 50),
                     *size)
        fbo, _ = frame_targets(ctx, *size)

        passes = {"pose": gpu.pose, "cull": lambda t, gpu=gpu, cam=cam: gpu.cull(cam),
                  "skin": lambda t, gpu=gpu: gpu.skin(),
                  "draw": lambda t, gpu=gpu, cam=cam, fbo=fbo: draw_people([gpu], cam, fbo)}
        totals = {k: 0.0 for k in passes}
        queries = {k: ctx.query(time=True) for k in passes}
        frame_total = 0.0
        for f in range(frames + 1):  # frame 0 warms shaders and buffers up
            t = 0.1 + f / 30
            ctx.finish()
            t0 = time.perf_counter()
            for k, run_pass in passes.items():
                if lazy:
                    run_pass(t)
                else:
                    with queries[k]:
                        run_pass(t)
            ctx.finish()
            if f:
                frame_total += time.perf_counter() - t0
                if not lazy:
                    for k, q in queries.items():
                        totals[k] += q.elapsed / 1e6
            if lazy and f:
                for k, run_pass in passes.items():
                    ctx.finish()
                    t1 = time.perf_counter()
                    run_pass(t)
                    ctx.finish()
                    totals[k] += (time.perf_counter() - t1) * 1000
        m = min(n, CHECK_PEOPLE)
        pal = crowd_palette(template, baked, crowd, 0.1 + frames / 30)
        if bodies:
            sized = deform(model, params[:m])
            rest, rest_n = sized.positions, sized.normals
        else:
            rest, rest_n = template.positions, template.normals
        ref, _ = linear_blend_skin(rest, rest_n, template.joints, template.weights, pal[:m])
        skinned = gpu.skinned()
        # Only the people in view were skinned; the check compares those of the first m.
        err = float(np.nanmax(np.linalg.norm(gpu.positions(0, m) - ref, axis=-1),
                              initial=0.0))
        cpu_pal = pal[:min(n, CPU_PEOPLE)]
        skin_ms = totals["skin"] / frames
        kept = int(skinned.sum())
        # Each skinned person at its level of detail's vertices.
        vertices = int(sum(gpu.levels.vertices[k].size for k in gpu.level_of()[skinned]))
        run = Run(instances=n, skinned=kept, frame_ms=frame_total / frames * 1000,
                  pose_ms=totals["pose"] / frames, skin_ms=skin_ms,
                  cull_ms=totals["cull"] / frames, draw_ms=totals["draw"] / frames,
                  skin_verts_per_s=vertices / (skin_ms / 1000),
                  numpy_verts_per_s=numpy_throughput(template, cpu_pal),
                  torch_lbs_verts_per_s=torch_throughput(template, cpu_pal),
                  max_abs_err_m=err)
        runs.append(run)
        gpu.release()
        log(f"N={n}: {kept} in view and skinned; frame {run.frame_ms:.1f} ms (pose "
            f"{run.pose_ms:.2f}, cull {run.cull_ms:.2f}, skin {run.skin_ms:.2f}, draw "
            f"{run.draw_ms:.2f} ms), skin "
            f"{run.skin_verts_per_s / 1e6:.1f} M verts/s, numpy "
            f"{run.numpy_verts_per_s / 1e6:.2f}, torch "
            + (f"{run.torch_lbs_verts_per_s / 1e6:.2f}" if run.torch_lbs_verts_per_s
               else "n/a") + f" M verts/s, max err {err * 1000:.4f} mm")
    return {"renderer": renderer, "template_vertices": template.num_vertices,
            "template": template.name, "size": list(size), "frames": frames,
            "timing": "glFinish-bracketed wall clock per pass" if lazy else "GL timer queries",
            "skin_pass": "deform and skin" if bodies else "skin only",
            "runs": [asdict(r) for r in runs]}


@dataclass
class Mode:
    """One way of drawing a scene's frames: cull before skinning (`compact`), levels of detail
    (`use_lod`, a level used once its error is under `error_pixels` on screen), MSAA
    `samples` (None: what `context.frame_samples` picks)."""

    name: str
    compact: bool = True
    use_lod: bool = True
    error_pixels: float | None = None
    samples: int | None = None


LOD_MODES = {"on": Mode("on"), "off": Mode("off", compact=False, use_lod=False)}


@dataclass
class SceneFrame:
    """One frame of a scene in one mode: times in ms, counts over every pipeline."""

    mode: str
    frame: int
    time_s: float
    people: int
    in_view: int
    per_level: list[int]
    vertices_skinned: int
    pose_ms: float
    cull_ms: float
    skin_ms: float
    draw_ms: float
    frame_ms: float


def _timed(ctx, lazy: bool, query, run) -> float:
    """ms of `run()`: a timer query on a GPU, glFinish brackets on a lazy software driver."""
    if not lazy:
        with query:
            run()
        return query.elapsed / 1e6
    ctx.finish()
    t0 = time.perf_counter()
    run()
    ctx.finish()
    return (time.perf_counter() - t0) * 1000


def run_scene_bench(scene, modes: list[Mode], size: tuple[int, int] = (1280, 720),
                    frames: int = 3, start: float = 4.0, instances: int | None = None,
                    log=print) -> dict:
    """Render `frames` frames (1/30 s apart from `start`, after one warm-up frame) of a scene
    file in each of `modes`, all on one context and one population. Returns the JSON-able
    report, and under "pictures" each mode's first timed frame ((H, W, 3) uint8); modes after
    the first are compared with it (best-frame ratio, pictures' mean absolute difference)."""
    from ..exchange import gltf_io
    from ..gpu import context
    from ..gpu.passes import draw_people, frame_targets, pipelines_for
    from ..scene.files import load_scene
    from ..scene.people import build_groups, scene_camera
    from ..view import lod

    ctx = context.headless()
    lazy = context.is_software(ctx)
    _, why = context.frame_samples(ctx)
    sc = load_scene(scene)
    templates = {sex: gltf_io.load(path) for sex, path in sc.templates.items()}
    t0 = time.perf_counter()
    groups = build_groups(sc, templates, instances, log=log)
    people = sum(len(g.crowd) for g in groups)
    # A mode that skins everyone (or everyone in view) at level 0 needs room for them all.
    full = any(not (m.compact and m.use_lod) for m in modes)
    pipelines = pipelines_for(groups, ctx, **({"level_people": (people, people)} if full
                                               else {}))
    log(f"{scene}: {people} people, set up in {time.perf_counter() - t0:.1f} s; {why}")
    cam = scene_camera(sc, *size)
    levels = max(len(p.levels.count) for p in pipelines)
    queries = [ctx.query(time=True) for _ in range(4)]
    rows: list[SceneFrame] = []
    pictures = {}
    try:
        for mode in modes:
            fbo, resolve = frame_targets(ctx, *size, samples=mode.samples)
            for p in pipelines:
                p.compact, p.use_lod = mode.compact, mode.use_lod
                p.switch = lod.switch_pixels(p.levels, p.radius, lod.ERROR_PIXELS
                                             if mode.error_pixels is None else mode.error_pixels)
                p.forget_levels()
            for f in range(frames + 1):   # frame 0 warms shaders, buffers and levels up
                t = start + max(f - 1, 0) / 30

                def frame(t=t, fbo=fbo, resolve=resolve):
                    for p in pipelines:
                        p.pose(t)
                        p.cull(cam)
                        p.skin()
                    draw_people(pipelines, cam, fbo)
                    ctx.copy_framebuffer(resolve, fbo)

                ms = _timed(ctx, True, None, frame)
                if f == 0:
                    continue
                if f == 1:
                    raw = resolve.read(components=3, alignment=1)
                    pictures[mode.name] = np.frombuffer(raw, np.uint8).reshape(
                        size[1], size[0], 3)[::-1].copy()
                # Each pass again, alone (their inputs unchanged, so the same work).
                passes = [lambda t=t: [p.pose(t) for p in pipelines],
                          lambda: [p.cull(cam) for p in pipelines],
                          lambda: [p.skin() for p in pipelines],
                          lambda fbo=fbo: draw_people(pipelines, cam, fbo)]
                pose, cull, skin, draw = (_timed(ctx, lazy, q, run)
                                          for q, run in zip(queries, passes, strict=True))
                lv = np.concatenate([p.level_of()[p.visible()] for p in pipelines])
                verts = sum(int(sum(p.levels.vertices[k].size
                                    for k in p.level_of()[p.skinned()])) for p in pipelines)
                row = SceneFrame(mode=mode.name, frame=f - 1, time_s=t, people=people,
                                 in_view=int(lv.size),
                                 per_level=np.bincount(lv, minlength=levels).tolist(),
                                 vertices_skinned=verts, pose_ms=pose, cull_ms=cull,
                                 skin_ms=skin, draw_ms=draw, frame_ms=ms)
                rows.append(row)
                log(f"  {mode.name} frame {row.frame}: {ms:9.1f} ms (pose {pose:.1f}, "
                    f"cull {cull:.1f}, skin {skin:.1f}, draw {draw:.1f}); {row.in_view} in "
                    f"view, per level {row.per_level}; {verts / 1e6:.2f} M vertices skinned")
    finally:
        for p in pipelines:
            p.release()
    best = {m.name: min(r.frame_ms for r in rows if r.mode == m.name) for m in modes}
    first = modes[0].name
    against = {}
    for m in modes[1:]:
        diff = np.abs(pictures[m.name].astype(float) - pictures[first].astype(float))
        against[m.name] = {"speedup": best[first] / best[m.name],
                           "mean_abs_difference": float(diff.mean())}
        log(f"{m.name}: {against[m.name]['speedup']:.1f}x faster a frame than {first} (best "
            f"of {frames}); pictures {against[m.name]['mean_abs_difference']:.2f} grey "
            "levels apart")
    return {"scene": str(scene), "renderer": context.renderer_name(ctx), "size": list(size),
            "antialiasing": why,
            "timing": ("frame: glFinish-bracketed wall clock; passes: each alone, "
                       + ("glFinish-bracketed" if lazy else "GL timer queries")),
            "modes": [asdict(m) for m in modes], "best_frame_ms": best,
            "against_" + first: against, "frames": [asdict(r) for r in rows],
            "pictures": pictures}
