"""The `crowd` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import CrowdError


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, e.g. 800x1000; got {text!r}")
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"size {w}x{h} outside 16..8192 pixels per side")
    return w, h


def cmd_render(args: argparse.Namespace) -> int:
    from .render import render_template

    out = render_template(template=args.template, clip=args.clip, time=args.time,
                          size=args.size, view=args.view, out=args.out)
    print(f"wrote {out}")
    return 0


def cmd_mannequin(args: argparse.Namespace) -> int:
    from . import gltf_io
    from .mannequin import build_mannequin, write_mannequins
    from .resources import default_template_path

    if args.all:
        for path in write_mannequins(Path(args.out) if args.out else
                                     default_template_path().parent):
            print(f"wrote {path}")
        return 0
    out = Path(args.out or f"mannequin_{args.sex}{'_tpose' if args.pose == 't' else ''}.glb")
    gltf_io.save(build_mannequin(args.sex, args.pose), out)
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="crowd", description="Differently sized, animated people from one skinned template.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("render", help="render a template posed at one time to a PNG")
    p.add_argument("--template", help="a skinned .glb/.gltf (default: the female mannequin)")
    p.add_argument("--clip", help="clip to play (default: 'walk' if there is one, else the "
                                  "first clip; 'none' for the bind pose)")
    p.add_argument("--time", type=float, default=0.35, help="seconds into the clip")
    p.add_argument("--size", type=_size, default=(800, 1000), help="WIDTHxHEIGHT pixels")
    p.add_argument("--view", default="three_quarter",
                   choices=["front", "back", "side", "three_quarter"])
    p.add_argument("--out", default="out/render.png", help="PNG to write")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("mannequin", help="build the default mannequin as a skinned .glb")
    p.add_argument("--sex", choices=["female", "male"], default="female")
    p.add_argument("--pose", choices=["a", "t"], default="a", help="bind pose: A or T")
    p.add_argument("--out", help="file to write (with --all: the folder)")
    p.add_argument("--all", action="store_true",
                   help="regenerate every shipped mannequin (scenes/mannequin_*.glb)")
    p.set_defaults(func=cmd_mannequin)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except CrowdError as exc:
        print(f"crowd {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        print(f"crowd {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
