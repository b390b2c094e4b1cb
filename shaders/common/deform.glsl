// The size deformation of one template vertex for one body: crowd/body.py's `_evaluate`,
// term by term (its module docstring has the math). The body-independent terms come
// precomputed per vertex (DeformVertex); the body is its coefficient row (crowd.body.Layout),
// read from `coef` starting at `base`. Returns the displacement and J - I.
//
// Needs: struct DeformVertex, buffers `coef` (float[]) and `bone_axes` (vec4[]), and the
// layout defines COEF_DQ, COEF_K, COEF_RADIAL, COEF_HEAD, COEF_ALPHA, COEF_BETA, COEF_LOWER,
// COEF_CROSS, COEF_FLOOR, KNOTS (limb knots per chain), TRUNK_KNOTS.

uniform vec3 u_trunk_up;
uniform vec3 u_trunk_left;
uniform vec3 u_trunk_front;
uniform vec2 u_trunk_slope;   // drift of the pelvis-to-neck axis per metre of height (u, z)

float coef_at(uint base, uint i) { return coef[base + i]; }

void deform_vertex(DeformVertex dv, uint base, out vec3 disp, out mat3 jac) {
    disp = vec3(0.0);
    jac = mat3(0.0);
    for (int i = 0; i < 4; ++i) {
        float w = dv.grad_w[i].w;
        uint b = dv.bone[i];
        vec3 e = bone_axes[b].xyz;
        float k = coef_at(base, COEF_K + b);
        vec3 dq = vec3(coef_at(base, COEF_DQ + 3u * b), coef_at(base, COEF_DQ + 3u * b + 1u),
                       coef_at(base, COEF_DQ + 3u * b + 2u));
        float s = dv.d_s[i].w;
        float ds = dv.rho_ds[i].w;
        vec3 d = dv.d_s[i].xyz;
        vec3 rho = dv.rho_ds[i].xyz;
        vec3 field = dq + (k * s) * e;
        float rm1 = 0.0;
        float drm = 0.0;
        if (dv.chain[i] > 0u) {
            uint at = COEF_RADIAL + (dv.chain[i] - 1u) * KNOTS + dv.knot[i];
            float r0 = coef_at(base, at);
            float r1 = coef_at(base, at + 1u);
            rm1 = r0 + (r1 - r0) * dv.prof[i].x;
            drm = (r1 - r0) * dv.prof[i].y;
        }
        field += rm1 * rho;
        float hd = dv.head[i] != 0u ? coef_at(base, COEF_HEAD) : 0.0;
        field += hd * d;
        disp += w * field;
        mat3 ee = outerProduct(e, e);
        mat3 dfield = (k * ds) * ee + rm1 * (mat3(1.0) - ee) + drm * outerProduct(rho, e)
                    + hd * mat3(1.0);
        jac += w * dfield + outerProduct(field, dv.grad_w[i].xyz);
    }

    uint t0 = dv.trunk_knot.x;
    float s = dv.trunk_prof.x;
    float ds = dv.trunk_prof.y;
    float pi = dv.trunk_prof.z;
    float dpi = dv.trunk_prof.w;
    float h = dv.huzt.x, u = dv.huzt.y, z = dv.huzt.z, t = dv.huzt.w;
    float sig = dv.blend.x, big_sig = dv.blend.y, psi = dv.blend.z, psi_h = dv.blend.w;
    float psi_u = dv.blend2.x, psi_z = dv.blend2.y;

    // A trunk profile from its knot values: value and d/dh.
    #define PROFILE(OFF, V, VH) { float a_ = coef_at(base, (OFF) + t0); \
        float b_ = coef_at(base, (OFF) + t0 + 1u); V = a_ + (b_ - a_) * s; VH = (b_ - a_) * ds; }
    float da, da_h, db, db_h, cf, cf_h, cb, cb_h, cs, cs_h;
    PROFILE(COEF_ALPHA, da, da_h)
    PROFILE(COEF_BETA, db, db_h)
    PROFILE(COEF_CROSS, cf, cf_h)
    PROFILE(COEF_CROSS + TRUNK_KNOTS, cb, cb_h)
    PROFILE(COEF_CROSS + 2u * TRUNK_KNOTS, cs, cs_h)
    #undef PROFILE
    float f1 = coef_at(base, COEF_LOWER);
    float b1 = coef_at(base, COEF_LOWER + 1u);
    float shift = coef_at(base, COEF_LOWER + 2u);
    float back = b1 + cb;
    float front = f1 + cf;
    float lower = back * (t - big_sig) + front * big_sig;
    float move = shift + cs;
    float du = da * u;
    float dz = db * z + pi * lower + psi * move;
    vec3 trunk = du * u_trunk_left + dz * u_trunk_front;
    float wt = dv.trunk_w.w;
    disp += wt * trunk;

    float du_u = da, du_h = da_h * u;
    float dz_z = db + pi * (back * (1.0 - sig) + front * sig) + move * psi_z;
    float dz_h = db_h * z + dpi * lower + pi * (cb_h * (t - big_sig) + cf_h * big_sig)
               + move * psi_h + psi * cs_h;
    float dz_u = move * psi_u;
    vec3 gu = u_trunk_left - u_trunk_slope.x * u_trunk_up;
    vec3 gz = u_trunk_front - u_trunk_slope.y * u_trunk_up;
    vec3 grad_u = du_u * gu + du_h * u_trunk_up;
    vec3 grad_z = dz_u * gu + dz_h * u_trunk_up + dz_z * gz;
    mat3 d_trunk = outerProduct(u_trunk_left, grad_u) + outerProduct(u_trunk_front, grad_z);
    jac += wt * d_trunk + outerProduct(trunk, dv.trunk_w.xyz);
    disp += coef_at(base, COEF_FLOOR) * u_trunk_up;
}
