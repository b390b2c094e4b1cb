#version 430
// Cull pass, after the pose pass and before the skin pass: one invocation per person. Its
// bounding sphere (centre: the skeleton root joint as posed, radius: the template's reach from
// that joint, valid in any pose of rigid bones) is tested against the six frustum planes; the
// person's indirect draw command gets one instance when any part of the sphere is inside,
// none otherwise. The sphere's size on screen picks the level of detail (its index range).
// A kept person takes the next slot of its chunk from the chunk's atomic counter: the skin
// pass then deforms and skins only the slots handed out (its dispatch grows with them), into
// the slot's range of the output, which the command's base vertex points at. A level whose
// slots are all taken (u_lod_slots) sends the person on to the next, coarser one (the
// coarsest has room for everyone). With u_keep_all every person keeps its own slot, whatever
// the frustum says (the path that skins everyone).
// Twins: crowd/view/culling.py, crowd/view/lod.py (choose_level, level_counts).

#ifndef LOD_MAX
#error "LOD_MAX (the most levels of detail) must be defined"
#endif

layout(local_size_x = POSE_GROUP) in;

#include "generated/layout.glsl"

// PALETTE_ROWS rows of each joint's affine matrix (crowd.gpu.layout).
layout(std430, binding = BINDING_PALETTE) readonly buffer Palette { vec4 palette[]; };
layout(std430, binding = BINDING_COMMANDS) writeonly buffer Commands { DrawCommand commands[]; };
// Per chunk person slot -> the person (relative to the chunk), in the order slots were taken.
layout(std430, binding = BINDING_SKIN_LIST) writeonly buffer SkinList { uint skin_list[]; };
// Each person's level of detail in the last frame: a level changes only once the size has
// moved HYSTERESIS past the switch (no flicker for a size that wobbles about it). NO_LEVEL
// (none chosen yet, or the last frame skinned everyone at level 0): the size alone decides.
layout(std430, binding = BINDING_LAST_LEVELS) buffer LastLevels { uint last_levels[]; };
layout(std430, binding = BINDING_SKIN_BATCHES) coherent buffer SkinBatches {
    SkinBatch batches[];
};

uniform uint u_count;        // people in this dispatch
uniform uint u_first;        // index of this dispatch's first person in the whole crowd
uniform uint u_joints;       // J
uniform uint u_root_joint;   // skin joint whose posed position centres the sphere
uniform vec3 u_root_bind;    // that joint's bind-pose position
uniform float u_radius;      // sphere radius (m)
uniform vec4 u_planes[6];    // inward normals (xyz) and offsets (w): inside when dot >= 0
uniform vec3 u_eye;          // camera position
uniform float u_pixels_per_radian;  // picture height / 2 / tan(fov_y / 2)
uniform uint u_levels;       // levels of detail in use (1..LOD_MAX)
uniform uint u_lod_first[LOD_MAX];  // first index of each level
uniform uint u_lod_count[LOD_MAX];  // index count of each level
uniform float u_lod_pixels[LOD_MAX];  // below this many pixels of sphere, the next level
uniform uint u_chunk;        // this dispatch's chunk: its SkinBatch records are LOD_MAX from
                             // u_chunk * LOD_MAX, one per level
uniform uint u_lod_stride[LOD_MAX];   // output entries per slot at each level
uniform uint u_output_base[LOD_MAX];  // first output entry of this chunk's slots per level
uniform uint u_lod_slots[LOD_MAX];    // this chunk's slots per level
uniform bool u_keep_all;     // every person keeps its own slot (skinned whether seen or not)

void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i >= u_count) return;
    uint r = uint(PALETTE_ROWS) * (i * u_joints + u_root_joint);
    vec4 b = vec4(u_root_bind, 1.0);
    vec3 c = vec3(dot(palette[r], b), dot(palette[r + 1u], b), dot(palette[r + 2u], b));
    bool visible = true;
    for (int k = 0; k < 6; ++k) {
        visible = visible && dot(u_planes[k].xyz, c) + u_planes[k].w >= -u_radius;
    }
    float pixels = 2.0 * u_radius * u_pixels_per_radian / max(distance(c, u_eye), 1e-6);
    uint coarser = 0u;   // the level were the person getting smaller ...
    uint finer = 0u;     // ... and were they getting larger
    uint sized = 0u;     // ... and with no last level to keep
    for (uint k = 0u; k + 1u < u_levels; ++k) {
        coarser += pixels < u_lod_pixels[k] * (1.0 - HYSTERESIS) ? 1u : 0u;
        finer += pixels < u_lod_pixels[k] * (1.0 + HYSTERESIS) ? 1u : 0u;
        sized += pixels < u_lod_pixels[k] ? 1u : 0u;
    }
    uint last = last_levels[i];
    uint level = last == NO_LEVEL ? sized : clamp(last, coarser, finer);
    uint person = u_first + i;
    int base = -1;
    if (u_keep_all) {
        level = 0u;
        skin_list[i] = i;
        base = int(u_output_base[0] + i * u_lod_stride[0]);
    } else if (visible) {
        for (; level < u_levels; ++level) {   // the coarsest level always has a slot
            uint b = u_chunk * uint(LOD_MAX) + level;
            uint slot = atomicAdd(batches[b].kept.x, 1u);
            if (slot < u_lod_slots[level]) {
                skin_list[level * u_count + slot] = i;
                atomicMax(batches[b].dispatch.y, slot / uint(SKIN_PEOPLE) + 1u);
                base = int(u_output_base[level] + slot * u_lod_stride[level]);
                break;
            }
            // Full: give the slot back (every taker past the last slot does, so the counter
            // ends at the slots handed out) and try the next level.
            atomicAdd(batches[b].kept.x, 0xFFFFFFFFu);
        }
        visible = base >= 0;
        level = min(level, u_levels - 1u);
    }
    // Level 0 for everyone (or one level in use) is no choice to keep.
    last_levels[i] = u_keep_all || u_levels == 1u ? NO_LEVEL : level;
    commands[i] = DrawCommand(u_lod_count[level], visible ? 1u : 0u, u_lod_first[level], base,
                              person);
}
