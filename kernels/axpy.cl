/* axpy.cl: y = a*x + y, the smallest kernel; the device layer's self-test.
 *
 * Defines: AVR_FP64 (0|1) selects the real type. Joined with: nothing.
 */
#if AVR_FP64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double real;
#else
typedef float real;
#endif

__kernel void axpy(
    const real a,              // scale of x
    __global const real *x,    // input, n values
    __global real *y,          // input and output, n values
    const unsigned int n)      // number of values
{
    const size_t i = get_global_id(0);
    if (i < n)
        y[i] = a * x[i] + y[i];
}
