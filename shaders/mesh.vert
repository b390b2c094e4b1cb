#version 430
// Draws vertices that are already posed (by the numpy reference or a compute pass).

uniform mat4 u_view_proj;

in vec3 a_position;
in vec3 a_normal;
in vec3 a_color;

out vec3 v_world;
out vec3 v_normal;
out vec3 v_color;

void main() {
    v_world = a_position;
    v_normal = a_normal;
    v_color = a_color;
    gl_Position = u_view_proj * vec4(a_position, 1.0);
}
