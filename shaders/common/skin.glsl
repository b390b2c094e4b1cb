// Linear blend skinning of one vertex with four influences. Normals go through the cofactor
// of the blended 3x3 (det * inverse-transpose), right for scaled blends too. Twin:
// crowd/skinning.py linear_blend_skin.

mat3 cofactor3(mat3 a) {
    return mat3(cross(a[1], a[2]), cross(a[2], a[0]), cross(a[0], a[1]));
}

void skin_vertex(mat4 m0, mat4 m1, mat4 m2, mat4 m3, vec4 w, vec3 p, vec3 n,
                 out vec3 p_out, out vec3 n_out) {
    mat4 b = m0 * w.x + m1 * w.y + m2 * w.z + m3 * w.w;
    p_out = (b * vec4(p, 1.0)).xyz;
    n_out = normalize(cofactor3(mat3(b)) * n);
}
