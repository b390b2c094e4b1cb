"""GPU data layouts, defined once: numpy structured dtypes that mirror std430 structs, the GLSL
text of those structs, the storage-buffer binding points, the work-group sizes and the vertex
attribute formats.

Shaders never spell a struct, a binding number or a work-group size themselves: `#include
"generated/layout.glsl"` gives them the structs generated from these dtypes, and the loader
defines `BINDING_<NAME>` for every entry of BINDINGS and the group sizes (`POSE_GROUP`, ...)
that Python dispatches with. Fields are vec4/uvec4/mat4 (std430 aligns them to 16 bytes and
packs arrays of them without padding, unlike vec3), or, in a struct of nothing else, 32-bit
scalars (aligned to 4: glDrawElementsIndirect's 20-byte command); so the numpy itemsize is the
std430 size, and each dtype's itemsize is asserted.
"""

from __future__ import annotations

import numpy as np

# GLSL type -> numpy (base, shape)
_GLSL = {
    "vec4": ("<f4", (4,)),
    "uvec4": ("<u4", (4,)),
    "ivec4": ("<i4", (4,)),
    "mat4": ("<f4", (4, 4)),
    "uint": ("<u4", ()),
    "int": ("<i4", ()),
}
_SCALARS = ("uint", "int")
# std430 sizes of the element types that buffers without a struct hold (a vec4 per vertex, a
# mat4 per joint, a float per coefficient).
VEC4_BYTES = np.dtype((_GLSL["vec4"][0], _GLSL["vec4"][1])).itemsize
MAT4_BYTES = np.dtype((_GLSL["mat4"][0], _GLSL["mat4"][1])).itemsize
FLOAT_BYTES = np.dtype("<f4").itemsize


def _field(glsl: str) -> tuple[str, tuple[int, ...], str, str]:
    """'vec4' or 'vec4[4]' -> (numpy base, numpy shape, GLSL type, GLSL array suffix)."""
    base, _, count = glsl.partition("[")
    np_base, shape = _GLSL[base]
    if count:
        n = int(count.rstrip("]"))
        return np_base, (n, *shape), base, f"[{n}]"
    return np_base, shape, base, ""


class Struct:
    """One std430 struct: `fields` is a list of (name, glsl type, comment); a type may be an
    array of a 16-byte type ('vec4[4]'), whose std430 stride is 16 like numpy's."""

    def __init__(self, name: str, fields: list[tuple[str, str, str]]):
        self.name = name
        self.fields = fields
        parts = [(f, *_field(t)) for f, t, _ in fields]
        self.dtype = np.dtype([(f, b, shape) for f, b, shape, _, _ in parts])
        size = sum(np.dtype(b).itemsize * int(np.prod(shape)) for _, b, shape, _, _ in parts)
        scalars = [base in _SCALARS for _, _, _, base, _ in parts]
        # std430: a struct of 16-byte members strides by 16; one of scalars alone by 4.
        assert all(scalars) or not any(scalars), (name, "scalars mixed with vectors")
        assert self.dtype.itemsize == size and size % (4 if all(scalars) else 16) == 0, \
            (name, self.dtype.itemsize)
        self._glsl = [(f, base, arr, c) for (f, _, _, base, arr), (_, _, c) in
                      zip(parts, fields, strict=True)]

    def zeros(self, n: int) -> np.ndarray:
        return np.zeros(n, dtype=self.dtype)

    def attribute(self, field: str, per_instance: bool = True) -> str:
        """moderngl's buffer format that reads one float vec4 field of this struct as a vertex
        attribute and skips the rest of each record ('32x 4f 16x/i')."""
        offset = self.dtype.fields[field][1]
        after = self.dtype.itemsize - offset - 16
        assert self.dtype.fields[field][0] == np.dtype(("<f4", (4,))), (self.name, field)
        parts = ([f"{offset}x"] if offset else []) + ["4f"] + ([f"{after}x"] if after else [])
        return " ".join(parts) + ("/i" if per_instance else "")

    def glsl(self) -> str:
        body = "\n".join(f"    {t} {f}{a};  // {c}" for f, t, a, c in self._glsl)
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
    ("extra", "vec4", "x: lane length (m; > 0 wraps forward travel), y: root-motion scale "
                       "(the body's leg ratio; 1 for the template), zw: 0"),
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
    ("root_rest", "vec4", "xyz: the root-motion node's template rest translation, w: 0"),
])

# The body-independent terms of the size deformation of one template vertex (crowd.sizing.body's
# vertex_terms): four influences, the five length chains, every bone's length clamp and the
# trunk field. Twin: crowd.sizing.body._evaluate. Read only when a template's basis is built.
MAX_DEFORM_BONES = 32
LENGTH_CHAIN_COUNT = 5
DEFORM_VERTEX = Struct("DeformVertex", [
    ("limb", "uvec4", "limb chain + 1 of each influence's girth profile (0: none)"),
    ("knot", "uvec4", "limb profile interval of each influence"),
    ("head", "uvec4", "1 where the influence is the head bone"),
    ("grad_w", "vec4[4]", "xyz: weight gradient (1/m), w: weight"),
    ("d_sb", "vec4[4]", "xyz: p - influence joint, w: limb profile weight of the upper knot"),
    ("rho_dsb", "vec4[4]", "xyz: radial offset from the profile axis, w: d(profile)/dx"),
    ("axis", "vec4[4]", "xyz: the influence's profile axis"),
    ("s", f"vec4[{MAX_DEFORM_BONES // 4}]", "length clamp s_b(x_b) of every bone"),
    ("ds", f"vec4[{MAX_DEFORM_BONES // 4}]", "its slope s_b'(x_b)"),
    ("chain_w", f"vec4[{LENGTH_CHAIN_COUNT}]", "xyz: gradient of the chain weight, w: W_c"),
    ("chain_beta", f"vec4[{LENGTH_CHAIN_COUNT}]", "xyz: gradient of beta_c, w: beta_c"),
    ("girdle", "vec4", "x: gamma(h), y: d gamma / dh, zw: 0"),
    ("trunk_w", "vec4", "xyz: trunk weight gradient, w: trunk weight"),
    ("huzt", "vec4", "trunk coordinates h, u, z and t = z - z_crotch"),
    ("trunk_knot", "uvec4", "x: trunk profile interval"),
    ("trunk_prof", "vec4", "trunk profile weight, its d/dh, lower-torso profile pi, d pi/dh"),
    ("blend", "vec4", "sigma(t), Sigma(t), crotch weight psi, d psi/dh"),
    ("blend2", "vec4", "d psi/du, d psi/dz, d pi/du, 0"),
])

# One deformation bone.
DEFORM_BONE = Struct("DeformBone", [
    ("axis", "vec4", "xyz: unit bone axis (LCS +X), w: 0"),
    ("info", "uvec4", "x: length chain + 1 (0: none), y: 1 for a girdle bone (clavicle), "
                      "z: the bone's index in the body model, w: 0"),
])

# The size deformation is linear in a body's coefficient row c (crowd.sizing.body): a vertex moves
# by sum_k c_k a_k and its Jacobian is I + sum_k c_k B_k. The deform-and-skin pass reads that
# basis sparsely, only the coefficients that move the vertex (about 13 of ~90 on the
# mannequins), built once per template from the closed form above (deform_basis.comp). Normals
# follow as (J t_a) x (J t_b) = cof(J) n for two tangents with t_a x t_b = n, so a term needs
# B_k t_a and B_k t_b, not all of B_k.
BASIS_VERTEX = Struct("BasisVertex", [
    ("tangent_a", "vec4", "xyz: unit tangent t_a, w: 0"),
    ("tangent_b", "vec4", "xyz: unit tangent t_b (t_a x t_b = the bind normal), w: 0"),
    ("terms", "uvec4", "x: first BasisTerm of the vertex, y: their count, zw: 0"),
])

BASIS_TERM = Struct("BasisTerm", [
    ("disp", "vec4", "xyz: displacement per unit of the coefficient (m), w: its index in "
                     "the coefficient row (a float holding an integer)"),
    ("ja", "vec4", "xyz: (J - I) t_a per unit of the coefficient, w: 0"),
    ("jb", "vec4", "xyz: (J - I) t_b per unit of the coefficient, w: 0"),
])

# glDrawElementsIndirect's command, one per person, written by the cull pass.
DRAW_COMMAND = Struct("DrawCommand", [
    ("count", "uint", "indices of the person's level of detail"),
    ("instance_count", "uint", "1 when visible, else 0"),
    ("first_index", "uint", "the level's first index"),
    ("base_vertex", "int", "the person's first vertex in the skin pass's output (its slot "
                           "times the stride), -1 when it is not skinned"),
    ("base_instance", "uint", "the person (its Instance record)"),
])

# One per chunk of people: the cull pass counts the people it keeps for the skin pass (their
# slots, in the order the atomic counter hands them out) and sizes the skin pass's indirect
# dispatch, which reads the first three words.
SKIN_BATCH = Struct("SkinBatch", [
    ("dispatch", "uvec4", "x, y, z: the skin pass's work groups (glDispatchComputeIndirect): "
                          "x the template's vertices, y the kept people in groups, z 1; w 0"),
    ("kept", "uvec4", "x: people of the chunk kept for skinning, yzw: 0"),
])

# Work-group sizes (local_size_x) of the compute passes, which the dispatches divide by.
POSE_GROUP = 64   # pose.comp and cull.comp: one invocation per person
SKIN_GROUP = 64   # skin.comp and deform_basis.comp: one invocation per template vertex

# Skinning palettes hold the top three rows of each joint's affine matrix (placement * world *
# inverse bind): 48 bytes, not a mat4's 64; the bottom row is always (0, 0, 0, 1).
PALETTE_ROWS = 3

STRUCTS = (VERTEX, INSTANCE, NODE_TRS, CLIP_INFO, DEFORM_VERTEX, DEFORM_BONE, BASIS_VERTEX,
           BASIS_TERM, DRAW_COMMAND, SKIN_BATCH)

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
    "DEFORM_VERTICES": 11,
    "DEFORM_BONES": 12,
    "COEFFICIENTS": 13,
    "BODY_NODES": 14,
    "BODY_INVERSE_BIND": 15,
    "BASIS_VERTICES": 16,
    "BASIS_TERMS": 17,
    "BASIS_OUT": 18,
    "SKIN_LIST": 19,
    "SKIN_BATCHES": 20,
    "LAST_LEVELS": 21,
}


def glsl_header() -> str:
    """The text of `generated/layout.glsl`."""
    return ("// Generated from crowd/gpu/layout.py; edit the dtypes there, not this text.\n"
            + "\n\n".join(s.glsl() for s in STRUCTS) + "\n")


def defines() -> dict[str, int]:
    """BINDING_<NAME> defines for every storage block, PALETTE_ROWS and the work-group sizes."""
    return {**{f"BINDING_{k}": v for k, v in BINDINGS.items()}, "PALETTE_ROWS": PALETTE_ROWS,
            "POSE_GROUP": POSE_GROUP, "SKIN_GROUP": SKIN_GROUP}
