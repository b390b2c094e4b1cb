"""Offscreen rendering through EGL, checked against the geometry that was drawn."""

import numpy as np
import pytest
from scipy.ndimage import binary_dilation

from crowd.exchange.png import read_png, write_png
from crowd.gpu.offscreen import BACKGROUND, render_meshes
from crowd.motion.skinning import pose_template
from crowd.view.camera import Camera
from helpers import cylinder_chain


def check_picture_against_geometry(pic, cam, positions):
    # pic: anything with .rgb (H, W, 3) and .coverage (H, W)
    """Silhouette bbox = projected vertices' bbox within 2 px; background untouched away from
    the silhouette; coverage neither empty nor the whole frame."""
    px = cam.project(positions)
    ys, xs = np.nonzero(pic.coverage)
    assert xs.size, "nothing was drawn"
    lo = np.array([xs.min(), ys.min()])
    hi = np.array([xs.max() + 1, ys.max() + 1])
    np.testing.assert_allclose(lo, px[:, :2].min(axis=0), atol=2.0)
    np.testing.assert_allclose(hi, px[:, :2].max(axis=0), atol=2.0)
    frac = pic.coverage.mean()
    assert 0.02 < frac < 0.9, frac
    far = ~binary_dilation(pic.coverage, iterations=2)
    bg = np.round(np.asarray(BACKGROUND) * 255).astype(int)
    assert np.abs(pic.rgb[far].astype(int) - bg).max() <= 1
    # Lit, not flat: the body shows a range of shades.
    shades = pic.rgb[pic.coverage].mean(axis=1)
    assert shades.std() > 5


@pytest.mark.parametrize("view", ["front", "side", "three_quarter"])
def test_bent_tube_silhouette_matches_projection(view):
    tpl = cylinder_chain(lengths=(0.4, 0.4, 0.4))
    posed = pose_template(tpl, "bend", [0.7])
    cam = Camera.framing(posed.positions[0], 240, 200, view=view)
    pic = render_meshes(posed.positions[0], posed.normals[0], tpl.triangles, cam)
    assert pic.rgb.shape == (200, 240, 3) and pic.rgb.dtype == np.uint8
    check_picture_against_geometry(pic, cam, posed.positions[0])


def test_several_copies_in_one_draw():
    tpl = cylinder_chain()
    posed = pose_template(tpl, "bend", [0.0, 0.5, 1.0])
    pos = posed.positions + np.array([[-0.8, 0, 0], [0, 0, 0], [0.8, 0, 0]])[:, None]
    cam = Camera.framing(pos, 300, 200, view="front")
    pic = render_meshes(pos, posed.normals, tpl.triangles, cam,
                        colors=np.array([[0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.1, 0.1, 0.8]]))
    check_picture_against_geometry(pic, cam, pos.reshape(-1, 3))
    # Each copy's colour dominates somewhere.
    rgb = pic.rgb[pic.coverage].astype(int)
    for c in range(3):
        assert (np.argmax(rgb, axis=1) == c).sum() > 50


def test_png_round_trip(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, size=(7, 11, 3), dtype=np.uint8)
    path = write_png(tmp_path / "a" / "x.png", img)
    np.testing.assert_array_equal(read_png(path), img)
    assert [p.name for p in path.parent.iterdir()] == ["x.png"]  # no temporary left behind


def test_default_mannequin_walking_matches_its_skinned_vertices():
    """The picture `crowd render` makes by default (female mannequin, walk clip), checked
    against the skinned vertices it drew."""
    from crowd.app.render import pick_clip, render_frame
    from crowd.exchange import gltf_io
    from crowd.exchange.resources import default_template_path

    tpl = gltf_io.load(default_template_path("female"))
    assert pick_clip(tpl, None) == "walk"
    for view in ("three_quarter", "side"):
        frame = render_frame(tpl, "walk", 0.35, (320, 400), view)
        check_picture_against_geometry(frame, frame.camera, frame.positions)


def test_cli_render_writes_the_png_it_names(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "walk.png"
    res = subprocess.run([sys.executable, "-m", "crowd.app.cli", "render", "--size", "200x250",
                          "--out", str(out)], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == f"wrote {out}"
    assert read_png(out).shape == (250, 200, 3)
