/*
 * campaign_driver.h -- the case and result records of driver.c (mirrored by the
 * ctypes structures of piezoctl/campaign/native.py; campaign_case_size() and
 * campaign_result_size() let the loader check the mirror).
 */
#ifndef CAMPAIGN_DRIVER_H
#define CAMPAIGN_DRIVER_H

#include <stdint.h>

#include "piezo_ctrl.h"

/* largest plant state the driver holds (Prandtl-Ishlinskii keeps one state per operator) */
#define CAMPAIGN_NXP_MAX 64

typedef struct {
    long n_steps;              /* samples to run */
    double Ts;                 /* nominal sample period (the firmware's) */
    double amplitude;          /* reference amplitude */
    double frequency_hz;       /* reference frequency */
    double y_limit;            /* |y| beyond this is divergence */
    const double *sensor;      /* campaign_io sensor parameters */
    const double *p_plant;     /* plant parameters (campaign_plant.h layout) */
    const double *x_plant0;    /* initial plant state */
    const uint64_t *noise_key; /* 4 words: the state the case's draws start from (campaign_noise.h) */
    double jitter;             /* largest relative deviation of an interval from Ts (0: none) */
    long n_periods;            /* reference periods measured */
    const long *period_start;  /* n_periods + 1 sample indices: period j is [start[j], start[j+1]) */
    double *trace;             /* NULL, or this chunk's t, y, e_p, applied v, measured y: 5 per sample */
} campaign_case;

typedef struct {
    long steps;                /* samples computed */
    long rejections;           /* controller steps that returned an error */
    long first_rejection;      /* status of the first one (0: none) */
    long projection_samples;   /* samples with an estimate on its projection bound */
    long saturated_samples;    /* samples with a command limit active */
    long diverged;             /* 1: the run stopped at divergence */
    double t_diverged;         /* true time of the divergence */
    double max_abs_v;          /* max |v| over the applied commands */
    double *sum_sq;            /* n_periods: sum of e_p^2 over the period */
    double *max_abs_e;         /* n_periods: max |e_p| over the period */
} campaign_result;

int campaign_begin(void *state, const campaign_case *c, const void *params, campaign_result *r);
long campaign_advance(void *state, const campaign_case *c, const void *params, campaign_result *r, long n);
int campaign_state_size(void);
int campaign_params_size(void);
int campaign_plant_nx(void);
int campaign_case_size(void);
int campaign_result_size(void);
int campaign_noise_channels(void);
void campaign_draws(const uint64_t key[4], double jitter, long n, double *w, double *u);
void campaign_noise_words(const uint64_t key[4], long n, uint64_t *out);
void campaign_noise_table(uint64_t *k, double *w, double *f);

#endif /* CAMPAIGN_DRIVER_H */
