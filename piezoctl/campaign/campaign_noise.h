/*
 * campaign_noise.h -- a case's random draws inside the driver: standard normals for the
 * sensor noise, uniforms for the sample-time jitter.
 *
 * Hand-written because the library generators cost a sixteenth of a sample: numpy's
 * Generator drawn per chunk from Python costs 185 instructions per sample (2 normals and
 * 1 uniform, callgrind), its C functions alone (random_standard_normal, random_uniform on
 * PCG64, which libnpyrandom exports) 160, against about 2900 for the whole loop. Inline in
 * the loop, the two classic algorithms below cost a few tens (97 with campaign_draws' own
 * loop and stores):
 *
 * - the bits: xoshiro256++ (Blackman & Vigna, "Scrambled linear pseudorandom number
 *   generators", ACM TOMS 47, 2021), period 2^256 - 1, seeded with four words of numpy's
 *   SeedSequence of (campaign seed, case id) (piezoctl/campaign/draws.py, noise_key);
 * - a uniform in [0, 1): the top 53 bits times 2^-53;
 * - a standard normal: the ziggurat of Marsaglia & Tsang ("The ziggurat method for
 *   generating random variables", J. Stat. Softw. 5(8), 2000) with 256 layers, in its
 *   64-bit form (8 bits of layer, 1 of sign, 52 of magnitude: disjoint bits of one
 *   word, as numpy's random_standard_normal takes them), the tail by Marsaglia's method.
 *   The layer table is computed by the paper's recursion (zig_init).
 *
 * The statistics are tested in tests/test_campaign_noise.py (mean, variance,
 * independence, the distribution, the tail), with tolerances derived from n.
 */
#ifndef CAMPAIGN_NOISE_H
#define CAMPAIGN_NOISE_H

#include <math.h>
#include <stdint.h>

#define ZIG_LAYERS 256
#define ZIG_R 3.6541528853610088       /* x of the base layer's edge (the tail's start) */
#define ZIG_V 4.92867323399e-3         /* area of each layer */
#define ZIG_M 4503599627370496.0       /* 2^52: the magnitude's scale */

typedef struct {
    uint64_t s[4];
} campaign_rng;

typedef struct {
    uint64_t k[ZIG_LAYERS];  /* accept rabs < k[i] at once: x inside the layer's rectangle */
    double w[ZIG_LAYERS];    /* x = rabs * w[i] */
    double f[ZIG_LAYERS];    /* exp(-x_i^2 / 2) at each layer's edge */
} campaign_zig;

static uint64_t rng_rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }

/* xoshiro256++ */
static inline uint64_t rng_next(campaign_rng *g)
{
    const uint64_t result = rng_rotl(g->s[0] + g->s[3], 23) + g->s[0];
    const uint64_t t = g->s[1] << 17;
    g->s[2] ^= g->s[0];
    g->s[3] ^= g->s[1];
    g->s[1] ^= g->s[2];
    g->s[0] ^= g->s[3];
    g->s[2] ^= t;
    g->s[3] = rng_rotl(g->s[3], 45);
    return result;
}

/* The key as the state; the all-zero state (xoshiro's one fixed point) is moved off. */
static void rng_seed(campaign_rng *g, const uint64_t key[4])
{
    int i;
    for (i = 0; i < 4; ++i) g->s[i] = key[i];
    if ((g->s[0] | g->s[1] | g->s[2] | g->s[3]) == 0) g->s[0] = 1;
}

/* uniform in [0, 1) */
static inline double rng_uniform(campaign_rng *g) { return (double)(rng_next(g) >> 11) * 0x1p-53; }

/* Marsaglia & Tsang's table setup (zigset), at 256 layers and a 52-bit magnitude. */
static void zig_init(campaign_zig *z)
{
    double dn = ZIG_R, tn = dn, q;
    int i;
    q = ZIG_V / exp(-0.5 * dn * dn);
    z->k[0] = (uint64_t)((dn / q) * ZIG_M);
    z->k[1] = 0;
    z->w[0] = q / ZIG_M;
    z->w[ZIG_LAYERS - 1] = dn / ZIG_M;
    z->f[0] = 1.0;
    z->f[ZIG_LAYERS - 1] = exp(-0.5 * dn * dn);
    for (i = ZIG_LAYERS - 2; i >= 1; --i) {
        dn = sqrt(-2.0 * log(ZIG_V / dn + exp(-0.5 * dn * dn)));
        z->k[i + 1] = (uint64_t)((dn / tn) * ZIG_M);
        tn = dn;
        z->f[i] = exp(-0.5 * dn * dn);
        z->w[i] = dn / ZIG_M;
    }
}

#if defined(__GNUC__)
#define ZIG_COLD __attribute__((noinline, cold))  /* keeps rng_normal small enough to inline */
#else
#define ZIG_COLD
#endif
#define ZIG_MAGNITUDE 0x000fffffffffffffULL

/* The rare paths, from a word r whose magnitude fell outside its layer's rectangle: the tail
 * beyond ZIG_R (layer 0, Marsaglia's method), the wedge test of layer i, and on a rejection
 * the next word. */
ZIG_COLD static double zig_slow(campaign_rng *g, const campaign_zig *z, uint64_t r)
{
    for (;;) {
        const int i = (int)(r & 0xff);
        const int neg = (int)((r >> 8) & 1);
        const uint64_t rabs = (r >> 9) & ZIG_MAGNITUDE;
        const double x = (double)rabs * z->w[i];
        if (rabs < z->k[i]) return neg ? -x : x;
        if (i == 0) {
            for (;;) {
                const double xx = -log1p(-rng_uniform(g)) / ZIG_R;
                const double yy = -log1p(-rng_uniform(g));
                if (yy + yy > xx * xx) return neg ? -(ZIG_R + xx) : ZIG_R + xx;
            }
        }
        if ((z->f[i - 1] - z->f[i]) * rng_uniform(g) + z->f[i] < exp(-0.5 * x * x)) return neg ? -x : x;
        r = rng_next(g);
    }
}

/* standard normal: a word's magnitude inside its layer's rectangle is accepted at once
 * (98.8 % of the words at 256 layers); the rest go to zig_slow */
static inline double rng_normal(campaign_rng *g, const campaign_zig *z)
{
    const uint64_t r = rng_next(g);
    const int i = (int)(r & 0xff);
    const uint64_t rabs = (r >> 9) & ZIG_MAGNITUDE;
    if (rabs < z->k[i]) {
        const double x = (double)rabs * z->w[i];
        return (r & 0x100) ? -x : x;
    }
    return zig_slow(g, z, r);
}

#endif /* CAMPAIGN_NOISE_H */
