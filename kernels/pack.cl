/* pack.cl: the lighting kernels' segment layouts, made on the device from the clipper's output.
 *
 * The clipper (clip.cl, avrcl/voxelize/clip.py Clipper.clip_device) leaves per piece a float32
 * tangent (3 words), float32 length and radius (world units) and a ushort material on
 * the device. These kernels turn them into what the lighting kernels read, with the
 * same arithmetic as the host packers they replace (avrcl/voxelize/fh_kernel.py
 * FunkHeckeKernel.run, avrcl/voxelize/light_kernel.py LightKernel.pack), so that nothing goes
 * to the host and back between clipping and lighting:
 *
 *   pack_funk_hecke: (4, stride) SoA rows x, y, z (unit tangent), w = 2 r l in `real`,
 *     zero past the last piece up to `stride`, and ushort material rows through a
 *     remap table (by-material rows: material -> row of the present materials; by
 *     channel: identity). Tangents within 4 eps of unit length (in `real`) are kept
 *     as they are, others renormalised (in double under AVR_PACK_FP64).
 *   pack_light: (n) real4 (unit tangent, w = 2 r l), every tangent normalised (in
 *     double under AVR_PACK_FP64, as the host does in float64; zero stays zero), and
 *     a copy of the materials in which an out-of-range index reads as 0.
 *
 * w = 2 r l: r * l is one rounding in `real` (exact in double: two float32 factors),
 * doubling is exact, so w matches the host packers bit for bit in every variant.
 *
 * Flags (one uint, atomic_or; the host reads it with the results): PACK_INVALID, a
 * piece the host packer would refuse (w not finite or < 0, a renormalised tangent not
 * finite, a zero tangent with w > 0, a material outside the scene's); PACK_THICK, a
 * piece with w * inv_coverage > a_max (the Funk-Hecke kernel's own rounding of its
 * coverage a: it leaves their optical depth to the host); PACK_ABSENT, a valid
 * material missing from the present-material table the host gave.
 *
 * Defines: AVR_FP64 (0|1, the output type `real`, see avrmath.cl), AVR_PACK_FP64
 * (0|1: normalise in double; needs cl_khr_fp64; must be 1 when AVR_FP64 is).
 * Joined with: avrmath.cl (first).
 */

#ifndef AVR_PACK_FP64
#error "pack.cl needs AVR_PACK_FP64"
#endif
#if AVR_FP64 && !AVR_PACK_FP64
#error "a float64 output needs AVR_PACK_FP64=1"
#endif
#if AVR_PACK_FP64 && !AVR_FP64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#endif

/* The host's numpy does no fused multiply-adds: neither may we. */
#pragma OPENCL FP_CONTRACT OFF

#if AVR_PACK_FP64
typedef double preal;  /* the type tangents are normalised in */
#else
typedef float preal;
#endif
#if AVR_FP64
#define PACK_EPS DBL_EPSILON
#else
#define PACK_EPS FLT_EPSILON
#endif

#define PACK_INVALID 1u
#define PACK_THICK 2u
#define PACK_ABSENT 4u
#define PACK_NO_ROW 0xffffu

/* x, y, z divided by sqrt((x^2 + y^2) + z^2) in preal (numpy's norm: the same sum
 * order); a zero vector stays zero. Returns the norm. */
inline preal pack_normalise(const float tx, const float ty, const float tz, preal *x, preal *y, preal *z)
{
    const preal px = (preal)tx, py = (preal)ty, pz = (preal)tz;
    const preal nrm = sqrt((px * px + py * py) + pz * pz);
    const preal d = nrm > (preal)0 ? nrm : (preal)1;
    *x = px / d;
    *y = py / d;
    *z = pz / d;
    return nrm;
}

__kernel void pack_funk_hecke(
    const uint n,                     // pieces
    const uint stride,                // row length of seg and tmat, >= n + vector width
    __global const float *tangent,    // (n, 3) tangent of each piece (world), about unit
    __global const float *length,     // (n) piece length (world units)
    __global const float *radius,     // (n) radius (world units)
    __global const ushort *material,  // (n) material index into the scene's materials
    __global const ushort *remap,     // (nmat) row of each material, PACK_NO_ROW if absent
    const uint nmat,                  // materials of the scene
    const real inv_coverage,          // 1 / (1.5 h^2), world units^-2
    const real a_max,                 // the Funk-Hecke kernel's largest coverage
    __global real *seg,               // out: (4, stride) rows x, y, z, w = 2 r l
    __global ushort *tmat,            // out: (stride) material row of each piece
    __global uint *flags)             // in/out: PACK_* bits, or-ed
{
    const uint q = get_global_id(0);
    if (q >= stride)
        return;
    if (q >= n) {  // padding the kernel's lanes read past the last piece: zeros
        seg[q] = (real)0;
        seg[stride + q] = (real)0;
        seg[2 * (size_t)stride + q] = (real)0;
        seg[3 * (size_t)stride + q] = (real)0;
        tmat[q] = 0;
        return;
    }
    uint bad = 0;
    const real w = (real)2 * ((real)radius[q] * (real)length[q]);
    if (!(isfinite(w) && w >= (real)0))
        bad |= PACK_INVALID;
    else if (w * inv_coverage > a_max)
        bad |= PACK_THICK;

    const float tx = tangent[3 * (size_t)q], ty = tangent[3 * (size_t)q + 1], tz = tangent[3 * (size_t)q + 2];
    real x = (real)tx, y = (real)ty, z = (real)tz;
    const real sq = (x * x + y * y) + z * z;  // in `real`, as the host's einsum
    if (!(fabs(sq - (real)1) <= (real)4 * PACK_EPS)) {
        preal nx, ny, nz;
        const preal nrm = pack_normalise(tx, ty, tz, &nx, &ny, &nz);
        if (!(isfinite(tx) && isfinite(ty) && isfinite(tz)) || (nrm == (preal)0 && w > (real)0))
            bad |= PACK_INVALID;
        x = (real)nx;
        y = (real)ny;
        z = (real)nz;
    }
    const ushort m = material[q];
    ushort row = 0;
    if (m >= nmat) {
        bad |= PACK_INVALID;
    } else {
        row = remap[m];
        if (row == PACK_NO_ROW) {
            bad |= PACK_ABSENT;
            row = 0;
        }
    }
    seg[q] = x;
    seg[stride + q] = y;
    seg[2 * (size_t)stride + q] = z;
    seg[3 * (size_t)stride + q] = w;
    tmat[q] = row;
    if (bad)
        atomic_or(flags, bad);
}

__kernel void pack_light(
    const uint n,                     // pieces
    __global const float *tangent,    // (n, 3) tangent of each piece (world), any length
    __global const float *length,     // (n) piece length (world units)
    __global const float *radius,     // (n) radius (world units)
    __global const ushort *material,  // (n) material index into the scene's materials
    const uint nmat,                  // materials of the scene
    __global real4 *seg,              // out: (n) unit tangent xyz, w = 2 r l
    __global ushort *mat_out,         // out: (n) material, 0 where out of range
    __global uint *flags)             // in/out: PACK_INVALID where a material is out of range
{
    const uint q = get_global_id(0);
    if (q >= n)
        return;
    preal x, y, z;
    pack_normalise(tangent[3 * (size_t)q], tangent[3 * (size_t)q + 1], tangent[3 * (size_t)q + 2], &x, &y, &z);
    const preal w = (preal)2 * ((preal)radius[q] * (preal)length[q]);
    seg[q] = (real4)((real)x, (real)y, (real)z, (real)w);
    const ushort m = material[q];
    mat_out[q] = m < nmat ? m : (ushort)0;
    if (m >= nmat)
        atomic_or(flags, PACK_INVALID);
}
