#version 430
// Draws people from the skin pass's output: positions and normals arrive as vertex
// attributes (each person's draw command offsets them by base_vertex, their slot at their
// level of detail), the colour as a per-instance attribute from the instance buffer
// (base_instance = person), or per vertex of the template when u_vertex_colors is set
// (segments made visible; the position's w is the template vertex, at any level).

#include "generated/layout.glsl"

layout(std430, binding = BINDING_VERTEX_COLORS) readonly buffer VertexColors {
    vec4 vertex_colors[];
};

uniform mat4 u_view_proj;
uniform bool u_vertex_colors;

in vec4 a_position;
in vec4 a_normal;
in vec4 a_color;

out vec3 v_world;
out vec3 v_normal;
out vec3 v_color;

void main() {
    v_world = a_position.xyz;
    v_normal = a_normal.xyz;
    v_color = u_vertex_colors ? vertex_colors[uint(a_position.w)].rgb : a_color.rgb;
    gl_Position = u_view_proj * vec4(a_position.xyz, 1.0);
}
