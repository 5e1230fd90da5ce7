"""Metrics of a run: per-period tracking errors, the observer's gain, adaptive states against
their boxes."""
from __future__ import annotations

import math

import numpy as np


def _finite(x):
    x = float(x)
    return x if math.isfinite(x) else None


def period_errors(res):
    """[(t0, t1, rms, max|e|)] of e_p over each full reference period after the first."""
    P = 1.0 / res.cfg["reference"]["frequency_hz"]
    e, t = res.signals["e_p"], res.t
    out, j = [], 1
    while (j + 1) * P <= t[-1] + 1e-9:
        sel = (t > j * P + 1e-12) & (t <= (j + 1) * P + 1e-9)
        out.append((j * P, (j + 1) * P, float(np.sqrt(np.mean(e[sel] ** 2))), float(np.max(np.abs(e[sel])))))
        j += 1
    return out


def _v(res):
    return res.signals["v"] if "v" in res.signals else res.col("v")


def _e2(res):
    return res.signals.get("e_2")


def tau_hat_gain(res, t_from=None):
    """Least-squares gain |tau_hat/tau| = <tau_hat, tau>/<tau, tau> after *t_from*."""
    if "tau_hat" not in res.labels:
        return None
    P = 1.0 / res.cfg["reference"]["frequency_hz"]
    sel = res.t >= (P if t_from is None else t_from)
    if not sel.any():
        sel = res.t >= 0
    tau, th = res.col("tau_pr")[sel], res.col("tau_hat")[sel]
    return _finite(np.dot(th, tau) / max(np.dot(tau, tau), 1e-300))


OBSERVER_KEYS = ("tau_hat_over_tau_gain", "tau_hat_scaled_gain", "rms_e2", "rms_tau_pr", "rms_scaled_e2",
                 "rms_c_tau_pr")


def observer_window(res):
    """The observer's figures over the last full period on the output grid (continuous loop);
    the same definitions as piezoctl.sim.window.observer (the sampled loop's, on every sample)."""
    per = period_errors(res)
    if not per:
        return None
    t0, t1 = per[-1][:2]
    sel = (res.t > t0 + 1e-12) & (res.t <= t1 + 1e-9)
    def eff(name):  # the firmware's split states: hi + res (the effective value)
        res_name = name.replace("[", "_res[") if "[" in name else name + "_res"
        return res.col(name) + (res.col(res_name) if res_name in res.labels else 0.0)
    tau, th = res.col("tau_pr")[sel], eff("tau_hat")[sel]
    ct, ts = res.cfg["plant"]["c"] * tau, th / eff("theta_p_hat[2]")[sel]
    rms = lambda x: _finite(np.sqrt(np.mean(x ** 2)))  # noqa: E731
    return dict(window=[t0, t1], samples=int(sel.sum()),
                tau_hat_over_tau_gain=_finite(np.dot(th, tau) / max(np.dot(tau, tau), 1e-300)),
                tau_hat_scaled_gain=_finite(np.dot(ts, ct) / max(np.dot(ct, ct), 1e-300)),
                rms_e2=rms(tau - th), rms_tau_pr=rms(tau), rms_scaled_e2=rms(ct - ts), rms_c_tau_pr=rms(ct))


def metrics(res):
    """The metrics.json record of one run (non-finite -> None)."""
    m = dict(loop=res.loop, compensated=res.compensated, diverged=res.diverged, t_diverged=res.t_diverged,
             solver_failed=res.solver_failed, solver_message=res.solver_message,
             t_end=_finite(res.t[-1]), wall_time_s=_finite(res.wall_time), solver_stats=res.stats)
    every = (res.stats or {}).get("every_sample")
    if every:  # the sampled loop: accumulated on every sample inside the step (piezoctl.sim.window)
        m["periods"], m["periods_resolution"] = every["periods"], "every sample"
    else:
        m["periods"] = [dict(t0=a, t1=b, rms_e=_finite(r), max_abs_e=_finite(x)) for a, b, r, x in period_errors(res)]
        m["periods_resolution"] = "output grid"
    m["max_abs_v"] = _finite(np.max(np.abs(_v(res))))
    if "v_dot_nn" in res.signals:
        st = res.stats
        m["sliding"] = dict(
            note="Filippov sliding on v'_nn = 0 (k = 0 jump unit), integrated (engine in "
                 "solver_stats) on the sliding field f_- + lambda (f_+ - f_-); windows are [entry, exit] event times",
            sliding_time_s=st.get("sliding_time_s"), sliding_windows=st.get("sliding_windows"),
            transversal_crossings=st.get("jump_crossings"),
            fallback_time_s=st.get("fallback_time_s"), fallback_windows=st.get("fallback_windows"))
    m["max_abs_tau_pr"] = _finite(np.max(np.abs(res.col("tau_pr"))))
    if res.compensated and "tau_hat" in res.labels:
        # the observer's figures over periods[-1], the window of every figure
        obs = every["observer"] if every else observer_window(res)
        if obs:
            m.update({k: obs[k] for k in OBSERVER_KEYS}, observer_window=obs["window"],
                     observer_samples=obs["samples"])
    adapt = {}
    for name in res.labels:
        # the firmware's accumulator residuals / increments (_res, _inc) are not parameters
        if name.startswith(("theta_p_hat", "W_hat", "mu_hat", "K_a_hat", "kappa_ff")) and "_res" not in name \
                and "_inc" not in name:
            x = res.col(name)
            d = dict(final=_finite(x[-1]), min=_finite(np.min(x)), max=_finite(np.max(x)))
            if name in res.bounds:
                lo, hi = res.bounds[name]
                d.update(lo=lo, hi=hi, within=bool(np.all((x >= lo - 1e-12 * max(1, abs(lo)))
                                                          & (x <= hi + 1e-12 * max(1, abs(hi))))))
            adapt[name] = d
    m["adaptive"] = adapt
    return m


def rms_ratio(comp, base):
    """Per-period RMS(e) compensated / baseline (the paper's claim is < 1)."""
    pc, pb = period_errors(comp), period_errors(base)
    return [_finite(a[2] / b[2]) if b[2] > 0 else None for a, b in zip(pc, pb)]
