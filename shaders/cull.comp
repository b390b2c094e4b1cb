#version 430
// Cull pass: one invocation per person. Its bounding sphere (centre: the skeleton root joint
// as posed, radius: the template's reach from that joint, valid in any pose of rigid bones)
// is tested against the six frustum planes; the person's indirect draw command gets one
// instance when any part of the sphere is inside, none otherwise. Twin: crowd/culling.py.

layout(local_size_x = 64) in;

struct DrawCommand {
    uint count;
    uint instance_count;
    uint first_index;
    int base_vertex;
    uint base_instance;
};

layout(std430, binding = BINDING_PALETTE) readonly buffer Palette { mat4 palette[]; };
layout(std430, binding = BINDING_COMMANDS) writeonly buffer Commands { DrawCommand commands[]; };

uniform uint u_count;        // people in this dispatch
uniform uint u_first;        // index of this dispatch's first person in the whole crowd
uniform uint u_joints;       // J
uniform uint u_root_joint;   // skin joint whose posed position centres the sphere
uniform vec3 u_root_bind;    // that joint's bind-pose position
uniform float u_radius;      // sphere radius (m)
uniform uint u_index_count;  // 3 * triangles
uniform uint u_stride;       // vertices per person in the skinned output
uniform vec4 u_planes[6];    // inward normals (xyz) and offsets (w): inside when dot >= 0

void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i >= u_count) return;
    vec3 c = (palette[i * u_joints + u_root_joint] * vec4(u_root_bind, 1.0)).xyz;
    bool visible = true;
    for (int k = 0; k < 6; ++k) {
        visible = visible && dot(u_planes[k].xyz, c) + u_planes[k].w >= -u_radius;
    }
    uint person = u_first + i;
    commands[i] = DrawCommand(u_index_count, visible ? 1u : 0u, 0u,
                              int(person * u_stride), person);
}
