"""Time the one-off analysis of a template and the measuring of many deformed bodies.

    .venv/bin/python benchmarks/bench_analysis.py [TEMPLATE.glb ...] [--bodies 10000]

Analysis is everything `crowd measure` does after loading: joint roles and frames
(`crowd.analysis.rig.find_rig`), segmentation (`crowd.analysis.segmentation.segment`) and the 21
landmarks' slices and proxies (`crowd.analysis.landmarks.analyse`); goal < 2 s for a 20k-vertex
template.
Measuring is `Measurer.measure_proxies` on N deformed bodies (goal < 1 s for 10,000): each body
is the template scaled by its own random factor per axis (0.85..1.15), skeleton with it, and
only the proxy rows (vertices, joints) are built, as a fitting loop would, float32 as on the
GPU path (float64 beside it).
Each figure is the best of --repeats runs. Prints a plain table; nothing is written.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
import warnings
from pathlib import Path

import numpy as np

from crowd.analysis.landmarks import analyse
from crowd.analysis.rig import find_rig
from crowd.analysis.segmentation import segment
from crowd.exchange import gltf_io

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = [ROOT / "scenes" / "mannequin_female.glb",
           ROOT.parent / "shared" / "models" / "makehuman" / "makehuman_female.glb"]


def best_of(repeats: int, fn):
    """(best wall time in seconds, last result) of `repeats` calls of fn()."""
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def bench(path: Path, bodies: int, repeats: int) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # sample models whose weights the loader renormalises
        t_load, tpl = best_of(repeats, lambda: gltf_io.load(path))
    t_rig, rig = best_of(repeats, lambda: find_rig(tpl))
    t_seg, seg = best_of(repeats, lambda: segment(tpl, rig))
    t_lm, m = best_of(repeats, lambda: analyse(tpl, rig, seg))
    rng = np.random.default_rng(0)
    scale = rng.uniform(0.85, 1.15, (bodies, 1, 3)).astype(np.float32)
    rows = m.proxy_rows(tpl.positions, rig.positions.astype(np.float32))   # (1, U + A, 3)
    proxies = rows * scale                        # (N, U + A, 3) float32, skeleton scaled too
    t32, out = best_of(repeats, lambda: m.measure_proxies(proxies))
    t64, _ = best_of(repeats, lambda: m.measure_proxies(proxies.astype(np.float64)))
    total = t_rig + t_seg + t_lm
    print(f"\n{tpl.name}: {tpl.num_vertices} vertices, {len(tpl.triangles)} triangles, "
          f"{m.vertices.size} proxy vertices, {m.edge_r.size} slice points in "
          f"{len(m.rings)} slices")
    print(f"  load                     {t_load:7.3f} s")
    print(f"  rig                      {t_rig:7.3f} s")
    print(f"  segmentation             {t_seg:7.3f} s")
    print(f"  landmarks                {t_lm:7.3f} s")
    print(f"  analysis (rig+seg+lm)    {total:7.3f} s   goal < 2 s")
    label = f"measure {bodies} bodies"
    print(f"  {label:<24} {t32:7.3f} s   float32, goal < 1 s ({1e6 * t32 / bodies:.1f} us "
          "per body)")
    print(f"  {label:<24} {t64:7.3f} s   float64")
    assert out.shape == (bodies, 21) and np.isfinite(out).all()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("templates", nargs="*", type=Path, default=DEFAULT)
    ap.add_argument("--bodies", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"numpy {np.__version__}, python {platform.python_version()}")
    for path in args.templates:
        if path.exists():
            bench(path, args.bodies, args.repeats)
        else:
            print(f"\n{path}: not present, skipped")


if __name__ == "__main__":
    main()
