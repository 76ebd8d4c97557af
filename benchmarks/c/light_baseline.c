/* light_baseline.c: the arithmetic of kernels/light.cl (world lights and headlights),
 * written as a plain C loop for gcc -O3 -march=native -fopenmp: the yardstick that
 * benchmarks/bench_light.py compares the OpenCL kernel with.
 *
 * Same forms, same home-made maths (avrmath.cl), same two-level Kahan summation; the loop
 * over view directions is innermost (`omp simd`), voxels are spread over threads.
 * Compile-time flags mirror the kernel's: -DREAL_DOUBLE, -DCHANNELS=1|3, -DAMBIENT,
 * -DDIFFUSE, -DSPECULAR (0|1), -DN_WORLD, -DN_HEAD.
 *
 * Usage: light_baseline INPUT OUTPUT REPEATS. INPUT (raw, little-endian):
 *   int32 nvox, nseg, nsp, nmat, table_size; real table_scale, inv_coverage;
 *   uint32 offsets[nvox+1]; real seg[nseg][4]; uint16 mat[nseg];
 *   real views[3][nsp]; real world_dir[N_WORLD][4]; real rgb[N_WORLD+1][4];
 *   real materials[nmat][16]; real table[ntab*table_size][2] (rest of the file).
 * OUTPUT: real out[nvox][CHANNELS+2][nsp]. Prints one JSON line of timings (seconds).
 */
#include <math.h>
#include <omp.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#ifdef REAL_DOUBLE
typedef double real;
typedef int64_t ireal;
#define DEGEN 1.4210854715202004e-14
#else
typedef float real;
typedef int32_t ireal;
#define DEGEN 7.62939453125e-06f
#endif
/* float versions for float: C's sqrt/fabs are double and would mix types */
#ifdef REAL_DOUBLE
#define R_SQRT sqrt
#define R_FABS fabs
#else
#define R_SQRT sqrtf
#define R_FABS fabsf
#endif
/* max/min as compare-and-select (as the kernel): fmaxf/fminf's NaN rules stop gcc's
 * vectoriser, and no NaN reaches them here. */
static inline real R_FMAX(real a, real b) { return a > b ? a : b; }
static inline real R_FMIN(real a, real b) { return a < b ? a : b; }
#define NCH (CHANNELS + 2)
#define BLOCK 64
/* s + x with Kahan's running correction c (the sum is s - c), as light.cl's AVR_KAHAN_ADD;
 * built without -ffast-math, so gcc keeps the order. */
#define KAHAN(s, c, x) { const real y_ = (x) - (c); const real t_ = (s) + y_; (c) = (t_ - (s)) - y_; (s) = t_; }
#define PI 3.14159265358979323846
#define MAXCOV 0.999999940395355224609375

static inline ireal as_i(real x) { ireal i; memcpy(&i, &x, sizeof i); return i; }
static inline real as_r(ireal i) { real x; memcpy(&x, &i, sizeof x); return x; }

#pragma omp declare simd
static inline real r_exp(real x)
{
#ifdef REAL_DOUBLE
    const double magic = 6755399441055744.0;
    x = R_FMIN(R_FMAX(x, -708.0), 709.0);
    double t = x * 1.4426950408889634074 + magic, n = t - magic;
    int64_t ni = as_i(t) - as_i(magic);
    double r = x - n * 6.93145751953125E-1; r = r - n * 1.42860682030941723212E-6;
    double p = 1.0 / 6227020800.0;
    p = p * r + 1.0 / 479001600.0; p = p * r + 1.0 / 39916800.0; p = p * r + 1.0 / 3628800.0;
    p = p * r + 1.0 / 362880.0; p = p * r + 1.0 / 40320.0; p = p * r + 1.0 / 5040.0;
    p = p * r + 1.0 / 720.0; p = p * r + 1.0 / 120.0; p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0; p = p * r + 0.5; p = p * r * r + r + 1.0;
    return p * as_r((ni + 1023) << 52);
#else
    const float magic = 12582912.0f;
    x = R_FMIN(R_FMAX(x, -87.0f), 88.0f);
    float t = x * 1.44269504088896341f + magic, n = t - magic;
    int32_t ni = as_i(t) - as_i(magic);
    float r = x - n * 0.693359375f; r = r - n * -2.12194440e-4f;
    float p = 1.9875691500E-4f;
    p = p * r + 1.3981999507E-3f; p = p * r + 8.3334519073E-3f; p = p * r + 4.1665795894E-2f;
    p = p * r + 1.6666665459E-1f; p = p * r + 5.0000001201E-1f; p = p * r * r + r + 1.0f;
    return p * as_r((ni + 127) << 23);
#endif
}

#pragma omp declare simd
static inline real r_log(real x)
{
#ifdef REAL_DOUBLE
    int64_t i = as_i(x), e = ((i >> 52) & 0x7ff) - 1023;
    double m = as_r((i & 0x000fffffffffffffLL) | 0x3ff0000000000000LL);
    int big = m > 1.41421356237309504880;
    m = big ? m * 0.5 : m; e = big ? e + 1 : e;
    double f = m - 1.0, s = f / (f + 2.0), z = s * s;
    double p = 2.0 / 21.0;
    p = p * z + 2.0 / 19.0; p = p * z + 2.0 / 17.0; p = p * z + 2.0 / 15.0; p = p * z + 2.0 / 13.0;
    p = p * z + 2.0 / 11.0; p = p * z + 2.0 / 9.0; p = p * z + 2.0 / 7.0; p = p * z + 2.0 / 5.0;
    p = p * z + 2.0 / 3.0;
    double fe = (double)e, r = s * z * p + (f - s * f);
    return fe * 6.93147180369123816490e-01 + (r + fe * 1.90821492927058770002e-10);
#else
    int32_t i = as_i(x), e = ((i >> 23) & 0xff) - 127;
    float m = as_r((i & 0x007fffff) | 0x3f800000);
    int big = m > 1.41421356f;
    m = big ? m * 0.5f : m; e = big ? e + 1 : e;
    float f = m - 1.0f, z = f * f;
    float p = 7.0376836292E-2f;
    p = p * f - 1.1514610310E-1f; p = p * f + 1.1676998740E-1f; p = p * f - 1.2420140846E-1f;
    p = p * f + 1.4249322787E-1f; p = p * f - 1.6668057665E-1f; p = p * f + 2.0000714765E-1f;
    p = p * f - 2.4999993993E-1f; p = p * f + 3.3333331174E-1f;
    float fe = (float)e, y = p * f * z + fe * -2.12194440e-4f;
    y = y - 0.5f * z;
    return f + y + fe * 0.693359375f;
#endif
}

#pragma omp declare simd
static inline real r_log1p_neg(real x)
{
    real u = (real)1 + x, c = x - (u - (real)1);
    return r_log(u) + c * ((real)2 - u);
}

#pragma omp declare simd
static inline real r_atan2_pos(real y, real x)
{
    real ax = R_FABS(x);
#ifdef REAL_DOUBLE
    int hi = y > 2.41421356237309504880 * ax, mid = y > 0.66 * ax;
    double num = hi ? -ax : (mid ? y - ax : y), den = hi ? y : (mid ? y + ax : ax);
    double off = hi ? PI / 2 + 6.123233995736765886130E-17 : (mid ? PI / 4 + 0.5 * 6.123233995736765886130E-17 : 0.0);
    double t = num / R_FMAX(den, 1e-300), z = t * t;
    double p = -8.750608600031904122785E-1;
    p = p * z - 1.615753718733365076637E1; p = p * z - 7.500855792314704667340E1;
    p = p * z - 1.228866684490136173410E2; p = p * z - 6.485021904942025371773E1;
    double q = z + 2.485846490142306297962E1;
    q = q * z + 1.650270098316988542046E2; q = q * z + 4.328810604912902668951E2;
    q = q * z + 4.853903996359136964868E2; q = q * z + 1.945506571482613964425E2;
    double a = off + (t * (z * p / q) + t);
#else
    int hi = y > 2.414213562373095f * ax, mid = y > 0.4142135623730950f * ax;
    float num = hi ? -ax : (mid ? y - ax : y), den = hi ? y : (mid ? y + ax : ax);
    float off = hi ? (float)(PI / 2) : (mid ? (float)(PI / 4) : 0.0f);
    float t = num / R_FMAX(den, 1e-30f), z = t * t;
    float p = 8.05374449538e-2f;
    p = p * z - 1.38776856032E-1f; p = p * z + 1.99777106478E-1f; p = p * z - 3.33329491539E-1f;
    float a = off + (p * z * t + t);
#endif
    return x < 0 ? (real)PI - a : a;
}

/* G(u) by linear interpolation in the (G_i, G_{i+1} - G_i) table, u >= -pi. */
static inline real r_table(const real *restrict tab, real u, real tscale, int tlast)
{
    const real x = (u + (real)PI) * tscale;
    int ii = (int)x;
    ii = ii > tlast ? tlast : (ii < 0 ? 0 : ii);
    const real t = x - (real)ii;
    return tab[2 * ii] + t * tab[2 * ii + 1];
}

/* One segment against all view directions: the kernel's per-segment body. */
static void shade_segment(const real *restrict T, const real *restrict mt, const real k, const real k1,
                          const real inv_k1, const real *restrict tab, const real lt[N_WORLD + 1],
                          const real cr[N_WORLD + 1][3], const real wl[N_WORLD + 1][3],
                          const real *restrict Vx, const real *restrict Vy, const real *restrict Vz,
                          const real *restrict LV, const real *restrict CH, const real *restrict rgb,
                          const real tscale, const int tlast, const real inv_cov, const int nsp,
                          real *restrict blk, real *restrict kblk)
{
    (void)k; (void)k1; (void)inv_k1; (void)tab; (void)lt; (void)cr; (void)wl; (void)LV; (void)CH;
    (void)rgb; (void)tscale; (void)tlast;
#pragma omp simd
        for (int i = 0; i < nsp; ++i) {
            const real vx = Vx[i], vy = Vy[i], vz = Vz[i];
            const real vt = vx * T[0] + vy * T[1] + vz * T[2];
            const real px = vx - vt * T[0], py = vy - vt * T[1], pz = vz - vt * T[2];
            const real vpp = px * px + py * py + pz * pz, vp0 = R_SQRT(vpp);
            const real vp = vp0 <= DEGEN ? (real)0 : vp0;
            const real area = T[3] * vp;
            real col[CHANNELS];
            for (int c = 0; c < CHANNELS; ++c) col[c] = AMBIENT ? mt[c] : (real)0;
#if DIFFUSE || SPECULAR
            const real log_vp = (real)0.5 * r_log(vpp);
            (void)log_vp;
#if N_WORLD > 0
            const real inv_vp = (real)1 / R_FMAX(vp0, DEGEN);
            for (int j = 0; j < N_WORLD; ++j) {
                const real ln = (LV[j * nsp + i] - vt * lt[j]) * inv_vp;
                const real lb = (vx * cr[j][0] + vy * cr[j][1] + vz * cr[j][2]) * inv_vp;
                const real alb = R_FABS(lb), lp2 = ln * ln + lb * lb;
                const int dark = lp2 <= DEGEN * DEGEN;
                const real alpha = r_atan2_pos(alb, ln);
                real d = 0, sv = 0;
                (void)d; (void)sv;
#if DIFFUSE
                d = dark ? (real)0 : R_FMAX((real)0.25 * (alb + ((real)PI - alpha) * ln), (real)0);
#endif
#if SPECULAR
                const real c_h = CH[j * nsp + i];
                const real hx = ln + vp, h2 = hx * hx + lb * lb;
                const real beta = r_atan2_pos(alb, hx);
                const real gamma = R_FMAX(alpha - beta, (real)0);
                const real log_h2 = r_log(h2), log_hp = (real)0.5 * log_h2 - c_h;
                const real log_hb = r_log(alb) - c_h;
                const real log_hg = log_hb + log_vp - (real)0.5 * r_log(lp2);
                const real base = -log_hp - (real)0.5 * log_h2;
                const real e0 = r_exp(k * log_hp - (real)0.5 * log_h2);
                const real e1 = r_exp(k1 * log_hb + base), e2 = r_exp(k1 * log_hg + base);
                const real F = r_table(tab, (real)(PI / 2) - beta, tscale, tlast)
                             - r_table(tab, gamma - (real)(PI / 2), tscale, tlast);
                sv = (real)0.5 * (e0 * hx * F + alb * inv_k1 * (e1 - e2));
                sv = dark ? (real)0 : R_FMAX(sv, (real)0);
#endif
                for (int c = 0; c < CHANNELS; ++c)
                    col[c] += (DIFFUSE ? mt[3 + c] * wl[j][c] * d : 0) + (SPECULAR ? mt[6 + c] * wl[j][c] * sv : 0);
            }
#endif
#if N_HEAD > 0
            {
                const real dh = (real)(PI / 4) * vp;
                const real sh = SPECULAR ? mt[12] * r_exp(k * log_vp) : (real)0;
                (void)dh; (void)sh;
                for (int c = 0; c < CHANNELS; ++c)
                    col[c] += (DIFFUSE ? mt[3 + c] * rgb[4 * N_WORLD + c] * dh : 0)
                            + (SPECULAR ? mt[6 + c] * rgb[4 * N_WORLD + c] * sh : 0);
            }
#endif
#endif
            KAHAN(blk[i], kblk[i], area);
            for (int c = 0; c < CHANNELS; ++c) KAHAN(blk[(1 + c) * nsp + i], kblk[(1 + c) * nsp + i], area * col[c]);
            KAHAN(blk[(1 + CHANNELS) * nsp + i], kblk[(1 + CHANNELS) * nsp + i],
                  -r_log1p_neg(-R_FMIN(area * inv_cov, (real)MAXCOV)));
        }
}

static double now(void) { return omp_get_wtime(); }

int main(int argc, char **argv)
{
    if (argc != 4) { fprintf(stderr, "usage: %s INPUT OUTPUT REPEATS\n", argv[0]); return 2; }
    FILE *f = fopen(argv[1], "rb");
    if (!f) { perror(argv[1]); return 1; }
    fseek(f, 0, SEEK_END); long fsize = ftell(f); fseek(f, 0, SEEK_SET);
    char *buf = malloc(fsize);
    if (fread(buf, 1, fsize, f) != (size_t)fsize) { perror("read"); return 1; }
    fclose(f);
    char *p = buf;
    int32_t hdr[5]; memcpy(hdr, p, sizeof hdr); p += sizeof hdr;
    const int nvox = hdr[0], nseg = hdr[1], nsp = hdr[2], nmat = hdr[3], tsize = hdr[4];
    real sc[2]; memcpy(sc, p, sizeof sc); p += sizeof sc;
    const real tscale = sc[0], inv_cov = sc[1];
    const int tlast = tsize - 2;
    const uint32_t *off = (const uint32_t *)p; p += sizeof(uint32_t) * (nvox + 1);
    const real *seg = (const real *)p; p += sizeof(real) * 4 * (size_t)nseg;
    const uint16_t *smat = (const uint16_t *)p; p += sizeof(uint16_t) * (size_t)nseg;
    const real *views = (const real *)p; p += sizeof(real) * 3 * (size_t)nsp;
    const real *wdir = (const real *)p; p += sizeof(real) * 4 * N_WORLD;
    const real *rgb = (const real *)p; p += sizeof(real) * 4 * (N_WORLD + 1);
    const real *mats = (const real *)p; p += sizeof(real) * 16 * (size_t)nmat;
    const real *table = (const real *)p;
    (void)tscale; (void)tlast; (void)table; (void)wdir;
    const real *Vx = views, *Vy = views + nsp, *Vz = views + 2 * nsp;
    real *out = malloc(sizeof(real) * (size_t)nvox * NCH * nsp);
    /* per-direction light invariants */
    real *LV = malloc(sizeof(real) * (N_WORLD + 1) * nsp), *CH = malloc(sizeof(real) * (N_WORLD + 1) * nsp);
    for (int j = 0; j < N_WORLD; ++j)
        for (int i = 0; i < nsp; ++i) {
            LV[j * nsp + i] = wdir[4 * j] * Vx[i] + wdir[4 * j + 1] * Vy[i] + wdir[4 * j + 2] * Vz[i];
            CH[j * nsp + i] = (real)0.5 * r_log((real)2 + (real)2 * LV[j * nsp + i]);
        }
    int repeats = atoi(argv[3]);
    printf("{\"threads\": %d, \"seconds\": [", omp_get_max_threads());
    for (int rep = 0; rep < repeats; ++rep) {
        double t0 = now();
#pragma omp parallel
        {
            real *acc = malloc(sizeof(real) * NCH * nsp), *blk = malloc(sizeof(real) * NCH * nsp);
            real *kacc = malloc(sizeof(real) * NCH * nsp), *kblk = malloc(sizeof(real) * NCH * nsp);
#pragma omp for schedule(dynamic, 4)
            for (int v = 0; v < nvox; ++v) {
                memset(acc, 0, sizeof(real) * NCH * nsp);
                memset(kacc, 0, sizeof(real) * NCH * nsp);
                for (uint32_t s0 = off[v]; s0 < off[v + 1]; s0 += BLOCK) {
                    uint32_t s1 = s0 + BLOCK < off[v + 1] ? s0 + BLOCK : off[v + 1];
                    memset(blk, 0, sizeof(real) * NCH * nsp);
                    memset(kblk, 0, sizeof(real) * NCH * nsp);
                    for (uint32_t s = s0; s < s1; ++s) {
                        const real *T = seg + 4 * (size_t)s;
                        const real *mt = mats + 16 * smat[s];
                        const real k = mt[9], inv_k1 = mt[10], k1 = k + 1;
                        const real *tab = table + 2 * (size_t)mt[11];
                        real wl[N_WORLD + 1][3], lt[N_WORLD + 1], cr[N_WORLD + 1][3];
                        for (int j = 0; j < N_WORLD; ++j) {
                            const real *L = wdir + 4 * j;
                            lt[j] = L[0] * T[0] + L[1] * T[1] + L[2] * T[2];
                            cr[j][0] = L[1] * T[2] - L[2] * T[1];
                            cr[j][1] = L[2] * T[0] - L[0] * T[2];
                            cr[j][2] = L[0] * T[1] - L[1] * T[0];
                            for (int c = 0; c < CHANNELS; ++c) { wl[j][c] = rgb[4 * j + c]; }
                        }
                        shade_segment(T, mt, k, k1, inv_k1, tab, lt, cr, wl, Vx, Vy, Vz, LV, CH, rgb, tscale, tlast, inv_cov, nsp, blk, kblk);
                    }
                    for (int i = 0; i < NCH * nsp; ++i) KAHAN(acc[i], kacc[i], blk[i] - kblk[i]);
                }
                for (int i = 0; i < NCH * nsp; ++i) out[(size_t)v * NCH * nsp + i] = acc[i] - kacc[i];
            }
            free(acc); free(blk); free(kacc); free(kblk);
        }
        printf("%s%.6f", rep ? ", " : "", now() - t0);
    }
    printf("]}\n");
    FILE *g = fopen(argv[2], "wb");
    fwrite(out, sizeof(real), (size_t)nvox * NCH * nsp, g);
    fclose(g);
    return 0;
}
