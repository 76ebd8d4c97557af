/* raycast.cl: front-to-back ray casting of a premultiplied RGBA volume, one work-item per pixel.
 *
 * The volume is the output of evaluate.cl: region voxel (i, j, k), stored at padded voxel
 * (i+1, j+1, k+1) in 4^3 bricks (for cache locality along any ray direction), holds
 * opacity-weighted colour and opacity
 * (r a, g a, b a, a), with a already corrected for one ray step (evaluate.cl), and the
 * one-voxel border is empty. Samples are trilinear in premultiplied RGBA (opacity-weighted
 * interpolation, Wittenbrink et al. 1998; never bare colour), taken at
 * t = t_near + (k + 1/2) * step along the ray (voxel units) and composited front to back; the
 * ray stops once its opacity exceeds alpha_stop. Outside the
 * region the volume is empty (transparent). Empty macro cells (cell_size^3 voxels whose
 * trilinear footprint, the cell plus a one-voxel apron, holds no non-empty voxel) are skipped
 * on the same sample lattice, so skipping changes no sample that could be non-zero: a
 * sample point within half a voxel of an empty cell reads only zero voxels, so where
 * rounding puts a sample near a face on either side does not matter. cells[] holds, per
 * macro cell, 0 where it is occupied, else its leap d >= 1 (render/volume.py:
 * leap_distances): every cell within d - 1 of it is empty, so the ray leaves that cube of
 * 2 d - 1 cells in one step (space leaping). In an occupied cell the samples up to its
 * exit are taken without looking the cell up again.
 *
 * Camera (docs/render.md): pixel (col, row), row 0 at the top; screen offset
 * u = col + 1/2 - W/2, v = H/2 - row - 1/2; perspective: origin eye, direction
 * normalize(forward + u pix_right + v pix_up); orthographic: origin eye + u pix_right + v pix_up,
 * direction forward. All vectors are world frame; pix_right, pix_up are one pixel long (at unit
 * depth for perspective).
 *
 * Defines: AVR_VOLUME_HALF (0|1, half4 or float4 voxels), AVR_FP64 (unused). Joined with: nothing.
 */

/* 4^3 bricks, bricks x fastest, voxels within a brick x fastest; nb = bricks per axis. */
#define BRICK_X(x) ((size_t)((x) >> 2) * 64 + (size_t)((x) & 3))
#define BRICK_Y(y, nb) ((size_t)((y) >> 2) * 64 * (size_t)(nb).x + (size_t)((y) & 3) * 4)
#define BRICK_Z(z, nb) ((size_t)((z) >> 2) * 64 * (size_t)(nb).x * (size_t)(nb).y + (size_t)((z) & 3) * 16)

#if AVR_VOLUME_HALF
#define VOXEL(idx) vload_half4((idx), (__global const half *)vol)
#else
#define VOXEL(idx) vload4((idx), vol)
#endif

/* Trilinear sample at region voxel-frame point p (voxel i's centre is at i + 1/2). The volume
 * is padded by one empty voxel on every side and stored in 4^3 bricks (brick.h in
 * evaluate.cl's words: padded voxel (x, y, z) at bx(x) + by(y) + bz(z), each axis' part separate),
 * so no fetch needs a bounds test: p is clamped to the padded box, where the field is zero. */
__attribute__((always_inline)) inline float4 sample_volume(__global const float *vol, const float3 p,
                                                          const int3 np, const int3 nb)
{
    /* The corner floor(q) clamped to [0, np - 2] and the fraction q - corner clamped to [0, 1],
     * as integer min and selects: q >= 0 makes truncation a floor, and the selects are one
     * instruction where floor, clamp and fmin are PoCL's NaN-aware sequences (p is finite). */
    const float3 q0 = p + 0.5f; /* p - 1/2 in padded coordinates (+1) */
    const float3 q = select(q0, (float3)(0.0f), isless(q0, 0.0f));
    const int3 i0 = min(convert_int3(q), np - 2), i1 = i0 + 1;
    const float3 f0 = q - convert_float3(i0);
    const float3 f = select(f0, (float3)(1.0f), isgreater(f0, 1.0f));
    const size_t x0 = BRICK_X(i0.x), x1 = BRICK_X(i1.x);
    const size_t y0 = BRICK_Y(i0.y, nb), y1 = BRICK_Y(i1.y, nb);
    const size_t z0 = BRICK_Z(i0.z, nb), z1 = BRICK_Z(i1.z, nb);
    const float4 c00 = mix(VOXEL(x0 + y0 + z0), VOXEL(x1 + y0 + z0), f.x);
    const float4 c10 = mix(VOXEL(x0 + y1 + z0), VOXEL(x1 + y1 + z0), f.x);
    const float4 c01 = mix(VOXEL(x0 + y0 + z1), VOXEL(x1 + y0 + z1), f.x);
    const float4 c11 = mix(VOXEL(x0 + y1 + z1), VOXEL(x1 + y1 + z1), f.x);
    return mix(mix(c00, c10, f.y), mix(c01, c11, f.y), f.z);
}

/* Ray/box slab test; inv = 1/direction with no zero components. Returns (t_enter, t_exit). */
inline float2 slab(const float3 o, const float3 inv, const float3 lo, const float3 hi)
{
    const float3 ta = (lo - o) * inv, tb = (hi - o) * inv;
    const float3 tmin = fmin(ta, tb), tmax = fmax(ta, tb);
    return (float2)(fmax(fmax(tmin.x, tmin.y), tmin.z), fmin(fmin(tmax.x, tmax.y), tmax.z));
}

__kernel void avr_raycast(
    __global const float *vol,        // padded region volume, premultiplied RGBA (float4 or half4)
    const int4 dims,                  // region voxels (nx, ny, nz, unused), without the padding
    const float4 vol_origin,          // world position of the region's low corner
    const float h,                    // voxel edge, world units
    __global const uchar *cells,      // macro cells, x fastest: 0 = occupied, else its leap
    const int4 cell_dims,             // macro cells per axis (cx, cy, cz, unused)
    const int cell_size,              // voxels per macro-cell edge
    const float4 eye,                 // world eye position
    const float4 pix_right,           // one pixel along screen right (world)
    const float4 pix_up,              // one pixel along screen up (world)
    const float4 forward,             // unit view direction (world)
    const int ortho,                  // 1: orthographic camera
    const int width,                  // image width, pixels
    const int height,                 // image height, pixels
    const float step,                 // sample spacing, voxel edges
    const float alpha_stop,           // early ray termination threshold on accumulated opacity
    const float4 background,          // premultiplied RGBA behind the volume
    __global float4 *image)           // width*height premultiplied RGBA, row 0 at the top
{
    const int col = get_global_id(0), row = get_global_id(1);
    if (col >= width || row >= height)
        return;
    const float u = (float)col + 0.5f - 0.5f * (float)width;
    const float v = 0.5f * (float)height - (float)row - 0.5f;
    float3 ow, dw;
    if (ortho) {
        ow = eye.xyz + u * pix_right.xyz + v * pix_up.xyz;
        dw = forward.xyz;
    } else {
        ow = eye.xyz;
        dw = normalize(forward.xyz + u * pix_right.xyz + v * pix_up.xyz);
    }
    /* Voxel frame: unit length there is one voxel edge, so t counts voxel edges. */
    const float3 o = (ow - vol_origin.xyz) / h;
    const float3 d = dw;
    const float tiny = 1e-30f;
    const float3 dsafe = (float3)(fabs(d.x) > tiny ? d.x : tiny, fabs(d.y) > tiny ? d.y : tiny,
                                  fabs(d.z) > tiny ? d.z : tiny);
    const float3 inv = 1.0f / dsafe;
    const float3 n = (float3)((float)dims.x, (float)dims.y, (float)dims.z);
    const int3 nb = (dims.xyz + 2 + 3) / 4;  /* bricks per axis of the padded volume */
    /* The trilinear field is non-zero only within half a voxel of the region. */
    const float2 tt = slab(o, inv, (float3)(-0.5f), n + 0.5f);
    const float t_near = fmax(tt.x, 0.0f), t_far = tt.y;
    float4 acc = (float4)(0.0f);
    if (t_far > t_near) {
        const float cs = (float)cell_size, inv_cs = 1.0f / cs, inv_step = 1.0f / step;
        int k = 0;
        for (;;) {
            float t = t_near + ((float)k + 0.5f) * step;
            if (t > t_far)
                break;
            const float3 p = o + t * d;
            const int3 c = min(convert_int3(fmax(p * inv_cs, 0.0f)), cell_dims.xyz - 1);
            const int leap = cells[c.x + cell_dims.x * (c.y + cell_dims.y * c.z)];
            if (leap) {
                /* the cube of 2 leap - 1 empty cells around c: the first lattice sample at
                 * or beyond its exit, clamped before the int cast */
                const float3 clo = convert_float3(c - (leap - 1)) * cs;
                const float t_exit = slab(o, inv, clo, clo + (float)(2 * leap - 1) * cs).y;
                const float kn = clamp(ceil((t_exit - t_near) * inv_step - 0.5f), 0.0f, 1.0e9f);
                k = max(k + 1, (int)kn);
                continue;
            }
            const float3 clo = convert_float3(c) * cs;
            const float t_end = fmin(slab(o, inv, clo, clo + cs).y, t_far);
            int opaque = 0;
            do { /* at least one sample, so that every pass moves on */
                const float4 s = sample_volume(vol, o + t * d, dims.xyz + 2, nb);
                if (s.w > 0.0f) {
                    /* already corrected for the step (evaluate.cl): plain "over" */
                    acc += (1.0f - acc.w) * s;
                    if (acc.w > alpha_stop) {
                        opaque = 1;
                        break;
                    }
                }
                ++k;
                t = t_near + ((float)k + 0.5f) * step;
            } while (t <= t_end);
            if (opaque)
                break;
        }
    }
    image[(size_t)row * (size_t)width + (size_t)col] = acc + (1.0f - acc.w) * background;
}
