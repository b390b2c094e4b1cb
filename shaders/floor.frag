#version 430
// Paving: a light floor with thin anti-aliased lines every metre, fading into the background
// with distance so the horizon has no edge.

uniform vec3 u_eye;
uniform vec3 u_background;  // sRGB, as the clear colour
uniform float u_fade;       // distance (m) at which the floor has become background

in vec3 v_world;
out vec4 f_color;

void main() {
    vec2 p = v_world.xz;
    vec2 w = fwidth(p);
    vec2 g = abs(fract(p - 0.5) - 0.5) / max(w, vec2(1e-6));
    float line = 1.0 - clamp(min(g.x, g.y) - 0.5, 0.0, 1.0);
    // Lines thin out where they would alias (far away, seen edge-on).
    line *= clamp(1.0 - 2.0 * max(w.x, w.y), 0.0, 1.0);
    vec3 floor_c = mix(vec3(0.80, 0.79, 0.77), vec3(0.70, 0.69, 0.67), line * 0.8);
    float d = length(v_world - u_eye);
    float fade = smoothstep(0.25 * u_fade, u_fade, d);
    f_color = vec4(mix(floor_c, u_background, fade), 1.0);
}
