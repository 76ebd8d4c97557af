/* evaluate.cl: AVR voxels -> ordinary premultiplied RGBA voxels for one view (paper Section 6).
 *
 * One work-item per non-empty voxel ("entry") of the loaded region. Coefficients are CSR rows
 * (slot, channel), one slot per stored (voxel, line type) series, in the order the store's block
 * files were loaded (each file's table copied as it is, avrcl/render/volume.py RegionData); the entry finds
 * its type t series at slot entry_slot[e * NTYPES + t] (a slot with empty rows where type t has
 * nothing there). A row is the truncated SH series of one channel (docs/store.md): channel 0
 * area A, channels 1..NCH-2 colour x area CA (1 grey or 3 RGB), channel NCH-1 optical depth
 * tau. The series are evaluated at the view vector V (from the voxel towards the eye), either from a per-block basis table (the paper's shortcut) or from V of the
 * voxel's own centre (exact, per voxel), and line types are recombined (docs/render.md):
 *
 *   tau = tau_scale * sum_t s_t tau_t,   colour = sum_t s_t tint_t CA_t / max(sum_t s_t A_t, floor)
 *   alpha = curve(1 - exp(-max(tau, 0)))            (for a path of path_ref voxel edges)
 *   alpha_step = 1 - (1 - alpha)^(step / path_ref)  (opacity correction for one ray step)
 *   rgba = (max(colour, 0) * alpha_step, alpha_step)
 *
 * The step correction is applied here, per voxel before interpolation, rather than per ray
 * sample after it: the same to first order in alpha and exact where neighbours agree, and it
 * takes two transcendental functions out of the ray caster's inner loop (docs/render.md).
 * The volume is padded by one empty voxel on every side and stored in 4^3 bricks (bricks x
 * fastest, voxels within a brick x fastest): region voxel (i, j, k) is padded voxel
 * (x, y, z) = (i+1, j+1, k+1) at index bx(x) + by(y) + bz(z) (raycast.cl's BRICK_X/Y/Z), so
 * that the ray caster's eight neighbours of a sample mostly share cache lines.
 *
 * Defines: AVR_SH_ORDER (L, nc = (L+1)^2), AVR_NTYPES, AVR_NCH (3 or 5), AVR_PER_VOXEL (0|1:
 * basis from block_basis, or evaluated per voxel into a private array of nc floats),
 * AVR_VOLUME_HALF (0|1: the RGBA volume is half4 through vstore_half4, else float4),
 * AVR_VALUE_HALF (0: coefficient values are float; 1: the store's float16, read with vload_half;
 * 2: the same float16 bits as ushort, converted with integer operations, half_bits_to_float:
 * PoCL's vload_half on a CPU is a library call per value, twice as slow as the whole
 * float32 evaluation), AVR_ROW_VECTORS (0|1|2: coefficient rows summed one at a time, 8 at a
 * time in explicit vectors, or with AVX-512 a slot's rows 16 at a time (below); the host
 * asks for vectors on CPUs for float16 values, whose conversion and basis lookups are what
 * they speed up), AVR_CURVE (0|1: the identity opacity curve, one
 * transcendental a voxel, or the piecewise-linear curve, three; a kernel without the
 * library's expm1 and log1p also compiles faster), AVR_FP64 (unused; the float type is float).
 * Joined with: raycast.cl, which follows this file (one program for both stages: on PoCL
 * each build costs 0.1 s whatever its size; avrcl/render/programs.py RENDER_SOURCES).
 *
 * Values are uploaded as stored: a row's series is sum(value * Y) times its block's
 * power-of-two scale coef_scale[(block * NTYPES + t) * NCH + c] (docs/store.md), which equals
 * scaling every value first (a power of two multiplies exactly) and keeps the host from
 * upcasting every coefficient.
 */
#define AVR_NC ((AVR_SH_ORDER + 1) * (AVR_SH_ORDER + 1))
/* a basis row's stride: whole float16s (the host pads block_basis rows with zeros), so that
 * the 16-lane row sums load a row as vectors */
#define AVR_NC_PAD (((AVR_NC + 15) / 16) * 16)

/* AVR_ROW_VECTORS 2: a slot's rows 16 coefficients at a time, their basis values picked from
 * the basis row held in registers by AVX-512's two-table permute (one instruction for 16
 * lookups, where a portable gather is 16 extracts and loads); only where the compiler
 * targets AVX-512 and the basis has at most 64 functions (order 7), else the 8-lane row
 * sums (1). */
#if AVR_ROW_VECTORS == 2 && !(defined(__AVX512F__) && AVR_NC <= 64)
#undef AVR_ROW_VECTORS
#define AVR_ROW_VECTORS 1
#endif
#if AVR_ROW_VECTORS == 2
typedef float avr_v16sf __attribute__((__vector_size__(64)));
typedef int avr_v16si __attribute__((__vector_size__(64)));
/* Y[l] for 16 indices l < 64 from the row Y0..Y3 (16 functions each) */
inline float16 basis_lookup(const int16 l, const float16 Y0, const float16 Y1, const float16 Y2, const float16 Y3)
{
#define AVR_PERMUTE(a, b) __builtin_astype(__builtin_ia32_vpermi2varps512(__builtin_astype((a), avr_v16sf), \
        __builtin_astype(l, avr_v16si), __builtin_astype((b), avr_v16sf)), float16)
#if AVR_NC > 32
    return select(AVR_PERMUTE(Y0, Y1), AVR_PERMUTE(Y2, Y3), l >= 32);
#else
    return AVR_PERMUTE(Y0, Y1);
#endif
#undef AVR_PERMUTE
}
#endif

/* float16 bits -> float, exactly vload_half's value for every finite half: normal halves by
 * moving exponent and mantissa into place (exponent bias 15 -> 127), subnormal ones as
 * mantissa * 2^-24 (a normal float, so no float denormal is involved). Inf and NaN, which
 * the store never holds, come out finite. */
inline float half_bits_to_float(const ushort bits)
{
    const uint u = (uint)bits;
    const uint mag = u & 0x7fffu;
    const float normal = as_float((mag + (112u << 10)) << 13);
    const float subnormal = (float)(u & 0x3ffu) * 0x1.0p-24f;
    const float f = (mag < 0x400u) ? subnormal : normal;
    return as_float(as_uint(f) | ((u & 0x8000u) << 16));
}

/* half_bits_to_float on 8 lanes */
inline float8 half8_bits_to_float(const ushort8 bits)
{
    const uint8 u = convert_uint8(bits);
    const uint8 mag = u & 0x7fffu;
    const float8 normal = as_float8((mag + (112u << 10)) << 13);
    const float8 subnormal = convert_float8(u & 0x3ffu) * 0x1.0p-24f;
    const float8 f = select(normal, subnormal, mag < 0x400u);
    return as_float8(as_uint8(f) | ((u & 0x8000u) << 16));
}

/* Real orthonormal SH up to AVR_SH_ORDER at the unit vector d, flat index l*l + l + m: the
 * same recurrences as avrcl/core/sh.py (normalised Legendre functions over sin^m theta, and
 * (x + i y)^m), so nothing divides by sin theta. rec holds sh.legendre_constants(L):
 * a[l][m] and b[l][m] ((L+1)^2 each, row l), then Q_m^m ((L+1)). */
inline void real_sh(const float3 d, __global const float *rec, float *Y)
{
    __global const float *ra = rec, *rb = rec + AVR_NC, *qmm = rec + 2 * AVR_NC;
    float c = 1.0f, s = 0.0f;          /* c + i s = (x + i y)^m */
    for (int m = 0; m <= AVR_SH_ORDER; ++m) {
        if (m > 0) {
            const float c2 = d.x * c - d.y * s;
            s = d.x * s + d.y * c;
            c = c2;
        }
        float q2 = qmm[m], q1 = 0.0f;
        for (int l = m; l <= AVR_SH_ORDER; ++l) {
            float q;
            if (l == m) {
                q = q2;
            } else if (l == m + 1) {
                q = sqrt(2.0f * m + 3.0f) * d.z * q2;
                q1 = q;
            } else {
                const int at = l * (AVR_SH_ORDER + 1) + m;
                q = ra[at] * (d.z * q1 - rb[at] * q2);
                q2 = q1;
                q1 = q;
            }
            const int base = l * l + l;
            if (m == 0) {
                Y[base] = q;
            } else {
                Y[base + m] = M_SQRT2_F * q * c;
                Y[base - m] = M_SQRT2_F * q * s;
            }
        }
    }
}

/* 1 - e^x for x <= 0 (-expm1(x)) in straight-line code, no library call: x = n ln2 + r with
 * |r| <= ln2/2 (ln2 in two parts, Cody and Waite), e^r - 1 by its Taylor series to r^8/8!
 * (truncation below 2^-28 relative), then 1 - e^x = 1 - 2^n - 2^n (e^r - 1): -(e^r - 1)
 * itself where n = 0, so tiny x keep their relative precision. */
inline float one_minus_exp(const float x)
{
    if (x < -87.0f)  /* 2^n below the normal floats: 1 - e^x rounds to 1 */
        return 1.0f;
    const float n = -(float)(int)(0.5f - x * M_LOG2E_F);  /* round(x / ln2), x <= 0 */
    const float r = fma(-n, 1.4286068202862268e-06f, fma(-n, 0.693145751953125f, x));
    const float p = r * (1.0f + r * (0.5f + r * (1.0f / 6.0f + r * (1.0f / 24.0f + r * (1.0f / 120.0f
                  + r * (1.0f / 720.0f + r * (1.0f / 5040.0f + r * (1.0f / 40320.0f))))))));
    const float scale = as_float(((int)n + 127) << 23);
    return 0.0f - (scale * p + (scale - 1.0f));
}

/* Piecewise-linear curve through n nodes (x ascending), constant beyond the ends (np.interp). */
inline float curve_eval(__global const float2 *nodes, const int n, const float x)
{
    if (x <= nodes[0].x)
        return nodes[0].y;
    for (int i = 1; i < n; ++i) {
        const float2 a = nodes[i - 1], b = nodes[i];
        if (x <= b.x)
            return (b.x > a.x) ? a.y + (b.y - a.y) * (x - a.x) / (b.x - a.x) : b.y;
    }
    return nodes[n - 1].y;
}

/* Coefficient q's stored value as float, and the 8 from q on (see AVR_VALUE_HALF). */
#if AVR_VALUE_HALF == 1
#define COEF(q) vload_half((q), value)
#define COEF8(q) vload_half8(0, value + (q))
#define COEF16(q) vload_half16(0, value + (q))
#elif AVR_VALUE_HALF == 2
#define COEF(q) half_bits_to_float(value[(q)])
#define COEF8(q) half8_bits_to_float(vload8(0, value + (q)))
/* AVX-512 has F16C: vload_half16 is one conversion there */
#define COEF16(q) vload_half16(0, (__global const half *)value + (q))
#else
#define COEF(q) value[(q)]
#define COEF8(q) vload8(0, value + (q))
#define COEF16(q) vload16(0, value + (q))
#endif

__kernel void avr_evaluate(
    __global const uint *entry_voxel,   // n_entries: linear index in the region volume, x fastest
    __global const uint *entry_basis,   // n_entries: the entry's block (row of block_basis, coef_scale)
    __global const uint *entry_slot,    // n_entries*NTYPES: slot of the entry's type-t series
    __global const uint *offsets,       // (n_slots + 1)*NCH + 1: CSR row starts, row slot*NCH + c
    __global const ushort *lm,          // per coefficient: flat SH index l*l + l + m
#if AVR_VALUE_HALF == 1
    __global const half *value,         // per coefficient: its stored float16 value
#elif AVR_VALUE_HALF == 2
    __global const ushort *value,       // per coefficient: the bits of its stored float16 value
#else
    __global const float *value,        // per coefficient: its stored float32 value
#endif
    __global const float *coef_scale,   // (n_blocks, NTYPES, NCH): the blocks' value scales
    __global const float *block_basis,  // (rows, NC): SH at each block's view vector (per block)
    const int basis_by_block,           // 0: every entry uses row 0 (orthographic view)
    __global const float *sh_rec,       // SH recurrence constants (real_sh above; per voxel)
    const float4 eye,                   // world eye position (per-voxel mode)
    const float4 vol_origin,            // world position of the region volume's low corner
    const float h,                      // voxel edge, world units
    const uint nx,                      // region volume voxels along x
    const uint ny,                      // region volume voxels along y
    __global const float *type_scale,   // NTYPES: radius (opacity) scale s_t, 0 = hidden
    __global const float4 *type_tint,   // NTYPES: linear RGB tint t_t (w unused)
    const float tau_scale,              // global opacity scale on the optical depth
    __global const float2 *curve,       // n_curve nodes (alpha_in, alpha_out), ascending
    const int n_curve,                  // number of curve nodes (>= 1; read with AVR_CURVE only)
    const float area_floor,             // floor on A in the colour quotient (world units^2)
    const float step_ratio,             // ray step / path_ref (both in voxel edges)
    const uint n_entries,               // number of entries
    __global float *rgba)               // padded region volume, 4 floats (or halves) per voxel
{
    const uint e = get_global_id(0);
    if (e >= n_entries)
        return;
    const uint vox = entry_voxel[e];
    const uint i = vox % nx, j = (vox / nx) % ny, k = vox / (nx * ny);
#if AVR_PER_VOXEL
    float Y[AVR_NC_PAD];
    for (int q = AVR_NC; q < AVR_NC_PAD; ++q)
        Y[q] = 0.0f;
    const float3 p = vol_origin.xyz + ((float3)((float)i, (float)j, (float)k) + 0.5f) * h;
    real_sh(normalize(eye.xyz - p), sh_rec, Y);
#else
    __global const float *Y = block_basis + (size_t)(basis_by_block ? entry_basis[e] : 0) * AVR_NC_PAD;
#endif
#if AVR_ROW_VECTORS == 2
    const float16 Y0 = vload16(0, Y), Y1 = AVR_NC > 16 ? vload16(1, Y) : Y0;
    const float16 Y2 = AVR_NC > 32 ? vload16(2, Y) : Y0, Y3 = AVR_NC > 48 ? vload16(3, Y) : Y0;
#endif
    const uint blk = entry_basis[e];
    float area = 0.0f, tau = 0.0f;
    float3 ca = (float3)(0.0f);
    for (int t = 0; t < AVR_NTYPES; ++t) {
        const float st = type_scale[t];
        if (st == 0.0f)
            continue;
        const size_t row0 = (size_t)entry_slot[(size_t)e * AVR_NTYPES + t] * AVR_NCH;
        __global const float *scale = coef_scale + ((size_t)blk * AVR_NTYPES + t) * AVR_NCH;
        const float3 tint = type_tint[t].xyz;
#if AVR_ROW_VECTORS == 2
        /* The slot's rows (one a channel) are one run of coefficients: 16 at a time over the
         * run, each lane into its row's sum by where it lies against the rows' starts, the
         * last vector ending at the run's end with the lanes already taken masked (the
         * dark-current preset's slots hold ~44: 3 vectors, where row by row it took 5-7,
         * 1.26x the kernel; unrolling the row loop gained as much but doubled the compile) */
        const uint o0 = offsets[row0], o1 = offsets[row0 + 1], o2 = offsets[row0 + 2];
#if AVR_NCH == 5
        const uint o3 = offsets[row0 + 3], o4 = offsets[row0 + 4], oe = offsets[row0 + 5];
#else
        const uint oe = offsets[row0 + 3];
#endif
        float16 A0 = (float16)(0.0f), A1 = A0, A2 = A0;
#if AVR_NCH == 5
        float16 A3 = A0, A4 = A0;
#endif
        float c0 = 0.0f, c1 = 0.0f, c2 = 0.0f, c3 = 0.0f, c4 = 0.0f;
        if (oe >= 16) {
            for (uint q = o0; q < oe; q += 16) {
                const uint qv = min(q, oe - 16);
                const uint16 at = (uint16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15) + qv;
                const float16 p = select((float16)(0.0f),
                                         COEF16(qv) * basis_lookup(convert_int16(vload16(0, lm + qv)), Y0, Y1, Y2, Y3),
                                         at >= q);
                const int16 m1 = at >= o1, m2 = at >= o2;
                A0 += select(p, (float16)(0.0f), m1);
                A1 += select((float16)(0.0f), p, m1 & ~m2);
#if AVR_NCH == 5
                const int16 m3 = at >= o3, m4 = at >= o4;
                A2 += select((float16)(0.0f), p, m2 & ~m3);
                A3 += select((float16)(0.0f), p, m3 & ~m4);
                A4 += select((float16)(0.0f), p, m4);
#else
                A2 += select((float16)(0.0f), p, m2);
#endif
            }
#define AVR_HSUM(a) ((((a).lo + (a).hi).lo + ((a).lo + (a).hi).hi).lo + (((a).lo + (a).hi).lo + ((a).lo + (a).hi).hi).hi)
#define AVR_HSUM16(a) (AVR_HSUM(a).x + AVR_HSUM(a).y)
            c0 = AVR_HSUM16(A0), c1 = AVR_HSUM16(A1), c2 = AVR_HSUM16(A2);
#if AVR_NCH == 5
            c3 = AVR_HSUM16(A3), c4 = AVR_HSUM16(A4);
#endif
#undef AVR_HSUM16
#undef AVR_HSUM
        } else { /* the buffer's first coefficients: row by row, one at a time */
            float ch[5] = {0.0f, 0.0f, 0.0f, 0.0f, 0.0f};
            for (int c = 0; c < AVR_NCH; ++c)
                for (uint q = offsets[row0 + c]; q < offsets[row0 + c + 1]; ++q)
                    ch[c] += COEF(q) * Y[lm[q]];
            c0 = ch[0], c1 = ch[1], c2 = ch[2], c3 = ch[3], c4 = ch[4];
        }
        area += st * (c0 * scale[0]);
#if AVR_NCH == 5
        ca += st * tint * ((float3)(c1, c2, c3) * (float3)(scale[1], scale[2], scale[3]));
        tau += st * (c4 * scale[4]);
#else
        ca += st * tint * (c1 * scale[1]);
        tau += st * (c2 * scale[2]);
#endif
    }
#else
        float ch[AVR_NCH];
        for (int c = 0; c < AVR_NCH; ++c) {
            float sum = 0.0f;
#if AVR_ROW_VECTORS
            /* 8 coefficients at a time in explicit vectors (PoCL does not vectorise the loop;
             * rows hold ~10 coefficients): whole vectors, then the 8 coefficients ending at
             * the row's end with the lanes before the row's rest masked, then the 8 lanes
             * summed pairwise. The order of the additions differs from the scalar loop's: a
             * few ulp of the row's sum. */
            const uint qb = offsets[row0 + c + 1];
            float8 acc8 = (float8)(0.0f);
            uint q = offsets[row0 + c];
            for (; q + 8 <= qb; q += 8) {
                const ushort8 l = vload8(0, lm + q);
                const float8 y = (float8)(Y[l.s0], Y[l.s1], Y[l.s2], Y[l.s3], Y[l.s4], Y[l.s5], Y[l.s6], Y[l.s7]);
                acc8 += COEF8(q) * y;
            }
            if (q < qb) {
                if (qb >= 8) {
                    const uint q8 = qb - 8;
                    const ushort8 l = vload8(0, lm + q8);
                    const float8 y = (float8)(Y[l.s0], Y[l.s1], Y[l.s2], Y[l.s3], Y[l.s4], Y[l.s5], Y[l.s6], Y[l.s7]);
                    const uint8 at = (uint8)(0, 1, 2, 3, 4, 5, 6, 7) + q8;
                    acc8 += select((float8)(0.0f), COEF8(q8) * y, at >= q);
                } else { /* the buffer's first row, shorter than 8 */
                    for (; q < qb; ++q)
                        sum += COEF(q) * Y[lm[q]];
                }
            }
            const float4 a4 = acc8.lo + acc8.hi;
            const float2 a2 = a4.lo + a4.hi;
            sum += a2.x + a2.y;
#else
            for (uint q = offsets[row0 + c]; q < offsets[row0 + c + 1]; ++q)
                sum += COEF(q) * Y[lm[q]];
#endif
            ch[c] = sum * scale[c];
        }
        area += st * ch[0];
#if AVR_NCH == 5
        ca += st * tint * (float3)(ch[1], ch[2], ch[3]);
#else
        ca += st * tint * ch[1];
#endif
        tau += st * ch[AVR_NCH - 1];
    }
#endif
    const float3 colour = (area > area_floor) ? fmax(ca / area, (float3)(0.0f)) : (float3)(0.0f);
#if AVR_CURVE
    float alpha = -expm1(-tau_scale * fmax(tau, 0.0f));
    alpha = clamp(curve_eval(curve, n_curve, alpha), 0.0f, 1.0f);
    /* 1 - (1 - alpha)^ratio, accurate for small alpha */
    alpha = (alpha < 1.0f) ? -expm1(step_ratio * log1p(-alpha)) : 1.0f;
#else
    /* the identity curve: 1 - (1 - alpha)^ratio with alpha = 1 - exp(-tau') is exactly
     * 1 - exp(-ratio tau'), one transcendental where the general path takes three */
    const float alpha = one_minus_exp(-step_ratio * (tau_scale * fmax(tau, 0.0f)));
#endif
    const float4 out = (float4)(colour * alpha, alpha);
    const size_t nbx = (nx + 2 + 3) / 4, nby = (ny + 2 + 3) / 4;
    const uint x = i + 1, y = j + 1, z = k + 1;
    const size_t padded = (size_t)(x >> 2) * 64 + (x & 3) + (size_t)(y >> 2) * 64 * nbx + (y & 3) * 4
                          + (size_t)(z >> 2) * 64 * nbx * nby + (z & 3) * 16;
#if AVR_VOLUME_HALF
    vstore_half4(out, padded, (__global half *)rgba);
#else
    vstore4(out, padded, rgba);
#endif
}
