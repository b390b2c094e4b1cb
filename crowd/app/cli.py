"""The `crowd` command line."""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from ..errors import CrowdError


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line (`crowd sample: error: ...`), exit 2, as every other
    error of the command line is."""

    def error(self, message: str):
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _natural(minimum: int):
    """An argparse type: an integer >= minimum."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
        return value
    parse.__name__ = f"integer >= {minimum}"
    return parse


def _seconds(text: str) -> float:
    """An argparse type: a finite number of seconds (nan or inf would draw nothing)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number of seconds, got {text!r}")
    return value


def _glb(text: str) -> str:
    """An argparse type for a .glb to write: the name is checked before any work is done."""
    if not text.lower().endswith(".glb"):
        raise argparse.ArgumentTypeError(f"{text}: avatars and mannequins are written as "
                                         "binary glTF; the name must end in .glb")
    return text


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, e.g. 800x1000; got "
                                         f"{text!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"size {w}x{h} outside 16..8192 pixels per side")
    return w, h


def cmd_render(args: argparse.Namespace) -> int:
    from .render import render_scene, render_template

    if args.scene:
        if args.template or args.clip:
            raise CrowdError("--scene renders the scene's own templates and clips; "
                             "drop --template/--clip")
        out, drawn = render_scene(args.scene, instances=args.instances, time=args.time,
                                  size=args.size or (1280, 720),
                                  out=args.out or "out/crowd.png")
        print(f"wrote {out} ({drawn} people in view)")
        return 0
    if args.instances is not None:
        raise CrowdError("--instances needs --scene")
    out = render_template(template=args.template, clip=args.clip, time=args.time,
                          size=args.size or (800, 1000), view=args.view,
                          out=args.out or "out/render.png")
    print(f"wrote {out}")
    return 0


def cmd_mannequin(args: argparse.Namespace) -> int:
    from ..exchange import gltf_io
    from ..exchange.resources import default_template_path
    from ..mannequin.generator import build_mannequin, write_mannequins

    if args.all:
        for path in write_mannequins(Path(args.out) if args.out else
                                     default_template_path().parent):
            print(f"wrote {path}")
        return 0
    out = Path(args.out or f"mannequin_{args.sex}{'_tpose' if args.pose == 't' else ''}.glb")
    if out.suffix.lower() != ".glb":   # before the build, not after it
        raise CrowdError(f"--out {out}: mannequins are written as binary glTF; the name must "
                         "end in .glb")
    gltf_io.save(build_mannequin(args.sex, args.pose), out)
    print(f"wrote {out}")
    return 0


def cmd_segment(args: argparse.Namespace) -> int:
    import json

    from ..analysis.rig import find_rig
    from ..analysis.segmentation import segment
    from ..exchange import gltf_io
    from ..exchange.png import write_png
    from .pictures import segment_picture

    tpl = gltf_io.load(args.template)
    rig = find_rig(tpl, args.roles)
    seg = segment(tpl, rig)
    counts = seg.counts()
    for note in rig.notes:
        print(f"crowd segment: note: {note}", file=sys.stderr)
    if args.out:
        out = write_png(args.out, segment_picture(tpl, seg, rig, args.size))
        # With --json, stdout carries only the JSON document.
        print(f"wrote {out}", file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps({"template": str(args.template), "segments": counts,
                          "vertices": tpl.num_vertices}, indent=2))
        return 0
    print(f"{tpl.name}: {tpl.num_vertices} vertices")
    print(f"{'segment':<12} {'vertices':>8} {'share':>7}")
    for name, n in counts.items():
        print(f"{name:<12} {n:>8} {100.0 * n / max(tpl.num_vertices, 1):>6.1f}%")
    return 0


def cmd_measure(args: argparse.Namespace) -> int:
    import json

    from ..analysis.landmarks import analyse
    from ..analysis.rig import find_rig
    from ..exchange import gltf_io
    from ..sizing.export import template_warnings

    tpl = gltf_io.load(args.template)
    rig = find_rig(tpl, args.roles)
    m = analyse(tpl, rig)
    values = m.as_dict(m.values)
    warnings = template_warnings(values)
    for w in warnings:
        print(f"crowd measure: warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps({
            "template": str(args.template), "units": "mm", "warnings": warnings,
            "measurements": {k: round(v, 2) for k, v in values.items()},
            "landmarks": {lm.key: {"paper_id": lm.paper_id, "type": lm.kind,
                                   "ansur2": lm.ansur2, "table2_ansur": lm.table2,
                                   "definition": lm.definition,
                                   "ansur2_relative": lm.relative} for lm in m.landmarks},
        }, indent=2))
        return 0
    print(f"{tpl.name}: the 21 measurements of Kasap & Magnenat-Thalmann 2011, Table 1 (mm)")
    print(f"{'key':<18} {'id':>2} {'type':<4} {'ANSUR II variable':<66} {'mm':>8}")
    for lm in m.landmarks:
        var = (lm.ansur2 or "-") + (" (relative)" if lm.relative else "")
        print(f"{lm.key:<18} {lm.paper_id:>2} {lm.kind:<4} {var:<66} {values[lm.key]:>8.1f}")
    print("(relative: measured otherwise than ANSUR II measured it; a survey's values become "
          "targets as ratios to its mean)")
    return 0


def cmd_fit(args: argparse.Namespace) -> int:
    from ..sizing.export import read_request, write_avatar, write_avatars

    # (The template is guarded by write_avatar itself, for callers of the API too.)
    for flag, out in (("--out", args.out), ("--report", args.report)):
        if out is not None and Path(out).resolve() == Path(args.targets).resolve():
            raise CrowdError(f"{flag} {out} is the targets file; refusing to overwrite it")
    request = read_request(args.targets, sex=args.sex)
    if args.out_dir:
        if args.out or args.report:
            raise CrowdError("--out-dir writes an avatar and a report per person; drop "
                             "--out/--report")
        print(f"fitting {len(request.ids)} people to {args.template}")
        index = write_avatars(args.template, request, args.out_dir,
                              best_effort=args.best_effort, root_motion=args.root_motion)
        print(f"wrote {len(request.ids)} avatars and reports, and {index}")
        return 0
    if not args.out:
        raise CrowdError("--out FILE.glb is needed (or --out-dir DIR for a CSV of people)")
    doc = write_avatar(args.template, request, args.out, report_path=args.report,
                       best_effort=args.best_effort, root_motion=args.root_motion)
    print(f"wrote {doc['out']}" + (f" and {args.report}" if args.report else "")
          + f" (measured {doc['measured']})")
    missed = []
    for key, m in doc["measurements"].items():
        what = "requested" if m["requested"] else "predicted"
        mapped = (f"  (ANSUR II {m['survey']:.0f})" if "survey" in m
                  and abs(m["survey"] - m["target"]) > 0.05 else "")
        print(f"{key:<18} {what:<9} target {m['target']:>8.1f}  achieved {m['achieved']:>8.1f}"
              f"  error {m['error']:>+7.2f} mm{mapped}")
        if m["requested"] and abs(m["error"]) > 1.0:
            missed.append(f"{key} off by {m['error']:+.1f} mm: "
                          + m.get("why", "on the written mesh (float32 vertices)"))
    for miss in missed:
        print(f"crowd fit: best effort: {miss}", file=sys.stderr)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from ..exchange.resources import scenes_dir
    from .demo import run_demo

    scene = Path(args.scene) if args.scene else scenes_dir() / "plaza.toml"
    run_demo(scene, instances=args.instances, seed=args.seed, size=args.size or (1280, 720),
             frames=args.frames, screenshot=Path(args.screenshot) if args.screenshot else None,
             out_dir=Path(args.out_dir))
    return 0


def cmd_sample(args: argparse.Namespace) -> int:
    from ..sizing.anthropometry import plot_population, sample_population, write_csv

    pop = sample_population(args.count, sex=args.sex, source=args.source, seed=args.seed)
    out = write_csv(args.out, pop)
    counts = {s: int((pop.sex == s).sum()) for s in ("female", "male")}
    print(f"wrote {out}: {args.count} people ({counts['female']} women, {counts['male']} men) "
          f"from {args.source}, seed {args.seed}")
    if args.plot:
        print(f"wrote {plot_population(args.plot, pop)}")
    return 0


def _counts(text: str) -> list[int]:
    try:
        counts = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated counts, got {text!r}"
                                         ) from None
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(f"counts must be positive, got {text!r}")
    return counts


def cmd_bench(args: argparse.Namespace) -> int:
    import json

    from ..exchange import gltf_io
    from ..exchange.resources import default_template_path
    from .bench import run_bench

    log = (lambda *a, **k: print(*a, file=sys.stderr, **k)) if args.json else print
    if args.scene is not None:
        return _bench_scene(args, log)
    tpl = gltf_io.load(args.template or default_template_path("female"))
    report = run_bench(tpl, args.instances or [100, 1000, 5000],
                       size=args.size or (640, 360), frames=args.frames,
                       bodies=not args.skin_only, log=log)
    if args.json:
        print(json.dumps(report, indent=1))
    return 0


def _bench_scene(args: argparse.Namespace, log) -> int:
    import json

    from ..exchange.png import write_png
    from .bench import LOD_MODES, run_scene_bench

    if args.instances is not None and len(args.instances) != 1:
        raise CrowdError(f"--instances: one head count with --scene, got {args.instances}")
    if args.template is not None or args.skin_only:
        raise CrowdError("--template and --skin-only are for the template bench, not --scene "
                         "(the scene names its templates and gives everyone a body)")
    modes = [LOD_MODES[m] for m in (["off", "on"] if args.lod == "both" else [args.lod])]
    report = run_scene_bench(args.scene, modes, size=args.size or (1280, 720),
                             frames=args.frames, start=args.time,
                             instances=args.instances[0] if args.instances else None, log=log)
    pictures = report.pop("pictures")
    if args.out is not None:
        for name, rgb in pictures.items():
            log(f"wrote {write_png(Path(args.out) / f'lod_{name}.png', rgb)}")
    if args.json:
        print(json.dumps(report, indent=1))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="crowd", description="Differently sized, animated people from one skinned template.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("render", help="render a template, or a scene's crowd, at one time to a "
                                      "PNG")
    p.add_argument("--scene", help="a scene .toml: render its crowd on the GPU passes")
    p.add_argument("--instances", type=_natural(1),
                   help="with --scene: this many people instead")
    p.add_argument("--template", help="a skinned .glb/.gltf (default: the female mannequin)")
    p.add_argument("--clip", help="clip to play (default: 'walk' if there is one, else the "
                                  "first clip; 'none' for the bind pose)")
    p.add_argument("--time", type=_seconds, default=0.35, help="seconds into the clip")
    p.add_argument("--size", type=_size, help="WIDTHxHEIGHT pixels (default 800x1000, "
                                               "scenes 1280x720)")
    p.add_argument("--view", default="three_quarter",
                   choices=["front", "back", "side", "three_quarter"])
    p.add_argument("--out", help="PNG to write (default out/render.png, scenes out/crowd.png)")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("mannequin", help="build the default mannequin as a skinned .glb")
    p.add_argument("--sex", choices=["female", "male"], default="female")
    p.add_argument("--pose", choices=["a", "t"], default="a", help="bind pose: A or T")
    p.add_argument("--out", help="file to write, .glb (with --all: the folder)")
    p.add_argument("--all", action="store_true",
                   help="regenerate every shipped mannequin (scenes/mannequin_*.glb)")
    p.set_defaults(func=cmd_mannequin)

    p = sub.add_parser("segment", help="segment a template into body parts (paper §3.2): a "
                                       "picture and the vertex count per segment")
    p.add_argument("template", help="a skinned humanoid .glb/.gltf")
    p.add_argument("--out", default="out/segments.png",
                   help="PNG of the segments, front and side views ('' for none)")
    p.add_argument("--size", type=_size, default=(480, 800),
                   help="WIDTHxHEIGHT pixels of each of the two views")
    p.add_argument("--roles", help="TOML file mapping roles to joint names "
                                   "(role = \"joint name\"), overriding detection")
    p.add_argument("--json", action="store_true",
                   help='print {"template", "segments": {name: count}, "vertices"} as JSON')
    p.set_defaults(func=cmd_segment)

    p = sub.add_parser("measure", help="the 21 body measurements of the paper's Table 1 (mm), "
                                       "each with its ANSUR II variable")
    p.add_argument("template", help="a skinned humanoid .glb/.gltf")
    p.add_argument("--roles", help="TOML file mapping roles to joint names "
                                   "(role = \"joint name\"), overriding detection")
    p.add_argument("--json", action="store_true",
                   help='print {"measurements": {key: mm}, "template", "units", "landmarks": '
                        '{key: {paper_id, type, ansur2, ...}}} as JSON')
    p.set_defaults(func=cmd_measure)
    p = sub.add_parser("fit", help="fit a template to target measurements (mm) and write the "
                                   "rigged, animated avatar as .glb")
    p.add_argument("template", help="a skinned humanoid .glb/.gltf")
    p.add_argument("--targets", required=True,
                   help='JSON file {key: mm, ...} (keys: crowd measure\'s; with a relative key, '
                        'also "terms": "survey" or "template"; optional "sex"), a crowd sample '
                        "CSV (one person a row; needs --out-dir), or "
                        "ansur2:<female|male>:<SubjectId> for an ANSUR II subject. Keys not "
                        "given are predicted from the survey given those that are")
    p.add_argument("--out", type=_glb, help="avatar .glb to write (never the template)")
    p.add_argument("--out-dir", help="for a CSV of people: the folder for <id>.glb, <id>.json "
                                     "and index.csv")
    p.add_argument("--sex", choices=["female", "male"],
                   help="whose survey predicts the keys not given (default: the targets', "
                        "else the one the template's measurements are likelier in)")
    p.add_argument("--report", help='JSON report to write: {"measurements": {key: {"target", '
                                    '"achieved", "error", "requested", "source" (requested or '
                                    'predicted), "survey", "survey_95", "why" (where missed)}}, '
                                    '"measured", "params", ...}')
    p.add_argument("--best-effort", action="store_true",
                   help="write the nearest body with per-key residuals instead of failing on "
                        "unreachable or contradictory targets")
    p.add_argument("--root-motion", action="store_true",
                   help="write the walk with its root motion (a looping glTF player then "
                        "jumps the walker back each loop); by default clips loop in place and "
                        "the stride is kept in the animation's extras, which crowd reads")
    p.set_defaults(func=cmd_fit)
    p = sub.add_parser("sample", help="sample people's target measurements from a survey")
    p.add_argument("--count", type=_natural(1), required=True)
    p.add_argument("--sex", choices=["female", "male", "mixed"], default="mixed")
    p.add_argument("--source", choices=["ansur2", "table2"], default="ansur2")
    p.add_argument("--seed", type=_natural(0), default=0)
    p.add_argument("--out", default="people.csv", help="CSV to write (one row per person)")
    p.add_argument("--plot", help="PNG of the samples' histograms over the survey's")
    p.set_defaults(func=cmd_sample)

    p = sub.add_parser("bench", help="time the GPU passes beside the CPU references")
    p.add_argument("--instances", type=_counts,
                   help="comma-separated crowd sizes (default 100,1000,5000); with --scene, "
                        "the scene's head count instead of its own")
    p.add_argument("--scene", help="time a scene file's frames instead (its people, layout "
                                   "and camera; default size 1280x720)")
    p.add_argument("--lod", choices=["on", "off", "both"], default="on",
                   help="with --scene: levels of detail and culling before skinning (on), "
                        "the old path, everyone skinned at level 0 (off), or both side by "
                        "side (default on)")
    p.add_argument("--time", type=_seconds, default=4.0,
                   help="with --scene: scene time of the first frame, s (default 4)")
    p.add_argument("--out", help="with --scene: folder for each mode's first frame as PNG")
    p.add_argument("--template", help="template .glb (default: the female mannequin)")
    p.add_argument("--size", type=_size, help="framebuffer WIDTHxHEIGHT (default 640x360)")
    p.add_argument("--frames", type=_natural(1), default=3, help="timed frames per size")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--skin-only", action="store_true",
                   help="everyone the template's size: the skin pass only skins")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("demo", help="the crowd in a window (offscreen frames without a "
                                    "display)")
    p.add_argument("--scene", help="scene .toml (default: the shipped plaza)")
    p.add_argument("--instances", type=_natural(1),
                   help="people to show (default: the scene's count, fewer on a software "
                        "renderer)")
    p.add_argument("--seed", type=_natural(0), help="population seed (default: the scene's)")
    p.add_argument("--size", type=_size, help="WIDTHxHEIGHT (default 1280x720)")
    p.add_argument("--frames", type=_natural(1), help="run this many frames, then exit")
    p.add_argument("--screenshot", help="save the last frame to this PNG")
    p.add_argument("--out-dir", default="out/demo",
                   help="where frames go when there is no display")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    """The command line; 0 on success, 2 with one line on stderr for any bad input (a flag,
    a file, a field), 130 on Ctrl-C."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:          # --help, or argparse's own one-line error
        return int(exc.code or 0)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print(f"crowd {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`crowd measure ... | head`): not an error of ours. Python
        # would report the flush of the closed stdout at exit, so point it at nothing.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except (CrowdError, OSError) as exc:   # OSError: a path that cannot be read or written
        print(f"crowd {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
