/*
 * driver.c -- one campaign case: the sampled firmware loop, entirely in C.
 *
 * Hand-written because no library iterates a generated firmware step against a
 * compiled plant without a call back into Python per sample (CasADi's
 * fold/mapaccum would iterate the model's step, not the firmware's C). It holds
 * no equation of its own: the controller is the generated firmware step
 * (piezo_ctrl_step_<sfx>, the object SIL checks), the plant is a generated plant
 * step (campaign_plant.h), and the reference and the sensor model are one
 * CasADi-generated function (campaign_io: the symbolic reference block and the
 * simulator's sensor model). The driver only sequences them and measures.
 *
 * Per sample k (firmware time k*Ts; true time t_k = sum of the jittered intervals):
 *   draws: the sensor noise w_k and the interval's jitter, from the case's own stream
 *          (campaign_noise.h: drawn here, in sample order, so no chunk size matters)
 *   io:    ref = y_d(k*Ts), meas = sensor(plant state, noise w_k, previous measured y)
 *   error: e_k = y_d(k*Ts) - y(t_k) (true position, every sample)
 *   ctrl:  out = piezo_ctrl_step(meas, ref); a negative status is a rejection:
 *          the previous command is held (the header's advice to firmware)
 *   plant: the ramp of v from the previous command to out.v over Ts*(1 + jitter_k)
 * The run stops at divergence: a non-finite plant state or |y| > y_limit.
 */
#include <math.h>

#include "campaign_driver.h"
#include "campaign_io.h"
#include "campaign_noise.h"
#include "campaign_plant.h"

#if CAMPAIGN_PLANT_NX > CAMPAIGN_NXP_MAX
#error "campaign_plant.h: plant state larger than CAMPAIGN_NXP_MAX"
#endif

#if defined(CAMPAIGN_CTRL_F64)
typedef double ctrl_real;
typedef piezo_ctrl_instance_f64 ctrl_instance;
typedef piezo_ctrl_params_f64 ctrl_params;
typedef piezo_ctrl_out_f64 ctrl_out;
#define CTRL_INIT piezo_ctrl_init_f64
#define CTRL_STEP piezo_ctrl_step_f64
#define CTRL_STATE piezo_ctrl_state_f64
#else
typedef float ctrl_real;
typedef piezo_ctrl_instance_f32 ctrl_instance;
typedef piezo_ctrl_params_f32 ctrl_params;
typedef piezo_ctrl_out_f32 ctrl_out;
#define CTRL_INIT piezo_ctrl_init_f32
#define CTRL_STEP piezo_ctrl_step_f32
#define CTRL_STATE piezo_ctrl_state_f32
#endif

int campaign_params_size(void) { return (int)sizeof(ctrl_params); }
int campaign_plant_nx(void) { return CAMPAIGN_PLANT_NX; }
int campaign_case_size(void) { return (int)sizeof(campaign_case); }
int campaign_result_size(void) { return (int)sizeof(campaign_result); }
int campaign_noise_channels(void) { return CAMPAIGN_IO_NW; }

/* 1 if any projected estimate sits on a bound of its box (the projection is acting). */
static int on_projection_bound(const ctrl_real *x, const ctrl_params *P)
{
    int i;
    for (i = 0; i < 3; ++i) {
        ctrl_real th = x[PIEZO_CTRL_X_theta_p_hat + i];
        if (th <= P->theta_p_min[i] || th >= P->theta_p_max[i]) return 1;
    }
    if (x[PIEZO_CTRL_X_mu_hat] <= P->mu_min || x[PIEZO_CTRL_X_mu_hat] >= P->mu_max) return 1;
    if (x[PIEZO_CTRL_X_K_a_hat] <= P->K_a_hat_min || x[PIEZO_CTRL_X_K_a_hat] >= P->K_a_hat_max) return 1;
    return 0;
}

static int plant_ok(const double *xp, double y_limit)
{
    int i;
    for (i = 0; i < CAMPAIGN_PLANT_NX; ++i)
        if (!isfinite(xp[i])) return 0;
    return fabs(xp[0]) <= y_limit;
}

/* The next sample's draws: the sensor's standard normals (CAMPAIGN_IO_NW of them: 1 when
 * y' is differenced from y), then, when the case has jitter, the uniform u of its interval
 * Ts (1 + jitter (2u - 1)) (without jitter u = 1/2: the interval is Ts exactly). */
static double draw(campaign_rng *g, const campaign_zig *z, double w[2], double jitter)
{
    w[0] = rng_normal(g, z);
#if CAMPAIGN_IO_NW > 1
    w[1] = rng_normal(g, z);
#endif
    return jitter > 0.0 ? rng_uniform(g) : 0.5;
}

/* Everything that carries over from one chunk of samples to the next. */
typedef struct {
    ctrl_instance S;
    campaign_rng rng;
    campaign_zig zig;
    double xp[CAMPAIGN_NXP_MAX];
    double y_prev, v_prev, t;
    long k, period;
    int stopped;
} campaign_state;

int campaign_state_size(void) { return (int)sizeof(campaign_state); }

/* Initialise the controller from *params, the plant and the draws from the case; clear the record. */
int campaign_begin(void *state, const campaign_case *c, const void *params, campaign_result *r)
{
    campaign_state *s = (campaign_state *)state;
    const ctrl_params *P = (const ctrl_params *)params;
    int i, st;
    r->steps = 0;
    r->rejections = 0;
    r->first_rejection = 0;
    r->projection_samples = 0;
    r->saturated_samples = 0;
    r->diverged = 0;
    r->t_diverged = 0.0;
    r->max_abs_v = 0.0;
    for (i = 0; i < c->n_periods; ++i) {
        r->sum_sq[i] = 0.0;
        r->max_abs_e[i] = 0.0;
    }
    st = CTRL_INIT(&s->S, P);
    rng_seed(&s->rng, c->noise_key);
    zig_init(&s->zig);
    for (i = 0; i < CAMPAIGN_PLANT_NX; ++i) s->xp[i] = c->x_plant0[i];
    s->y_prev = 0.0;
    s->v_prev = (double)P->init.v;
    s->t = 0.0;
    s->k = 0;
    s->period = 0;
    s->stopped = st != PIEZO_CTRL_OK;
    return st;
}

/* The next n samples (c->trace, if set, holds this chunk's entries); returns the samples
 * done (fewer than n once the run has diverged or ended). */
long campaign_advance(void *state, const campaign_case *c, const void *params, campaign_result *r, long n)
{
    campaign_state *s = (campaign_state *)state;
    const ctrl_params *P = (const ctrl_params *)params;
    const long n_periods = c->n_periods, *start = c->period_start;
    double *trace = c->trace;
    ctrl_out out;
    double xn[CAMPAIGN_NXP_MAX], meas[2], ref[3], y_m, kd, w[2] = {0.0, 0.0}, refp[3];
    double y_prev = s->y_prev, v_prev = s->v_prev, t = s->t, max_v = r->max_abs_v;
    double sq = 0.0, mx = 0.0;  /* the running period's sums, flushed to r when it ends */
    long k = s->k, period = s->period, j, rejections = r->rejections;
    long saturated = r->saturated_samples, projected = r->projection_samples;
    casadi_int iw[CAMPAIGN_IO_SZ_IW + 1];
    double work[CAMPAIGN_IO_SZ_W + 1];
    const double *arg[6];
    double *res[3];
    ctrl_real meas_c[2], ref_c[3];
    int i, st;

    if (s->stopped) return 0;
    refp[0] = c->amplitude;
    refp[1] = c->frequency_hz;
    refp[2] = c->Ts;
    arg[0] = &kd;
    arg[1] = s->xp;
    arg[2] = w;
    arg[3] = &y_prev;
    arg[4] = c->sensor;
    arg[5] = refp;
    res[0] = meas;
    res[1] = &y_m;
    res[2] = ref;
    while (period < n_periods && k >= start[period + 1]) ++period;
    if (period < n_periods) {
        sq = r->sum_sq[period];
        mx = r->max_abs_e[period];
    }
    for (j = 0; j < n && k < c->n_steps; ++j, ++k) {
        const double h = c->Ts * (1.0 + c->jitter * (2.0 * draw(&s->rng, &s->zig, w, c->jitter) - 1.0));
        double e, a;
        kd = (double)k;
        (void)campaign_io(arg, res, iw, work, 0);
        y_prev = y_m;
        e = ref[0] - s->xp[0];
        if (period < n_periods && k >= start[period + 1]) {
            r->sum_sq[period] = sq;
            r->max_abs_e[period] = mx;
            while (period < n_periods && k >= start[period + 1]) ++period;
            sq = period < n_periods ? r->sum_sq[period] : 0.0;
            mx = period < n_periods ? r->max_abs_e[period] : 0.0;
        }
        if (period < n_periods && k >= start[period]) {
            a = fabs(e);
            sq += e * e;
            if (a > mx) mx = a;
        }
        if (trace) {
            trace[5 * j] = t;
            trace[5 * j + 1] = s->xp[0];
            trace[5 * j + 2] = e;
            trace[5 * j + 3] = v_prev;
            trace[5 * j + 4] = y_m;
        }
        meas_c[0] = (ctrl_real)meas[0];
        meas_c[1] = (ctrl_real)meas[1];
        ref_c[0] = (ctrl_real)ref[0];
        ref_c[1] = (ctrl_real)ref[1];
        ref_c[2] = (ctrl_real)ref[2];
        st = CTRL_STEP(&s->S, meas_c, ref_c, &out);
        if (st == PIEZO_CTRL_OK) {
            const double v = (double)out.v;
            if (fabs(v) > max_v) max_v = fabs(v);
            saturated += out.saturated ? 1 : 0;
            projected += on_projection_bound(CTRL_STATE(&s->S), P);
            (void)campaign_plant_step(s->xp, v_prev, v, h, c->p_plant, xn);
            v_prev = v;
        } else {
            if (rejections == 0) r->first_rejection = st;
            ++rejections;
            (void)campaign_plant_step(s->xp, v_prev, v_prev, h, c->p_plant, xn);
        }
        for (i = 0; i < CAMPAIGN_PLANT_NX; ++i) s->xp[i] = xn[i];
        t += h;
        if (!plant_ok(s->xp, c->y_limit)) {
            r->diverged = 1;
            r->t_diverged = t;
            s->stopped = 1;
            ++j;
            ++k;
            break;
        }
    }
    if (period < n_periods) {
        r->sum_sq[period] = sq;
        r->max_abs_e[period] = mx;
    }
    r->steps = k;
    r->rejections = rejections;
    r->saturated_samples = saturated;
    r->projection_samples = projected;
    r->max_abs_v = max_v;
    s->y_prev = y_prev;
    s->v_prev = v_prev;
    s->t = t;
    s->k = k;
    s->period = period;
    return j;
}

/* n draws of the case's stream, in the loop's order: w[CAMPAIGN_IO_NW * i + c] the sensor
 * normals of sample i, u[i] its jitter uniform in [0, 1) (when jitter > 0). The loop's
 * draws, for the tests of their statistics. */
void campaign_draws(const uint64_t key[4], double jitter, long n, double *w, double *u)
{
    campaign_rng g;
    campaign_zig z;
    double wi[2] = {0.0, 0.0};
    long i;
    int m;
    rng_seed(&g, key);
    zig_init(&z);
    for (i = 0; i < n; ++i) {
        const double ui = draw(&g, &z, wi, jitter);
        for (m = 0; m < CAMPAIGN_IO_NW; ++m) w[CAMPAIGN_IO_NW * i + m] = wi[m];
        if (jitter > 0.0) u[i] = ui;
    }
}

/* The generator's first n words from *key*, and the ziggurat's layer table: what the tests
 * check against the published algorithms (tests/test_campaign_noise.py). */
void campaign_noise_words(const uint64_t key[4], long n, uint64_t *out)
{
    campaign_rng g;
    long i;
    rng_seed(&g, key);
    for (i = 0; i < n; ++i) out[i] = rng_next(&g);
}

void campaign_noise_table(uint64_t *k, double *w, double *f)
{
    campaign_zig z;
    int i;
    zig_init(&z);
    for (i = 0; i < ZIG_LAYERS; ++i) {
        k[i] = z.k[i];
        w[i] = z.w[i];
        f[i] = z.f[i];
    }
}
