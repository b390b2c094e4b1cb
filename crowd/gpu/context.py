"""The one place that creates OpenGL contexts.

Headless contexts come from EGL (Mesa llvmpipe on machines without a GPU, the vendor's EGL
driver on a GPU). Windows (glfw) make their own context and wrap it with `moderngl
.create_context()`; nothing else in `crowd` calls moderngl's constructors.
"""

from __future__ import annotations

import functools

import moderngl

from ..errors import CrowdError

GL_REQUIRE = 430  # compute shaders and shader storage buffers
GPU_SAMPLES = 4   # MSAA samples of a crowd frame on a hardware driver


class GLUnavailable(CrowdError, RuntimeError):
    """No OpenGL 4.3 context could be created here."""


@functools.lru_cache(maxsize=1)
def headless() -> moderngl.Context:
    """A process-wide standalone EGL context (created on first use, then reused: EGL
    displays are expensive to create and some drivers leak them)."""
    try:
        return moderngl.create_context(standalone=True, backend="egl", require=GL_REQUIRE)
    except Exception as exc:  # moderngl raises bare Exception subclasses from glcontext
        raise GLUnavailable(
            f"could not create an OpenGL {GL_REQUIRE // 100}.{GL_REQUIRE % 100 // 10} context "
            f"through EGL ({exc}); on Debian install libegl1 and libegl-mesa0 "
            "(make setup does this)") from exc


def renderer_name(ctx: moderngl.Context) -> str:
    """'llvmpipe (LLVM 15.0.6, 256 bits)' or the GPU's name."""
    return str(ctx.info["GL_RENDERER"])


def is_software(ctx: moderngl.Context) -> bool:
    """True on Mesa's CPU rasterisers (llvmpipe, softpipe)."""
    name = renderer_name(ctx)
    return "llvmpipe" in name or "softpipe" in name


def frame_samples(ctx: moderngl.Context) -> tuple[int, str]:
    """MSAA samples for a crowd frame on this context, and a sentence saying why.

    A software rasteriser shades and stores every sample: on llvmpipe 4x MSAA made the
    plaza's draw 2.3-2.6x slower and its frame 1.7x (1280x720, benchmarks/RESULTS.md), so
    there frames are drawn with one sample and no post filter; a GPU keeps 4x MSAA."""
    if is_software(ctx):
        return 0, (f"{renderer_name(ctx)} is a software rasteriser: frames drawn without "
                   "MSAA (4x MSAA costs it 2.3-2.6x the draw)")
    return GPU_SAMPLES, f"{renderer_name(ctx)}: frames drawn with {GPU_SAMPLES}x MSAA"


def max_storage_block_bytes(ctx: moderngl.Context) -> int:
    """GL_MAX_SHADER_STORAGE_BLOCK_SIZE: the largest buffer range one SSBO binding may see."""
    return int(ctx.info["GL_MAX_SHADER_STORAGE_BLOCK_SIZE"])


def check_gl_error(ctx: moderngl.Context, where: str) -> None:
    """Raise if the GL error flag is set (moderngl reports most errors itself; this catches
    the ones a driver only flags)."""
    err = ctx.error
    if err != "GL_NO_ERROR":
        raise RuntimeError(f"OpenGL error after {where}: {err}")
