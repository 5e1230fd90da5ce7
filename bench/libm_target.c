/*
 * libm_target.c -- error of newlib's expf and expm1f on the Cortex-M4F (QEMU), for
 * bench/libm_target.py.
 *
 * Each input line "bits count stride" (hex) names the float32 arguments bits + i*stride,
 * i < count; the answer line holds, for expf and for expm1f, the largest error in float32
 * ulp of the reference and the argument where it occurs. The reference is newlib's double
 * exp/expm1 on the same target (error below one double ulp, 2^-29 float32 ulp): the float
 * result is compared with it in double, exactly.
 */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include "harness_io.h"

static float from_bits(uint32_t b) { float f; memcpy(&f, &b, sizeof f); return f; }

static double ulp_err(float got, double ref)
{
    int e;
    double m = frexp(fabs(ref), &e);   /* |ref| = m 2^e, 0.5 <= m < 1: ulp = 2^(e-24) */
    (void)m;
    if (e < -125) {
        e = -125;                       /* subnormal: fixed ulp 2^-149 */
    }
    return fabs((double)got - ref) / ldexp(1.0, e - 24);
}

int main(void)
{
    uint32_t h[3];
    while (hio_read_u32_line(stdin, h, 3u) == 3) {
        double w1 = 0.0, w2 = 0.0;
        uint32_t a1 = h[0], a2 = h[0];
        for (uint32_t i = 0; i < h[1]; i++) {
            uint32_t b = h[0] + i * h[2];
            float x = from_bits(b);
            double e1 = ulp_err(expf(x), exp((double)x));
            double e2 = ulp_err(expm1f(x), expm1((double)x));
            if (e1 > w1) { w1 = e1; a1 = b; }
            if (e2 > w2) { w2 = e2; a2 = b; }
        }
        float row[4] = {(float)w1, from_bits(a1), (float)w2, from_bits(a2)};
        if (hio_write_f32_line(stdout, row, 4) != 0) {
            return 14;
        }
        fflush(stdout);
    }
    return 0;
}
