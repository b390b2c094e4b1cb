// The size deformation of one template vertex for one body: crowd/sizing/body.py's `_evaluate`,
// term by term (its module docstring has the math). The body-independent terms come
// precomputed per vertex (DeformVertex); the body is its coefficient row (crowd.sizing.body.Layout),
// read from `coef` starting at `base`. Returns the displacement and J - I.
//
// Needs: structs DeformVertex and DeformBone, buffers `coef` (float[]) and `deform_bones`
// (DeformBone[]), and the layout defines COEF_ROOT, COEF_K, COEF_RADIAL, COEF_HEAD,
// COEF_ALPHA, COEF_BETA, COEF_LOWER, COEF_CROSS, COEF_FLOOR, KNOTS (limb knots per chain),
// TRUNK_KNOTS, DEFORM_BONES, LENGTH_CHAINS.

uniform vec3 u_trunk_up;
uniform vec3 u_trunk_left;
uniform vec3 u_trunk_front;
uniform vec2 u_trunk_slope;   // drift of the pelvis-to-neck axis per metre of height (u, z)

uniform uint u_chain_first[LENGTH_CHAINS];  // deform_bones is sorted by length chain:
uniform uint u_chain_count[LENGTH_CHAINS];  // each chain's bones are one range
uniform uint u_girdle_first;                // and the girdle bones (clavicles) ...
uniform uint u_girdle_count;                // ... are copied once more at the end

float coef_at(uint base, uint i) { return coef[base + i]; }

// One bone's stretch field k_b s_b(x_b) e_b and its Jacobian, added to (f, fj).
void chain_field(uint v, uint base, DeformBone bone, inout vec3 f, inout mat3 fj) {
    uint b = bone.info.z;
    vec3 e = bone.axis.xyz;
    float k = coef_at(base, COEF_K + b);
    f += (deform_vertices[v].s[b / 4u][b % 4u] * k) * e;
    fj += (deform_vertices[v].ds[b / 4u][b % 4u] * k) * outerProduct(e, e);
}

// v: the template vertex (read in place from deform_vertices: copying its 832 bytes out
// would cost more than the arithmetic).
void deform_vertex(uint v, uint base, out vec3 disp, out mat3 jac) {
    disp = vec3(0.0);
    jac = mat3(0.0);
    // Length: each chain's own stretch field, the sum over its bones of k_b s_b(x_b) e_b.
    // The torso's field (the pelvis is its origin) is always needed: the limbs hang from it,
    // blending to their root's displacement (beta); the torso's own skin widens with the
    // clavicles (gamma). Chains a vertex has no weight in are skipped.
    vec3 torso = vec3(0.0);
    mat3 torso_j = mat3(0.0);
    vec3 clav = vec3(0.0);
    mat3 clav_j = mat3(0.0);
    for (uint j = u_chain_first[0]; j < u_chain_first[0] + u_chain_count[0]; ++j) {
        chain_field(v, base, deform_bones[j], torso, torso_j);
    }
    for (uint j = 0u; j < u_girdle_count; ++j) {
        chain_field(v, base, deform_bones[u_girdle_first + j], clav, clav_j);
    }
    vec3 chain = torso + deform_vertices[v].girdle.x * clav;
    mat3 chain_j = torso_j + deform_vertices[v].girdle.x * clav_j + outerProduct(clav, deform_vertices[v].girdle.y * u_trunk_up);
    disp += deform_vertices[v].chain_w[0].w * chain;
    jac += deform_vertices[v].chain_w[0].w * chain_j + outerProduct(chain, deform_vertices[v].chain_w[0].xyz);
    for (int c = 1; c < LENGTH_CHAINS; ++c) {
        if (deform_vertices[v].chain_w[c] == vec4(0.0) && deform_vertices[v].chain_beta[c] == vec4(0.0)) continue;
        vec3 own = vec3(0.0);
        mat3 own_j = mat3(0.0);
        for (uint j = u_chain_first[c]; j < u_chain_first[c] + u_chain_count[c]; ++j) {
            chain_field(v, base, deform_bones[j], own, own_j);
        }
        float b_ = deform_vertices[v].chain_beta[c].w;
        uint r = COEF_ROOT + 3u * uint(c);
        vec3 root = vec3(coef_at(base, r), coef_at(base, r + 1u), coef_at(base, r + 2u));
        chain = (1.0 - b_) * torso + b_ * root + own;
        chain_j = (1.0 - b_) * torso_j + own_j + outerProduct(root - torso, deform_vertices[v].chain_beta[c].xyz);
        disp += deform_vertices[v].chain_w[c].w * chain;
        jac += deform_vertices[v].chain_w[c].w * chain_j + outerProduct(chain, deform_vertices[v].chain_w[c].xyz);
    }
    // Limb girth (SCODEF profiles) and the head, per influence.
    for (int i = 0; i < 4; ++i) {
        float w = deform_vertices[v].grad_w[i].w;
        vec3 e = deform_vertices[v].axis[i].xyz;
        vec3 d = deform_vertices[v].d_sb[i].xyz;
        vec3 rho = deform_vertices[v].rho_dsb[i].xyz;
        float rm1 = 0.0;
        float drm = 0.0;
        if (deform_vertices[v].limb[i] > 0u) {
            uint at = COEF_RADIAL + (deform_vertices[v].limb[i] - 1u) * KNOTS + deform_vertices[v].knot[i];
            float r0 = coef_at(base, at);
            float r1 = coef_at(base, at + 1u);
            rm1 = r0 + (r1 - r0) * deform_vertices[v].d_sb[i].w;
            drm = (r1 - r0) * deform_vertices[v].rho_dsb[i].w;
        }
        float hd = deform_vertices[v].head[i] != 0u ? coef_at(base, COEF_HEAD) : 0.0;
        vec3 field = rm1 * rho + hd * d;
        disp += w * field;
        mat3 ee = outerProduct(e, e);
        mat3 dfield = rm1 * (mat3(1.0) - ee) + drm * outerProduct(rho, e) + hd * mat3(1.0);
        jac += w * dfield + outerProduct(field, deform_vertices[v].grad_w[i].xyz);
    }

    uint t0 = deform_vertices[v].trunk_knot.x;
    float s = deform_vertices[v].trunk_prof.x;
    float ds = deform_vertices[v].trunk_prof.y;
    float pi = deform_vertices[v].trunk_prof.z;
    float dpi = deform_vertices[v].trunk_prof.w;
    float h = deform_vertices[v].huzt.x, u = deform_vertices[v].huzt.y, z = deform_vertices[v].huzt.z, t = deform_vertices[v].huzt.w;
    float sig = deform_vertices[v].blend.x, big_sig = deform_vertices[v].blend.y, psi = deform_vertices[v].blend.z, psi_h = deform_vertices[v].blend.w;
    float psi_u = deform_vertices[v].blend2.x, psi_z = deform_vertices[v].blend2.y;
    float dpi_u = deform_vertices[v].blend2.z;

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
    float wt = deform_vertices[v].trunk_w.w;
    disp += wt * trunk;

    float du_u = da, du_h = da_h * u;
    float dz_z = db + pi * (back * (1.0 - sig) + front * sig) + move * psi_z;
    float dz_h = db_h * z + dpi * lower + pi * (cb_h * (t - big_sig) + cf_h * big_sig)
               + move * psi_h + psi * cs_h;
    float dz_u = move * psi_u + dpi_u * lower;
    vec3 gu = u_trunk_left - u_trunk_slope.x * u_trunk_up;
    vec3 gz = u_trunk_front - u_trunk_slope.y * u_trunk_up;
    vec3 grad_u = du_u * gu + du_h * u_trunk_up;
    vec3 grad_z = dz_u * gu + dz_h * u_trunk_up + dz_z * gz;
    mat3 d_trunk = outerProduct(u_trunk_left, grad_u) + outerProduct(u_trunk_front, grad_z);
    jac += wt * d_trunk + outerProduct(trunk, deform_vertices[v].trunk_w.xyz);
    disp += coef_at(base, COEF_FLOOR) * u_trunk_up;
}
