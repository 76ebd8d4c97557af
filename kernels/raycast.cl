/* raycast.cl: front-to-back ray casting of a premultiplied RGBA volume: one work-item per pixel
 * (avr_raycast), or 8 pixels of a row a work-item in explicit vectors (avr_raycast_x8, for CPUs).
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
 * exit are taken without looking the cell up again. The packets (avr_raycast_x8) also
 * read a bit a padded voxel (corners[], render/volume.py: corner_bits): whether the cube
 * of a sample's 8 corners holds a stored voxel of a visible type; where it does not, the
 * sample is zero and its corners are read from padded voxel 0 (empty, cached) instead.
 *
 * Camera (docs/render.md): pixel (col, row), row 0 at the top; screen offset
 * u = col + 1/2 - W/2, v = H/2 - row - 1/2; perspective: origin eye, direction
 * normalize(forward + u pix_right + v pix_up); orthographic: origin eye + u pix_right + v pix_up,
 * direction forward. All vectors are world frame; pix_right, pix_up are one pixel long (at unit
 * depth for perspective).
 *
 * Defines: AVR_VOLUME_HALF (0|1, half4 or float4 voxels), AVR_FP64 (unused). Joined with:
 * evaluate.cl (first; one program for both stages, nothing here uses its other defines).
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

/* The ray of pixel (col, row) in the region's voxel frame (unit length = one voxel edge, so t
 * counts voxel edges): origin o, unit direction d, inv = 1/d with no zero components, and the
 * span [t_near, t_far] where the trilinear field can be non-zero (half a voxel around the
 * region); empty where t_far <= t_near. Both kernels take their rays from here. */
inline void ray_setup(const int col, const int row, const int4 dims, const float4 vol_origin, const float h,
                      const float4 eye, const float4 pix_right, const float4 pix_up, const float4 forward,
                      const int ortho, const int width, const int height,
                      float3 *o_, float3 *d_, float3 *inv_, float *t_near_, float *t_far_)
{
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
    const float3 o = (ow - vol_origin.xyz) / h;
    const float3 d = dw;
    const float tiny = 1e-30f;
    const float3 dsafe = (float3)(fabs(d.x) > tiny ? d.x : tiny, fabs(d.y) > tiny ? d.y : tiny,
                                  fabs(d.z) > tiny ? d.z : tiny);
    const float3 inv = 1.0f / dsafe;
    const float3 n = (float3)((float)dims.x, (float)dims.y, (float)dims.z);
    const float2 tt = slab(o, inv, (float3)(-0.5f), n + 0.5f);
    *o_ = o;
    *d_ = d;
    *inv_ = inv;
    *t_near_ = fmax(tt.x, 0.0f);
    *t_far_ = tt.y;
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
    float3 o, d, inv;
    float t_near, t_far;
    ray_setup(col, row, dims, vol_origin, h, eye, pix_right, pix_up, forward, ortho, width, height,
              &o, &d, &inv, &t_near, &t_far);
    const int3 nb = (dims.xyz + 2 + 3) / 4;  /* bricks per axis of the padded volume */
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


/* avr_raycast for 8 rays a work-item, pixels (8 gx + j, row), j = 0..7, in lock-step over
 * explicit vectors (PoCL does not vectorise across work-items around the ray loop; the
 * scalar kernel runs one ray's branches at a time). Per lane the same samples as
 * avr_raycast's and the same arithmetic, so the same image bit for bit; every step a lane
 * either leaps (its sample is in an empty cell) or takes its sample (looking its cell up
 * each step: a sample near a face of an empty cell is zero on either side, the same
 * argument as the skipping's), its branches selects. The fetches are per lane; the lerps
 * and the compositing run across lanes, 4 lanes' RGBA a float16 (half the instructions of
 * a float4 per lane; 1.4-1.5x the kernel). Lanes past the image's right edge
 * trace its last pixel and write nothing. Brick offsets are 32-bit here: the host takes
 * avr_raycast for a padded volume of 2^31 voxels or more. */
__kernel void avr_raycast_x8(
    __global const float *vol, const int4 dims, const float4 vol_origin, const float h,
    __global const uchar *cells, const int4 cell_dims, const int cell_size, __global const uchar *corners,
    const float4 eye, const float4 pix_right, const float4 pix_up, const float4 forward, const int ortho,
    const int width, const int height, const float step, const float alpha_stop, const float4 background,
    __global float4 *image)
{
    const int gx = get_global_id(0), row = get_global_id(1);
    if (8 * gx >= width || row >= height)
        return;
    float ox[8], oy[8], oz[8], dxs[8], dys[8], dzs[8], ixs[8], iys[8], izs[8], tn[8], tf[8];
    for (int j = 0; j < 8; ++j) {
        float3 o, d, inv;
        ray_setup(min(8 * gx + j, width - 1), row, dims, vol_origin, h, eye, pix_right, pix_up, forward, ortho,
                  width, height, &o, &d, &inv, &tn[j], &tf[j]);
        ox[j] = o.x; oy[j] = o.y; oz[j] = o.z;
        dxs[j] = d.x; dys[j] = d.y; dzs[j] = d.z;
        ixs[j] = inv.x; iys[j] = inv.y; izs[j] = inv.z;
    }
    const float8 Ox = vload8(0, ox), Oy = vload8(0, oy), Oz = vload8(0, oz);
    const float8 Dx = vload8(0, dxs), Dy = vload8(0, dys), Dz = vload8(0, dzs);
    const float8 Ix = vload8(0, ixs), Iy = vload8(0, iys), Iz = vload8(0, izs);
    const float8 Tn = vload8(0, tn), Tf = vload8(0, tf);
    /* the lanes' accumulated RGBA, 4 lanes a float16 (lanes 0-3, 4-7): the lerps and the
     * compositing run across lanes, each element the scalar kernel's arithmetic */
    float16 Alo = (float16)(0.0f), Ahi = (float16)(0.0f);
    const uint16 LO = (uint16)(0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3), HI = LO + 4;
    const uint8 ALPHAS = (uint8)(3, 7, 11, 15, 19, 23, 27, 31);  /* shuffle2(lo, hi, .): the 8 w's */
    const int3 np = dims.xyz + 2;
    const int3 nb = (np + 3) / 4;
    const int sy = 64 * nb.x, sz = 64 * nb.x * nb.y;
    const float cs = (float)cell_size, inv_cs = 1.0f / cs, inv_step = 1.0f / step;
    const int8 entered = isgreater(Tf, Tn);
    int8 live = entered;  /* -1: the lane's ray goes on */
    int8 K = (int8)(0);
    while (any(live)) {
        const float8 T = Tn + (convert_float8(K) + 0.5f) * step;
        live &= islessequal(T, Tf);
        if (!any(live))
            break;
        /* a lane whose ray never entered may hold any t: its point is the origin; one that has
         * ended takes its point at t_far at most; so every fetch stays inside the volume. Not
         * masked by live, which depends on the last sample's compositing: the next step's
         * points, cells and fetches need not wait for it (1.2x a frame) */
        const float8 Tc = fmin(T, Tf);
        const float8 Px = select((float8)(0.0f), Ox + Tc * Dx, entered);
        const float8 Py = select((float8)(0.0f), Oy + Tc * Dy, entered);
        const float8 Pz = select((float8)(0.0f), Oz + Tc * Dz, entered);
        /* the sample's macro cell and its leap */
        const int8 Cx = min(convert_int8(fmax(Px * inv_cs, 0.0f)), cell_dims.x - 1);
        const int8 Cy = min(convert_int8(fmax(Py * inv_cs, 0.0f)), cell_dims.y - 1);
        const int8 Cz = min(convert_int8(fmax(Pz * inv_cs, 0.0f)), cell_dims.z - 1);
        const int8 Ci = Cx + cell_dims.x * (Cy + cell_dims.y * Cz);
        int ci[8];
        vstore8(Ci, 0, ci);
        const int8 L = (int8)(cells[ci[0]], cells[ci[1]], cells[ci[2]], cells[ci[3]],
                              cells[ci[4]], cells[ci[5]], cells[ci[6]], cells[ci[7]]);
        const int8 leaping = live & (L != 0), sampling = live & (L == 0);
        int8 Knext = K + 1;
        if (any(leaping)) {
            /* leaping lanes: the first lattice sample at or beyond their cube's exit */
            const float8 lox = convert_float8(Cx - (L - 1)) * cs, loy = convert_float8(Cy - (L - 1)) * cs,
                         loz = convert_float8(Cz - (L - 1)) * cs;
            const float8 Lf = convert_float8(2 * L - 1);
            const float8 hix = lox + Lf * cs, hiy = loy + Lf * cs, hiz = loz + Lf * cs;
            const float8 tax = (lox - Ox) * Ix, tbx = (hix - Ox) * Ix;
            const float8 tay = (loy - Oy) * Iy, tby = (hiy - Oy) * Iy;
            const float8 taz = (loz - Oz) * Iz, tbz = (hiz - Oz) * Iz;
            const float8 t_exit = fmin(fmin(fmax(tax, tbx), fmax(tay, tby)), fmax(taz, tbz));
            const float8 kn = clamp(ceil((t_exit - Tn) * inv_step - 0.5f), 0.0f, 1.0e9f);
            const int8 Kleap = max(K + 1, convert_int8(kn));
            Knext = select(Knext, Kleap, leaping);
        }
        if (any(sampling)) {
            /* sampling lanes: sample_volume's corner and fractions, per lane */
            const float8 Qx0 = Px + 0.5f, Qy0 = Py + 0.5f, Qz0 = Pz + 0.5f;
            const float8 Qx = select(Qx0, (float8)(0.0f), isless(Qx0, 0.0f));
            const float8 Qy = select(Qy0, (float8)(0.0f), isless(Qy0, 0.0f));
            const float8 Qz = select(Qz0, (float8)(0.0f), isless(Qz0, 0.0f));
            const int8 Xi = min(convert_int8(Qx), np.x - 2), Yi = min(convert_int8(Qy), np.y - 2),
                       Zi = min(convert_int8(Qz), np.z - 2);
            /* the cube of the lane's 8 corners holds a stored voxel (corners[], a bit a padded
             * voxel, x fastest); where not, its corners are read from padded voxel 0, which is
             * empty and stays in the cache: the lerps of zeros are the same zero sample as the
             * cube's own voxels give (an empty voxel is 0 exactly), so the image is the same */
            const int8 Vi = Xi + np.x * (Yi + np.y * Zi);
            int vi[8];
            vstore8(Vi >> 3, 0, vi);
            const int8 Cb = convert_int8((uchar8)(corners[vi[0]], corners[vi[1]], corners[vi[2]], corners[vi[3]],
                                                  corners[vi[4]], corners[vi[5]], corners[vi[6]], corners[vi[7]]));
            const int8 full = ((Cb >> (Vi & 7)) & 1) != 0;
            if (any(sampling & full)) {  /* else every sampling lane's sample is zero */
                const float8 Fx0 = Qx - convert_float8(Xi), Fy0 = Qy - convert_float8(Yi),
                             Fz0 = Qz - convert_float8(Zi);
                const float8 Fx = select(Fx0, (float8)(1.0f), isgreater(Fx0, 1.0f));
                const float8 Fy = select(Fy0, (float8)(1.0f), isgreater(Fy0, 1.0f));
                const float8 Fz = select(Fz0, (float8)(1.0f), isgreater(Fz0, 1.0f));
                /* the 8 corners' brick offsets per lane: the corner's, and the step to the next voxel
                 * along each axis (into the next brick after 3) */
                const int8 B000 = select((int8)(0), (Xi >> 2) * 64 + (Xi & 3) + (Yi >> 2) * sy + (Yi & 3) * 4 +
                                                        (Zi >> 2) * sz + (Zi & 3) * 16, full);
                const int8 DX = select((int8)(0), select((int8)(1), (int8)(61), (Xi & 3) == 3), full);
                const int8 DY = select((int8)(0), select((int8)(4), (int8)(sy - 12), (Yi & 3) == 3), full);
                const int8 DZ = select((int8)(0), select((int8)(16), (int8)(sz - 48), (Zi & 3) == 3), full);
                int b000[8], b100[8], b010[8], b110[8], b001[8], b101[8], b011[8], b111[8];
                const int8 B010 = B000 + DY, B001 = B000 + DZ, B011 = B001 + DY;
                vstore8(B000, 0, b000); vstore8(B000 + DX, 0, b100);
                vstore8(B010, 0, b010); vstore8(B010 + DX, 0, b110);
                vstore8(B001, 0, b001); vstore8(B001 + DX, 0, b101);
                vstore8(B011, 0, b011); vstore8(B011 + DX, 0, b111);
                /* each corner of 4 lanes one float16 (the fetches are per lane; the lerps are not) */
#define QUAD(b, o) (float16)(VOXEL((uint)(b)[o]), VOXEL((uint)(b)[o + 1]), VOXEL((uint)(b)[o + 2]), VOXEL((uint)(b)[o + 3]))
#define TRILINEAR(o, W)                                                                                        \
    mix(mix(mix(QUAD(b000, o), QUAD(b100, o), shuffle(Fx, W)), mix(QUAD(b010, o), QUAD(b110, o), shuffle(Fx, W)), \
            shuffle(Fy, W)),                                                                                   \
        mix(mix(QUAD(b001, o), QUAD(b101, o), shuffle(Fx, W)), mix(QUAD(b011, o), QUAD(b111, o), shuffle(Fx, W)), \
            shuffle(Fy, W)),                                                                                   \
        shuffle(Fz, W))
                const float16 Slo = TRILINEAR(0, LO), Shi = TRILINEAR(4, HI);
#undef TRILINEAR
#undef QUAD
                const int8 take = sampling & isgreater(shuffle2(Slo, Shi, ALPHAS), 0.0f);
                /* already corrected for the step (evaluate.cl): plain "over" */
                const float16 Nlo = Alo + (1.0f - shuffle(Alo, LO * 4 + 3)) * Slo;
                const float16 Nhi = Ahi + (1.0f - shuffle(Ahi, LO * 4 + 3)) * Shi;
                Alo = select(Alo, Nlo, shuffle(take, LO) != 0);
                Ahi = select(Ahi, Nhi, shuffle(take, HI) != 0);
                live &= ~(take & isgreater(shuffle2(Alo, Ahi, ALPHAS), alpha_stop));
            }
        }
        K = Knext;
    }
    float accs[32];
    vstore16(Alo, 0, accs);
    vstore16(Ahi, 1, accs);
    for (int j = 0; j < 8; ++j) {
        const int col = 8 * gx + j;
        const float4 acc = vload4(j, accs);
        if (col < width)
            image[(size_t)row * (size_t)width + (size_t)col] = acc + (1.0f - acc.w) * background;
    }
}
