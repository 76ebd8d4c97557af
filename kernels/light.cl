/* light.cl: light the thin-cylinder segments of each voxel and accumulate, for many
 * view directions at once, the additive AVR channels of the shared contract:
 *
 *   area          A(V)  = sum_i w_i |V_p,i|                 (w_i = 2 r_i l_i)
 *   colour_area   CA(V) = sum_i C_i(V) A_i(V)               (AVR_CHANNELS = 1 or 3)
 *   optical depth t(V)  = -sum_i log1p(-min(A_i / (1.5 h^2), 1 - 2^-24))
 *
 * C_i is the cylinder-averaged Phong colour of paper Section 4 (Eqs. 8-17) exactly as
 * defined by the float64 reference avrcl/voxelize/lighting.py (segment_intensity with the
 * scene's specular table, linear interpolation). Forms used here, all algebraically
 * equal to the reference's (derivation in avrcl/voxelize/light_kernel.py's module docstring):
 *   with lb' = |L.B| (the integrand is symmetric in theta -> -theta), alpha in [0, pi]:
 *   diffuse   d = 1/4 (lb' + (pi - alpha) L.N)                          (Eq. 11)
 *   specular  s = 1/(2|H'|) [E0 H'.N F + lb' (E1 - E2)/(k+1)]           (Eq. 17)
 *     H' = (L.N + |V_p|, lb'), beta = angle of H', gamma = alpha - beta,
 *     F = G(pi/2 - beta) - G(gamma - pi/2) from the table, and the powers
 *     E0 = |H_p|^k, E1 = |H_p|^k sin^(k+1) beta, E2 = |H_p|^k sin^(k+1) gamma
 *     taken as exp of sums of logs (no trig besides atan2).
 *   headlight (L = V): d = pi/4 |V_p|, s = |V_p|^k F(-pi/2, pi/2) / 2 (a constant per
 *     material from the table), colours of all headlights summed.
 *
 * One work-item = one voxel x AVR_VW consecutive view directions (an explicit vector:
 * PoCL does not vectorise across work-items around an inner loop); it loops over the
 * voxel's segments in blocks of AVR_BLOCK. Sums are compensated at both levels: a
 * Kahan sum per lane within a block, its value added to a Kahan total per lane, so
 * each channel's rounding error is a few ulp of the sum, independent of the segment
 * count (a plain float sum of 10^6 identical terms drifted by ~1e-4 relative). The
 * compensation needs IEEE evaluation order: never build this file with
 * -cl-fast-relaxed-math or -cl-unsafe-math-optimizations (FMA contraction is harmless:
 * the compensation steps have no products); tests/test_light_kernel.py checks it.
 *
 * Defines (all required unless noted):
 *   AVR_CHANNELS 1|3, AVR_AMBIENT, AVR_DIFFUSE, AVR_SPECULAR 0|1 (terms compiled in),
 *   AVR_N_DIRECTIONAL = AVR_N_WORLD + AVR_N_EYE + AVR_N_HEAD (world-fixed lights,
 *   eye-fixed lights given per sample, headlights in closed form), AVR_HEADLIGHT_ONLY
 *   (checked against the counts), AVR_VW, AVR_FP64 (see avrmath.cl), AVR_BLOCK (opt.),
 *   AVR_EVEN_PART (opt., 0|1): the world lights' diffuse as its even part in V, for
 *   scenes without specular or eye lights; light_odd_l1 then sums the odd part, which is
 *   of order 1, into AVR_ROW_EXTRA = 3 more columns of each row (see light_odd_l1).
 * Joined with: avrmath.cl (first).
 */

#if !defined(AVR_CHANNELS) || !defined(AVR_N_WORLD) || !defined(AVR_N_EYE) || !defined(AVR_N_HEAD)
#error "light.cl needs AVR_CHANNELS, AVR_N_WORLD, AVR_N_EYE, AVR_N_HEAD"
#endif
#if AVR_N_WORLD + AVR_N_EYE + AVR_N_HEAD != AVR_N_DIRECTIONAL
#error "AVR_N_WORLD + AVR_N_EYE + AVR_N_HEAD must equal AVR_N_DIRECTIONAL"
#endif
#if AVR_HEADLIGHT_ONLY && (AVR_N_WORLD + AVR_N_EYE) > 0
#error "AVR_HEADLIGHT_ONLY with world or eye lights"
#endif
#if AVR_CHANNELS != 1 && AVR_CHANNELS != 3
#error "AVR_CHANNELS must be 1 or 3"
#endif

#define AVR_NCH (AVR_CHANNELS + 2)
#ifndef AVR_BLOCK
#define AVR_BLOCK 64
#endif
#ifndef AVR_EVEN_PART
#define AVR_EVEN_PART 0
#endif
#if AVR_EVEN_PART
#if AVR_SPECULAR || AVR_N_EYE > 0
#error "AVR_EVEN_PART: the odd part is of order 1 only without specular and eye lights"
#endif
#define AVR_ROW_EXTRA 3
#else
#define AVR_ROW_EXTRA 0
#endif

/* s + x with Kahan's running correction c (the sum is s - c). The correction is fed
 * back into the next term, so the error stays 2 ulp + O(n u^2) of the sum (Higham,
 * Accuracy and Stability, 4.3); Neumaier's variant sums its corrections apart, which
 * is (n u)^2 at second order: 1.7e-6 relative at 10^7 identical terms, measured. All
 * terms here are >= 0, so a term exceeds the running sum only near the start, the
 * case Neumaier's variant exists for. */
#define AVR_KAHAN_ADD(s, c, x) {                                                        \
    const realv y_ = (x) - (c);                                                          \
    const realv t_ = (s) + y_;                                                           \
    (c) = (t_ - (s)) - y_;                                                               \
    (s) = t_; }

/* Rows of the materials table (AVR_MAT_STRIDE reals per material). */
#define AVR_MAT_STRIDE 16
#define M_AMB 0     /* 3: ambient colour * summed ambient light colour */
#define M_DIF 3     /* 3: diffuse colour */
#define M_SPE 6     /* 3: specular colour */
#define M_K 9       /* shininess k */
#define M_INV_K1 10 /* 1 / (k + 1) */
#define M_TAB 11    /* first entry of the material's specular table (an integer) */
#define M_HEAD 12   /* F(-pi/2, pi/2) / 2 from that table: the headlight's specular */

/* Below this |V_p| (or |L_p|) a projection of unit vectors is rounding noise: 64 ulp
 * of 1, as the reference's DEGENERATE (which is 64 ulp of 1 in float64). */
#if AVR_FP64
#define AVR_DEGENERATE 1.4210854715202004e-14
#else
#define AVR_DEGENERATE 7.62939453125e-06f
#endif
/* The reference's MAX_SEGMENT_COVERAGE, 1 - 2^-24, exact in float and double. */
#define AVR_MAX_COVERAGE AVR_F(0.999999940395355224609375)

/* Per-lane gather of (G_i, G_{i+1} - G_i) pairs: one 2-real load per lane. */
#if AVR_VW == 1
#define AVR_GATHER2(tab, i, gx, gy) { const real2 e_ = (tab)[(i)]; gx = e_.x; gy = e_.y; }
#elif AVR_VW == 2
#define AVR_GATHER2(tab, i, gx, gy) {                                                    \
    const real2 e0 = (tab)[(i).s0], e1 = (tab)[(i).s1];                                  \
    gx = (realv)(e0.x, e1.x); gy = (realv)(e0.y, e1.y); }
#elif AVR_VW == 4
#define AVR_GATHER2(tab, i, gx, gy) {                                                    \
    const real2 e0 = (tab)[(i).s0], e1 = (tab)[(i).s1], e2 = (tab)[(i).s2],              \
                e3 = (tab)[(i).s3];                                                      \
    gx = (realv)(e0.x, e1.x, e2.x, e3.x); gy = (realv)(e0.y, e1.y, e2.y, e3.y); }
#elif AVR_VW == 8
#define AVR_GATHER2(tab, i, gx, gy) {                                                    \
    const real2 e0 = (tab)[(i).s0], e1 = (tab)[(i).s1], e2 = (tab)[(i).s2],              \
                e3 = (tab)[(i).s3], e4 = (tab)[(i).s4], e5 = (tab)[(i).s5],              \
                e6 = (tab)[(i).s6], e7 = (tab)[(i).s7];                                  \
    gx = (realv)(e0.x, e1.x, e2.x, e3.x, e4.x, e5.x, e6.x, e7.x);                        \
    gy = (realv)(e0.y, e1.y, e2.y, e3.y, e4.y, e5.y, e6.y, e7.y); }
#else
#define AVR_GATHER2(tab, i, gx, gy) {                                                    \
    const real2 e0 = (tab)[(i).s0], e1 = (tab)[(i).s1], e2 = (tab)[(i).s2],              \
                e3 = (tab)[(i).s3], e4 = (tab)[(i).s4], e5 = (tab)[(i).s5],              \
                e6 = (tab)[(i).s6], e7 = (tab)[(i).s7], e8 = (tab)[(i).s8],              \
                e9 = (tab)[(i).s9], ea = (tab)[(i).sa], eb = (tab)[(i).sb],              \
                ec = (tab)[(i).sc], ed = (tab)[(i).sd], ee = (tab)[(i).se],              \
                ef = (tab)[(i).sf];                                                      \
    gx = (realv)(e0.x, e1.x, e2.x, e3.x, e4.x, e5.x, e6.x, e7.x,                         \
                 e8.x, e9.x, ea.x, eb.x, ec.x, ed.x, ee.x, ef.x);                        \
    gy = (realv)(e0.y, e1.y, e2.y, e3.y, e4.y, e5.y, e6.y, e7.y,                         \
                 e8.y, e9.y, ea.y, eb.y, ec.y, ed.y, ee.y, ef.y); }
#endif

/* G(u) = int_{-pi}^{u} max(cos w, 0)^(k+1) dw by linear interpolation in the table
 * whose nodes are linspace(-pi, pi, size); u >= -pi here (u in [-pi/2, pi/2]). */
inline realv avr_spec_G(__global const real2 *tab, const realv u, const real scale, const int last)
{
    const realv x = (u + AVR_PI) * scale;
    idxv i = AVR_TO_IDXV(x); /* truncation = floor, as x >= 0 */
    i = max(min(i, (idxv)last), (idxv)0);
    const realv t = x - AVR_TO_REALV(i);
    realv g0, dg;
    AVR_GATHER2(tab, i, g0, dg);
    return g0 + t * dg;
}

/* Averaged diffuse (d) and specular (s) factors of one directional light, from the
 * light's cylinder-frame components ln = L.N, lb = L.B (per lane), |V_p| and its log,
 * and c_h = log|L + V| (per lane). Reference: lighting._diffuse, lighting._specular. */
inline void avr_directional(const realv ln, const realv lb, const realv vp, const realv log_vp,
                            const realv c_h, const real k, const real inv_k1,
                            __global const real2 *tab, const real scale, const int last,
                            realv *d, realv *s)
{
    const realv alb = avr_fabs(lb);
    const realv lp2 = ln * ln + lb * lb;
    const intv dark = lp2 <= AVR_DEGENERATE * AVR_DEGENERATE; /* light along the axis */
    const realv alpha = avr_atan2_pos(alb, ln);
#if AVR_DIFFUSE
    *d = dark ? (realv)AVR_F(0.0) : fmax(AVR_F(0.25) * (alb + (AVR_PI - alpha) * ln), AVR_F(0.0));
#endif
#if AVR_SPECULAR
    const real k1 = k + AVR_F(1.0);
    const realv hx = ln + vp;            /* H' = |L + V| H_p in (N, B) */
    const realv h2 = hx * hx + lb * lb;
    const realv beta = avr_atan2_pos(alb, hx);
    const realv gamma = fmax(alpha - beta, AVR_F(0.0));
    const realv log_h2 = avr_log(h2);
    const realv log_hp = AVR_F(0.5) * log_h2 - c_h;                  /* log |H_p| */
    const realv log_hb = avr_log(alb) - c_h;                         /* log |H_p| sin beta */
    const realv log_hg = log_hb + log_vp - AVR_F(0.5) * avr_log(lp2); /* log |H_p| sin gamma */
    const realv base = -log_hp - AVR_F(0.5) * log_h2;
    const realv e0 = avr_exp(k * log_hp - AVR_F(0.5) * log_h2);      /* |H_p|^k / |H'| */
    const realv e1 = avr_exp(k1 * log_hb + base);
    const realv e2 = avr_exp(k1 * log_hg + base);
    const realv F = avr_spec_G(tab, AVR_PI_2 - beta, scale, last)
                  - avr_spec_G(tab, gamma - AVR_PI_2, scale, last);
    const realv sv = AVR_F(0.5) * (e0 * hx * F + alb * inv_k1 * (e1 - e2));
    *s = dark ? (realv)AVR_F(0.0) : fmax(sv, AVR_F(0.0));
#endif
}

__kernel void light_voxels(
    const uint nvox,                    // voxels in this batch
    const uint nchunks,                 // view chunks: padded sample count / AVR_VW
    __global const uint *voxel_offsets, // (nvox + 1): voxel v owns segments [off[v], off[v+1])
    __global const real4 *seg,          // per segment: unit tangent xyz (world), w = 2 r l (world units^2)
    __global const ushort *seg_mat,     // per segment: material index (row of materials)
    __global const real *views,         // (3, nsp): rows x, y, z of the unit view directions (world, towards the eye)
    __global const real4 *world_dir,    // (AVR_N_WORLD): unit world directions towards the world-fixed lights
    __global const real *eye_dir,       // (AVR_N_EYE, 3, nsp): world directions of the eye-fixed lights per sample
    __global const real4 *light_rgb,    // (AVR_N_WORLD + AVR_N_EYE + 1): colours; the last is the headlights' sum
    __global const real *materials,     // (n_materials, AVR_MAT_STRIDE): rows, see M_*
    __global const real2 *spec_table,   // (n_tables * size): (G_i, G_{i+1} - G_i) per node
    const int table_last,               // size - 2: last interval of a table
    const real table_scale,             // (size - 1) / (2 pi): nodes per radian
    const real inv_coverage,            // 1 / (1.5 h^2), world units^-2
    __global real *out)                 // (nvox, AVR_NCH, nsp): area, colour_area x AVR_CHANNELS, optical depth
{
    const uint chunk = get_global_id(0);
    const uint vox = get_global_id(1);
    if (chunk >= nchunks || vox >= nvox)
        return;
    const size_t nsp = (size_t)nchunks * AVR_VW;
    const realv Vx = AVR_VLOAD(chunk, views);
    const realv Vy = AVR_VLOAD(chunk, views + nsp);
    const realv Vz = AVR_VLOAD(chunk, views + 2 * nsp);

    /* Loop invariants: light directions, L.V and log|L + V| per lane, colours. */
#if AVR_N_WORLD > 0
    real4 WL[AVR_N_WORLD];
    realv WLV[AVR_N_WORLD], WCH[AVR_N_WORLD];
    real4 WRGB[AVR_N_WORLD];
#pragma unroll
    for (int j = 0; j < AVR_N_WORLD; ++j) {
        WL[j] = world_dir[j];
        WRGB[j] = light_rgb[j];
        WLV[j] = WL[j].x * Vx + WL[j].y * Vy + WL[j].z * Vz;
        WCH[j] = AVR_F(0.5) * avr_log(AVR_F(2.0) + AVR_F(2.0) * WLV[j]);
    }
#endif
#if AVR_N_EYE > 0
    realv ELx[AVR_N_EYE], ELy[AVR_N_EYE], ELz[AVR_N_EYE], ELV[AVR_N_EYE], ECH[AVR_N_EYE];
    real4 ERGB[AVR_N_EYE];
#pragma unroll
    for (int j = 0; j < AVR_N_EYE; ++j) {
        __global const real *e = eye_dir + (size_t)3 * j * nsp;
        ELx[j] = AVR_VLOAD(chunk, e);
        ELy[j] = AVR_VLOAD(chunk, e + nsp);
        ELz[j] = AVR_VLOAD(chunk, e + 2 * nsp);
        ERGB[j] = light_rgb[AVR_N_WORLD + j];
        ELV[j] = ELx[j] * Vx + ELy[j] * Vy + ELz[j] * Vz;
        ECH[j] = AVR_F(0.5) * avr_log(AVR_F(2.0) + AVR_F(2.0) * ELV[j]);
    }
#endif
#if AVR_N_HEAD > 0
    const real4 HRGB = light_rgb[AVR_N_WORLD + AVR_N_EYE];
#endif

    /* Totals (acc*) and their Kahan corrections (cor*), per lane. */
    realv accA = (realv)AVR_F(0.0), accT = (realv)AVR_F(0.0);
    realv corA = (realv)AVR_F(0.0), corT = (realv)AVR_F(0.0);
    realv accC[AVR_CHANNELS], corC[AVR_CHANNELS];
    for (int c = 0; c < AVR_CHANNELS; ++c)
        accC[c] = corC[c] = (realv)AVR_F(0.0);

    const uint s_end = voxel_offsets[vox + 1];
    for (uint s0 = voxel_offsets[vox]; s0 < s_end; s0 += AVR_BLOCK) {
        const uint s1 = min(s0 + AVR_BLOCK, s_end);
        /* Block sums (b*) and their Kahan corrections (k*), per lane. */
        realv bA = (realv)AVR_F(0.0), bT = (realv)AVR_F(0.0);
        realv kA = (realv)AVR_F(0.0), kT = (realv)AVR_F(0.0);
        realv bC[AVR_CHANNELS], kC[AVR_CHANNELS];
        for (int c = 0; c < AVR_CHANNELS; ++c)
            bC[c] = kC[c] = (realv)AVR_F(0.0);
        for (uint s = s0; s < s1; ++s) {
            const real4 T = seg[s];
            __global const real *mt = materials + AVR_MAT_STRIDE * (uint)seg_mat[s];
            /* V_p = V - (V.T) T, |V_p| and the projected area (Eq. 3). */
            const realv vt = Vx * T.x + Vy * T.y + Vz * T.z;
            const realv px = Vx - vt * T.x, py = Vy - vt * T.y, pz = Vz - vt * T.z;
            const realv vpp = px * px + py * py + pz * pz;
            const realv vp0 = sqrt(vpp);
            const realv vp = vp0 <= AVR_DEGENERATE ? (realv)AVR_F(0.0) : vp0; /* end-on: area 0 */
            const realv area = T.w * vp;

            realv col[AVR_CHANNELS];
#if AVR_EVEN_PART
            realv colA[AVR_CHANNELS]; /* terms already weighted by the area */
            for (int c = 0; c < AVR_CHANNELS; ++c)
                colA[c] = (realv)AVR_F(0.0);
#endif
            for (int c = 0; c < AVR_CHANNELS; ++c)
#if AVR_AMBIENT
                col[c] = (realv)mt[M_AMB + c];
#else
                col[c] = (realv)AVR_F(0.0);
#endif

#if AVR_DIFFUSE || AVR_SPECULAR
            const real k = mt[M_K];
            const realv log_vp = AVR_F(0.5) * avr_log(vpp);
#if (AVR_N_WORLD + AVR_N_EYE) > 0 && !AVR_EVEN_PART
            /* N = V_p / |V_p|; end-on it is bounded garbage, weighted by area 0 */
            const realv inv_vp = AVR_F(1.0) / fmax(vp0, AVR_DEGENERATE);
            const real inv_k1 = mt[M_INV_K1];
            __global const real2 *tab = spec_table + (int)mt[M_TAB];
            realv d = (realv)AVR_F(0.0), s = (realv)AVR_F(0.0);
#endif
#if AVR_N_WORLD > 0
#pragma unroll
            for (int j = 0; j < AVR_N_WORLD; ++j) {
                const real lt = WL[j].x * T.x + WL[j].y * T.y + WL[j].z * T.z;
                const real cx = WL[j].y * T.z - WL[j].z * T.y; /* L x T */
                const real cy = WL[j].z * T.x - WL[j].x * T.z;
                const real cz = WL[j].x * T.y - WL[j].y * T.x;
#if AVR_EVEN_PART
                /* A d = (w/4)(|a| + (pi - alpha) b), a = V.(L x T) = |V_p| L.B, b = V.L_p =
                 * |V_p| L.N, alpha = atan2(|a|, b) (scale-free); its even part in V is
                 * (w/8)(2|a| + (pi - 2 alpha) b), >= 0. Summed area-weighted (colA), end-on 0. */
                const realv aa = avr_fabs(Vx * cx + Vy * cy + Vz * cz);
                const realv b = WLV[j] - vt * lt;
                const realv alpha = avr_atan2_pos(aa, b);
                const realv de0 = (AVR_F(0.125) * T.w) * (AVR_F(2.0) * aa + (AVR_PI - AVR_F(2.0) * alpha) * b);
                const realv de = vp > AVR_F(0.0) ? fmax(de0, AVR_F(0.0)) : (realv)AVR_F(0.0);
                for (int c = 0; c < AVR_CHANNELS; ++c)
                    colA[c] += (mt[M_DIF + c] * ((const real *)&WRGB[j])[c]) * de;
#else
                const realv ln = (WLV[j] - vt * lt) * inv_vp;                 /* L.N */
                const realv lb = (Vx * cx + Vy * cy + Vz * cz) * inv_vp;     /* L.B = V.(L x T)/|V_p| */
                avr_directional(ln, lb, vp, log_vp, WCH[j], k, inv_k1, tab, table_scale, table_last, &d, &s);
                for (int c = 0; c < AVR_CHANNELS; ++c) {
                    const real lc = ((const real *)&WRGB[j])[c];
#if AVR_DIFFUSE
                    col[c] += (mt[M_DIF + c] * lc) * d;
#endif
#if AVR_SPECULAR
                    col[c] += (mt[M_SPE + c] * lc) * s;
#endif
                }
#endif
            }
#endif
#if AVR_N_EYE > 0
            /* T x V per lane, shared by the eye lights: L.B = L.(T x V)/|V_p| */
            const realv tvx = T.y * Vz - T.z * Vy, tvy = T.z * Vx - T.x * Vz, tvz = T.x * Vy - T.y * Vx;
#pragma unroll
            for (int j = 0; j < AVR_N_EYE; ++j) {
                const realv lt = ELx[j] * T.x + ELy[j] * T.y + ELz[j] * T.z;
                const realv ln = (ELV[j] - vt * lt) * inv_vp;
                const realv lb = (ELx[j] * tvx + ELy[j] * tvy + ELz[j] * tvz) * inv_vp;
                avr_directional(ln, lb, vp, log_vp, ECH[j], k, inv_k1, tab, table_scale, table_last, &d, &s);
                for (int c = 0; c < AVR_CHANNELS; ++c) {
                    const real lc = ((const real *)&ERGB[j])[c];
#if AVR_DIFFUSE
                    col[c] += (mt[M_DIF + c] * lc) * d;
#endif
#if AVR_SPECULAR
                    col[c] += (mt[M_SPE + c] * lc) * s;
#endif
                }
            }
#endif
#if AVR_N_HEAD > 0
            {
                /* L = V: L.N = |V_p|, L.B = 0, alpha = beta = 0, H_p = V_p */
#if AVR_DIFFUSE
                const realv dh = AVR_PI_4 * vp;
#endif
#if AVR_SPECULAR
                const realv sh = mt[M_HEAD] * avr_exp(k * log_vp); /* |V_p|^k F / 2 */
#endif
                for (int c = 0; c < AVR_CHANNELS; ++c) {
                    const real lc = ((const real *)&HRGB)[c];
#if AVR_DIFFUSE
                    col[c] += (mt[M_DIF + c] * lc) * dh;
#endif
#if AVR_SPECULAR
                    col[c] += (mt[M_SPE + c] * lc) * sh;
#endif
                }
            }
#endif
#endif /* AVR_DIFFUSE || AVR_SPECULAR */

            AVR_KAHAN_ADD(bA, kA, area);
            AVR_KAHAN_ADD(bT, kT, -avr_log1p_neg(-fmin(area * inv_coverage, AVR_MAX_COVERAGE)));
            for (int c = 0; c < AVR_CHANNELS; ++c)
#if AVR_EVEN_PART
                AVR_KAHAN_ADD(bC[c], kC[c], area * col[c] + colA[c]);
#else
                AVR_KAHAN_ADD(bC[c], kC[c], area * col[c]);
#endif
        }
        AVR_KAHAN_ADD(accA, corA, bA - kA);
        AVR_KAHAN_ADD(accT, corT, bT - kT);
        for (int c = 0; c < AVR_CHANNELS; ++c)
            AVR_KAHAN_ADD(accC[c], corC[c], bC[c] - kC[c]);
    }
    accA -= corA;
    accT -= corT;
    for (int c = 0; c < AVR_CHANNELS; ++c)
        accC[c] -= corC[c];

    const size_t row = nsp + AVR_ROW_EXTRA;
    __global real *o = out + (size_t)vox * AVR_NCH * row;
    AVR_VSTORE(accA, chunk, o);
    for (int c = 0; c < AVR_CHANNELS; ++c)
        AVR_VSTORE(accC[c], chunk, o + (size_t)(1 + c) * row);
    AVR_VSTORE(accT, chunk, o + (size_t)(1 + AVR_CHANNELS) * row);
}

#if AVR_EVEN_PART
/* The odd part in V of each voxel's area-weighted colour, beside light_voxels' even part:
 * sum over its segments and world lights of (w pi / 8)(dif_c lc_c) V.L_p, L_p = L - (L.T) T,
 * a linear function of V: written as the vector sum_i,j (w_i dif_c lc_jc) L_p,ij (without
 * pi / 8) in the 3 extra columns of each colour row; area and optical depth are even (0).
 * One work-item a voxel; Kahan sums as light_voxels' (the terms have either sign). */
__kernel void light_odd_l1(
    const uint nvox,
    const uint nsp,                     // light_voxels' padded sample count (the row is nsp + 3)
    __global const uint *voxel_offsets,
    __global const real4 *seg,
    __global const ushort *seg_mat,
    __global const real4 *world_dir,
    __global const real4 *light_rgb,
    __global const real *materials,
    __global real *out)
{
    const uint vox = get_global_id(0);
    if (vox >= nvox)
        return;
    real s[AVR_CHANNELS][3], k[AVR_CHANNELS][3];
    for (int c = 0; c < AVR_CHANNELS; ++c)
        for (int x = 0; x < 3; ++x)
            s[c][x] = k[c][x] = AVR_F(0.0);
    const uint s_end = voxel_offsets[vox + 1];
    for (uint i = voxel_offsets[vox]; i < s_end; ++i) {
        const real4 T = seg[i];
        __global const real *mt = materials + AVR_MAT_STRIDE * (uint)seg_mat[i];
        for (int j = 0; j < AVR_N_WORLD; ++j) {
            const real4 L = world_dir[j];
            const real4 rgb = light_rgb[j];
            const real lt = L.x * T.x + L.y * T.y + L.z * T.z;
            const real lp[3] = {L.x - lt * T.x, L.y - lt * T.y, L.z - lt * T.z};
            for (int c = 0; c < AVR_CHANNELS; ++c) {
                const real g = (mt[M_DIF + c] * ((const real *)&rgb)[c]) * T.w;
                for (int x = 0; x < 3; ++x) {
                    const real y = g * lp[x] - k[c][x];
                    const real t = s[c][x] + y;
                    k[c][x] = (t - s[c][x]) - y;
                    s[c][x] = t;
                }
            }
        }
    }
    const size_t row = (size_t)nsp + 3;
    __global real *o = out + (size_t)vox * AVR_NCH * row + nsp;
    for (int x = 0; x < 3; ++x) {
        o[x] = AVR_F(0.0);
        o[(size_t)(AVR_NCH - 1) * row + x] = AVR_F(0.0);
    }
    for (int c = 0; c < AVR_CHANNELS; ++c)
        for (int x = 0; x < 3; ++x)
            o[(size_t)(1 + c) * row + x] = s[c][x] - k[c][x];
}
#endif
