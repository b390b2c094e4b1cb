"""GPU data layouts, defined once: numpy structured dtypes that mirror std430 structs, the GLSL
text of those structs, and the storage-buffer binding points.

Shaders never spell a struct or a binding number themselves: `#include "generated/layout.glsl"`
gives them the structs generated from these dtypes, and the loader defines `BINDING_<NAME>`
for every entry of BINDINGS. Fields are vec4/uvec4/mat4 only (std430 aligns them to 16 bytes
and packs arrays of them without padding, unlike vec3), so the numpy itemsize is the std430
size; each dtype's itemsize is asserted.
"""

from __future__ import annotations

import numpy as np

# GLSL type -> numpy (base, shape)
_GLSL = {
    "vec4": ("<f4", (4,)),
    "uvec4": ("<u4", (4,)),
    "ivec4": ("<i4", (4,)),
    "mat4": ("<f4", (4, 4)),
}


class Struct:
    """One std430 struct: `fields` is a list of (name, glsl type, comment)."""

    def __init__(self, name: str, fields: list[tuple[str, str, str]]):
        self.name = name
        self.fields = fields
        self.dtype = np.dtype([(f, *_GLSL[t]) for f, t, _ in fields])
        size = sum(np.dtype(_GLSL[t][0]).itemsize * int(np.prod(_GLSL[t][1]))
                   for _, t, _ in fields)
        assert self.dtype.itemsize == size and size % 16 == 0, (name, self.dtype.itemsize)

    def zeros(self, n: int) -> np.ndarray:
        return np.zeros(n, dtype=self.dtype)

    def glsl(self) -> str:
        body = "\n".join(f"    {t} {f};  // {c}" for f, t, c in self.fields)
        return f"struct {self.name} {{\n{body}\n}};"


# A template vertex, uploaded once.
VERTEX = Struct("Vertex", [
    ("position", "vec4", "xyz: bind-pose position (m), w: 1"),
    ("normal", "vec4", "xyz: unit bind-pose normal, w: 0"),
    ("joints", "uvec4", "skin joint indices"),
    ("weights", "vec4", "skin weights, sum 1"),
])

# One person in the crowd.
INSTANCE = Struct("Instance", [
    ("placement", "vec4", "xyz: floor position of the root (m), w: heading about +Y (rad)"),
    ("timing", "vec4", "x: phase (s), y: playback speed (1 = clip rate), z: clip index, w: 0"),
    ("color", "vec4", "rgb: linear albedo, a: 1"),
    ("extra", "vec4", "x: lane length (m; > 0 wraps forward travel), yzw: 0"),
])

# Baked clip frame of one node: local translation, rotation, scale.
NODE_TRS = Struct("NodeTRS", [
    ("translation", "vec4", "xyz: local translation, w: 0"),
    ("rotation", "vec4", "unit quaternion xyzw"),
    ("scale", "vec4", "xyz: local scale, w: 0"),
])

# Where one baked clip sits in the frame buffer.
CLIP_INFO = Struct("ClipInfo", [
    ("frames", "uvec4", "x: first NodeTRS index, y: frame count, z: root-motion node + 1 "
                         "(0: none), w: 0"),
    ("timing", "vec4", "x: frames per second, y: duration (s), z, w: 0"),
    ("stride", "vec4", "xyz: root translation gained per loop (m), w: 0"),
])

STRUCTS = (VERTEX, INSTANCE, NODE_TRS, CLIP_INFO)

BINDINGS = {
    "VERTICES": 0,
    "INSTANCES": 1,
    "CLIP_FRAMES": 2,
    "CLIPS": 3,
    "NODES": 4,
    "INVERSE_BIND": 5,
    "PALETTE": 6,
    "OUT_POSITIONS": 7,
    "OUT_NORMALS": 8,
    "COMMANDS": 9,
    "VERTEX_COLORS": 10,
}


def glsl_header() -> str:
    """The text of `generated/layout.glsl`."""
    return ("// Generated from crowd/gpu/layout.py; edit the dtypes there, not this text.\n"
            + "\n\n".join(s.glsl() for s in STRUCTS) + "\n")


def defines() -> dict[str, int]:
    """BINDING_<NAME> defines for every storage block."""
    return {f"BINDING_{k}": v for k, v in BINDINGS.items()}
