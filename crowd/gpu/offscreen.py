"""Offscreen rendering of posed meshes through EGL: numpy arrays in, an RGB picture out."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import moderngl
import numpy as np

from ..transforms import to_gl
from ..view.camera import Camera
from . import context, shaders

BACKGROUND = (0.93, 0.94, 0.96)  # sRGB, also the value tests expect in empty pixels
MANNEQUIN_ALBEDO = (0.62, 0.60, 0.57)  # linear; a light warm grey, like a store mannequin
SAMPLES = 4  # MSAA; llvmpipe supports it and the silhouette test tolerates edge blending


@dataclass
class Picture:
    """A rendered frame.

    rgb : (H, W, 3) uint8, row 0 at the top.
    coverage : (H, W) bool, pixels any triangle touched (from the depth buffer, so exact and
        free of anti-aliasing blur).
    """

    rgb: np.ndarray
    coverage: np.ndarray


def render_meshes(positions: np.ndarray, normals: np.ndarray, triangles: np.ndarray,
                  camera: Camera, colors: np.ndarray | None = None,
                  ctx: moderngl.Context | None = None) -> Picture:
    """Draw N posed copies of one mesh.

    positions, normals : (N, V, 3) or (V, 3) float, world space.
    triangles : (T, 3) int, shared by all N.
    colors : (N, 3) linear albedo per copy, or (N, V, 3) per vertex; default mannequin grey.
    """
    ctx = ctx or context.headless()
    pos = np.asarray(positions, dtype=np.float32)
    nrm = np.asarray(normals, dtype=np.float32)
    if pos.ndim == 2:
        pos, nrm = pos[None], nrm[None]
    if pos.shape != nrm.shape or pos.shape[-1] != 3:
        raise ValueError(f"positions {pos.shape} and normals {nrm.shape} must both be (N, V, 3)")
    n, v, _ = pos.shape
    if colors is None:
        col = np.broadcast_to(np.asarray(MANNEQUIN_ALBEDO, np.float32), (n, v, 3))
    else:
        col = np.asarray(colors, dtype=np.float32)
        col = np.broadcast_to(col[:, None, :] if col.ndim == 2 else col, (n, v, 3))
    tri = np.asarray(triangles, dtype=np.uint32)
    # One index buffer for all copies: copy i's vertices start at i * V.
    idx = (tri[None] + (np.arange(n, dtype=np.uint32) * v)[:, None, None]).reshape(-1)
    interleaved = np.concatenate([pos, nrm, col], axis=-1).reshape(-1, 9)

    prog = shaders.program(ctx, "mesh.vert", "mesh.frag")
    prog["u_view_proj"].write(to_gl(camera.view_proj).tobytes())
    prog["u_eye"].value = tuple(float(x) for x in camera.eye)
    w, h = camera.width, camera.height
    vbo = ctx.buffer(interleaved.tobytes())
    ibo = ctx.buffer(idx.tobytes())
    vao = ctx.vertex_array(prog, [(vbo, "3f 3f 3f", "a_position", "a_normal", "a_color")],
                           index_buffer=ibo, index_element_size=4)
    t = _targets(ctx, w, h)
    try:
        t.ms_fbo.use()
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        # The fragment shader writes sRGB itself (the target is not sRGB-encoded), so the
        # clear colour is given as it should appear.
        t.ms_fbo.clear(*BACKGROUND, 1.0, depth=1.0)
        vao.render(moderngl.TRIANGLES)
        ctx.copy_framebuffer(t.fbo, t.ms_fbo)
        rgb = np.frombuffer(t.fbo.read(components=3, alignment=1), np.uint8).reshape(h, w, 3)
        # A single-sample depth pass gives exact coverage (MSAA resolve blurs edges).
        t.fbo.use()
        t.fbo.clear(*BACKGROUND, 1.0, depth=1.0)
        vao.render(moderngl.TRIANGLES)
        d = np.frombuffer(t.depth.read(), np.float32).reshape(h, w)
        context.check_gl_error(ctx, "render_meshes")
    finally:
        for obj in (vao, vbo, ibo):
            obj.release()
    return Picture(rgb=np.ascontiguousarray(rgb[::-1]),
                   coverage=np.ascontiguousarray(d[::-1] < 1.0))



@dataclass
class _Targets:
    ms_fbo: moderngl.Framebuffer
    fbo: moderngl.Framebuffer
    depth: moderngl.Texture


@functools.lru_cache(maxsize=4)
def _targets(ctx: moderngl.Context, w: int, h: int) -> _Targets:
    # Kept alive and reused: releasing a framebuffer that is still bound leaves GL pointing at
    # a deleted name, which the next framebuffer moderngl creates trips over.
    ms_fbo = ctx.framebuffer([ctx.renderbuffer((w, h), 4, samples=SAMPLES)],
                             ctx.depth_renderbuffer((w, h), samples=SAMPLES))
    depth = ctx.depth_texture((w, h))
    return _Targets(ms_fbo, ctx.framebuffer([ctx.renderbuffer((w, h), 4)], depth), depth)
