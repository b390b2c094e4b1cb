"""Scenes to crowds to pictures: the whole GPU path from a scene file to a PNG."""

import subprocess
import sys
import warnings

import numpy as np
import pytest

from conftest import MODELS, MODELS_MISSING
from crowd.exchange import gltf_io
from crowd.exchange.png import read_png
from crowd.scene.files import load_scene
from crowd.scene.people import build_groups
from helpers import makehuman_scene

pytestmark = pytest.mark.skipif(not MODELS.is_dir(), reason=MODELS_MISSING)

SCENE = makehuman_scene(40, 5, 'kind = "paths"\nlanes = [[-6.0, 0.0, 6.0, 0.0]]',
                        eye=(0.0, 4.0, 12.0), target=(0.0, 0.8, 0.0))


@pytest.fixture(scope="module")
def templates():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return {s: gltf_io.load(MODELS / f"makehuman/makehuman_{s}.glb")
                for s in ("female", "male")}


def test_groups_follow_the_seed(tmp_path, templates):
    (tmp_path / "s.toml").write_text(SCENE)
    sc = load_scene(tmp_path / "s.toml")
    a = build_groups(sc, templates)
    b = build_groups(sc, templates)
    assert sum(len(g.crowd) for g in a) == 40 and {g.sex for g in a} == {"female", "male"}
    for ga, gb in zip(a, b, strict=True):
        np.testing.assert_array_equal(ga.crowd.position, gb.crowd.position)
        np.testing.assert_array_equal(ga.crowd.phase, gb.crowd.phase)
    # An in-place walk cannot carry anyone along the lane: they stand beside it, along it.
    x = np.concatenate([g.crowd.position[:, 0] for g in a])
    assert np.ptp(x) > 8.0


def test_cli_renders_a_scene(tmp_path):
    (tmp_path / "s.toml").write_text(SCENE)
    out = tmp_path / "crowd.png"
    res = subprocess.run([sys.executable, "-m", "crowd.app.cli", "render", "--scene",
                          str(tmp_path / "s.toml"), "--size", "320x180", "--out", str(out)],
                         capture_output=True, text=True, check=True)
    assert f"wrote {out}" in res.stdout and "people in view" in res.stdout
    img = read_png(out)
    assert img.shape == (180, 320, 3)
    assert (np.abs(img.astype(int) - img[0, 0].astype(int)).max(axis=-1) > 10).mean() > 0.01
