#version 430
// Draws people from the skin pass's output: positions and normals arrive as vertex
// attributes (each person's draw command offsets them by base_vertex), the colour as a
// per-instance attribute from the instance buffer (base_instance = person).

uniform mat4 u_view_proj;

in vec4 a_position;
in vec4 a_normal;
in vec4 a_color;

out vec3 v_world;
out vec3 v_normal;
out vec3 v_color;

void main() {
    v_world = a_position.xyz;
    v_normal = a_normal.xyz;
    v_color = a_color.rgb;
    gl_Position = u_view_proj * vec4(a_position.xyz, 1.0);
}
