/* funk_hecke.cl: direct SH accumulation of headlight voxels by the Funk-Hecke theorem.
 *
 * Under headlights a segment's area, colour-times-area and optical depth depend on the
 * view V only through V.T (T its unit tangent), so their real-SH coefficients are
 * weight_l * Y_lm(T) (avrcl/voxelize/funk_hecke.py, the float64 reference, derives the weights).
 * Per voxel this kernel sums, over the voxel's segments s and for even l only,
 *
 *     acc[r][lm] = sum_s W_r,l(s) Y_lm(T_s)          r = 0 .. AVR_ROWS - 1
 *
 * with the weight rows chosen by AVR_ROW_MODE:
 *   0 (by material): rows j < AVR_NMAT hold w_s [mat_s == j] (w = 2 r l, no l
 *     dependence; the host applies each material's Legendre constants afterwards),
 *   1 (by channel):  rows r < AVR_CHANNELS + 1 hold w_s K[mat_s][r][l] (area, colour
 *     times area; the constants K already include 2 pi), gathered per lane,
 * and in both modes the last row the optical depth weight
 *     2 pi g_l(a) = sum_{n=1..N} a^n TT[n][l],  a = w / (1.5 h^2),
 * N the fewest terms whose remainder is below the host's relative target for the
 * largest a of the chunk (thresholds thr[N-1], ascending). Segments with
 * a > a_max get no optical depth here: the host adds theirs (quadrature fallback).
 *
 * Y_lm: the normalised recurrence of avrcl/core/sh.py (Q_l^m over sin^m theta; cos m phi,
 * sin m phi times sin^m theta from (x + i y)^m): no trigonometry, no division, finite
 * at the poles. Even-only flat index of (l, m): l (l - 1) / 2 + l + m.
 *
 * One work-item = one voxel; it walks the voxel's segments AVR_VW at a time as explicit
 * vector lanes (PoCL 3.0 does not vectorise across work-items around an inner loop),
 * lanes past the voxel's end masked to zero weight. Summation is two-level: lanes sum
 * AVR_BLOCK chunks (AVR_VW * AVR_BLOCK segments) in the vector accumulator, which is then
 * reduced pairwise across lanes and added to a Neumaier-compensated total, so the
 * rounding error of a coefficient is about (AVR_BLOCK + log2 AVR_VW + 2) ulp of the sum
 * of |terms|, independent of the segment count.
 *
 * Output: per voxel the channels [area, colour_area x AVR_CHANNELS, optical depth] in the
 * full flat layout up to AVR_OUT_ORDER (= L or L + 1), odd l written as zeros; mode 0
 * applies the material constants kmat[present[j]] to its rows here.
 *
 * Not specialised: specular, diffuse and ambient terms only change the host's constant
 * tables (kmat), not the generated code, so AVR_SPECULAR etc. are not needed here.
 *
 * Defines (all required): AVR_ORDER (even SH order L), AVR_OUT_ORDER, AVR_ROW_MODE (0|1), AVR_NMAT
 * (material rows in mode 0, materials in mode 1), AVR_CHANNELS (1|3), AVR_ROWS (rows,
 * must match the mode), AVR_NTERMS (rows of TT and thr), AVR_VW (1, 2, 4, 8, 16),
 * AVR_BLOCK (chunks per block), AVR_FP64 (0|1).
 * Joined with: nothing.
 */

#if !defined(AVR_ORDER) || !defined(AVR_ROW_MODE) || !defined(AVR_NMAT) || !defined(AVR_CHANNELS) \
    || !defined(AVR_ROWS) || !defined(AVR_NTERMS) || !defined(AVR_VW) || !defined(AVR_BLOCK)       \
    || !defined(AVR_FP64)
#error "funk_hecke.cl needs AVR_ORDER, AVR_ROW_MODE, AVR_NMAT, AVR_CHANNELS, AVR_ROWS, AVR_NTERMS, AVR_VW, AVR_BLOCK, AVR_FP64"
#endif
#if !defined(AVR_OUT_ORDER) || (AVR_OUT_ORDER != AVR_ORDER && AVR_OUT_ORDER != AVR_ORDER + 1)
#error "AVR_OUT_ORDER (the requested order) must be AVR_ORDER or AVR_ORDER + 1"
#endif
#if AVR_ORDER % 2 != 0
#error "AVR_ORDER must be even (odd orders of an even function vanish)"
#endif
#if AVR_ROW_MODE == 0 && AVR_ROWS != AVR_NMAT + 1
#error "by-material rows: AVR_ROWS must be AVR_NMAT + 1"
#endif
#if AVR_ROW_MODE == 1 && AVR_ROWS != AVR_CHANNELS + 2
#error "by-channel rows: AVR_ROWS must be AVR_CHANNELS + 2"
#endif

#if AVR_FP64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#define FH_RT double
#define FH_IT long
#else
#define FH_RT float
#define FH_IT int
#endif

#define FH_CAT_(a, b) a##b
#define FH_CAT(a, b) FH_CAT_(a, b)
#if AVR_VW == 1
#define FH_VSUF
#define FH_VLOAD(p) (*(p))
#define FH_VSTORE(v, p) (*(p) = (v))
#elif AVR_VW == 2 || AVR_VW == 4 || AVR_VW == 8 || AVR_VW == 16
#define FH_VSUF AVR_VW
#define FH_VLOAD(p) FH_CAT(vload, AVR_VW)(0, (p))
#define FH_VSTORE(v, p) FH_CAT(vstore, AVR_VW)((v), 0, (p))
#else
#error "AVR_VW must be 1, 2, 4, 8 or 16"
#endif

typedef FH_RT real;
typedef FH_CAT(FH_RT, FH_VSUF) realv;  /* AVR_VW lanes: one segment each */
typedef FH_CAT(FH_IT, FH_VSUF) intv;   /* same-width integers: lane masks */
typedef FH_CAT(ushort, FH_VSUF) ushortv;
#define FH_TO_INTV FH_CAT(convert_, FH_CAT(FH_IT, FH_VSUF))
#if AVR_VW == 1
/* Scalar comparisons give 1, not -1: all() tests the sign bit, so spell it out. */
#define FH_ALL(x) (x)
#define FH_S0(v) (v)
#define FH_STORE_INT(v, p) (*(p) = (int)(v))
#else
#define FH_ALL(x) all(x)
#define FH_S0(v) ((v).s0)
#define FH_STORE_INT(v, p) FH_CAT(vstore, AVR_VW)(FH_CAT(convert_int, AVR_VW)(v), 0, (p))
#endif

#define FH_L AVR_ORDER
#define FH_L1 (AVR_ORDER + 1)
#define FH_NL (AVR_ORDER / 2 + 1)                       /* even orders 0, 2, .., L */
#define FH_NCE ((AVR_ORDER / 2 + 1) * (AVR_ORDER + 1))  /* even-l coefficients */
#define FH_NACC (AVR_ROWS * FH_NCE)
#define FH_NC ((AVR_OUT_ORDER + 1) * (AVR_OUT_ORDER + 1))  /* full layout of the output */
/* AVR_COMPACT 1: the output holds the even orders' columns alone (FH_NCE a channel, in
 * flat-index order), the layout the voxelizer truncates and packs; 0: the full layout. */
#ifndef AVR_COMPACT
#define AVR_COMPACT 0
#endif
#define FH_OUT_NC (AVR_COMPACT ? FH_NCE : FH_NC)

/* Offsets into the recurrence table `rec` (avrcl/core/sh.py legendre_constants):
 * a_lm at l * L1 + m, b_lm at L1^2 + l * L1 + m, Q_m^m at 2 L1^2 + m, sqrt(2m+3) after. */
#define FH_REC_A 0
#define FH_REC_B (FH_L1 * FH_L1)
#define FH_REC_Q (2 * FH_L1 * FH_L1)
#define FH_REC_S (2 * FH_L1 * FH_L1 + FH_L1)

/* Pairwise reductions across lanes. */
#if AVR_VW == 1
#define FH_HSUM(v) (v)
#define FH_HMAX(v) (v)
#elif AVR_VW == 2
#define FH_HSUM(v) ((v).s0 + (v).s1)
#define FH_HMAX(v) fmax((v).s0, (v).s1)
#elif AVR_VW == 4
#define FH_HSUM(v) (((v).s0 + (v).s2) + ((v).s1 + (v).s3))
#define FH_HMAX(v) fmax(fmax((v).s0, (v).s2), fmax((v).s1, (v).s3))
#endif
#if AVR_VW == 8 || AVR_VW == 16
inline real fh_hsum(const realv v)
{
#if AVR_VW == 16
    const FH_CAT(FH_RT, 8) v8 = v.lo + v.hi;
#else
    const FH_CAT(FH_RT, 8) v8 = v;
#endif
    const FH_CAT(FH_RT, 4) v4 = v8.lo + v8.hi;
    const FH_CAT(FH_RT, 2) v2 = v4.lo + v4.hi;
    return v2.lo + v2.hi;
}
inline real fh_hmax(const realv v)
{
#if AVR_VW == 16
    const FH_CAT(FH_RT, 8) v8 = fmax(v.lo, v.hi);
#else
    const FH_CAT(FH_RT, 8) v8 = v;
#endif
    const FH_CAT(FH_RT, 4) v4 = fmax(v8.lo, v8.hi);
    const FH_CAT(FH_RT, 2) v2 = fmax(v4.lo, v4.hi);
    return fmax(v2.lo, v2.hi);
}
#define FH_HSUM(v) fh_hsum(v)
#define FH_HMAX(v) fh_hmax(v)
#endif

#if AVR_ROW_MODE == 1
/* tab[idx[k]] per lane k, through private memory (no variable lane indexing in C). */
inline realv fh_gather(__global const real *tab, const int *idx)
{
    real t[AVR_VW];
    for (int k = 0; k < AVR_VW; ++k)
        t[k] = tab[idx[k]];
    return FH_VLOAD(t);
}
#endif

/* Add Y = y of even-only coefficient i, order l, to every row. */
#if AVR_ROW_MODE == 0
/* Material rows weigh every l alike (wm, registers); the last row is the optical depth. */
#define FH_EMIT(i, l, y)                                                  \
    {                                                                     \
        const realv y_ = (y);                                             \
        _Pragma("unroll")                                                 \
        for (int r_ = 0; r_ < AVR_NMAT; ++r_)                             \
            blk[r_ * FH_NCE + (i)] += wm[r_] * y_;                        \
        blk[AVR_NMAT * FH_NCE + (i)] += Wt[(l) >> 1] * y_;                \
    }
#else
#define FH_EMIT(i, l, y)                                                  \
    {                                                                     \
        const realv y_ = (y);                                             \
        for (int r_ = 0; r_ < AVR_ROWS; ++r_)                             \
            blk[r_ * FH_NCE + (i)] += W[r_ * FH_NL + ((l) >> 1)] * y_;    \
    }
#endif

/* Both coefficients (l, +-m) of an even l, or (l, 0). */
#define FH_EMIT_LM(l, m, q)                                                \
    {                                                                      \
        const int base_ = ((l) * ((l) - 1)) / 2 + (l);                     \
        if ((m) == 0) {                                                    \
            FH_EMIT(base_, l, q);                                          \
        } else {                                                           \
            FH_EMIT(base_ + (m), l, (q) * cs);                             \
            FH_EMIT(base_ - (m), l, (q) * ss);                             \
        }                                                                  \
    }

__kernel void funk_hecke_voxels(
    const uint nvox,                    // voxels in this batch
    __global const uint *voxel_offsets, // (nvox + 1): voxel v owns segments [off[v], off[v+1])
    __global const real *seg,           // (4, stride) rows: unit tangent x, y, z (world), w = 2 r l (world units^2)
    const uint stride,                  // row length, >= n + AVR_VW (zero padded past the last segment)
    __global const ushort *tmat,        // (stride) material row (mode 0: row of present materials)
    __global const real *rec,           // SH recurrence constants, see FH_REC_*
    __global const real *kmat,          // (n_materials, AVR_CHANNELS + 1, FH_NL): 2 pi K per material, row, even l
    __global const ushort *present,     // mode 0: (AVR_NMAT) material of each material row; mode 1: unused
    __global const real *tt,            // (AVR_NTERMS, FH_NL): 2 pi M_l(n/2) / n, row n - 1
    __global const real *thr,           // (AVR_NTERMS): largest a that n terms (row n - 1) resolve
    const real inv_coverage,            // 1 / (1.5 h^2), world units^-2
    const real a_max,                   // largest a done here; above it the host adds the optical depth
    __global real *out)                 // (nvox, AVR_CHANNELS + 2, FH_NC): the channels' coefficients, full layout
{
    const uint vox = get_global_id(0);
    if (vox >= nvox)
        return;
    __global const real *tx = seg;
    __global const real *ty = seg + stride;
    __global const real *tz = seg + 2 * (size_t)stride;
    __global const real *tw = seg + 3 * (size_t)stride;
    const uint s0 = voxel_offsets[vox];
    const uint s1 = voxel_offsets[vox + 1];

    realv blk[FH_NACC];   /* lane sums of the current block */
    real tot[FH_NACC];    /* compensated total: value ... */
    real cmp[FH_NACC];    /* ... and its running correction */
    realv W[AVR_ROWS * FH_NL];
    for (int i = 0; i < FH_NACC; ++i) {
        tot[i] = (real)0;
        cmp[i] = (real)0;
    }
#if AVR_VW == 1
    const intv lane = 0;
#elif AVR_VW == 2
    const intv lane = (intv)(0, 1);
#elif AVR_VW == 4
    const intv lane = (intv)(0, 1, 2, 3);
#elif AVR_VW == 8
    const intv lane = (intv)(0, 1, 2, 3, 4, 5, 6, 7);
#else
    const intv lane = (intv)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
#endif
    const real sqrt2 = (real)1.41421356237309504880;

    for (uint b0 = s0; b0 < s1; b0 += (uint)(AVR_VW * AVR_BLOCK)) {
        const uint b1 = min(s1, b0 + (uint)(AVR_VW * AVR_BLOCK));
        for (int i = 0; i < FH_NACC; ++i)
            blk[i] = (realv)0;
        for (uint j = b0; j < b1; j += AVR_VW) {
            const realv x = FH_VLOAD(tx + j);
            const realv y = FH_VLOAD(ty + j);
            const realv z = FH_VLOAD(tz + j);
            const intv valid = lane < (intv)(FH_IT)(b1 - j);
            const realv w = valid ? FH_VLOAD(tw + j) : (realv)0;
            const intv matv = FH_TO_INTV(FH_VLOAD(tmat + j));

            /* Optical depth: Horner in a over the fewest terms the chunk needs. */
            const realv a0 = w * inv_coverage;
            const realv a = (a0 > (realv)a_max) ? (realv)0 : a0;
            const real amax = FH_HMAX(a);
            int nt = 1;
            while (nt < AVR_NTERMS && amax > thr[nt - 1])
                ++nt;
            realv *Wt = W + (AVR_ROWS - 1) * FH_NL;
            for (int l = 0; l < FH_NL; ++l)
                Wt[l] = (realv)tt[(nt - 1) * FH_NL + l];
            for (int n = nt - 1; n >= 1; --n)
                for (int l = 0; l < FH_NL; ++l)
                    Wt[l] = fma(Wt[l], a, (realv)tt[(n - 1) * FH_NL + l]);
            for (int l = 0; l < FH_NL; ++l)
                Wt[l] *= a;

#if AVR_ROW_MODE == 0
            realv wm[AVR_NMAT];
#pragma unroll
            for (int r = 0; r < AVR_NMAT; ++r)
                wm[r] = (matv == (intv)(FH_IT)r) ? w : (realv)0;
#else
            {
                /* Lanes past the end carry lane 0's material so a uniform chunk stays uniform. */
                const intv mv = valid ? matv : (intv)FH_S0(matv);
                const int stride = (AVR_CHANNELS + 1) * FH_NL;
                if (FH_ALL(mv == (intv)FH_S0(mv))) {
                    __global const real *k = kmat + (int)FH_S0(mv) * stride;
                    for (int i = 0; i < stride; ++i)
                        W[i] = w * k[i];
                } else {
                    int base[AVR_VW], idx[AVR_VW];
                    FH_STORE_INT(mv * (intv)stride, base);
                    for (int i = 0; i < stride; ++i) {
                        for (int k = 0; k < AVR_VW; ++k)
                            idx[k] = base[k] + i;
                        W[i] = w * fh_gather(kmat, idx);
                    }
                }
            }
#endif

            /* Y_lm(T) for even l, accumulated row by row as it is made. */
            realv c = (realv)1, s = (realv)0; /* (x + i y)^m */
            for (int m = 0; m <= FH_L; ++m) {
                if (m > 0) {
                    const realv cn = x * c - y * s;
                    s = x * s + y * c;
                    c = cn;
                }
                const realv cs = sqrt2 * c, ss = sqrt2 * s;
                realv q2 = (realv)rec[FH_REC_Q + m]; /* Q_m^m */
                if ((m & 1) == 0)
                    FH_EMIT_LM(m, m, q2);
                if (m + 1 > FH_L)
                    break;
                realv q1 = rec[FH_REC_S + m] * z * q2; /* Q_{m+1}^m */
                if (((m + 1) & 1) == 0)
                    FH_EMIT_LM(m + 1, m, q1);
                for (int l = m + 2; l <= FH_L; ++l) {
                    const realv q = rec[FH_REC_A + l * FH_L1 + m]
                                  * (z * q1 - rec[FH_REC_B + l * FH_L1 + m] * q2);
                    q2 = q1;
                    q1 = q;
                    if ((l & 1) == 0)
                        FH_EMIT_LM(l, m, q);
                }
            }
        }
        /* Block done: pairwise across lanes, then Neumaier into the total. */
        for (int i = 0; i < FH_NACC; ++i) {
            const real v = FH_HSUM(blk[i]);
            const real t = tot[i] + v;
            cmp[i] += (fabs(tot[i]) >= fabs(v)) ? ((tot[i] - t) + v) : ((v - t) + tot[i]);
            tot[i] = t;
        }
    }
    /* Totals to channels in the full flat layout l*l + l + m (odd l zero). Mode 0 applies
     * each material row's constants here; mode 1 rows already are the channels. */
    for (int i = 0; i < FH_NACC; ++i)
        tot[i] += cmp[i];
    __global real *o = out + (size_t)vox * (AVR_CHANNELS + 2) * FH_OUT_NC;
    for (int ch = 0; ch < AVR_CHANNELS + 2; ++ch) {
        for (int l = 0; l <= AVR_OUT_ORDER; ++l) {
            const int base = (l * (l - 1)) / 2;  /* even l: its first column among the even ones */
#if AVR_COMPACT
            if (l & 1)
                continue;
            __global real *ol = o + ch * FH_OUT_NC + base;
#else
            __global real *ol = o + ch * FH_OUT_NC + l * l;
            if (l & 1) {
                for (int k = 0; k <= 2 * l; ++k)
                    ol[k] = (real)0;
                continue;
            }
#endif
            for (int k = 0; k <= 2 * l; ++k) {
                real v;
                if (ch == AVR_CHANNELS + 1) {
                    v = tot[(AVR_ROWS - 1) * FH_NCE + base + k];
                } else {
#if AVR_ROW_MODE == 0
                    v = (real)0;
                    for (int p = 0; p < AVR_NMAT; ++p)
                        v += kmat[((int)present[p] * (AVR_CHANNELS + 1) + ch) * FH_NL + (l >> 1)]
                           * tot[p * FH_NCE + base + k];
#else
                    v = tot[ch * FH_NCE + base + k];
#endif
                }
                ol[k] = v;
            }
        }
    }
}
