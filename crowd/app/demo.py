"""`crowd demo`: a window with a living crowd, or frames offscreen where there is no display.

glfw is imported only here (and only when a window opens), so headless runs never need a
display or the window extra.

Controls: left drag orbits, right or middle drag pans, the wheel zooms; W A S D fly over the
floor (Q/E down/up); space pauses; + and - change the playback speed; C colours people by
body segment; R resamples the population; P saves a screenshot; a click on a person prints
who it is; Esc or closing the window quits.
"""

from __future__ import annotations

import math
import os
import sys
import time as _time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import CrowdError
from ..view import lod
from ..view.camera import Camera, look_at, perspective

FRAME_BUDGET_MS = 250.0  # a software renderer's demo frame: about 4 frames a second
PROBE_PEOPLE = 100       # the first head count timed against that budget
PROBE_GROWTH = 8.0       # the most one probe multiplies the last one's head count by
PROBES = 4               # probes at most (each builds a population and times frames)
PROBE_FRAMES = 2         # timed frames per probe, after a warm-up
# On a software rasteriser, levels of detail switch once their error is under 2 px on screen
# (0.6 px elsewhere, crowd.view.lod.ERROR_PIXELS): frames without antialiasing have edges a
# pixel off anyway. 300 people at 1280x720 then take 236 ms a frame instead of 1.37 s, their
# picture 0.85 grey levels from the 0.6 px one on average (benchmarks/RESULTS.md).
SOFTWARE_ERROR_PIXELS = 2.0
SPEEDS = (0.0625, 0.125, 0.25, 0.5, 1.0, 1.5, 2.0, 4.0)


def _quiet(*args, **kwargs) -> None:
    """A log that says nothing (the budget's probe populations)."""


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


@dataclass
class OrbitCamera:
    """A camera orbiting a target point: yaw about +Y, pitch above the floor, distance."""

    target: np.ndarray
    yaw: float
    pitch: float
    distance: float
    fov: float = 40.0

    @classmethod
    def looking(cls, eye, target, fov: float) -> OrbitCamera:
        d = np.asarray(eye, float) - np.asarray(target, float)
        dist = float(np.linalg.norm(d))
        return cls(np.asarray(target, float), math.atan2(d[0], d[2]),
                   math.asin(max(-1.0, min(1.0, d[1] / dist))), dist, fov)

    @property
    def eye(self) -> np.ndarray:
        cp = math.cos(self.pitch)
        return self.target + self.distance * np.array(
            [cp * math.sin(self.yaw), math.sin(self.pitch), cp * math.cos(self.yaw)])

    def camera(self, width: int, height: int) -> Camera:
        near = max(0.05, self.distance * 0.01)
        return Camera(look_at(self.eye, self.target),
                      perspective(math.radians(self.fov), width / max(height, 1), near,
                                  self.distance + 300.0), width, height)

    def orbit(self, dx: float, dy: float) -> None:
        self.yaw -= dx * 0.005
        self.pitch = min(1.45, max(0.03, self.pitch + dy * 0.005))

    def zoom(self, steps: float) -> None:
        self.distance = min(500.0, max(1.0, self.distance * 0.9 ** steps))

    def pan(self, dx: float, dy: float) -> None:
        right = np.array([math.cos(self.yaw), 0.0, -math.sin(self.yaw)])
        scale = self.distance * 0.0015
        self.target = self.target - right * dx * scale + np.array([0.0, 1.0, 0.0]) * dy * scale

    def fly(self, forward: float, sideways: float, up: float) -> None:
        ahead = -np.array([math.sin(self.yaw), 0.0, math.cos(self.yaw)])
        right = np.array([math.cos(self.yaw), 0.0, -math.sin(self.yaw)])
        self.target = self.target + ahead * forward + right * sideways + np.array([0, up, 0])


@dataclass
class DemoState:
    """What the controls change."""

    time: float = 0.0
    speed_index: int = SPEEDS.index(1.0)
    paused: bool = False
    by_segment: bool = False
    seed: int = 0
    quit: bool = False
    screenshots: list[Path] = field(default_factory=list)

    @property
    def speed(self) -> float:
        return SPEEDS[self.speed_index]


class CrowdView:
    """The crowd of a scene on one GL context: pipelines, camera and controls, independent of
    any window. The window (or the headless loop) calls `frame` and feeds it input."""

    def __init__(self, ctx, scene_path: Path, instances: int | None, seed: int | None,
                 size: tuple[int, int], log=print):
        from ..exchange import gltf_io
        from ..gpu.context import frame_samples, is_software
        from ..scene.files import load_scene

        self.ctx = ctx
        self.log = log
        self.scene = load_scene(scene_path)
        self.templates = {sex: gltf_io.load(p) for sex, p in self.scene.templates.items()}
        self.state = DemoState(seed=self.scene.seed if seed is None else seed)
        self.size = size
        self.pipelines = []
        self.groups = []
        self.log(frame_samples(ctx)[1])
        self.error_pixels = SOFTWARE_ERROR_PIXELS if is_software(ctx) else lod.ERROR_PIXELS
        if is_software(ctx):
            self.log(f"levels of detail switch at {self.error_pixels:g} px of error on screen "
                     f"({lod.ERROR_PIXELS:g} px on a GPU)")
        if instances is not None or not is_software(ctx):
            self.count = self.scene.count if instances is None else instances
            self.populate()
        else:
            self.count = self._fit_budget()

    def _fit_budget(self) -> int:
        """A software renderer's crowd: the most people (up to the scene's) whose frame,
        measured here at this size and camera, fits FRAME_BUDGET_MS. Frame time grows about
        linearly with the people shown, so each probe scales the last one's head count by
        budget / time (by at most PROBE_GROWTH); the largest that fitted is kept."""
        from ..gpu.context import renderer_name

        budget, total = FRAME_BUDGET_MS, self.scene.count
        n, tried = min(PROBE_PEOPLE, total), {}
        for _ in range(PROBES):
            self.count = n
            self.populate(log=_quiet)
            tried[n] = self._frame_ms()
            nxt = max(1, min(total, int(n * min(PROBE_GROWTH, 0.95 * budget / tried[n]))))
            if (tried[n] <= budget and n == total) or abs(nxt - n) <= 0.1 * n or nxt in tried:
                break
            n = nxt
        under = [k for k, ms in tried.items() if ms <= budget]
        best = max(under) if under else min(tried)
        if best != self.count:
            self.count = best
            self.populate(log=_quiet)
        probes = ", ".join(f"{k} people {ms:.0f} ms" for k, ms in tried.items())
        self.log(f"{renderer_name(self.ctx)} is a software renderer: showing {best} of the "
                 f"scene's {total} people, the most whose frame measured under "
                 f"{budget:.0f} ms (about {1000 / budget:.0f} frames a second) at "
                 f"{self.size[0]}x{self.size[1]} ({probes}; --instances N to choose)")
        return best

    def _frame_ms(self) -> float:
        """The best of PROBE_FRAMES frames' wall time (ms) after a warm-up, offscreen."""
        from ..gpu.passes import draw_frame, frame_targets

        fbo, _ = frame_targets(self.ctx, *self.size)
        best = math.inf
        for f in range(PROBE_FRAMES + 1):
            self.ctx.finish()
            t0 = _time.perf_counter()
            draw_frame(self.pipelines, self.state.time + f / 30, self.camera(), fbo)
            self.ctx.finish()
            if f:
                best = min(best, (_time.perf_counter() - t0) * 1000)
        return best

    def _frame_camera(self) -> None:
        """The scene's camera, brought close enough to see a cut-down crowd standing round
        its target."""
        from ..scene.people import ground_positions

        self.orbit = OrbitCamera.looking(self.scene.camera.eye, self.scene.camera.target,
                                         self.scene.camera.fov)
        self.centre = None      # where a cut-down crowd walks round (it follows the camera)
        if self.count < self.scene.count:
            spread = max(float(np.linalg.norm(ground_positions(g)[:, [0, 2]]
                                              - self.orbit.target[[0, 2]], axis=1).max())
                         for g in self.groups)
            self.orbit.distance = min(self.orbit.distance, max(6.0, 2.2 * spread + 3.0))
            self.centre = self.orbit.target.copy()

    def follow(self) -> None:
        """Bring a cut-down crowd along when the camera's target moves (pan, fly; an orbit
        keeps it): everyone's place is shifted by that move on the floor, frame by frame, so
        the crowd stays round the target without a jump (one buffer write per template while
        the camera moves, no refit)."""
        if self.centre is None:
            return
        shift = self.orbit.target - self.centre
        shift[1] = 0.0
        if not shift.any():
            return
        for g, p in zip(self.groups, self.pipelines, strict=True):
            g.crowd.position = g.crowd.position + shift
            p.update_instances(g.crowd, g.colors)
        self.centre = self.centre + shift

    def populate(self, log=None) -> None:
        """(Re)build every person from the current seed, and frame them."""
        from ..gpu.passes import pipelines_for
        from ..scene.people import build_groups

        for p in self.pipelines:
            p.release()
        self.scene.seed = self.state.seed
        self.groups = build_groups(self.scene, self.templates, self.count,
                                   log=self.log if log is None else log)
        self.pipelines = pipelines_for(self.groups, ctx=self.ctx)
        for p in self.pipelines:
            p.switch = lod.switch_pixels(p.levels, p.radius, self.error_pixels)  # new people
        self._frame_camera()

    def camera(self) -> Camera:
        return self.orbit.camera(*self.size)

    def advance(self, dt: float) -> None:
        if not self.state.paused:
            self.state.time += dt * self.state.speed

    def frame(self, fbo) -> None:
        from ..gpu.passes import draw_frame

        self.follow()
        draw_frame(self.pipelines, self.state.time, self.camera(), fbo)

    # -- controls (window-independent names) ---------------------------------------------------

    def key(self, name: str) -> None:
        """Handle one key press by its name: 'space', 'plus', 'minus', 'c', 'r', 'p',
        'escape', or w/a/s/d/q/e for one fly step."""
        st = self.state
        step = self.orbit.distance * 0.03
        moves = {"w": (step, 0, 0), "s": (-step, 0, 0), "d": (0, step, 0), "a": (0, -step, 0),
                 "e": (0, 0, step), "q": (0, 0, -step)}
        if name in moves:
            self.orbit.fly(*moves[name])
        elif name == "space":
            st.paused = not st.paused
            self.log("paused" if st.paused else "playing")
        elif name == "plus":
            st.speed_index = min(len(SPEEDS) - 1, st.speed_index + 1)
            self.log(f"playback speed {st.speed}x")
        elif name == "minus":
            st.speed_index = max(0, st.speed_index - 1)
            self.log(f"playback speed {st.speed}x")
        elif name == "c":
            st.by_segment = not st.by_segment
            self.recolor()
        elif name == "r":
            st.seed += 1
            self.populate()
            self.log(f"resampled the population (seed {st.seed})")
        elif name == "escape":
            st.quit = True

    def recolor(self) -> None:
        """Clothing colours, or every vertex in the colour of its body segment."""
        from ..analysis.segmentation import SEGMENT_COLORS, segment

        for g, p in zip(self.groups, self.pipelines, strict=True):
            if self.state.by_segment:
                seg = segment(g.template)
                p.set_vertex_colors(SEGMENT_COLORS[seg.labels])
            else:
                p.set_vertex_colors(None)
        self.log("colour: " + ("body segments" if self.state.by_segment else "clothing"))

    def status(self, frame_ms: float) -> str:
        people = sum(len(g.crowd) for g in self.groups)
        return (f"crowd — {people} people — {frame_ms:.1f} ms/frame — "
                f"{'paused' if self.state.paused else f'{self.state.speed}x'}")

    def release(self) -> None:
        for p in self.pipelines:
            p.release()
        self.pipelines = []


def run_headless(scene: Path, instances: int | None, seed: int | None, size: tuple[int, int],
                 frames: int, out_dir: Path, screenshot: Path | None) -> Path:
    """Render `frames` frames at 30 fps of scene time into out_dir/frame_NNNN.png."""
    from ..exchange.io_util import make_folder
    from ..exchange.png import write_png
    from ..gpu import context
    from ..gpu.passes import render_frame

    ctx = context.headless()
    view = CrowdView(ctx, scene, instances, seed, size)
    make_folder(out_dir)
    last = None
    for i in range(frames):
        t0 = _time.perf_counter()
        view.follow()
        rgb = render_frame(view.pipelines, view.state.time, view.camera())
        last = write_png(out_dir / f"frame_{i:04d}.png", rgb)
        view.advance(1 / 30)
        print(f"\rframe {i + 1}/{frames}  {(_time.perf_counter() - t0) * 1000:.0f} ms",
              end="", flush=True, file=sys.stderr)
    print(file=sys.stderr)
    if screenshot is not None and last is not None:
        write_png(screenshot, rgb)
    view.release()
    return out_dir


class Window:
    """A glfw window (OpenGL 4.3 core, vsync) driving a CrowdView."""

    def __init__(self, scene: Path, instances: int | None, seed: int | None,
                 size: tuple[int, int]):
        import glfw
        import moderngl

        self.glfw = glfw
        if not glfw.init():
            raise CrowdError("glfw could not initialise a display connection "
                             f"(DISPLAY={os.environ.get('DISPLAY')!r})")
        glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 4)
        glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
        glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
        glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)
        glfw.window_hint(glfw.SAMPLES, 0)  # frames are drawn offscreen, then blitted
        self.win = glfw.create_window(size[0], size[1], "crowd", None, None)
        if not self.win:
            glfw.terminate()
            raise CrowdError("could not open an OpenGL 4.3 core window on this display")
        glfw.make_context_current(self.win)
        glfw.swap_interval(1)
        self.ctx = moderngl.create_context(require=430)
        fb = glfw.get_framebuffer_size(self.win)
        self.view = CrowdView(self.ctx, scene, instances, seed, fb)
        self.drag: int | None = None
        self.cursor = glfw.get_cursor_pos(self.win)
        self.pressed_at = self.cursor
        glfw.set_key_callback(self.win, self.on_key)
        glfw.set_char_callback(self.win, self.on_char)
        glfw.set_mouse_button_callback(self.win, self.on_button)
        glfw.set_cursor_pos_callback(self.win, self.on_cursor)
        glfw.set_scroll_callback(self.win, self.on_scroll)
        glfw.set_framebuffer_size_callback(self.win, self.on_resize)

    # glfw callbacks: their signatures are glfw's.
    def on_key(self, win, key, scancode, action, mods) -> None:
        g = self.glfw
        if action not in (g.PRESS, g.REPEAT):
            return
        names = {g.KEY_SPACE: "space", g.KEY_ESCAPE: "escape", g.KEY_C: "c", g.KEY_R: "r",
                 g.KEY_P: "p", g.KEY_W: "w", g.KEY_A: "a", g.KEY_S: "s", g.KEY_D: "d",
                 g.KEY_Q: "q", g.KEY_E: "e", g.KEY_KP_ADD: "plus",
                 g.KEY_KP_SUBTRACT: "minus", g.KEY_MINUS: "minus", g.KEY_EQUAL: "plus"}
        name = names.get(key)
        if name == "p":
            self.screenshot(Path(f"crowd-{_time.strftime('%Y%m%d-%H%M%S')}.png"))
        elif name is not None:
            self.view.key(name)

    def on_char(self, win, codepoint) -> None:
        # '+' typed with shift on layouts where it has no key of its own.
        if chr(codepoint) == "+":
            self.view.key("plus")

    def on_button(self, win, button, action, mods) -> None:
        g = self.glfw
        if action == g.PRESS:
            self.drag = button
            self.pressed_at = self.cursor
        elif action == g.RELEASE:
            x, y = self.cursor
            moved = abs(x - self.pressed_at[0]) + abs(y - self.pressed_at[1])
            if button == g.MOUSE_BUTTON_LEFT and moved < 3:
                self.pick(x, y)
            self.drag = None

    def on_cursor(self, win, x, y) -> None:
        g = self.glfw
        dx, dy = x - self.cursor[0], y - self.cursor[1]
        self.cursor = (x, y)
        if self.drag == g.MOUSE_BUTTON_LEFT:
            self.view.orbit.orbit(dx, dy)
        elif self.drag in (g.MOUSE_BUTTON_RIGHT, g.MOUSE_BUTTON_MIDDLE):
            self.view.orbit.pan(dx, dy)

    def on_scroll(self, win, dx, dy) -> None:
        self.view.orbit.zoom(dy)

    def on_resize(self, win, width, height) -> None:
        if width > 0 and height > 0:
            self.view.size = (width, height)

    def pick(self, x: float, y: float) -> None:
        """Print the person under the cursor (window coordinates, top-left origin)."""
        from ..view.picking import describe_pick

        w, h = self.glfw.get_window_size(self.win)
        fw, fh = self.view.size
        print(describe_pick(self.view, x * fw / max(w, 1), y * fh / max(h, 1)))

    def present(self) -> None:
        """Draw the frame into its own target (MSAA as `context.frame_samples` chose) and
        copy it to the window's back buffer."""
        from ..gpu.passes import frame_targets

        fbo, _ = frame_targets(self.ctx, *self.view.size)
        self.view.frame(fbo)
        self.ctx.copy_framebuffer(self.ctx.screen, fbo)

    def read_rgb(self) -> np.ndarray:
        fw, fh = self.view.size
        raw = self.ctx.screen.read(viewport=(0, 0, fw, fh), components=3, alignment=1)
        return np.frombuffer(raw, np.uint8).reshape(fh, fw, 3)[::-1].copy()

    def screenshot(self, path: Path) -> Path:
        from ..exchange.png import write_png

        out = write_png(path, self.read_rgb())
        self.view.state.screenshots.append(out)
        print(f"wrote {out}")
        return out

    def run(self, frames: int | None, screenshot: Path | None) -> int:
        g = self.glfw
        done = 0
        last = _time.perf_counter()
        frame_ms = 0.0
        while not g.window_should_close(self.win) and not self.view.state.quit:
            self.present()
            done += 1
            if frames is not None and done >= frames and screenshot is not None:
                self.screenshot(screenshot)  # before the swap: the back buffer holds the frame
            g.swap_buffers(self.win)
            g.poll_events()
            now = _time.perf_counter()
            frame_ms = 0.9 * frame_ms + 0.1 * (now - last) * 1000 if done > 1 else \
                (now - last) * 1000
            self.view.advance(now - last)
            last = now
            g.set_window_title(self.win, self.view.status(frame_ms))
            if frames is not None and done >= frames:
                break
        return done

    def close(self) -> None:
        self.view.release()
        self.glfw.destroy_window(self.win)
        self.glfw.terminate()


def run_demo(scene: Path, instances: int | None = None, seed: int | None = None,
             size: tuple[int, int] = (1280, 720), frames: int | None = None,
             screenshot: Path | None = None, out_dir: Path = Path("out/demo")) -> None:
    """The window when there is a display; otherwise frames offscreen (60 by default)."""
    if not has_display():
        n = frames if frames is not None else 60
        print(f"no display (DISPLAY and WAYLAND_DISPLAY are unset): rendering {n} frames "
              f"offscreen to {out_dir}/")
        run_headless(scene, instances, seed, size, n, out_dir, screenshot)
        print(f"wrote {n} frames to {out_dir}/ (frame_0000.png … frame_{n - 1:04d}.png)")
        return
    win = Window(scene, instances, seed, size)
    try:
        done = win.run(frames, screenshot)
    finally:
        win.close()
    print(f"ran {done} frames")
