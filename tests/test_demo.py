"""`crowd demo` for real: a glfw window under Xvfb, and the offscreen fallback without one.

The window tests need Xvfb (make setup installs it); they skip with a reason without it.
"""

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import MODELS, MODELS_MISSING
from crowd.exchange.png import read_png
from helpers import makehuman_scene

pytestmark = pytest.mark.skipif(not MODELS.is_dir(), reason=MODELS_MISSING)

SCENE = makehuman_scene(6, 2, 'kind = "grid"\nspacing = 1.2', eye=(0.0, 2.5, 7.0),
                        target=(0.0, 0.9, 0.0))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    p = tmp_path_factory.mktemp("scene") / "s.toml"
    p.write_text(SCENE)
    return p


@pytest.fixture(scope="module")
def xvfb():
    """A private X display for this module's windows."""
    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is not installed (make setup installs it)")
    display = f":{70 + os.getpid() % 200}"
    proc = subprocess.Popen(["Xvfb", display, "-screen", "0", "1024x768x24", "-nolisten",
                             "tcp"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sock = Path(f"/tmp/.X11-unix/X{display[1:]}")
    for _ in range(100):
        if sock.exists():
            break
        time.sleep(0.05)
    else:
        proc.kill()
        pytest.skip(f"Xvfb did not start on {display}")
    yield display
    proc.terminate()
    proc.wait(timeout=10)


def demo(args, display, cwd):
    env = dict(os.environ)
    env.pop("WAYLAND_DISPLAY", None)
    if display is None:
        env.pop("DISPLAY", None)
    else:
        env["DISPLAY"] = display
    return subprocess.run([sys.executable, "-m", "crowd.app.cli", "demo", *args], env=env, cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def not_blank(img):
    bg = img[0, 0].astype(int)
    return (np.abs(img.astype(int) - bg).max(axis=-1) > 12).mean()


def test_window_runs_60_frames_and_saves_a_screenshot(scene, xvfb, tmp_path):
    shot = tmp_path / "shot.png"
    res = demo(["--scene", str(scene), "--frames", "60", "--size", "320x240",
                "--screenshot", str(shot)], xvfb, tmp_path)
    assert res.returncode == 0, res.stderr
    assert "ran 60 frames" in res.stdout
    img = read_png(shot)
    assert img.shape == (240, 320, 3)
    assert not_blank(img) > 0.03  # people and floor, not an empty clear colour


def test_headless_renders_frames_to_a_named_folder(scene, tmp_path):
    res = demo(["--scene", str(scene), "--frames", "2", "--size", "160x120", "--out-dir",
                str(tmp_path / "frames")], None, tmp_path)
    assert res.returncode == 0, res.stderr
    assert "no display" in res.stdout and str(tmp_path / "frames") in res.stdout
    frames = sorted((tmp_path / "frames").glob("frame_*.png"))
    assert [f.name for f in frames] == ["frame_0000.png", "frame_0001.png"]
    assert not_blank(read_png(frames[1])) > 0.03


def test_keys_through_glfw_callbacks(scene, xvfb, tmp_path):
    """The window's own glfw callbacks, called as glfw calls them (tests/demo_keys.py, in a
    process of its own: a GLX window cannot share a thread with the EGL context other tests
    made current)."""
    pytest.importorskip("glfw", reason="the window extra (glfw) is not installed")
    script = Path(__file__).resolve().parent / "demo_keys.py"
    env = dict(os.environ, DISPLAY=xvfb)
    env.pop("WAYLAND_DISPLAY", None)
    res = subprocess.run([sys.executable, str(script), str(scene)], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert res.stdout.strip().endswith("all keys ok")


def test_click_reports_measurements_and_percentiles():
    """A click on a person (here: the pixel where its root joint projects) names it and lists
    its fitted measurements with their survey percentiles; a click on the sky names nobody."""
    from crowd.app.demo import CrowdView
    from crowd.exchange.resources import scenes_dir
    from crowd.gpu import context
    from crowd.view.picking import describe_pick

    view = CrowdView(context.headless(), scenes_dir() / "small.toml", instances=1, seed=None,
                     size=(320, 240), log=lambda *a: None)
    try:
        view.state.time = 0.4
        cam = view.camera()
        for p in view.pipelines:
            p.pose(view.state.time)
        g, p = view.groups[0], view.pipelines[0]
        pal = p.palettes()[0, p.root_joint]
        root = pal[:3, :3] @ p.root_bind + pal[:3, 3]
        x, y, _ = cam.project(root)
        report = describe_pick(view, float(x), float(y))
        assert report.startswith(f"person {int(g.index[0])} ({g.sex}")
        assert "waist_girth" in report and "percentile" in report
        chest = next(line for line in report.splitlines() if "chest_width" in line)
        assert "(survey " in chest          # a relative key, shown in the survey's terms too
        assert "nobody" in describe_pick(view, 160.0, 2.0)
    finally:
        view.release()


def _people_share(view, t: float) -> float:
    """The share of the view's pixels that show people at scene time t (drawn without the
    floor, so every pixel not the background is a person)."""
    from crowd.gpu.offscreen import BACKGROUND
    from crowd.gpu.passes import render_frame

    rgb = render_frame(view.pipelines, t, view.camera(), floor=False)
    bg = np.round(np.array(BACKGROUND) * 255)
    return float((np.abs(rgb.astype(float) - bg).max(axis=-1) > 2).mean())


def test_a_cut_down_crowd_keeps_its_density_in_view():
    """200 of the plaza's 4,000 at 800x450 (the demo's framing): the people cover at least
    half as much of the frame after 33 s and after 2 min as at 1.6 s (frames 3 and 60 of a
    window at ~0.5 s a frame); they walked off an empty floor before. A camera flown away
    brings them along."""
    from crowd.app.demo import CrowdView
    from crowd.gpu import context

    view = CrowdView(context.headless(), Path("scenes/plaza.toml"), 200, None, (800, 450),
                     log=lambda *a: None)
    try:
        shares = [_people_share(view, t) for t in (1.6, 33.0, 120.0)]
        walking = sum(int((g.crowd.lanes() > 0).sum()) for g in view.groups)
        # The camera flies 60 m off (the fly keys move its target): the crowd comes along.
        view.orbit.fly(60.0, 0.0, 0.0)
        alone = _people_share(view, 1.6)
        view.follow()
        followed = _people_share(view, 1.6)
    finally:
        view.release()
    assert walking > 100
    assert shares[0] > 0.02, shares
    assert min(shares[1:]) >= 0.5 * shares[0], shares
    assert alone < 0.1 * shares[0] and followed >= 0.5 * shares[0], (alone, followed)
