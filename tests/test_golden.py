"""Golden images: a few small, fixed pictures compared exactly (|difference| <= 1) on the one
canonical rasteriser, Mesa llvmpipe; other drivers differ in the last bits, so there these
tests skip (the invariant tests elsewhere hold everywhere).

Regenerate after an intended change with CROWD_REGEN_GOLDEN=1; a failure writes the actual
picture and an amplified difference next to the golden one under out/golden/ for a look.
"""

import os
from pathlib import Path

import numpy as np
import pytest

from crowd.exchange.png import read_png, write_png
from crowd.gpu import context
from crowd.gpu.passes import CrowdGPU, render_frame
from crowd.motion.pose import Crowd, bake_clips
from crowd.view.camera import Camera
from helpers import cylinder_chain

GOLDEN = Path(__file__).resolve().parent / "golden"
OUT = Path(__file__).resolve().parents[1] / "out" / "golden"

pytestmark = pytest.mark.skipif("llvmpipe" not in context.renderer_name(context.headless()),
                                reason="golden images are compared on Mesa llvmpipe only")


def compare(name: str, rgb: np.ndarray) -> None:
    path = GOLDEN / f"{name}.png"
    if os.environ.get("CROWD_REGEN_GOLDEN") == "1":
        write_png(path, rgb)
        pytest.skip(f"regenerated {path}")
    want = read_png(path)
    diff = np.abs(rgb.astype(int) - want.astype(int))
    if diff.max() > 1:
        write_png(OUT / f"{name}.actual.png", rgb)
        write_png(OUT / f"{name}.diff.png", np.clip(diff * 16, 0, 255).astype(np.uint8))
        raise AssertionError(f"{name}: {int((diff > 1).any(axis=-1).sum())} pixels differ by "
                             f"up to {int(diff.max())}; see {OUT}")


def test_golden_tube_crowd():
    tpl = cylinder_chain(lengths=(0.4, 0.4, 0.4))
    baked = bake_clips(tpl)
    rng = np.random.default_rng(12)
    n = 9
    crowd = Crowd(clip=np.zeros(n, int), phase=rng.uniform(0, 2, n), speed=np.ones(n),
                  position=np.stack([np.repeat([-1.2, 0.0, 1.2], 3), np.zeros(n),
                                     np.tile([-1.2, 0.0, 1.2], 3)], -1),
                  heading=rng.uniform(-np.pi, np.pi, n))
    gpu = CrowdGPU(tpl, baked)
    gpu.set_crowd(crowd, rng.uniform(0.1, 0.9, (n, 3)))
    cam = Camera.framing(np.array([[-2.0, 0.0, -2.0], [2.0, 1.3, 2.0]]), 160, 120,
                         view="three_quarter")
    compare("tube_crowd", render_frame([gpu], 0.5, cam))
