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
from crowd.png import read_png

pytestmark = pytest.mark.skipif(not MODELS.is_dir(), reason=MODELS_MISSING)

SCENE = f"""
[scene]
count = 6
seed = 2
[templates]
female = "{MODELS}/makehuman/makehuman_female.glb"
male = "{MODELS}/makehuman/makehuman_male.glb"
[population]
source = "template"
[layout]
kind = "grid"
spacing = 1.2
[motion]
clips = ["walk_synthetic"]
[camera]
eye = [0.0, 2.5, 7.0]
target = [0.0, 0.9, 0.0]
"""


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
    return subprocess.run([sys.executable, "-m", "crowd.cli", "demo", *args], env=env, cwd=cwd,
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


def test_keys_through_glfw_callbacks(scene, xvfb, tmp_path, monkeypatch):
    """The window's own glfw callbacks, called as glfw calls them: pause, speed, resample,
    screenshot, zoom, orbit, resize and Esc all do what they say."""
    glfw = pytest.importorskip("glfw", reason="the window extra (glfw) is not installed")
    monkeypatch.setenv("DISPLAY", xvfb)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.chdir(tmp_path)
    from crowd.demo import Window

    win = Window(scene, instances=None, seed=None, size=(320, 240))
    try:
        st = win.view.state
        press = lambda key: win.on_key(win.win, key, 0, glfw.PRESS, 0)  # noqa: E731
        win.run(frames=3, screenshot=None)
        t0 = st.time
        press(glfw.KEY_SPACE)
        assert st.paused
        win.run(frames=3, screenshot=None)
        assert st.time == t0
        press(glfw.KEY_SPACE)
        speed = st.speed
        press(glfw.KEY_KP_ADD)
        assert st.speed > speed
        press(glfw.KEY_MINUS)
        press(glfw.KEY_MINUS)
        assert st.speed < speed
        press(glfw.KEY_C)
        assert st.by_segment and all(p.use_vertex_colors for p in win.view.pipelines)
        st.paused = True  # the same pose in both pictures
        win.run(frames=1, screenshot=tmp_path / "segments.png")
        press(glfw.KEY_C)
        assert not any(p.use_vertex_colors for p in win.view.pipelines)
        win.run(frames=1, screenshot=tmp_path / "clothes.png")
        st.paused = False
        segs, clothes = read_png(tmp_path / "segments.png"), read_png(tmp_path / "clothes.png")
        people = np.abs(clothes.astype(int) - segs.astype(int)).max(axis=-1) > 30
        assert people.mean() > 0.005  # the bodies changed colour ...
        assert (segs[~people] == clothes[~people]).mean() > 0.95  # ... and nothing else did
        st.screenshots.clear()
        before = np.concatenate([g.crowd.phase for g in win.view.groups])
        press(glfw.KEY_R)
        after = np.concatenate([g.crowd.phase for g in win.view.groups])
        assert not np.array_equal(before, after)
        dist = win.view.orbit.distance
        win.on_scroll(win.win, 0, 2)
        assert win.view.orbit.distance < dist
        yaw = win.view.orbit.yaw
        win.on_button(win.win, glfw.MOUSE_BUTTON_LEFT, glfw.PRESS, 0)
        win.on_cursor(win.win, win.cursor[0] + 40, win.cursor[1])
        win.on_button(win.win, glfw.MOUSE_BUTTON_LEFT, glfw.RELEASE, 0)
        assert win.view.orbit.yaw != yaw
        win.on_resize(win.win, 200, 150)
        assert win.view.size == (200, 150)
        win.run(frames=1, screenshot=None)
        press(glfw.KEY_P)
        (shot,) = st.screenshots
        assert read_png(shot).shape == (150, 200, 3)
        press(glfw.KEY_ESCAPE)
        assert win.run(frames=None, screenshot=None) == 0  # quits before another frame
    finally:
        win.close()
