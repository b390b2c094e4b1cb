"""A scene's frame, timed side by side: today's path against the one that costs what is on screen.

Three ways to draw the same frames of a scene (`scenes/plaza.toml` by default), in one run,
on one context:

- baseline: everyone skinned at level 0, then culled for the draw (`compact = False`,
  `use_lod = False`: the path before culling moved ahead of skinning);
- cull first: only the people in view skinned, all at level 0 (`use_lod = False`);
- levels: only the people in view skinned, each at the level its size on screen allows.

For each: the frame's wall time (pose, cull, skin and draw, glFinish-bracketed; best of
--frames after a warm-up), the people in view and per level, and the vertices skinned. The
pictures of the baseline and of the levels are compared: the mean absolute difference over the
frame (grey levels), and written to --out for looking at.

    .venv/bin/python benchmarks/bench_frame.py [--scene scenes/plaza.toml] [--size 1280x720]
        [--frames 3] [--time 4.0] [--out out/bench_frame] [--error-pixels 1.0 0.5]

--error-pixels runs the levels once per value: the error on screen at which a level is used
(`crowd.view.lod.ERROR_PIXELS`), the trade of frame time against picture.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from crowd.exchange import gltf_io
from crowd.exchange.png import write_png
from crowd.gpu import context
from crowd.gpu.passes import pipelines_for, render_frame
from crowd.scene.files import load_scene
from crowd.scene.people import build_groups, scene_camera
from crowd.view import lod

ROOT = Path(__file__).resolve().parents[1]
MODES = {"baseline": (False, False), "cull first": (True, False), "levels": (True, True)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "plaza.toml"))
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--time", type=float, default=4.0)
    ap.add_argument("--out", default=str(ROOT / "out" / "bench_frame"))
    ap.add_argument("--error-pixels", type=float, nargs="+", default=[lod.ERROR_PIXELS])
    args = ap.parse_args()
    w, h = (int(x) for x in args.size.split("x"))
    ctx = context.headless()
    sc = load_scene(args.scene)
    templates = {sex: gltf_io.load(path) for sex, path in sc.templates.items()}
    t0 = time.perf_counter()
    pipelines = pipelines_for(build_groups(sc, templates, None), ctx)
    print(f"{args.scene}: {sum(p.count for p in pipelines)} people, set up in "
          f"{time.perf_counter() - t0:.1f} s; {context.renderer_name(ctx)}, {w}x{h}")
    cam = scene_camera(sc, w, h)
    pictures = {}
    best = {}
    modes = [(name, compact, use_lod, lod.ERROR_PIXELS)
             for name, (compact, use_lod) in MODES.items() if not use_lod]
    modes += [(f"levels {e:g} px" if len(args.error_pixels) > 1 else "levels", True, True, e)
              for e in args.error_pixels]
    for name, compact, use_lod, error in modes:
        for p in pipelines:
            p.compact, p.use_lod = compact, use_lod
            p.switch = lod.switch_pixels(p.levels, p.radius, error)
        times = []
        for f in range(args.frames + 1):
            ctx.finish()
            t1 = time.perf_counter()
            rgb = render_frame(pipelines, args.time + f / 30, cam)
            ctx.finish()
            if f:
                times.append(time.perf_counter() - t1)
        rgb = render_frame(pipelines, args.time, cam)
        pictures[name] = rgb
        levels = np.concatenate([p.level_of()[p.visible()] for p in pipelines])
        skinned = sum(int(sum(p.levels.vertices[k].size for k in p.level_of()[p.skinned()]))
                      for p in pipelines)
        best[name] = min(times)
        counts = np.bincount(levels, minlength=4)
        print(f"  {name:10s}: frame {1000 * best[name]:8.1f} ms (best of {args.frames}); "
              f"{levels.size} in view, per level {counts.tolist()}; {skinned / 1e6:.1f} M "
              f"vertices skinned")
    out = Path(args.out)
    for name, rgb in pictures.items():
        write_png(out / f"{name.replace(' ', '_')}.png", rgb)
    print(f"  cull first: {best['baseline'] / best['cull first']:.1f}x faster a frame than "
          f"the baseline; pictures in {out}")
    for name, *_ in modes[2:]:
        diff = np.abs(pictures[name].astype(float) - pictures["baseline"].astype(float))
        print(f"  {name}: {best['baseline'] / best[name]:.1f}x faster a frame than the "
              f"baseline; mean abs difference {diff.mean():.2f} grey levels")


if __name__ == "__main__":
    main()
