"""Our GLSL loader: `#version` first, sorted defines after it, `#include` resolved once.

Shader files live in the repository's top-level `shaders/`; an installed wheel carries them as
`crowd/shaders` (pyproject's force-include). Every source must start with a `#version` line.
`#include "path"` (relative to the shaders folder) pastes a file in, each file at most once per
program; an include that reaches a file already being included is a cycle and is refused.
`#line L S` markers carry a source-string number per file, so a driver message such as
`3:17(2): error` is rewritten to `common/deform.glsl:17(2): error`.

`program` and `compute` also define every storage binding point (`BINDING_<NAME>`) and serve
`#include "generated/layout.glsl"` (the std430 structs) from `crowd.gpu.layout`, so the
Python and GLSL sides of a buffer cannot drift apart.
"""

from __future__ import annotations

import re
from pathlib import Path

import moderngl

from ..errors import CrowdError
from ..exchange.resources import shaders_dir

_INCLUDE = re.compile(r'^\s*#\s*include\s+"([^"]+)"\s*$')
_VERSION = re.compile(r"^\s*#\s*version\s+\d+")
_DEFINE_NAME = re.compile(r"^[A-Z_][A-Z0-9_]*$")
# Mesa/NVIDIA style locations: "0:17(3)" or "0(17)".
_LOCATION = re.compile(r"\b(\d+)(:|\()(\d+)")


class ShaderError(CrowdError):
    """A shader that could not be assembled or compiled; the message names the file."""


class _Assembler:
    def __init__(self, root: Path, generated: dict[str, str]):
        self.root = root
        self.generated = generated
        self.files: list[str] = []  # source-string number -> relative path
        self.done: set[str] = set()
        self.stack: list[str] = []

    def file_id(self, rel: str) -> int:
        if rel not in self.files:
            self.files.append(rel)
        return self.files.index(rel)

    def read(self, rel: str) -> list[str]:
        if rel in self.generated:
            return self.generated[rel].splitlines()
        path = (self.root / rel).resolve()
        if self.root not in path.parents:
            raise ShaderError(f"{rel}: include leaves the shaders folder {self.root}")
        try:
            return path.read_text(encoding="utf-8").splitlines()
        except FileNotFoundError:
            where = f" (included from {self.stack[-1]})" if self.stack else ""
            raise ShaderError(f"{rel}: no such shader file in {self.root}{where}") from None

    def expand(self, rel: str) -> list[str]:
        if rel in self.stack:
            raise ShaderError("#include cycle: " + " -> ".join(self.stack + [rel]))
        if rel in self.done:
            return []
        self.done.add(rel)
        self.stack.append(rel)
        sid = self.file_id(rel)
        out = [f"#line 1 {sid}"]
        for n, line in enumerate(self.read(rel), start=1):
            m = _INCLUDE.match(line)
            if m:
                out += self.expand(m.group(1))
                out.append(f"#line {n + 1} {sid}")
            elif _VERSION.match(line):
                raise ShaderError(f"{rel}:{n}: #version is only allowed on line 1 of a stage file")
            else:
                out.append(line)
        self.stack.pop()
        return out


def assemble(rel: str, defines: dict[str, object] | None = None,
             root: Path | None = None,
             generated: dict[str, str] | None = None) -> tuple[str, list[str]]:
    """Build the full source of one stage.

    rel : path relative to the shaders folder, e.g. 'mesh.vert'.
    defines : injected as `#define NAME value` right after `#version`, sorted by name.
    generated : include names served from memory instead of files.
    returns (source text, list of file paths by source-string number).
    """
    root = (root or shaders_dir()).resolve()
    asm = _Assembler(root, generated or {})
    lines = asm.read(rel)
    if not lines or not _VERSION.match(lines[0]):
        raise ShaderError(f"{rel}:1: a shader must start with #version, found "
                          f"{lines[0] if lines else 'an empty file'!r}")
    head = [lines[0]]
    for name, value in sorted((defines or {}).items()):
        if not _DEFINE_NAME.match(name):
            raise ShaderError(f"{rel}: define name {name!r} is not an UPPER_CASE identifier")
        head.append(f"#define {name} {_define_value(value)}")
    asm.done.add(rel)
    asm.stack.append(rel)
    sid = asm.file_id(rel)
    body = [f"#line 2 {sid}"]
    for n, line in enumerate(lines[1:], start=2):
        m = _INCLUDE.match(line)
        if m:
            body += asm.expand(m.group(1))
            body.append(f"#line {n + 1} {sid}")
        elif _VERSION.match(line):
            raise ShaderError(f"{rel}:{n}: #version is only allowed on line 1")
        else:
            body.append(line)
    return "\n".join(head + body) + "\n", asm.files


def _define_value(value: object) -> str:
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def name_locations(message: str, files: list[str]) -> str:
    """Rewrite driver locations `S:L` to `file:L` using the source-string table."""
    def sub(m: re.Match) -> str:
        sid = int(m.group(1))
        if sid < len(files):
            return f"{files[sid]}{m.group(2)}{m.group(3)}"
        return m.group(0)
    return _LOCATION.sub(sub, message)


_CACHE: dict[tuple, moderngl.Program | moderngl.ComputeShader] = {}


def _build(path: str, defines: dict[str, object] | None) -> tuple[str, list[str]]:
    from . import layout

    return assemble(path, {**layout.defines(), **(defines or {})},
                    generated={"generated/layout.glsl": layout.glsl_header()})


def _key(ctx: moderngl.Context, stages: dict[str, str], defines: dict | None) -> tuple:
    return (id(ctx), tuple(sorted(stages.items())), tuple(sorted((defines or {}).items())))


def program(ctx: moderngl.Context, vertex: str, fragment: str,
            defines: dict[str, object] | None = None) -> moderngl.Program:
    """A cached render program from two stage files (paths relative to shaders/)."""
    key = _key(ctx, {"vertex": vertex, "fragment": fragment}, defines)
    if key not in _CACHE:
        vs, vfiles = _build(vertex, defines)
        fs, ffiles = _build(fragment, defines)
        try:
            _CACHE[key] = ctx.program(vertex_shader=vs, fragment_shader=fs)
        except moderngl.Error as exc:
            msg = str(exc)
            # Both stages number their own strings; say which table applies.
            raise ShaderError(f"{vertex} + {fragment}:\nas vertex: {name_locations(msg, vfiles)}"
                              f"\nas fragment: {name_locations(msg, ffiles)}") from None
    return _CACHE[key]


def compute(ctx: moderngl.Context, path: str,
            defines: dict[str, object] | None = None) -> moderngl.ComputeShader:
    """A cached compute shader from one file (path relative to shaders/)."""
    key = _key(ctx, {"compute": path}, defines)
    if key not in _CACHE:
        src, files = _build(path, defines)
        try:
            _CACHE[key] = ctx.compute_shader(src)
        except moderngl.Error as exc:
            raise ShaderError(f"{path}: {name_locations(str(exc), files)}") from None
    return _CACHE[key]
