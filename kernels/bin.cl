/* bin.cl: the block of every segment of a chunk, for the partitioner.
 *
 * One work-item per 32-byte record (avrcl/core/segments.py SEGMENT_DTYPE: p0, p1 as
 * float32 triples, radius float32, type and material ushort). Host wrapper:
 * avrcl/partition/bin_kernel.py BinKernel; host references: assign_blocks_exact
 * (avrcl/partition/blocktest.py) for the blocks, valid_mask (avrcl/io/validate.py) for validity.
 *
 * Output per record, one KEY_T: (block << 16) | type, where block is
 *   - the flat block number (C order over nb0, nb1, nb2) when both ends lie in the
 *     same block, exactly as the host's float64 test decides it (assign_blocks_exact:
 *     floor(((double)x - lo) / edge) clamped to the grid), in float32 alone: the
 *     host gives per axis the smallest float32 x of each block (its threshold, where
 *     that float64 floor first reaches the block), the kernel finds the nearest
 *     plane j from an approximate float32 quotient and takes j - 1 or j by one
 *     exact comparison with threshold j (the approximation errs by far less than
 *     half a block: the host checks that the grid allows it);
 *   - KEY_SLOW (all block bits set but the lowest) when the segment crosses more
 *     than one block plane: the host cuts it in float64;
 *   - KEY_BAD (all block bits set) when the record may be invalid (a non-finite
 *     number, radius not > 0, an end outside the float32 bounds, zero length): the
 *     host then validates the chunk with the readers' own tests.
 * and a second key, key2: for a segment crossing exactly one block plane, the block of
 * its p1 (its first key is p0's; the host's assign_blocks_exact takes these two blocks as
 * the whole answer too), else KEY_BAD (no second copy).
 * The type in the low 16 bits lets the host count line types per block from runs of
 * equal keys, without reading the records again.
 *
 * Each work-item takes 8 consecutive records and holds them as 8-lane vectors
 * (x0 of 8 segments in one float8, ...), branch-free: PoCL 3.0 does not vectorise a
 * per-record scalar body well (a first version, one record a work-item, was several
 * times slower).
 * Loads past the end reread record n - 1; the key buffer holds whole groups of 8.
 *
 * No double arithmetic: it runs on devices without fp64, and deciding in double as the
 * host does (a vector of double divisions per coordinate) is slower on CPU devices
 * too (docs/performance.md, "Design measurements").
 *
 * Defines: AVR_KEY64 (0|1: KEY_T ulong with 48 block bits, else uint with 16),
 * AVR_GATHER (0|1: how block_of searches the thresholds).
 *
 * params (float): lo32[3], hi32[3] (bounds, exact for float32 ends: grid.float32_bounds),
 *   org[3] (the grid's origin in float32), inv (1 / block edge in float32).
 * thr (float): per axis nb + 1 thresholds, -inf first and +inf last, axes one after
 *   the other (avrcl/partition/bin_kernel.py block_thresholds).
 */

/* numpy does no fused multiply-adds: neither may we. */
#pragma OPENCL FP_CONTRACT OFF

#if AVR_KEY64
typedef ulong key_t;
typedef ulong8 key8;
typedef long8 mask8;
#define convert_key8 convert_ulong8
#define convert_mask8 convert_long8
#define BLOCK_ALL 0xFFFFFFFFFFFFUL
#else
typedef uint key_t;
typedef uint8 key8;
typedef int8 mask8;
#define convert_key8 convert_uint8
#define convert_mask8 convert_int8
#define BLOCK_ALL 0xFFFFu
#endif
#define KEY_BAD ((key_t)BLOCK_ALL << 16)
#define KEY_SLOW ((key_t)(BLOCK_ALL - 1) << 16)

/* Component c of 8 records as one vector. */
#define LANES(c) (float8)(r0.c, r1.c, r2.c, r3.c, r4.c, r5.c, r6.c, r7.c)
#define GATHER(t, j) (float8)(t[j.s0], t[j.s1], t[j.s2], t[j.s3], t[j.s4], t[j.s5], t[j.s6], t[j.s7])

/* The block of 8 coordinates on one axis, exactly as the host's float64 test. NaN
 * ends up in some block (such records are bad anyway).
 * AVR_GATHER=0: count the thresholds at or below x (nb - 1 vector comparisons with
 *   a broadcast: the cheaper for few blocks an axis, its cost growing with nb).
 * AVR_GATHER=1: the nearest plane j from the approximate quotient, then j - 1 below
 *   its threshold, j at or above it (one gather, whatever nb). The host picks
 *   (avrcl/partition/bin_kernel.py COUNT_MAX_BLOCKS; docs/performance.md, "Design measurements"). */
inline int8 block_of(float8 x, float org, float inv, int nb, __global const float *t) {
#if AVR_GATHER
    /* Saturating: defined for any x (NaN gives 0), then an index of the table. */
    const int8 j = clamp(convert_int8_sat((x - org) * inv + 0.5f), 0, nb);
    return clamp(j + (x < GATHER(t, j)), 0, nb - 1);  /* a true comparison is -1 */
#else
    int8 k = (int8)0;
    for (int j = 1; j < nb; ++j)
        k -= (x >= t[j]);
    return k;
#endif
}

__kernel void block_keys(__global const float8 *seg, const uint n,
                         __global const float *params, __global const float *thr,
                         const int nb0, const int nb1, const int nb2,
                         __global key_t *key, __global key_t *key2)
{
    const uint base = (uint)get_global_id(0) * 8u, last = n - 1u;
    const float8 r0 = seg[min(base, last)], r1 = seg[min(base + 1u, last)];
    const float8 r2 = seg[min(base + 2u, last)], r3 = seg[min(base + 3u, last)];
    const float8 r4 = seg[min(base + 4u, last)], r5 = seg[min(base + 5u, last)];
    const float8 r6 = seg[min(base + 6u, last)], r7 = seg[min(base + 7u, last)];
    const float8 x0 = LANES(s0), y0 = LANES(s1), z0 = LANES(s2);
    const float8 x1 = LANES(s3), y1 = LANES(s4), z1 = LANES(s5);
    const float8 rad = LANES(s6);
    const uint8 type = as_uint8(LANES(s7)) & (uint8)0xFFFFu;

    /* Validity (readers._valid): all finite, radius > 0, inside the closed bounds,
     * p0 != p1. NaN fails every comparison, so the bound tests catch it too.
     * Vector comparisons give -1 (true) or 0 per lane. */
    int8 good = isfinite(rad) & (rad > 0.0f);
    good &= (x0 >= params[0]) & (x0 <= params[3]) & (x1 >= params[0]) & (x1 <= params[3]);
    good &= (y0 >= params[1]) & (y0 <= params[4]) & (y1 >= params[1]) & (y1 <= params[4]);
    good &= (z0 >= params[2]) & (z0 <= params[5]) & (z1 >= params[2]) & (z1 <= params[5]);
    good &= ~((x0 == x1) & (y0 == y1) & (z0 == z1));

    const float inv = params[9];
    __global const float *t1 = thr + (nb0 + 1), *t2 = t1 + (nb1 + 1);
    const int8 a0 = block_of(x0, params[6], inv, nb0, thr), b0 = block_of(x1, params[6], inv, nb0, thr);
    const int8 a1 = block_of(y0, params[7], inv, nb1, t1), b1 = block_of(y1, params[7], inv, nb1, t1);
    const int8 a2 = block_of(z0, params[8], inv, nb2, t2), b2 = block_of(z1, params[8], inv, nb2, t2);
    /* Block planes crossed: 0 (one block), 1 (the two end blocks), more (the host). */
    const uint8 planes = abs_diff(a0, b0) + abs_diff(a1, b1) + abs_diff(a2, b2);
    const key8 flat_a = (convert_key8(a0) * (key_t)nb1 + convert_key8(a1)) * (key_t)nb2 + convert_key8(a2);
    const key8 flat_b = (convert_key8(b0) * (key_t)nb1 + convert_key8(b1)) * (key_t)nb2 + convert_key8(b2);
    const key8 tk = convert_key8(type);
    const mask8 m_good = convert_mask8(good);

    key8 k = select((key8)KEY_SLOW | tk, (flat_a << (key8)16) | tk, convert_mask8(planes <= 1u));
    k = select((key8)KEY_BAD | tk, k, m_good);
    key8 k2 = select((key8)KEY_BAD, (flat_b << (key8)16) | tk, convert_mask8(planes == 1u));
    k2 = select((key8)KEY_BAD, k2, m_good);
    vstore8(k, get_global_id(0), key);
    vstore8(k2, get_global_id(0), key2);
}
