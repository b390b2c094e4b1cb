// Studio lighting for mannequins: a warm key light, a cool fill, a rim from behind and a
// sky/ground hemisphere, in world space so every view of a body is lit alike.
// Colours are linear; the caller converts to sRGB once.

vec3 studio_light(vec3 n, vec3 view_dir, vec3 albedo) {
    const vec3 key_dir = normalize(vec3(0.45, 0.75, 0.55));
    const vec3 fill_dir = normalize(vec3(-0.6, 0.25, 0.45));
    const vec3 rim_dir = normalize(vec3(0.0, 0.4, -1.0));
    float key = max(dot(n, key_dir), 0.0);
    float fill = max(dot(n, fill_dir), 0.0);
    float rim = pow(1.0 - max(dot(n, view_dir), 0.0), 3.0) * max(dot(n, rim_dir) + 0.3, 0.0);
    vec3 hemi = mix(vec3(0.16, 0.14, 0.13), vec3(0.30, 0.32, 0.36), 0.5 + 0.5 * n.y);
    vec3 h = normalize(key_dir + view_dir);
    float spec = pow(max(dot(n, h), 0.0), 40.0) * 0.18;
    vec3 c = albedo * (hemi + key * vec3(1.00, 0.96, 0.90) * 0.95 + fill * vec3(0.55, 0.62, 0.75) * 0.35)
           + rim * vec3(0.35) + spec * vec3(1.0);
    return c;
}

vec3 linear_to_srgb(vec3 c) {
    return mix(c * 12.92, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, c));
}
