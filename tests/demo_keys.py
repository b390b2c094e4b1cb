"""Drives `crowd demo`'s window through its glfw callbacks, as glfw would call them: pause,
speed, segment colours, resample, zoom, orbit, resize, screenshot and Esc. Run by
tests/test_demo.py under Xvfb with DISPLAY set: python demo_keys.py SCENE (cwd: a scratch
folder). Exits non-zero on the first check that fails."""

import sys
from pathlib import Path

import glfw
import numpy as np

from crowd.app.demo import Window
from crowd.exchange.png import read_png

scene = Path(sys.argv[1])
tmp_path = Path.cwd()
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
print("all keys ok")
