// tubes.cl -- ground truth for AVR: line segments as opaque cylinders, supersampled.
//
// Computes, per pixel, TUBE_SS x TUBE_SS subsample rays through the points
// (col + (i + 1/2)/TUBE_SS, row + (j + 1/2)/TUBE_SS) of continuous pixel coordinates
// (avrcl/core/camera.py), intersects each exactly with the segments binned to the pixel's
// screen tile, keeps the nearest hit, shades it with OpenGL Phong at the hit point
// and averages the subsamples: premultiplied RGBA over a premultiplied background,
// plus the pixel's coverage (hit fraction).
//
// Geometry: a segment is the OUTER LATERAL SURFACE of a finite cylinder (axis centre c,
// unit axis T, half length hl, radius r), no caps, as in the AVR model (docs/reference.md):
// a ray counts as a hit only where it enters the infinite cylinder at |axial offset| <= hl
// and t > 0. Its projected area is then exactly 2 r l |V_p| (orthographic), AVR's area.
//
// Acceleration (host side, avrcl/analysis/reference.py): segments are sorted by a lower bound of
// their depth (zmin); each TUBE_TILE x TUBE_TILE pixel tile has the list of segments whose
// conservative 2D footprint (capsule: projected ends c0, c1, radius R in pixels) can reach
// it, in zmin order. A pixel stops reading its list once every subsample has a hit nearer
// than the next segment's zmin (ray t >= depth for every camera, so no later hit can win).
//
// Constants (-D):
//   TUBE_SS    subsamples per pixel edge (N of the N x N supersampling), >= 1
//   TUBE_TILE  tile edge in pixels; the work-group is TUBE_TILE x TUBE_TILE
// Joined with: nothing.

#ifndef TUBE_SS
#error "define TUBE_SS"
#endif
#ifndef TUBE_TILE
#error "define TUBE_TILE"
#endif
#define SS2 (TUBE_SS * TUBE_SS)

// Entering hit of the ray (origin o, unit direction d) with the outer lateral surface.
// mo = c - o (axis centre relative to the ray origin). Returns the ray parameter t > 0,
// or INFINITY for a miss; *nrm gets the outward unit normal at the hit.
// Written around the ray point nearest the axis centre, so that no quantity is of the
// size of the eye distance squared (the textbook quadratic b^2 - ac cancels
// catastrophically in float32 when r << |c - o|).
inline float cyl_hit(const float3 mo, const float3 d, const float3 T, const float hl,
                     const float r, float3 *nrm)
{
    const float t0 = dot(mo, d);
    const float3 w = t0 * d - mo;          // nearest ray point to c, minus c
    const float dT = dot(d, T);
    const float wT = dot(w, T);
    const float3 dp = d - dT * T;          // parts perpendicular to the axis
    const float3 wp = w - wT * T;
    const float a = dot(dp, dp);           // sin^2(ray, axis)
    if (!(a > 1e-12f))
        return INFINITY;                   // along the axis: would hit caps only
    const float tc = -dot(wp, dp) / a;     // closest approach to the axis (from t0)
    const float3 q = wp + tc * dp;         // perpendicular offset there
    const float r2 = r * r;
    const float h2 = dot(q, q);
    if (!(h2 < r2))
        return INFINITY;
    const float dt = sqrt((r2 - h2) / a);
    const float tl = tc - dt;              // entering (front) intersection
    const float t = t0 + tl;
    if (fabs(wT + tl * dT) > hl || !(t > 0.0f))
        return INFINITY;
    *nrm = normalize(q - dt * dp);         // = perpendicular offset of the hit, length r
    return t;
}

// Ray of the continuous pixel point (px, py): origin offset from the eye and direction.
inline void pixel_ray(const float px, const float py, const float4 cam_right,
                      const float4 cam_up, const float4 cam_fwd, const float half_w,
                      const float half_h, float3 *off, float3 *d)
{
    const float3 o = (px - half_w) * cam_right.xyz + (half_h - py) * cam_up.xyz;
    if (cam_fwd.w > 0.5f) {                // orthographic: parallel rays from the eye plane
        *off = o;
        *d = cam_fwd.xyz;
    } else {
        *off = (float3)(0.0f);
        *d = normalize(cam_fwd.xyz + o);
    }
}

// Squared distance of point p to the 2D segment [c0, c0 + e].
inline float seg2_dist2(const float2 p, const float2 c0, const float2 e)
{
    const float ee = dot(e, e);
    const float2 pc = p - c0;
    const float s = ee > 0.0f ? clamp(dot(pc, e) / ee, 0.0f, 1.0f) : 0.0f;
    const float2 dd = pc - s * e;
    return dot(dd, dd);
}

// OpenGL Phong at a surface point with outward normal n seen from V (towards the eye).
inline float3 phong(const float3 n, const float3 V, const int m,
                    __global const float4 *mats, __global const float4 *lights,
                    const int n_lights)
{
    const float4 amb = mats[4 * m + 0];    // A_m * sum of ambient light colours
    const float4 dif = mats[4 * m + 1];
    const float4 spe = mats[4 * m + 2];
    const float k = mats[4 * m + 3].x;
    float3 c = amb.xyz;
    // Eye frame of V (avrcl/core/scene.py eye_frame), for lights given in the eye frame.
    const float3 U = fabs(V.z) > 0.999f ? (float3)(0.0f, 1.0f, 0.0f) : (float3)(0.0f, 0.0f, 1.0f);
    const float3 xe = normalize(cross(U, V));
    const float3 ye = cross(V, xe);
    for (int l = 0; l < n_lights; ++l) {
        const float4 ld = lights[2 * l + 0];   // direction (towards the light), w: 1 eye frame
        const float3 C = lights[2 * l + 1].xyz;
        const float3 L = ld.w > 0.5f ? ld.x * xe + ld.y * ye + ld.z * V : ld.xyz;
        const float ndl = dot(L, n);
        if (ndl > 0.0f) {                      // OpenGL: specular only where lit
            const float3 H = normalize(L + V);
            const float hn = fmax(dot(H, n), 0.0f);
            c += C * (dif.xyz * ndl + spe.xyz * pow(hn, k));
        }
    }
    return c;
}

__kernel void tubes(
    __global const float4 *seg_box,   // per segment (zmin order): c0.xy, c1.xy, continuous pixel coords
    __global const float2 *seg_rz,    // per segment: 2D footprint radius R (pixels), zmin (depth lower bound)
    __global const float4 *seg_c,     // per segment: axis centre - eye (world), half length hl
    __global const float4 *seg_t,     // per segment: unit axis T (world), radius r
    __global const int *seg_mat,      // per segment: material index
    __global const int *tile_start,   // band tile b's entries are tile_seg[tile_start[b] .. tile_start[b+1])
    __global const int *tile_seg,     // segment index of each entry, zmin order within a tile
    __global const float4 *mats,      // 4 per material: ambient term, diffuse, specular, (shininess, -, -, -)
    __global const float4 *lights,    // 2 per directional light: (direction, 1 if eye frame), (colour, -)
    const int n_lights,               // directional lights
    const float4 cam_right,           // screen right times the pixel pitch (world)
    const float4 cam_up,              // screen up times the pixel pitch (world)
    const float4 cam_fwd,             // forward (unit, world); w: 1 orthographic, 0 perspective
    const int width,                  // image size, pixels
    const int height,
    const int row0,                   // first image row of this band (a multiple of TUBE_TILE)
    const int tiles_x,                // tiles per image row
    const float4 background,          // premultiplied RGBA behind the tubes
    __global float4 *image,           // (height, width) premultiplied RGBA, row 0 at the top
    __global float *coverage)         // (height, width) fraction of subsamples that hit a tube
{
    const int col = get_global_id(0);
    const int brow = get_global_id(1);
    const int row = row0 + brow;
    if (col >= width || row >= height)
        return;
    const int tile = (brow / TUBE_TILE) * tiles_x + col / TUBE_TILE;
    const float half_w = 0.5f * (float)width, half_h = 0.5f * (float)height;
    const float inv = 1.0f / (float)TUBE_SS;

    float tb[SS2];
    int sb[SS2];
    for (int k = 0; k < SS2; ++k) {
        tb[k] = INFINITY;
        sb[k] = -1;
    }
    float tmax = INFINITY;                  // farthest best hit over the subsamples
    const float2 pc = (float2)((float)col + 0.5f, (float)row + 0.5f);
    const int e1 = tile_start[tile + 1];
    for (int e = tile_start[tile]; e < e1; ++e) {
        const int s = tile_seg[e];
        const float2 rz = seg_rz[s];
        if (rz.y >= tmax)
            break;                          // every later segment is farther
        const float4 b = seg_box[s];
        const float2 c0 = b.xy, ev = b.zw - b.xy;
        const float lim = rz.x + 0.70710678f;   // footprint grown by the pixel's half diagonal
        if (seg2_dist2(pc, c0, ev) > lim * lim)
            continue;
        const float4 sc = seg_c[s], st = seg_t[s];
        const float R2 = rz.x * rz.x;
        int changed = 0;
        for (int j = 0; j < TUBE_SS; ++j) {
            for (int i = 0; i < TUBE_SS; ++i) {
                const float2 p = (float2)((float)col + ((float)i + 0.5f) * inv,
                                          (float)row + ((float)j + 0.5f) * inv);
                if (seg2_dist2(p, c0, ev) > R2)
                    continue;
                float3 off, d, n;
                pixel_ray(p.x, p.y, cam_right, cam_up, cam_fwd, half_w, half_h, &off, &d);
                const float t = cyl_hit(sc.xyz - off, d, st.xyz, sc.w, st.w, &n);
                const int k = j * TUBE_SS + i;
                if (t < tb[k]) {
                    tb[k] = t;
                    sb[k] = s;
                    changed = 1;
                }
            }
        }
        if (changed) {
            float m = 0.0f;
            for (int k = 0; k < SS2; ++k)
                m = fmax(m, tb[k]);         // a subsample without a hit keeps it INFINITY
            tmax = m;
        }
    }

    float3 acc = (float3)(0.0f);
    int hits = 0;
    for (int j = 0; j < TUBE_SS; ++j) {
        for (int i = 0; i < TUBE_SS; ++i) {
            const int s = sb[j * TUBE_SS + i];
            if (s < 0)
                continue;
            float3 off, d, n;
            pixel_ray((float)col + ((float)i + 0.5f) * inv, (float)row + ((float)j + 0.5f) * inv,
                      cam_right, cam_up, cam_fwd, half_w, half_h, &off, &d);
            const float4 sc = seg_c[s], st = seg_t[s];
            const float t = cyl_hit(sc.xyz - off, d, st.xyz, sc.w, st.w, &n);
            if (!(t < INFINITY))
                continue;                   // cannot happen: the same arithmetic hit before
            acc += phong(n, -d, seg_mat[s], mats, lights, n_lights);   // V = -d at every hit
            ++hits;
        }
    }
    const float cov = (float)hits / (float)SS2;
    const size_t at = (size_t)row * (size_t)width + (size_t)col;
    image[at] = (float4)(acc / (float)SS2, cov) + (1.0f - cov) * background;
    coverage[at] = cov;
}

// Test kernel: cyl_hit for n independent (ray, cylinder) pairs.
__kernel void tube_hit(
    __global const float4 *ray_o,     // ray origin (world), -
    __global const float4 *ray_d,     // unit ray direction, -
    __global const float4 *seg_c,     // axis centre (world), half length
    __global const float4 *seg_t,     // unit axis, radius
    __global float4 *out,             // outward normal at the hit, t (INFINITY: miss)
    const int n)                      // pairs
{
    const int g = get_global_id(0);
    if (g >= n)
        return;
    float3 nrm = (float3)(0.0f);
    const float4 c = seg_c[g], t = seg_t[g];
    const float th = cyl_hit(c.xyz - ray_o[g].xyz, ray_d[g].xyz, t.xyz, c.w, t.w, &nrm);
    out[g] = (float4)(nrm, th);
}
