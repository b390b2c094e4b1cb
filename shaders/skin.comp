#version 430
// Deform-and-skin pass, after the cull pass. x runs over the template's vertices, y over
// groups of SKIN_PEOPLE of the slots the cull pass handed out in this chunk (its indirect
// dispatch): an invocation reads its vertex's data once and serves that many people (loads,
// not arithmetic, are what a vertex costs, on llvmpipe most of all). A slot's person comes
// from the skin list; its output goes to the slot's range. Storage blocks are limited in size,
// so every per-person buffer is bound as the range of this dispatch's people, and indices
// here are relative to it.

#ifndef SKIN_PEOPLE
#error "SKIN_PEOPLE (people per invocation) must be defined"
#endif

layout(local_size_x = SKIN_GROUP) in;

#include "generated/layout.glsl"

layout(std430, binding = BINDING_VERTICES) readonly buffer Vertices { Vertex vertices[]; };
// PALETTE_ROWS rows of the affine matrix per joint (crowd.gpu.layout).
layout(std430, binding = BINDING_PALETTE) readonly buffer Palette { vec4 palette[]; };
layout(std430, binding = BINDING_OUT_POSITIONS) writeonly buffer OutP { vec4 out_positions[]; };
layout(std430, binding = BINDING_OUT_NORMALS) writeonly buffer OutN { vec4 out_normals[]; };

#ifdef USE_DEFORM
// The body's size deformation before skinning: its coefficient row (crowd.sizing.body.coefficients)
// times the template's sparse basis (crowd.gpu.layout's BasisVertex / BasisTerm). Twin:
// crowd.sizing.body.deform (coefficients @ basis, normals through cof(J)).
layout(std430, binding = BINDING_BASIS_VERTICES) readonly buffer BasisVertices {
    BasisVertex basis_vertices[];
};
layout(std430, binding = BINDING_BASIS_TERMS) readonly buffer BasisTerms {
    BasisTerm basis_terms[];
};
layout(std430, binding = BINDING_COEFFICIENTS) readonly buffer Coefficients { float coef[]; };
#endif

layout(std430, binding = BINDING_SKIN_LIST) readonly buffer SkinList { uint skin_list[]; };
layout(std430, binding = BINDING_SKIN_BATCHES) readonly buffer SkinBatches {
    SkinBatch batches[];
};

uniform uint u_vertices;    // V
uniform uint u_stride;      // output entries per slot (V rounded up for range alignment)
uniform uint u_joints;      // J
uniform uint u_chunk;       // this dispatch's SkinBatch (its chunk and level)
uniform uint u_list_base;   // the level's first entry in the chunk's skin list

void main() {
    uint v = gl_GlobalInvocationID.x;
    uint first = gl_GlobalInvocationID.y * uint(SKIN_PEOPLE);
    uint count = batches[u_chunk].kept.x;   // slots handed out
    if (v >= u_vertices || first >= count) return;
    Vertex vx = vertices[v];
    vec3 rest[SKIN_PEOPLE];
#ifdef USE_DEFORM
    // Per person, the deformed bind position and J t_a, J t_b (the deformed tangents).
    vec3 ta[SKIN_PEOPLE];
    vec3 tb[SKIN_PEOPLE];
    BasisVertex bv = basis_vertices[v];
    for (int k = 0; k < SKIN_PEOPLE; ++k) {
        rest[k] = vx.position.xyz;
        ta[k] = bv.tangent_a.xyz;
        tb[k] = bv.tangent_b.xyz;
    }
    // Past the last slot the rows are the last slot's person's (never written out).
    uint row[SKIN_PEOPLE];
    for (int k = 0; k < SKIN_PEOPLE; ++k) {
        row[k] = skin_list[u_list_base + min(first + uint(k), count - 1u)]
               * uint(COEF_STRIDE);
    }
    for (uint t = bv.terms.x; t < bv.terms.x + bv.terms.y; ++t) {
        vec4 d = basis_terms[t].disp;
        vec3 ja = basis_terms[t].ja.xyz;
        vec3 jb = basis_terms[t].jb.xyz;
        uint c = uint(d.w);
        for (int k = 0; k < SKIN_PEOPLE; ++k) {
            float w = coef[row[k] + c];
            rest[k] += w * d.xyz;
            ta[k] += w * ja;
            tb[k] += w * jb;
        }
    }
#else
    for (int k = 0; k < SKIN_PEOPLE; ++k) rest[k] = vx.position.xyz;
#endif
    uvec4 j = uint(PALETTE_ROWS) * vx.joints;
    vec4 w = vx.weights;
    for (int k = 0; k < SKIN_PEOPLE; ++k) {
        uint slot = first + uint(k);
        if (slot >= count) break;
        uint person = skin_list[u_list_base + slot];
        // Linear blend skinning with the blended affine rows r0, r1, r2. Normals through the
        // cofactor of the blended 3x3 (right for scaled blends too). Twin:
        // crowd/motion/skinning.py linear_blend_skin.
        uint b = person * u_joints * uint(PALETTE_ROWS);
        vec4 r0 = w.x * palette[b + j.x] + w.y * palette[b + j.y]
                + w.z * palette[b + j.z] + w.w * palette[b + j.w];
        vec4 r1 = w.x * palette[b + j.x + 1u] + w.y * palette[b + j.y + 1u]
                + w.z * palette[b + j.z + 1u] + w.w * palette[b + j.w + 1u];
        vec4 r2 = w.x * palette[b + j.x + 2u] + w.y * palette[b + j.y + 2u]
                + w.z * palette[b + j.z + 2u] + w.w * palette[b + j.w + 2u];
        vec4 p4 = vec4(rest[k], 1.0);
        vec3 p = vec3(dot(r0, p4), dot(r1, p4), dot(r2, p4));
#ifdef USE_DEFORM
        // cof(L) (J t_a x J t_b) = (L J t_a) x (L J t_b), L the blended 3x3.
        vec3 la = vec3(dot(r0.xyz, ta[k]), dot(r1.xyz, ta[k]), dot(r2.xyz, ta[k]));
        vec3 lb = vec3(dot(r0.xyz, tb[k]), dot(r1.xyz, tb[k]), dot(r2.xyz, tb[k]));
        vec3 n = cross(la, lb);
#else
        // cof(L) n from L's rows: cof(L) = cof(L^T)^T and L^T's columns are the rows.
        vec3 nb = vx.normal.xyz;
        vec3 n = vec3(dot(cross(r1.xyz, r2.xyz), nb), dot(cross(r2.xyz, r0.xyz), nb),
                      dot(cross(r0.xyz, r1.xyz), nb));
#endif
        uint o = slot * u_stride + v;
        out_positions[o] = vec4(p, vx.position.w);   // w: the template vertex
        out_normals[o] = vec4(normalize(n), 0.0);
    }
}
