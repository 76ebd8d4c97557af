/* avrmath.cl: the real type, its SIMD vector type, and branch-free home-made maths.
 *
 * Why home-made: PoCL 3.0 (LLVM 14) does not vectorise across work-items whose body
 * has an inner loop, so the lighting kernel holds an explicit vector of AVR_VW view
 * directions per work-item; the library's atan2/log/exp/sincos on those vectors were
 * measured an order of magnitude slower than these polynomials (and sqrt on float16
 * crashed PoCL's code generator). Only sqrt and the division operator are used from
 * the compiler. Every function is straight-line code: select (?:) instead of branches.
 *
 * Accuracy (measured by tests/test_light_kernel.py::test_home_made_maths against
 * float64/long double numpy, over the ranges the kernel uses):
 *   float : avr_exp, avr_log  ~2 ulp; avr_log1p ~2 ulp relative on (-1, 0];
 *           avr_atan2_pos ~2e-7 absolute (Cephes atanf, reduced to |t| <= tan(pi/8)).
 *   double: avr_exp ~2 ulp (Taylor 13 on |r| <= ln2/2); avr_log ~2 ulp (atanh series);
 *           avr_atan2_pos ~2 ulp of pi (Cephes atan rational).
 *
 * Defines: AVR_FP64 (0|1) selects float or double; AVR_VW (1, 2, 4, 8, 16) the
 * number of lanes of `realv`. Joined with: light.cl (which follows this file).
 */

#if AVR_FP64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#define AVR_RT double
#define AVR_IT long        /* integer type of the same width, for bit tricks and masks */
#define AVR_F(x) x         /* a literal in the real type */
#else
#define AVR_RT float
#define AVR_IT int
#define AVR_F(x) x##f
#endif

#ifndef AVR_VW
#define AVR_VW 1
#endif

#define AVR_CAT_(a, b) a##b
#define AVR_CAT(a, b) AVR_CAT_(a, b)

#if AVR_VW == 1
#define AVR_VSUF
#elif AVR_VW == 2 || AVR_VW == 4 || AVR_VW == 8 || AVR_VW == 16
#define AVR_VSUF AVR_VW
#else
#error "AVR_VW must be 1, 2, 4, 8 or 16"
#endif

typedef AVR_RT real;
typedef AVR_CAT(AVR_RT, 2) real2;
typedef AVR_CAT(AVR_RT, 4) real4;
typedef AVR_CAT(AVR_RT, AVR_VSUF) realv;  /* AVR_VW lanes */
typedef AVR_CAT(AVR_IT, AVR_VSUF) intv;   /* same-width integers: masks, exponents */
typedef AVR_CAT(int, AVR_VSUF) idxv;      /* 32-bit indices (table lookups) */

#define AVR_AS_REALV AVR_CAT(as_, AVR_CAT(AVR_RT, AVR_VSUF))
#define AVR_AS_INTV AVR_CAT(as_, AVR_CAT(AVR_IT, AVR_VSUF))
#define AVR_TO_REALV AVR_CAT(convert_, AVR_CAT(AVR_RT, AVR_VSUF))
#define AVR_TO_IDXV AVR_CAT(convert_, AVR_CAT(int, AVR_VSUF))

#if AVR_VW == 1
#define AVR_VLOAD(i, p) ((p)[(i)])
#define AVR_VSTORE(v, i, p) ((p)[(i)] = (v))
#else
#define AVR_VLOAD(i, p) AVR_CAT(vload, AVR_VW)((i), (p))
#define AVR_VSTORE(v, i, p) AVR_CAT(vstore, AVR_VW)((v), (i), (p))
#endif

#define AVR_PI AVR_F(3.14159265358979323846)
#define AVR_PI_2 AVR_F(1.57079632679489661923)
#define AVR_PI_4 AVR_F(0.785398163397448309616)

/* |x| by clearing the sign bit (cheaper than a call on some PoCL builds). */
inline realv avr_fabs(realv x)
{
#if AVR_FP64
    return AVR_AS_REALV(AVR_AS_INTV(x) & (AVR_IT)0x7fffffffffffffffL);
#else
    return AVR_AS_REALV(AVR_AS_INTV(x) & (AVR_IT)0x7fffffff);
#endif
}

/* exp(x); x is clamped to the normal range, so the result is finite and > 0
 * (exp of a very negative x returns about the smallest normal, not 0). */
inline realv avr_exp(realv x)
{
#if AVR_FP64
    const real magic = 6755399441055744.0; /* 1.5 * 2^52: adding it rounds to an integer */
    x = fmin(fmax(x, -708.0), 709.0);
    const realv t = x * 1.4426950408889634074 + magic;
    const realv n = t - magic;
    const intv ni = AVR_AS_INTV(t) - AVR_AS_INTV((realv)magic);
    realv r = x - n * 6.93145751953125E-1; /* Cody-Waite split of ln 2 (Cephes) */
    r = r - n * 1.42860682030941723212E-6;
    /* Taylor to r^13 on |r| <= ln2/2: truncation < 5e-18 relative. */
    realv p = 1.0 / 6227020800.0;
    p = p * r + 1.0 / 479001600.0;
    p = p * r + 1.0 / 39916800.0;
    p = p * r + 1.0 / 3628800.0;
    p = p * r + 1.0 / 362880.0;
    p = p * r + 1.0 / 40320.0;
    p = p * r + 1.0 / 5040.0;
    p = p * r + 1.0 / 720.0;
    p = p * r + 1.0 / 120.0;
    p = p * r + 1.0 / 24.0;
    p = p * r + 1.0 / 6.0;
    p = p * r + 0.5;
    p = p * r * r + r + 1.0;
    return p * AVR_AS_REALV((ni + 1023) << 52);
#else
    const real magic = 12582912.0f; /* 1.5 * 2^23 */
    x = fmin(fmax(x, -87.0f), 88.0f);
    const realv t = x * 1.44269504088896341f + magic;
    const realv n = t - magic;
    const intv ni = AVR_AS_INTV(t) - AVR_AS_INTV((realv)magic);
    realv r = x - n * 0.693359375f; /* Cody-Waite split of ln 2 (Cephes expf) */
    r = r - n * -2.12194440e-4f;
    realv p = 1.9875691500E-4f;     /* Cephes expf minimax on |r| <= ln2/2 */
    p = p * r + 1.3981999507E-3f;
    p = p * r + 8.3334519073E-3f;
    p = p * r + 4.1665795894E-2f;
    p = p * r + 1.6666665459E-1f;
    p = p * r + 5.0000001201E-1f;
    p = p * r * r + r + 1.0f;
    return p * AVR_AS_REALV((ni + 127) << 23);
#endif
}

/* log(x) for x >= 0 (finite). log(0) returns about log(smallest normal / 2)
 * (-88.0 float, -709.1 double) instead of -inf, so that exp(k log 0) = 0 for
 * k >= 1 and exp(0 * log 0) = 1 (the reference's 0^0 = 1). Subnormals are read
 * as if normal (too large by at most their exponent gap); they never matter here. */
inline realv avr_log(realv x)
{
#if AVR_FP64
    const intv i = AVR_AS_INTV(x);
    intv e = ((i >> 52) & 0x7ff) - 1023;
    realv m = AVR_AS_REALV((i & 0x000fffffffffffffL) | 0x3ff0000000000000L); /* [1, 2) */
    const intv big = m > 1.41421356237309504880;
    m = big ? m * 0.5 : m;      /* m in [sqrt(1/2), sqrt(2)) */
    e = big ? e + 1 : e;
    const realv f = m - 1.0;
    const realv s = f / (f + 2.0); /* log(1+f) = 2 atanh(s), |s| <= 0.1716 */
    const realv z = s * s;
    realv p = 2.0 / 21.0;          /* series to s^21: truncation < 1e-17 relative */
    p = p * z + 2.0 / 19.0;
    p = p * z + 2.0 / 17.0;
    p = p * z + 2.0 / 15.0;
    p = p * z + 2.0 / 13.0;
    p = p * z + 2.0 / 11.0;
    p = p * z + 2.0 / 9.0;
    p = p * z + 2.0 / 7.0;
    p = p * z + 2.0 / 5.0;
    p = p * z + 2.0 / 3.0;
    /* 2s = f - s f: keeps the leading term exact-ish (fdlibm's trick) */
    const realv fe = AVR_TO_REALV(e);
    const realv r = s * z * p + (f - s * f);
    return fe * 6.93147180369123816490e-01 + (r + fe * 1.90821492927058770002e-10);
#else
    const intv i = AVR_AS_INTV(x);
    intv e = ((i >> 23) & 0xff) - 127;
    realv m = AVR_AS_REALV((i & 0x007fffff) | 0x3f800000); /* [1, 2) */
    const intv big = m > 1.41421356f;
    m = big ? m * 0.5f : m;
    e = big ? e + 1 : e;
    const realv f = m - 1.0f;
    const realv z = f * f;
    realv p = 7.0376836292E-2f;     /* Cephes logf minimax */
    p = p * f - 1.1514610310E-1f;
    p = p * f + 1.1676998740E-1f;
    p = p * f - 1.2420140846E-1f;
    p = p * f + 1.4249322787E-1f;
    p = p * f - 1.6668057665E-1f;
    p = p * f + 2.0000714765E-1f;
    p = p * f - 2.4999993993E-1f;
    p = p * f + 3.3333331174E-1f;
    const realv fe = AVR_TO_REALV(e);
    realv y = p * f * z + fe * -2.12194440e-4f;
    y = y - 0.5f * z;
    return f + y + fe * 0.693359375f;
#endif
}

/* log(1 + x) for x in (-1, 0], relative accuracy kept for tiny |x|:
 * u = 1 + x rounds; c = x - (u - 1) is that rounding (exact), and
 * log1p(x) = log(u) + c/u + O(c^2), with 1/u ~ 2 - u good enough where c matters. */
inline realv avr_log1p_neg(realv x)
{
    const realv u = AVR_F(1.0) + x;
    const realv c = x - (u - AVR_F(1.0));
    return avr_log(u) + c * (AVR_F(2.0) - u);
}

/* atan2(y, x) for y >= 0 (either sign of x): the angle in [0, pi].
 * atan2(0, 0) = 0, atan2(0, x < 0) = pi, as the library's. One division. */
inline realv avr_atan2_pos(realv y, realv x)
{
    const realv ax = avr_fabs(x);
#if AVR_FP64
    /* Cephes atan: reduce by tan(3pi/8) and 0.66, rational P/Q */
    const intv hi = y > 2.41421356237309504880 * ax;
    const intv mid = y > 0.66 * ax;
    const realv num = hi ? -ax : (mid ? y - ax : y);
    const realv den = hi ? y : (mid ? y + ax : ax);
    const realv off = hi ? (realv)(AVR_PI_2 + 6.123233995736765886130E-17)
                         : (mid ? (realv)(AVR_PI_4 + 0.5 * 6.123233995736765886130E-17) : (realv)0.0);
    const realv t = num / fmax(den, 1e-300);
    const realv z = t * t;
    realv p = -8.750608600031904122785E-1;
    p = p * z - 1.615753718733365076637E1;
    p = p * z - 7.500855792314704667340E1;
    p = p * z - 1.228866684490136173410E2;
    p = p * z - 6.485021904942025371773E1;
    realv q = z + 2.485846490142306297962E1;
    q = q * z + 1.650270098316988542046E2;
    q = q * z + 4.328810604912902668951E2;
    q = q * z + 4.853903996359136964868E2;
    q = q * z + 1.945506571482613964425E2;
    const realv a = off + (t * (z * p / q) + t);
#else
    /* Cephes atanf: reduce by tan(3pi/8) and tan(pi/8) to |t| <= tan(pi/8) */
    const intv hi = y > 2.414213562373095f * ax;
    const intv mid = y > 0.4142135623730950f * ax;
    const realv num = hi ? -ax : (mid ? y - ax : y);
    const realv den = hi ? y : (mid ? y + ax : ax);
    const realv off = hi ? (realv)AVR_PI_2 : (mid ? (realv)AVR_PI_4 : (realv)0.0f);
    const realv t = num / fmax(den, 1e-30f);
    const realv z = t * t;
    realv p = 8.05374449538e-2f;
    p = p * z - 1.38776856032E-1f;
    p = p * z + 1.99777106478E-1f;
    p = p * z - 3.33329491539E-1f;
    const realv a = off + (p * z * t + t);
#endif
    return x < AVR_F(0.0) ? AVR_PI - a : a;
}
