/* clip.cl: clip line segments to one block's voxels (exact ray-grid traversal).
 *
 * For each segment (8 words: p0.xyz, p1.xyz world float32, radius float32,
 * type | material << 16 as one uint) the walk clips the segment to the block's box
 * [0, n) (voxel frame relative to the block's low corner, n = the block's voxel
 * counts inside the grid) and visits the voxels it passes through in order
 * (Amanatides & Woo 1987), yielding (voxel linear index i + B*(j + B*k), length in
 * world units) for every piece of nonzero length.
 *
 * Numerics, which the tests rely on:
 *  - local coordinates are ((p - origin_hi) - origin_lo) / h, the block origin
 *    split in two floats, so float32 precision is relative to the block, not the world;
 *  - every plane crossing is t = (k - u0) / du, computed afresh (no accumulated
 *    tMax += tDelta), so crossings of two axes that coincide exactly in real
 *    arithmetic coincide in float (given correctly rounded division, which the host
 *    asks for) and pieces through voxel edges and corners have zero length and are
 *    dropped, and the clip bounds are the same expressions as the crossings;
 *  - an axis with du == 0 is inside the block iff origin <= p < origin + n h, tested
 *    exactly in world coordinates (half-open: a segment lying on a voxel face belongs
 *    to the voxel above it, and one on a block face to the block above it).
 *
 * Defines: AVR_FP64 (0|1, unused: float32 throughout). Joined with: pyopencl's
 * ListOfListsBuilder template, which defines PLB_COUNT_STAGE or PLB_WRITE_STAGE and
 * the APPEND_* macros; this file is passed as its generate template. Without those
 * macros (the host's own program) it defines clip_bound and clip_write_slots (one walk
 * into bounded slots, for the host's grouping on CPU devices), clip_write_slots_x8 (the
 * same walk, 8 segments a work-item as vectors) and the gather kernel.
 */

#ifndef AVR_CLIP_CL
#define AVR_CLIP_CL

// The list builder compiles this file twice (count, then write) in two programs:
// both must round identically, so no fused multiply-adds chosen per program.
#pragma OPENCL FP_CONTRACT OFF

typedef struct {
    float3 u0;       // start, voxel frame of the block
    float3 du;       // u1 - u0, voxel units
    int3 idx;        // current voxel
    int3 step;       // +1, -1, or 0 where du == 0
    float3 tnext;    // parameter where the current voxel is left along each axis
    int3 n;          // block voxel counts inside the grid
    float t;         // parameter reached so far
    float t_hi;      // parameter where the segment leaves the block
    float len;       // world length of the whole segment
    int guard;       // iterations left: a bound that rounding cannot break
} clip_walk;

/* Parameter where the segment crosses plane u = k of one axis. */
inline float clip_cross(float k, float u0, float du)
{
    return (k - u0) / du;
}

/* Plane through which voxel g is left along the direction of travel. */
inline float clip_exit_plane(int g, int s)
{
    return (float)(s > 0 ? g + 1 : g);
}

/* Voxel of one axis just after parameter t: start from the rounded position and fix
 * it against the crossings themselves, so that it agrees with the stepping below. */
inline int clip_start_index(float u0, float du, int s, int n, float t)
{
    if (s == 0)  // inside by the exact test: rounding of u0 must not push it out
        return clamp((int)floor(u0), 0, n - 1);
    int g = (int)floor(u0 + t * du);
    g = clamp(g, 0, n - 1);
    for (int it = 0; it < 4 && g >= 0 && g < n && clip_cross(clip_exit_plane(g, s), u0, du) <= t; ++it)
        g += s;
    for (int it = 0; it < 4 && g - s >= 0 && g - s < n
                     && clip_cross(clip_exit_plane(g - s, s), u0, du) > t; ++it)
        g -= s;
    return clamp(g, 0, n - 1);
}

/* Set up the walk of segment `s`; false when nothing of it lies in the block. */
inline bool clip_begin(
    clip_walk *w,
    __global const float *s,   // 8 words of the segment
    const float3 origin_hi,    // block low corner (world), high float part
    const float3 origin_lo,    // block low corner (world), low part: origin - origin_hi
    const float3 top_hi,       // clip box high corner origin + n h (world), high part
    const float3 top_lo,       // clip box high corner, low part
    const float h,             // voxel edge (world units)
    const int3 n)              // block voxel counts inside the grid
{
    const float3 p0 = (float3)(s[0], s[1], s[2]);
    const float3 p1 = (float3)(s[3], s[4], s[5]);
    w->len = length(p1 - p0);
    if (!(w->len > 0.0f))
        return false;  // degenerate (or NaN): nothing to emit
    const float3 u0 = ((p0 - origin_hi) - origin_lo) / h;
    const float3 u1 = ((p1 - origin_hi) - origin_lo) / h;
    const float3 du = u1 - u0;
    w->u0 = u0;
    w->du = du;
    w->n = n;

    // An axis along which the segment does not move is tested in world coordinates
    // against the split corners: the sign of (p - hi) - lo is exact, and the
    // neighbouring block's low corner is the same float64 number as this block's
    // high corner, so a segment lying on a block face is kept by exactly one block.
    const int3 in_lo = ((p0 - origin_hi) - origin_lo) >= (float3)(0.0f);
    const int3 in_hi = ((p0 - top_hi) - top_lo) < (float3)(0.0f);
    int ok[3] = {in_lo.x && in_hi.x, in_lo.y && in_hi.y, in_lo.z && in_hi.z};
    float t_lo = 0.0f, t_hi = 1.0f;
    float uu[3] = {u0.x, u0.y, u0.z};
    float dd[3] = {du.x, du.y, du.z};
    int nn[3] = {n.x, n.y, n.z};
    for (int a = 0; a < 3; ++a) {
        if (nn[a] <= 0)
            return false;
        if (dd[a] == 0.0f) {
            if (!ok[a])
                return false;
        } else {
            const float ta = clip_cross(0.0f, uu[a], dd[a]);
            const float tb = clip_cross((float)nn[a], uu[a], dd[a]);
            t_lo = fmax(t_lo, fmin(ta, tb));
            t_hi = fmin(t_hi, fmax(ta, tb));
        }
    }
    if (!(t_lo < t_hi))
        return false;

    int ii[3], ss[3];
    float tn[3];
    for (int a = 0; a < 3; ++a) {
        ss[a] = dd[a] > 0.0f ? 1 : (dd[a] < 0.0f ? -1 : 0);
        ii[a] = clip_start_index(uu[a], dd[a], ss[a], nn[a], t_lo);
        tn[a] = ss[a] == 0 ? INFINITY : clip_cross(clip_exit_plane(ii[a], ss[a]), uu[a], dd[a]);
    }
    w->idx = (int3)(ii[0], ii[1], ii[2]);
    w->step = (int3)(ss[0], ss[1], ss[2]);
    w->tnext = (float3)(tn[0], tn[1], tn[2]);
    w->t = t_lo;
    w->t_hi = t_hi;
    w->guard = n.x + n.y + n.z + 8;
    return true;
}

/* Next piece of nonzero length: its voxel (linear index in a block of edge `bsize`)
 * and world length; false when the walk has left the block. */
inline bool clip_next(clip_walk *w, const int bsize, uint *voxel, float *piece)
{
    while (w->t < w->t_hi && w->guard-- > 0) {
        const float t0 = w->t;
        const float t1 = fmin(fmin(fmin(w->tnext.x, w->tnext.y), w->tnext.z), w->t_hi);
        const int3 cur = w->idx;
        // Step every axis whose crossing is reached: ties (edges, corners) step together.
        if (w->tnext.x <= t1) {
            w->idx.x += w->step.x;
            w->tnext.x = clip_cross(clip_exit_plane(w->idx.x, w->step.x), w->u0.x, w->du.x);
        }
        if (w->tnext.y <= t1) {
            w->idx.y += w->step.y;
            w->tnext.y = clip_cross(clip_exit_plane(w->idx.y, w->step.y), w->u0.y, w->du.y);
        }
        if (w->tnext.z <= t1) {
            w->idx.z += w->step.z;
            w->tnext.z = clip_cross(clip_exit_plane(w->idx.z, w->step.z), w->u0.z, w->du.z);
        }
        w->t = fmax(t0, t1);
        const float len = (t1 - t0) * w->len;
        const bool inside = all(cur >= (int3)(0)) && all(cur < w->n);
        if (len > 0.0f && inside) {
            *voxel = (uint)cur.x + (uint)bsize * ((uint)cur.y + (uint)bsize * (uint)cur.z);
            *piece = len;
            return true;
        }
    }
    return false;
}

#endif /* AVR_CLIP_CL */

#if defined(PLB_COUNT_STAGE) || defined(PLB_WRITE_STAGE)

/* ListOfListsBuilder's per-object function: append every piece of segment i. */
void generate(LIST_ARG_DECL USER_ARG_DECL index_type i)
{
    clip_walk w;
    const int3 n = (int3)(nx, ny, nz);
    if (!clip_begin(&w, seg + 8 * (size_t)i, (float3)(ohx, ohy, ohz), (float3)(olx, oly, olz),
                    (float3)(thx, thy, thz), (float3)(tlx, tly, tlz), h, n))
        return;
    uint voxel;
    float piece;
    while (clip_next(&w, bsize, &voxel, &piece)) {
        APPEND_voxel(voxel);
        APPEND_seg((uint)i);
        APPEND_length(piece);
    }
}

#else

/* One walk instead of the list builder's two (count, then write), for the host's
 * grouping: segment i writes its pieces into slots start[i] .. start[i + 1] - 1, whose
 * number clip_bound gave, and fills the rest with the voxel id CLIP_SLOT_EMPTY, which
 * the host's sort puts last. More pieces than slots (a bound broken by rounding) sets
 * *overflow and the host builds the lists instead. */
#define CLIP_SLOT_EMPTY 0xffffu

/* Slots for segment i: an upper bound of its pieces, 1 + the integer planes between
 * its clamped ends along each axis, plus one where an end lies within 1e-3 voxel of a
 * plane (the walk's crossings, computed from t, could fall on either side of it). */
__kernel void clip_bound(
    __global const float *seg, float ohx, float ohy, float ohz, float olx, float oly, float olz,
    float h, int nx, int ny, int nz,
    __global uint *bound,             // out: slots per segment, nseg
    const uint nseg)
{
    const size_t i = get_global_id(0);
    if (i >= nseg)
        return;
    __global const float *s = seg + 8 * i;
    const float3 p0 = (float3)(s[0], s[1], s[2]);
    const float3 p1 = (float3)(s[3], s[4], s[5]);
    const float3 oh = (float3)(ohx, ohy, ohz), ol = (float3)(olx, oly, olz);
    const float3 u0 = ((p0 - oh) - ol) / h;
    const float3 u1 = ((p1 - oh) - ol) / h;
    const float3 n = convert_float3((int3)(nx, ny, nz));
    const float3 lo_raw = fmin(u0, u1), hi_raw = fmax(u0, u1);
    const float d = 1e-3f;
    if (!(length(p1 - p0) > 0.0f) || any(hi_raw < -d) || any(lo_raw > n + d)) {
        bound[i] = 0;
        return;
    }
    const float3 lo = clamp(lo_raw, (float3)(0.0f), n), hi = clamp(hi_raw, (float3)(0.0f), n);
    const float3 flo = floor(lo), fhi = floor(hi);
    const int3 planes = convert_int3(fhi - flo);
    const int3 near = -((lo - flo) < d) - ((hi - fhi) > 1.0f - d);  // -(true) == 1 for vectors
    const int3 c = planes + near;
    bound[i] = (uint)(1 + c.x + c.y + c.z);
}

__kernel void clip_write_slots(
    __global const float *seg, float ohx, float ohy, float ohz, float olx, float oly, float olz,
    float thx, float thy, float thz, float tlx, float tly, float tlz, float h,
    int nx, int ny, int nz, int bsize,
    __global const uint *start,       // first slot of each segment, nseg + 1
    __global uint *voxel_out,         // out: voxel id per slot (CLIP_SLOT_EMPTY: none)
    __global uint *seg_out,           // out: segment per filled slot
    __global float *length_out,       // out: piece length per filled slot
    __global uint *overflow,          // out: set to 1 when a segment has more pieces than slots
    const uint nseg)
{
    const size_t i = get_global_id(0);
    if (i >= nseg)
        return;
    uint at = start[i];
    const uint end = start[i + 1];
    clip_walk w;
    const int3 n = (int3)(nx, ny, nz);
    if (clip_begin(&w, seg + 8 * i, (float3)(ohx, ohy, ohz), (float3)(olx, oly, olz),
                   (float3)(thx, thy, thz), (float3)(tlx, tly, tlz), h, n)) {
        uint voxel;
        float piece;
        while (clip_next(&w, bsize, &voxel, &piece)) {
            if (at == end) {
                overflow[0] = 1u;
                break;
            }
            voxel_out[at] = voxel;
            seg_out[at] = (uint)i;
            length_out[at] = piece;
            ++at;
        }
    }
    for (; at < end; ++at)
        voxel_out[at] = CLIP_SLOT_EMPTY;
}

/* clip_write_slots for 8 segments per work-item, in lock-step as explicit float8/int8
 * vectors: PoCL does not vectorise across work-items around the walk's data-dependent
 * loop (nor straight-line per-axis code, which the compiler's SLP pass turns into short
 * vectors first; docs/performance.md), so the lanes are written out. Per lane it is the
 * arithmetic of clip_begin and clip_next exactly (the same IEEE operations in the same
 * order, branches as selects, length() per segment as there), so the slots are the
 * scalar walk's bit for bit (tests/test_clip.py); the loop runs until every lane's walk
 * is over. 2.4x faster than clip_write_slots on the 10M dark-current blocks
 * (benchmarks/bench_clip_sort.py). */
#define CV float8
#define IV int8
#define LANES(M) M(0) M(1) M(2) M(3) M(4) M(5) M(6) M(7)

inline CV cv_cross(const CV k, const CV u0, const CV du) { return (k - u0) / du; }
inline CV cv_exit(const IV g, const IV s) { return convert_float8(s > 0 ? g + 1 : g); }

inline IV cv_start(const CV u0, const CV du, const IV s, const int n, const CV t)
{
    IV g = clamp(convert_int8(floor(u0 + t * du)), 0, n - 1);
    for (int it = 0; it < 4; ++it) {
        const IV go = (g >= 0) & (g < n) & (cv_cross(cv_exit(g, s), u0, du) <= t);
        g += go & s;
    }
    for (int it = 0; it < 4; ++it) {
        const IV gs = g - s;
        const IV go = (gs >= 0) & (gs < n) & (cv_cross(cv_exit(gs, s), u0, du) > t);
        g -= go & s;
    }
    g = clamp(g, 0, n - 1);
    return s == 0 ? clamp(convert_int8(floor(u0)), 0, n - 1) : g;
}

/* clip_bound for 8 segments per work-item as float8/int8 lanes (PoCL leaves the scalar
 * kernel's float3 code unvectorised): per lane the same IEEE operations in the same
 * order, so the same bounds (tests/test_clip.py). */
__kernel void clip_bound_x8(
    __global const float *seg, float ohx, float ohy, float ohz, float olx, float oly, float olz,
    float h, int nx, int ny, int nz,
    __global uint *bound,             // out: slots per segment, nseg
    const uint nseg)
{
    const uint base = (uint)get_global_id(0) * 8u;
    if (base >= nseg)
        return;
    CV p0x, p0y, p0z, p1x, p1y, p1z, len_all;
#define LOAD(L) {                                                                        \
        __global const float *s_ = seg + 8 * (size_t)min(base + L, nseg - 1);             \
        const float3 a_ = (float3)(s_[0], s_[1], s_[2]), b_ = (float3)(s_[3], s_[4], s_[5]); \
        p0x.s##L = a_.x; p0y.s##L = a_.y; p0z.s##L = a_.z;                                \
        p1x.s##L = b_.x; p1y.s##L = b_.y; p1z.s##L = b_.z;                                \
        len_all.s##L = length(b_ - a_); }
    LANES(LOAD)
#undef LOAD
    const float d = 1e-3f;
    IV bad = !(len_all > 0.0f);
    IV c = (IV)(1);
#define AXIS(p0, p1, ohv, olv, nv) {                                                     \
        const CV u0 = ((p0 - ohv) - olv) / h, u1 = ((p1 - ohv) - olv) / h;                \
        const float n_ = convert_float(nv);                                               \
        const CV lo_raw = fmin(u0, u1), hi_raw = fmax(u0, u1);                            \
        bad |= (hi_raw < -d) | (lo_raw > n_ + d);                                         \
        const CV lo = clamp(lo_raw, 0.0f, n_), hi = clamp(hi_raw, 0.0f, n_);              \
        const CV flo = floor(lo), fhi = floor(hi);                                        \
        c += convert_int8(fhi - flo) - ((lo - flo) < d) - ((hi - fhi) > 1.0f - d); }
    AXIS(p0x, p1x, ohx, olx, nx)
    AXIS(p0y, p1y, ohy, oly, ny)
    AXIS(p0z, p1z, ohz, olz, nz)
#undef AXIS
    const uint8 out = as_uint8(bad ? (IV)(0) : c);
#define STORE(L) if (base + L < nseg) bound[base + L] = out.s##L;
    LANES(STORE)
#undef STORE
}

__kernel void clip_write_slots_x8(
    __global const float *seg, float ohx, float ohy, float ohz, float olx, float oly, float olz,
    float thx, float thy, float thz, float tlx, float tly, float tlz, float h,
    int nx, int ny, int nz, int bsize,
    __global const uint *start, __global uint *voxel_out, __global uint *seg_out,
    __global float *length_out, __global uint *overflow, const uint nseg)
{
    const uint base = (uint)get_global_id(0) * 8u;
    if (base >= nseg)
        return;
    CV p0x, p0y, p0z, p1x, p1y, p1z, len_all;
    IV live, at, end;
    uint si[8];
#define LOAD(L) {                                                                        \
        const uint i_ = min(base + L, nseg - 1);                                          \
        si[L] = i_;                                                                       \
        __global const float *s_ = seg + 8 * (size_t)i_;                                  \
        p0x.s##L = s_[0]; p0y.s##L = s_[1]; p0z.s##L = s_[2];                             \
        p1x.s##L = s_[3]; p1y.s##L = s_[4]; p1z.s##L = s_[5];                             \
        len_all.s##L = length((float3)(s_[3], s_[4], s_[5]) - (float3)(s_[0], s_[1], s_[2])); \
        live.s##L = base + L < nseg ? -1 : 0;                                             \
        at.s##L = (int)start[i_]; end.s##L = (int)start[i_ + 1]; }
    LANES(LOAD)
#undef LOAD
    const CV u0x = ((p0x - ohx) - olx) / h, u0y = ((p0y - ohy) - oly) / h, u0z = ((p0z - ohz) - olz) / h;
    const CV u1x = ((p1x - ohx) - olx) / h, u1y = ((p1y - ohy) - oly) / h, u1z = ((p1z - ohz) - olz) / h;
    const CV dux = u1x - u0x, duy = u1y - u0y, duz = u1z - u0z;
    IV ok = len_all > 0.0f;
    CV t_lo = (CV)(0.0f), t_hi = (CV)(1.0f);
#define AXIS(p0, u0, du, ohv, olv, thv, tlv, nv) {                                       \
        const IV okk = (((p0 - ohv) - olv) >= 0.0f) & (((p0 - thv) - tlv) < 0.0f);       \
        const IV flat = du == 0.0f;                                                       \
        ok &= (IV)(nv > 0 ? -1 : 0);                                                      \
        ok &= ~flat | okk;                                                                \
        const CV ta = cv_cross((CV)(0.0f), u0, du), tb = cv_cross((CV)((float)nv), u0, du); \
        t_lo = flat ? t_lo : fmax(t_lo, fmin(ta, tb));                                    \
        t_hi = flat ? t_hi : fmin(t_hi, fmax(ta, tb)); }
    AXIS(p0x, u0x, dux, ohx, olx, thx, tlx, nx)
    AXIS(p0y, u0y, duy, ohy, oly, thy, tly, ny)
    AXIS(p0z, u0z, duz, ohz, olz, thz, tlz, nz)
#undef AXIS
    ok &= t_lo < t_hi;
    ok &= live;
    const IV sx = (dux > 0.0f) ? (IV)(1) : ((dux < 0.0f) ? (IV)(-1) : (IV)(0));
    const IV sy = (duy > 0.0f) ? (IV)(1) : ((duy < 0.0f) ? (IV)(-1) : (IV)(0));
    const IV sz = (duz > 0.0f) ? (IV)(1) : ((duz < 0.0f) ? (IV)(-1) : (IV)(0));
    IV ix = cv_start(u0x, dux, sx, max(nx, 1), t_lo);
    IV iy = cv_start(u0y, duy, sy, max(ny, 1), t_lo);
    IV iz = cv_start(u0z, duz, sz, max(nz, 1), t_lo);
    CV tnx = sx == 0 ? (CV)(INFINITY) : cv_cross(cv_exit(ix, sx), u0x, dux);
    CV tny = sy == 0 ? (CV)(INFINITY) : cv_cross(cv_exit(iy, sy), u0y, duy);
    CV tnz = sz == 0 ? (CV)(INFINITY) : cv_cross(cv_exit(iz, sz), u0z, duz);
    CV t = t_lo;
    IV guard = (IV)(nx + ny + nz + 8);
    for (;;) {
        const IV go = ok & (t < t_hi) & (guard > 0);
        if (!any(go))
            break;
        guard += go;  /* -1 where going */
        const CV t0 = t;
        const CV t1 = fmin(fmin(fmin(tnx, tny), tnz), t_hi);
        const IV cx = ix, cy = iy, cz = iz;
        IV st = go & (tnx <= t1);
        ix += st & sx;
        tnx = st ? cv_cross(cv_exit(ix, sx), u0x, dux) : tnx;
        st = go & (tny <= t1);
        iy += st & sy;
        tny = st ? cv_cross(cv_exit(iy, sy), u0y, duy) : tny;
        st = go & (tnz <= t1);
        iz += st & sz;
        tnz = st ? cv_cross(cv_exit(iz, sz), u0z, duz) : tnz;
        t = go ? fmax(t0, t1) : t;
        const CV len = (t1 - t0) * len_all;
        const IV inside = (cx >= 0) & (cy >= 0) & (cz >= 0) & (cx < nx) & (cy < ny) & (cz < nz);
        const IV emit = go & (len > 0.0f) & inside;
        if (any(emit)) {
            const IV vox = cx + bsize * (cy + bsize * cz);
#define STORE(L) if (emit.s##L) {                                                         \
                if (at.s##L == end.s##L) { overflow[0] = 1u; ok.s##L = 0; }               \
                else { voxel_out[at.s##L] = (uint)vox.s##L; seg_out[at.s##L] = si[L];     \
                       length_out[at.s##L] = len.s##L; at.s##L += 1; } }
            LANES(STORE)
#undef STORE
        }
    }
#define FILL(L) if (live.s##L) { for (int a_ = at.s##L; a_ < end.s##L; ++a_) voxel_out[a_] = CLIP_SLOT_EMPTY; }
    LANES(FILL)
#undef FILL
}

/* The walk's slots grouped by voxel, stably (each voxel's pieces in slot order, which is
 * segment order), the empty slots dropped: a counting sort in ONE work-item, for CPU
 * devices, where one thread runs a block's 10^5..10^6 slots through two passes and a
 * scan of the block's voxels (L2-resident counts) 2.3-3.4x faster than the host's
 * argsort, gathers and uploads it replaces (benchmarks/bench_clip_sort.py, the busiest
 * blocks of the 10^7 dark-current scene; numpy's version, Clipper.group_pieces with
 * serial_group=False, is the reference: the same arrays bit for bit). Writes the sorted
 * (voxel, seg, length), the CSR heads (ids of the voxels holding pieces, ascending, and
 * their offsets, m + 1 of them) and totals = (pieces, voxels). On a GPU this would be
 * serial: the device chain sorts there (pyopencl's radix sort). */
__kernel void clip_group_serial(
    __global const uint * restrict voxel,  // n slots: voxel id, or CLIP_SLOT_EMPTY
    __global const uint * restrict seg,    // n: the slot's segment index
    __global const float * restrict len,   // n: the slot's piece length
    const uint n,
    const uint nvox,                       // voxels a block (every id below it)
    __global uint * restrict count,        // nvox scratch: counts, then each voxel's next place
    __global uint * restrict voxel_out,    // out: n at most, sorted by voxel
    __global uint * restrict seg_out,      // out
    __global float * restrict len_out,     // out
    __global uint * restrict ids,          // out: nvox at most
    __global uint * restrict offsets,      // out: nvox + 1 at most
    __global uint * restrict totals)       // out: pieces kept, voxels holding them
{
    if (get_global_id(0) != 0)
        return;
    for (uint v = 0; v < nvox; ++v)
        count[v] = 0;
    for (uint i = 0; i < n; ++i) {
        const uint v = voxel[i];
        if (v < nvox)
            count[v]++;
    }
    uint at = 0, m = 0;
    for (uint v = 0; v < nvox; ++v) {
        const uint c = count[v];
        if (c) {
            ids[m] = v;
            offsets[m] = at;
            ++m;
        }
        count[v] = at;
        at += c;
    }
    offsets[m] = at;
    for (uint i = 0; i < n; ++i) {
        const uint v = voxel[i];
        if (v < nvox) {
            const uint p = count[v]++;
            voxel_out[p] = v;
            seg_out[p] = seg[i];
            len_out[p] = len[i];
        }
    }
    totals[0] = at;
    totals[1] = m;
}

/* Per-piece attributes from its segment, for pieces already sorted by voxel. */
__kernel void clip_gather(
    __global const float *seg,        // 8 words per segment (see top)
    __global const uint *piece_seg,   // segment index of each piece, n
    __global float *tangent,          // out: unit tangent (world), 3 per piece
    __global float *radius,           // out: radius (world units), n
    __global ushort *type,            // out: line type, n
    __global ushort *material,        // out: material, n
    const uint n)                     // number of pieces
{
    const size_t q = get_global_id(0);
    if (q >= n)
        return;
    __global const float *s = seg + 8 * (size_t)piece_seg[q];
    const float3 d = (float3)(s[3] - s[0], s[4] - s[1], s[5] - s[2]);
    const float3 t = d / length(d);  // nonzero: degenerate segments emit no pieces
    tangent[3 * q + 0] = t.x;
    tangent[3 * q + 1] = t.y;
    tangent[3 * q + 2] = t.z;
    radius[q] = s[6];
    const uint tm = as_uint(s[7]);
    type[q] = (ushort)(tm & 0xffffu);
    material[q] = (ushort)(tm >> 16);
}

#endif
