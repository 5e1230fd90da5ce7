/*
 * libFuzzer harness of the generated controller API (init, reset, set_state, step,
 * state) for one precision: -DFZ_F64 selects the double build, else float.
 *
 * Built by verify/fuzz/driver.py with clang -fsanitize=fuzzer,address,undefined,
 * -DFZ_RULES_HEADER=<rules header> (the parameter rules as rows, written by the driver from
 * piezoctl.rules) and -I generated/c. An input is a byte program: a parameter
 * edit list, then operations (init with further edits, reset, set_state of an
 * edited state, runs of steps with tracking or edited inputs, the API on a
 * never-initialised instance). A violated property prints one line naming it and
 * aborts, which libFuzzer reports as a crash with the input saved.
 *
 * Properties (each checked after every operation):
 *   init      returns OK exactly when fz_params_valid (a loop over the rule rows,
 *             written here independently of the generated init) passes; on OK the
 *             packed parameters are the struct's and the state is the initial state
 *             (the init fields, v_acc = v, the rest 0); on an error a running
 *             instance keeps its state, its parameters and its readiness.
 *   set_state returns OK exactly when fz_state_valid passes (every value finite, v in
 *             [v_min, v_max], each projected estimate and its effective value in its
 *             box); on OK the state is the one given.
 *   step      returns NONFINITE_INPUT exactly when an input is not finite; after OK
 *             every state and output is finite, v is in [v_min, v_max] and within
 *             dv_max*Ts of the previous v (the bounds formed as the kernel forms
 *             them), every projected estimate is in its box, the parameters are the
 *             bytes init stored.
 *   errors    after any error the state, the parameters, cur and ready are
 *             byte-identical; after an error raised before the kernel runs (NULL,
 *             not initialised, non-finite input) the whole instance is.
 *   fresh     on an instance never initialised (arbitrary bytes, ready not the
 *             magic) state() is NULL and reset/step/set_state return
 *             NOT_INITIALISED without writing it; a NULL argument anywhere returns
 *             ERR_NULL (state(NULL) is NULL).
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "piezo_ctrl.h"
#if defined(__has_include)
#if __has_include("piezo_ctrl_internal.h")
#include "piezo_ctrl_internal.h"
#endif
#endif

#ifdef FZ_F64
typedef double real;
typedef uint64_t rbits;
#define API(name) piezo_ctrl_##name##_f64
#define T(name) piezo_ctrl_##name##_f64
#define FZ_DEFAULT PIEZO_CTRL_PARAMS_DEFAULT_F64
#define R_MAX 1.7976931348623157e308
#define R_MIN 2.2250738585072014e-308
#define FZ_NAME "f64"
#define R_NEXT nextafter
#else
typedef float real;
typedef uint32_t rbits;
#define API(name) piezo_ctrl_##name##_f32
#define T(name) piezo_ctrl_##name##_f32
#define FZ_DEFAULT PIEZO_CTRL_PARAMS_DEFAULT_F32
#define R_MAX 3.4028234663852886e38
#define R_MIN 1.1754943508222875e-38
#define FZ_NAME "f32"
#define R_NEXT nextafterf
#endif

typedef T(params) params_t;
typedef T(instance) inst_t;
typedef T(out) out_t;

#define NPAR ((int)(sizeof(params_t) / sizeof(real)))
#define NPK ((int)(sizeof(((inst_t *)0)->p) / sizeof(real)))
#define NX PIEZO_CTRL_NX
#define PIX(field) ((int)(offsetof(params_t, field) / sizeof(real)))

/* Rows of the rules header: p[a] OP c (FZ_GT..FZ_LE) or p[a] OP p[b] (FZ_LT_P, FZ_LE_P),
 * indices into the params struct as an array of reals (the init fields follow the
 * packed parameters). */
enum { FZ_GT, FZ_GE, FZ_LT, FZ_LE, FZ_LT_P, FZ_LE_P };
struct fz_rule {
    int kind, a, b;
    double c;
};
#ifndef FZ_RULES_HEADER
#error "build with -DFZ_RULES_HEADER='\"<rules header>\"' (verify/fuzz/driver.py writes it)"
#endif
#include FZ_RULES_HEADER

/* Outcome counts, printed at exit when PIEZO_FUZZ_STATS is set (what the run reached).
 * With -DFZ_MASKED the controller source is a copy (driver.masked_intermediates) whose
 * kernel sets fz_masked when any intermediate is not finite: the OK steps where that
 * happened are counted too. */
static unsigned long n_init[2], n_set[2], n_step[4], n_sat, n_masked;
#ifdef FZ_MASKED
extern int fz_masked;
#endif
static void print_stats(void)
{
    fprintf(stderr, "piezo fuzz " FZ_NAME " stats: init ok %lu err %lu; set_state ok %lu err %lu; "
            "step ok %lu (saturated %lu, non-finite intermediate %lu) nonfinite-result %lu "
            "nonfinite-input %lu not-initialised %lu\n", n_init[0], n_init[1], n_set[0], n_set[1],
            n_step[0], n_sat, n_masked, n_step[1], n_step[2], n_step[3]);
}

static void fail(const char *what)
{
    fprintf(stderr, "piezo fuzz " FZ_NAME ": property violated: %s\n", what);
    abort();
}

/* ------------------------------------------------------------------ input reader */
typedef struct {
    const uint8_t *p;
    size_t n;
} reader;

static unsigned u8(reader *r)
{
    unsigned v;
    if (r->n == 0) return 0;
    v = r->p[0];
    r->p++;
    r->n--;
    return v;
}

static rbits ubits(reader *r)
{
    rbits v = 0;
    size_t i;
    for (i = 0; i < sizeof(rbits); ++i) v = (rbits)((v << 8) | (rbits)u8(r));
    return v;
}

static real from_bits(rbits b)
{
    real x;
    memcpy(&x, &b, sizeof x);
    return x;
}

/* A value derived from base (the current one) by one edit chosen by the input. */
static real edit(reader *r, real base, const real *pool, int npool)
{
    unsigned k = u8(r) % 18u;
    int s = (int)u8(r) - 128;
    switch (k) {
    case 0: return base;
    case 1: return (real)ldexp((double)base, s / 8);
    case 2: return -base;
    case 3: return (real)0;
    case 4: return (real)-0.0;
    case 5: return (real)INFINITY;
    case 6: return (real)-INFINITY;
    case 7: return (real)NAN;
    case 8: return (real)ldexp(R_MAX, -(s & 63));
    case 9: return (real)ldexp(R_MIN, s & 31);
    case 10: return from_bits(ubits(r));
    case 11: { /* a few ulps away: the edge of a rule */
        real x = base;
        int i;
        for (i = 0; i < (s & 7); ++i) x = R_NEXT(x, s < 0 ? (real)-INFINITY : (real)INFINITY);
        return x;
    }
    case 12: return npool > 0 ? pool[u8(r) % (unsigned)npool] : base; /* equal bounds */
    case 13: return (real)1;
    case 14: return (real)-1;
    case 15: return base * (real)(1.0 + s / 128.0);
    case 16: return (real)ldexp(1.0, s);
    default: return base + (real)(s / 16.0);
    }
}

/* ------------------------------------------------------------------ independent checks */
static int fz_params_valid(const real *q)
{
    size_t i;
    int j;
    for (j = 0; j < NPAR; ++j)
        if (!isfinite(q[j])) return 0;
    for (i = 0; i < sizeof fz_rules / sizeof fz_rules[0]; ++i) {
        const struct fz_rule *w = &fz_rules[i];
        real a = q[w->a], c = (real)w->c;
        int ok;
        switch (w->kind) {
        case FZ_GT: ok = a > c; break;
        case FZ_GE: ok = a >= c; break;
        case FZ_LT: ok = a < c; break;
        case FZ_LE: ok = a <= c; break;
        case FZ_LT_P: ok = a < q[w->b]; break;
        default: ok = a <= q[w->b]; break;
        }
        if (!ok) return 0;
    }
    return 1;
}

struct box {
    int x, res, n, lo, hi; /* state offset, residual offset (-1: none), length, params lo/hi */
};
static const struct box boxes[] = {
    {PIEZO_CTRL_X_theta_p_hat, PIEZO_CTRL_X_theta_p_hat_res, 3, PIX(theta_p_min), PIX(theta_p_max)},
    {PIEZO_CTRL_X_mu_hat, PIEZO_CTRL_X_mu_hat_res, 1, PIX(mu_min), PIX(mu_max)},
    {PIEZO_CTRL_X_K_a_hat, PIEZO_CTRL_X_K_a_hat_res, 1, PIX(K_a_hat_min), PIX(K_a_hat_max)},
#ifdef PIEZO_CTRL_X_kappa_ff /* the sampled formulation's reference feedforward gains (not split) */
    {PIEZO_CTRL_X_kappa_ff, -1, 1, PIX(kappa_ff_min), PIX(kappa_ff_max)},
    {PIEZO_CTRL_X_kappa_ffd, -1, 1, PIX(kappa_ffd_min), PIX(kappa_ffd_max)},
#endif
};

static int in_boxes(const real *x, const real *q)
{
    size_t b;
    int i;
    for (b = 0; b < sizeof boxes / sizeof boxes[0]; ++b)
        for (i = 0; i < boxes[b].n; ++i) {
            real lo = q[boxes[b].lo + i], hi = q[boxes[b].hi + i];
            real h = x[boxes[b].x + i], e = boxes[b].res < 0 ? h : h + x[boxes[b].res + i];
            if (!(h >= lo && h <= hi && e >= lo && e <= hi)) return 0;
        }
    return 1;
}

static int fz_state_valid(const real *x, const real *q)
{
    int i;
    real v = x[PIEZO_CTRL_X_v];
    for (i = 0; i < NX; ++i)
        if (!isfinite(x[i])) return 0;
    return v >= q[PIX(v_min)] && v <= q[PIX(v_max)] && in_boxes(x, q);
}

/* ------------------------------------------------------------------ snapshots */
typedef struct {
    real x[NX];
    real p[sizeof(((inst_t *)0)->p) / sizeof(real)];
    int cur, ready, have;
} snap;

static void take(const inst_t *S, snap *s)
{
    const real *x = API(state)(S);
    memset(s, 0, sizeof *s); /* padding too: snapshots are compared with memcmp */
    s->have = x != 0;
    if (x) memcpy(s->x, x, sizeof s->x);
    memcpy(s->p, S->p, sizeof s->p);
    s->cur = S->cur;
    s->ready = S->ready;
}

static void same(const inst_t *S, const snap *s, const char *what)
{
    snap t;
    take(S, &t);
    if (memcmp(&t, s, sizeof t) != 0) fail(what);
}

/* ------------------------------------------------------------------ the program */
static params_t P;       /* parameters of the last init call */
static params_t Pok;     /* parameters of the last successful init */
static real x_start[NX]; /* the initial state of the last successful init */

static void params_edit(reader *r, params_t *q)
{
    real *a = (real *)(void *)q;
    unsigned m = u8(r) % 6u, i;
    for (i = 0; i < m; ++i) {
        int j = (int)(u8(r) % (unsigned)NPAR);
        a[j] = edit(r, a[j], a, NPAR);
    }
}

static void expected_start(const params_t *q, real *x)
{
    const real *a = (const real *)(const void *)q;
    int i, ni = NPAR - NPK;
    for (i = 0; i < NX; ++i) x[i] = i < ni ? a[NPK + i] : (real)0;
    x[PIEZO_CTRL_X_v_acc] = x[PIEZO_CTRL_X_v];
}

static void op_init(inst_t *S, reader *r, int *ready)
{
    snap before;
    int rc, valid;
    take(S, &before);
    params_edit(r, &P);
    valid = fz_params_valid((const real *)(const void *)&P);
    rc = API(init)(S, &P);
    n_init[rc != PIEZO_CTRL_OK]++;
    if ((rc == PIEZO_CTRL_OK) != valid) fail(valid ? "init rejected valid parameters" : "init accepted invalid parameters");
    if (rc == PIEZO_CTRL_OK) {
        const real *x = API(state)(S);
        expected_start(&P, x_start);
        if (x == 0 || memcmp(x, x_start, sizeof x_start) != 0) fail("init: state is not the initial state");
        if (memcmp(S->p, &P, sizeof S->p) != 0) fail("init: packed parameters differ from the struct");
        Pok = P;
        *ready = 1;
    } else {
        if (*ready) same(S, &before, "failed re-init changed a running instance");
        else if (API(state)(S) != 0) fail("failed init left an instance that reports a state");
    }
}

static void op_set_state(inst_t *S, reader *r, int ready)
{
    real x[NX];
    const real *cur = API(state)(S);
    snap before;
    unsigned m, i;
    int rc, valid;
    if (cur) memcpy(x, cur, sizeof x);
    else memcpy(x, x_start, sizeof x);
    m = u8(r) % 6u;
    for (i = 0; i < m; ++i) {
        int j = (int)(u8(r) % (unsigned)NX);
        x[j] = edit(r, x[j], x, NX);
    }
    take(S, &before);
    rc = API(set_state)(S, x);
    n_set[rc != PIEZO_CTRL_OK]++;
    if (!ready) {
        if (rc != PIEZO_CTRL_ERR_NOT_INITIALISED) fail("set_state on an uninitialised instance");
        same(S, &before, "set_state error changed the instance");
        return;
    }
    valid = fz_state_valid(x, (const real *)(const void *)&Pok);
    if ((rc == PIEZO_CTRL_OK) != valid) fail(valid ? "set_state rejected a valid state" : "set_state accepted an invalid state");
    if (rc == PIEZO_CTRL_OK) {
        if (memcmp(API(state)(S), x, sizeof x) != 0) fail("set_state: state is not the one given");
        if (memcmp(S->p, before.p, sizeof before.p) != 0) fail("set_state changed the parameters");
    } else {
        same(S, &before, "set_state error changed the state");
    }
}

static void check_ok_step(const inst_t *S, const real *x0, const out_t *o, const snap *before)
{
    const real *x = API(state)(S);
    const real *q = (const real *)(const void *)&Pok;
    real v = x[PIEZO_CTRL_X_v], vp = x0[PIEZO_CTRL_X_v], d = Pok.dv_max * Pok.Ts;
    real up = vp + d, lo = vp - d;
    int i;
    for (i = 0; i < NX; ++i)
        if (!isfinite(x[i])) fail("OK step: a state is not finite");
    if (!isfinite(o->v) || !isfinite(o->tau_pd)) fail("OK step: an output is not finite");
    if (memcmp(&o->v, &v, sizeof v) != 0) fail("OK step: out.v is not the state v");
    if (!(o->saturated == 0 || o->saturated == 1)) fail("OK step: saturated is not 0/1");
    up = Pok.v_max < up ? Pok.v_max : up;
    lo = Pok.v_min > lo ? Pok.v_min : lo;
    if (!(v >= Pok.v_min && v <= Pok.v_max)) fail("OK step: v outside [v_min, v_max]");
    if (!(v >= lo && v <= up)) fail("OK step: |v - v_prev| > dv_max*Ts");
    if (!in_boxes(x, q)) fail("OK step: a projected estimate outside its box");
    if (memcmp(S->p, before->p, sizeof before->p) != 0) fail("step changed the parameters");
}

static void op_steps(inst_t *S, reader *r, int ready, unsigned *clock)
{
    unsigned n = u8(r) % 24u + 1u, mode = u8(r), k;
    real meas[PIEZO_CTRL_NMEAS], ref[3];
    real amp = (real)(0.5 + (u8(r) % 8u)), e = (real)((int)u8(r) - 128) / (real)64;
    for (k = 0; k < n; ++k) {
        snap before;
        real x0[NX] = {0};
        out_t o;
        int rc, fin, i;
        double t = (double)(*clock)++ * 1e-3, w = 2.0 * 3.141592653589793;
        ref[0] = (real)(amp * sin(w * t));
        ref[1] = (real)(amp * w * cos(w * t));
        ref[2] = (real)(-amp * w * w * sin(w * t));
        meas[0] = ref[0] + e;
        meas[1] = ref[1] - e;
        if (mode & 1u) { /* edited inputs: extremes, non-finite, raw bits */
            unsigned m = u8(r) % 3u, j;
            for (j = 0; j < m; ++j) {
                unsigned which = u8(r) % 5u;
                real *slot = which < 2 ? &meas[which] : &ref[which - 2];
                *slot = edit(r, *slot, ref, 3);
            }
        }
        fin = 1;
        for (i = 0; i < 2; ++i) fin &= isfinite(meas[i]) != 0;
        for (i = 0; i < 3; ++i) fin &= isfinite(ref[i]) != 0;
        take(S, &before);
        if (before.have) memcpy(x0, before.x, sizeof x0);
        {
            unsigned char raw[sizeof(inst_t)];
            memcpy(raw, S, sizeof raw);
#ifdef FZ_MASKED
            fz_masked = 0;
#endif
            rc = API(step)(S, meas, ref, &o);
#ifdef FZ_MASKED
            if (rc == PIEZO_CTRL_OK && fz_masked) n_masked++;
#endif
            n_step[rc == PIEZO_CTRL_OK ? 0 : rc == PIEZO_CTRL_ERR_NONFINITE_RESULT ? 1
                   : rc == PIEZO_CTRL_ERR_NONFINITE_INPUT ? 2 : 3]++;
            if (rc == PIEZO_CTRL_OK && o.saturated) n_sat++;
            if (!ready) {
                if (rc != PIEZO_CTRL_ERR_NOT_INITIALISED) fail("step on an uninitialised instance");
            } else if (!fin) {
                if (rc != PIEZO_CTRL_ERR_NONFINITE_INPUT) fail("step: non-finite input not rejected");
            } else if (rc != PIEZO_CTRL_OK && rc != PIEZO_CTRL_ERR_NONFINITE_RESULT) {
                fail("step: unexpected status");
            }
            if (rc == PIEZO_CTRL_OK) {
                check_ok_step(S, x0, &o, &before);
            } else if (rc == PIEZO_CTRL_ERR_NONFINITE_RESULT) {
                same(S, &before, "step error changed the state");
            } else if (memcmp(raw, S, sizeof raw) != 0) {
                fail("step error before the kernel wrote the instance");
            }
        }
    }
}

static void op_reset(inst_t *S, int ready)
{
    snap before;
    int rc;
    take(S, &before);
    rc = API(reset)(S);
    if (!ready) {
        if (rc != PIEZO_CTRL_ERR_NOT_INITIALISED) fail("reset on an uninitialised instance");
        same(S, &before, "reset error changed the instance");
        return;
    }
    if (rc != PIEZO_CTRL_OK) fail("reset of a running instance failed");
    if (memcmp(API(state)(S), x_start, sizeof x_start) != 0) fail("reset: state is not the initial state");
}

static void op_fresh(reader *r)
{
    static inst_t G; /* static: an instance is several KB */
    unsigned char pattern = (unsigned char)u8(r), raw[sizeof(inst_t)];
    real x[NX] = {0};
    real meas[PIEZO_CTRL_NMEAS] = {0}, ref[3] = {0};
    out_t o;
    memset(&G, pattern, sizeof G);
    G.cur = (int)(u8(r) % 5u) - 1;  /* garbage, and sometimes a valid index */
    if (G.ready == PIEZO_CTRL_READY) G.ready ^= 1; /* never initialised: not the magic */
    memcpy(raw, &G, sizeof raw);
    if (API(state)(&G) != 0) fail("state() of a never-initialised instance is not NULL");
    if (API(reset)(&G) != PIEZO_CTRL_ERR_NOT_INITIALISED) fail("reset of a never-initialised instance");
    if (API(set_state)(&G, x) != PIEZO_CTRL_ERR_NOT_INITIALISED) fail("set_state of a never-initialised instance");
    if (API(step)(&G, meas, ref, &o) != PIEZO_CTRL_ERR_NOT_INITIALISED) fail("step of a never-initialised instance");
    if (API(init)(&G, 0) != PIEZO_CTRL_ERR_NULL || API(set_state)(&G, 0) != PIEZO_CTRL_ERR_NULL
        || API(step)(&G, 0, ref, &o) != PIEZO_CTRL_ERR_NULL || API(step)(&G, meas, ref, 0) != PIEZO_CTRL_ERR_NULL)
        fail("a NULL argument is not PIEZO_CTRL_ERR_NULL");
    if (API(init)(0, &P) != PIEZO_CTRL_ERR_NULL || API(reset)(0) != PIEZO_CTRL_ERR_NULL || API(state)(0) != 0)
        fail("a NULL instance is not PIEZO_CTRL_ERR_NULL");
    if (memcmp(raw, &G, sizeof raw) != 0) fail("a never-initialised instance was written");
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static inst_t S;
    static const params_t defaults = FZ_DEFAULT;
    static int registered;
    reader r;
    int ready = 0, ops = 0;
    unsigned clock = 0;
    if (!registered) {
        registered = 1;
        if (getenv("PIEZO_FUZZ_STATS")) atexit(print_stats);
    }
    r.p = data;
    r.n = size;
    memset(&S, 0, sizeof S);
    memset(x_start, 0, sizeof x_start);
    P = defaults;
    Pok = defaults;
    op_init(&S, &r, &ready); /* the first operation is always an init */
    while (r.n > 0 && ops++ < 64) {
        switch (u8(&r) % 8u) {
        case 0: op_init(&S, &r, &ready); break;
        case 1: op_reset(&S, ready); break;
        case 2: op_set_state(&S, &r, ready); break;
        case 3: op_fresh(&r); break;
        default: op_steps(&S, &r, ready, &clock); break;
        }
    }
    return 0;
}
