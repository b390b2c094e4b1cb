#version 430
// The size deformation's basis: one invocation per (template vertex, coefficient). Each row
// of `coef` is a unit vector, so the closed form of common/deform.glsl gives the vertex's
// displacement a_k and Jacobian part B_k for coefficient k (crowd/sizing/body.py's BodyModel.basis,
// in float32). Run once per template; the skin pass reads the result sparsely.

layout(local_size_x = SKIN_GROUP) in;

#include "generated/layout.glsl"

layout(std430, binding = BINDING_DEFORM_VERTICES) readonly buffer DeformVertices {
    DeformVertex deform_vertices[];
};
layout(std430, binding = BINDING_DEFORM_BONES) readonly buffer DeformBones {
    DeformBone deform_bones[];
};
layout(std430, binding = BINDING_COEFFICIENTS) readonly buffer Coefficients { float coef[]; };
#include "common/deform.glsl"

// Per (coefficient row, vertex): displacement, then the three columns of J - I.
layout(std430, binding = BINDING_BASIS_OUT) writeonly buffer BasisOut { vec4 basis_out[]; };

uniform uint u_vertices;
uniform uint u_rows;        // coefficient rows in this dispatch

void main() {
    uint v = gl_GlobalInvocationID.x;
    uint r = gl_GlobalInvocationID.y;
    if (v >= u_vertices || r >= u_rows) return;
    vec3 disp;
    mat3 jac;
    deform_vertex(v, r * COEF_STRIDE, disp, jac);
    uint o = 4u * (r * u_vertices + v);
    basis_out[o] = vec4(disp, 0.0);
    basis_out[o + 1u] = vec4(jac[0], 0.0);
    basis_out[o + 2u] = vec4(jac[1], 0.0);
    basis_out[o + 3u] = vec4(jac[2], 0.0);
}
