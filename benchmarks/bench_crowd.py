"""Instance-count benchmark of the GPU crowd passes (wraps `crowd bench`).

    .venv/bin/python benchmarks/bench_crowd.py [--instances 100,1000,5000] [--out FILE.json]

Prints each crowd size's figures as it goes and writes the JSON report; the figures quoted in
benchmarks/RESULTS.md come from this script. It also prints the two ratios the goals are
stated in: the skin pass's vertex throughput over PyTorch's dense LBS, and frame time at the
largest size over the smallest size's scaled linearly.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from crowd.app.bench import run_bench
from crowd.exchange import gltf_io
from crowd.exchange.io_util import atomic_write_text
from crowd.exchange.resources import default_template_path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instances", default="100,1000,5000")
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--template", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=Path("out/bench_crowd.json"))
    args = ap.parse_args()
    sizes = [int(x) for x in args.instances.split(",")]
    w, h = (int(x) for x in args.size.split("x"))
    tpl = gltf_io.load(args.template or default_template_path("female"))
    report = run_bench(tpl, sizes, size=(w, h), frames=args.frames)
    runs = report["runs"]
    for r in runs:
        if r["torch_lbs_verts_per_s"]:
            print(f"N={r['instances']}: skin pass / torch dense LBS = "
                  f"{r['skin_verts_per_s'] / r['torch_lbs_verts_per_s']:.2f}x")
    if len(runs) > 1:
        a, b = runs[0], runs[-1]
        linear = a["frame_ms"] * b["instances"] / a["instances"]
        print(f"frame time at {b['instances']} / ({b['instances'] // a['instances']} x frame "
              f"time at {a['instances']}) = {b['frame_ms'] / linear:.3f}")
    print(f"wrote {atomic_write_text(args.out, json.dumps(report, indent=1) + chr(10))}")


if __name__ == "__main__":
    main()
