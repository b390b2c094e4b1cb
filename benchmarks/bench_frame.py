"""A scene's frame, timed side by side: today's path against the one that costs what is on screen.

Ways to draw the same frames of a scene (`scenes/plaza.toml` by default), in one run, on one
context and one population (`crowd.app.bench.run_scene_bench`):

- baseline: everyone skinned at level 0, then culled for the draw (`crowd bench --lod off`);
- cull first: only the people in view skinned, all at level 0;
- levels: only the people in view skinned, each at the level its size on screen allows
  (`--lod on`), once per --error-pixels value (the error on screen at which a level is used,
  `crowd.view.lod.ERROR_PIXELS`: the trade of frame time against picture);
- with --msaa, the levels again into a 4x multisampled frame, to weigh the antialiasing a
  software rasteriser is spared (`crowd.gpu.context.frame_samples`).

For each: the frame's wall time (best of --frames after a warm-up) and its passes, the people
in view per level, the vertices skinned, and the picture's mean absolute difference from the
baseline's; every picture is written to --out for looking at.

    .venv/bin/python benchmarks/bench_frame.py [--scene scenes/plaza.toml] [--size 1280x720]
        [--frames 3] [--time 4.0] [--out out/bench_frame] [--error-pixels 1.0 0.6] [--msaa]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from crowd.app.bench import Mode, run_scene_bench
from crowd.exchange.png import write_png
from crowd.view import lod

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "plaza.toml"))
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--time", type=float, default=4.0)
    ap.add_argument("--out", default=str(ROOT / "out" / "bench_frame"))
    ap.add_argument("--error-pixels", type=float, nargs="+", default=[lod.ERROR_PIXELS])
    ap.add_argument("--msaa", action="store_true", help="also draw the levels with 4x MSAA")
    ap.add_argument("--no-baseline", action="store_true",
                    help="leave out the two level-0 paths (they take a minute a frame)")
    args = ap.parse_args()
    w, h = (int(x) for x in args.size.split("x"))
    modes = [] if args.no_baseline else [Mode("baseline", compact=False, use_lod=False),
                                         Mode("cull first", use_lod=False)]
    several = len(args.error_pixels) > 1
    modes += [Mode(f"levels {e:g} px" if several else "levels", error_pixels=e)
              for e in args.error_pixels]
    if args.msaa:
        modes.append(Mode("levels, 4x MSAA", samples=4))
    report = run_scene_bench(args.scene, modes, size=(w, h), frames=args.frames,
                             start=args.time)
    out = Path(args.out)
    for name, rgb in report["pictures"].items():
        write_png(out / f"{name.replace(' ', '_').replace(',', '')}.png", rgb)
    print(f"pictures in {out}")


if __name__ == "__main__":
    main()
