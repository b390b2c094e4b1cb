#version 430
// Pose pass: one invocation per person. Samples its clip at its own time from the baked
// frames, runs forward kinematics down the node list (parents come first) and writes the
// skinning palette: placement * world[joint] * inverse_bind, as its top PALETTE_ROWS rows
// (crowd.gpu.layout). Twin: crowd/motion/pose.py.
// Per-person buffers are bound as the range of this dispatch's people (storage blocks are
// limited in size), so person indices here are relative to it.

#ifndef MAX_NODES
#error "MAX_NODES (the template's node count) must be defined"
#endif

layout(local_size_x = POSE_GROUP) in;

#include "generated/layout.glsl"
#include "common/quat.glsl"

layout(std430, binding = BINDING_INSTANCES) readonly buffer Instances { Instance instances[]; };
layout(std430, binding = BINDING_CLIP_FRAMES) readonly buffer Frames { NodeTRS frames[]; };
layout(std430, binding = BINDING_CLIPS) readonly buffer Clips { ClipInfo clips[]; };
// x: parent node (-1 for a root); y: node of skin joint i (for i < joint count).
layout(std430, binding = BINDING_NODES) readonly buffer Nodes { ivec4 nodes[]; };
layout(std430, binding = BINDING_INVERSE_BIND) readonly buffer InverseBind { mat4 inverse_bind[]; };
layout(std430, binding = BINDING_PALETTE) writeonly buffer Palette { vec4 palette[]; };
#ifdef USE_BODIES
// Each person's adapted skeleton: node rest translations minus the template's (xyz), and
// inverse bind matrices; the root-motion scale (the leg ratio) is the instance's extra.y.
layout(std430, binding = BINDING_BODY_NODES) readonly buffer BodyNodes { vec4 body_nodes[]; };
layout(std430, binding = BINDING_BODY_INVERSE_BIND) readonly buffer BodyInverseBind {
    mat4 body_inverse_bind[];
};
#endif

uniform uint u_count;       // people in this dispatch
uniform uint u_joints;      // skin joints J
uniform float u_time;       // world time (s)

void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i >= u_count) return;
    Instance inst = instances[i];
    uint c = uint(inst.timing.z);
    ClipInfo clip = clips[c];
    float t = inst.timing.x + inst.timing.y * u_time;
    float dur = clip.timing.y;
    float loops = floor(t / dur);
    float tau = t - loops * dur;
    float u = tau * clip.timing.x;
    float f0 = min(floor(u), float(clip.frames.y - 2u));
    float a = u - f0;
    uint base0 = clip.frames.x + uint(f0) * uint(MAX_NODES);
    uint base1 = base0 + uint(MAX_NODES);
    int root = int(clip.frames.z) - 1;

    float h = inst.placement.w;
    mat4 place = mat4(vec4(cos(h), 0.0, -sin(h), 0.0), vec4(0.0, 1.0, 0.0, 0.0),
                      vec4(sin(h), 0.0, cos(h), 0.0), vec4(inst.placement.xyz, 1.0));

    mat4 world[MAX_NODES];
    for (int m = 0; m < MAX_NODES; ++m) {
        NodeTRS k0 = frames[base0 + uint(m)];
        NodeTRS k1 = frames[base1 + uint(m)];
        vec3 tr = mix(k0.translation.xyz, k1.translation.xyz, a);
        if (m == root) {
            tr += loops * clip.stride.xyz;
#ifdef USE_BODIES
            // A resized body's root travels in proportion to its legs (no foot skating).
            tr = clip.root_rest.xyz + inst.extra.y * (tr - clip.root_rest.xyz);
#endif
            float lane = inst.extra.x;
            if (lane > 0.0) tr.z -= lane * floor(tr.z / lane);
        }
#ifdef USE_BODIES
        // The adapted skeleton: this body's rest offsets (template's + delta).
        tr += body_nodes[i * uint(MAX_NODES) + uint(m)].xyz;
#endif
        mat4 local = trs_to_mat4(tr, quat_nlerp(k0.rotation, k1.rotation, a),
                                 mix(k0.scale.xyz, k1.scale.xyz, a));
        int p = nodes[m].x;
        world[m] = p >= 0 ? world[p] * local : place * local;
    }
    for (uint j = 0u; j < u_joints; ++j) {
#ifdef USE_BODIES
        mat4 m = world[nodes[j].y] * body_inverse_bind[i * u_joints + j];
#else
        mat4 m = world[nodes[j].y] * inverse_bind[j];
#endif
        uint o = uint(PALETTE_ROWS) * (i * u_joints + j);
        for (int r = 0; r < PALETTE_ROWS; ++r) {
            palette[o + uint(r)] = vec4(m[0][r], m[1][r], m[2][r], m[3][r]);
        }
    }
}
