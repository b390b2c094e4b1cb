#version 430
#include "common/lighting.glsl"

uniform vec3 u_eye;

in vec3 v_world;
in vec3 v_normal;
in vec3 v_color;

out vec4 f_color;

void main() {
    vec3 n = normalize(v_normal);
    vec3 view_dir = normalize(u_eye - v_world);
    // Seen from inside (a cut or open mesh): light the back face as if it faced the viewer.
    if (!gl_FrontFacing) n = -n;
    f_color = vec4(linear_to_srgb(studio_light(n, view_dir, v_color)), 1.0);
}
