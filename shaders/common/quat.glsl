// Quaternions are vec4(x, y, z, w), unit length. Matrices are column-major mat4, as in
// crowd/transforms.py (column vectors, translation in column 3).

mat3 quat_to_mat3(vec4 q) {
    float x = q.x, y = q.y, z = q.z, w = q.w;
    // GLSL mat3 constructors take columns.
    return mat3(
        1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + z * w), 2.0 * (x * z - y * w),
        2.0 * (x * y - z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + x * w),
        2.0 * (x * z + y * w), 2.0 * (y * z - x * w), 1.0 - 2.0 * (x * x + y * y));
}

// T * R * S, the glTF local transform.
mat4 trs_to_mat4(vec3 t, vec4 q, vec3 s) {
    mat3 r = quat_to_mat3(q);
    return mat4(vec4(r[0] * s.x, 0.0), vec4(r[1] * s.y, 0.0), vec4(r[2] * s.z, 0.0),
                vec4(t, 1.0));
}

// Shorter-arc normalised lerp (the baked frames are close enough that nlerp matches slerp).
vec4 quat_nlerp(vec4 a, vec4 b, float t) {
    if (dot(a, b) < 0.0) b = -b;
    return normalize(mix(a, b, t));
}
