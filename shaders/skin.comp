#version 430
// Skin pass: one invocation per (vertex, person): x runs over the template's vertices, y over
// the people of this dispatch. Storage blocks are limited in size, so every per-person buffer
// is bound as the range of this dispatch's people, and indices here are relative to it.

layout(local_size_x = 128) in;

#include "generated/layout.glsl"
#include "common/skin.glsl"

#ifdef USE_DEFORM
// The body's size deformation before skinning: one coefficient row per person.
layout(std430, binding = BINDING_DEFORM_VERTICES) readonly buffer DeformVertices {
    DeformVertex deform_vertices[];
};
layout(std430, binding = BINDING_DEFORM_BONES) readonly buffer DeformBones {
    DeformBone deform_bones[];
};
layout(std430, binding = BINDING_COEFFICIENTS) readonly buffer Coefficients { float coef[]; };
#include "common/deform.glsl"
#endif

layout(std430, binding = BINDING_VERTICES) readonly buffer Vertices { Vertex vertices[]; };
layout(std430, binding = BINDING_PALETTE) readonly buffer Palette { mat4 palette[]; };
layout(std430, binding = BINDING_OUT_POSITIONS) writeonly buffer OutP { vec4 out_positions[]; };
layout(std430, binding = BINDING_OUT_NORMALS) writeonly buffer OutN { vec4 out_normals[]; };

uniform uint u_vertices;    // V
uniform uint u_stride;      // output entries per person (V rounded up for range alignment)
uniform uint u_joints;      // J
uniform uint u_count;       // people in this dispatch

void main() {
    uint v = gl_GlobalInvocationID.x;
    if (v >= u_vertices || gl_GlobalInvocationID.y >= u_count) return;
    uint person = gl_GlobalInvocationID.y;
    Vertex vx = vertices[v];
    vec3 rest = vx.position.xyz;
    vec3 normal = vx.normal.xyz;
#ifdef USE_DEFORM
    vec3 disp;
    mat3 jac;
    deform_vertex(v, person * COEF_STRIDE, disp, jac);
    rest += disp;
    normal = normalize(cofactor3(mat3(1.0) + jac) * normal);
#endif
    uint base = person * u_joints;
    vec3 p, n;
    skin_vertex(palette[base + vx.joints.x], palette[base + vx.joints.y],
                palette[base + vx.joints.z], palette[base + vx.joints.w], vx.weights,
                rest, normal, p, n);
    uint o = person * u_stride + v;
    out_positions[o] = vec4(p, 1.0);
    out_normals[o] = vec4(n, 0.0);
}
