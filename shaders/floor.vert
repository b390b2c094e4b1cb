#version 430
// A square of floor at y = 0 centred under the camera's target.

uniform mat4 u_view_proj;
uniform vec2 u_centre;   // xz (m)
uniform float u_half;    // half side (m)

out vec3 v_world;

void main() {
    vec2 corner = vec2((gl_VertexID & 1) == 0 ? -1.0 : 1.0, (gl_VertexID & 2) == 0 ? -1.0 : 1.0);
    v_world = vec3(u_centre.x + corner.x * u_half, 0.0, u_centre.y + corner.y * u_half);
    gl_Position = u_view_proj * vec4(v_world, 1.0);
}
