"""The plant integration error of the case driver: RK4 at ``campaign.substeps`` per sample
against a fine reference.

The plant step (closed_loop.plant_step) moves the hysteresis exactly along the sample's
ramp of v and integrates y, y' by RK4 at n substeps of h = Ts/n; its global error is
RK4's, O((omega h)^4) for the plant's fastest mode omega = sqrt(k/m), with a constant set
by the commands that drive it. So it is measured, not assumed: the plant alone, from the
config's initial state, driven by the commands a case applied (the driver's trace, with
its jittered intervals), at the box corner of the fastest and least damped mode (m lowest,
k and c highest, b lowest), at n and at FINE_SUBSTEPS substeps; the error is
max |y_n - y_fine| / A over every sample, and beside it max |y'_n - y'_fine| / (A 2 pi f),
the measured rate's (A 2 pi f: the reference's peak rate, the unit of the y' noise).

What it bounds: for any traces e and d, RMS(e + d) and max |e + d| differ from RMS(e)
and max |e| by at most max |d| (triangle inequality), so a y error below :func:`tolerance`
moves a plant-alone trace's last-period fractions by at most TOL_SHARE of the tighter pass
criterion. The closed loop is not continuous in its inputs (projection bounds, command
limits, float32 rounding), so its verdicts are compared at n and at FINE_SUBSTEPS on whole
campaigns beside it (bench/campaign.py, docs/campaign.md).
"""
from __future__ import annotations

import numpy as np

from . import build, native

#: the fine reference: RK4's error falls as n^-4, so 16 substeps hold the error of n below
#: 1/16 of n's own for n <= 8
FINE_SUBSTEPS = 16
#: the share of the tightest criterion (pass_rms_fraction, pass_max_fraction) the plant's
#: integration error may take
TOL_SHARE = 1e-3


def tolerance(cfg) -> float:
    """Largest admissible max |y_n - y_fine| / A."""
    t = cfg["campaign"]
    return TOL_SHARE * min(t["pass_rms_fraction"], t["pass_max_fraction"])


def fastest_corner(cfg, row) -> dict:
    """*row* with the plant at the box corner of the fastest, least damped mode, the most
    forcing (a drawn value lies in x0 (1 -+ r))."""
    t, pl = cfg["campaign"], cfg["plant"]
    return dict(row, m=pl["m"] * (1 - t["m"]), k=pl["k"] * (1 + t["k"]), b=pl["b"] * (1 - t["b"]),
                c=pl["c"] * (1 + t["c"]))


def plant_y(M, substeps, x0, p_plant, v, h):
    """(y, y') after each sample of the plant alone: v ramps v[j] -> v[j+1] over h[j]."""
    import casadi as ca

    step = build.plant_function(M, "plant_y", substeps)
    x, u, p = step.sx_in(0), ca.SX.sym("u", 3), step.sx_in(4)
    f = ca.Function("plant_u", [x, u, p], [step(x, u[0], u[1], u[2], p)]).mapaccum(len(h))
    U = np.vstack([v[:-1], v[1:], h])
    return np.asarray(f(np.asarray(x0, dtype=float), U, np.asarray(p_plant, dtype=float)))[:2]


def integration_error(cfg, M, plan, samples=20000, substeps=None, model=None) -> dict:
    """The error of *substeps* (default campaign.substeps) against FINE_SUBSTEPS on the
    plan's first row of plant hysteresis *model* (default the config's), over its first
    *samples* samples."""
    from .engine import _plant_models, prepare

    n = int(cfg["campaign"]["substeps"] if substeps is None else substeps)
    model = model or cfg["hysteresis"]["model"]
    row = next(r for r in plan.rows if r["model"] == model)
    spec, params = plan.builds[model]
    M = _plant_models(plan.spec, cfg, M)[model]
    K = min(int(samples), int(row["period_start"][-1]))
    _, tr = native.run_case(spec, params, dict(row, period_start=[0, K]), plan.criteria, trace=True)
    t, v = tr[:, 0], tr[:, 3]   # v[j]: the command held from sample j's start (the ramp's v0)
    h = np.diff(t)
    corner = prepare(fastest_corner(cfg, {k: row[k] for k in row if k not in native._PREPARED}), cfg, M, plan.seed)
    y = {s: plant_y(M, s, corner["x_plant0"], corner["p_plant"], v, h) for s in (n, FINE_SUBSTEPS)}
    A, rate = row["amplitude"], row["amplitude"] * 2 * np.pi * row["frequency_hz"]
    e_y = float(np.max(np.abs(y[n][0] - y[FINE_SUBSTEPS][0]))) / A
    e_yd = float(np.max(np.abs(y[n][1] - y[FINE_SUBSTEPS][1]))) / rate
    return dict(model=model, substeps=n, fine_substeps=FINE_SUBSTEPS, samples=len(h), error=e_y,
                error_y_dot=e_yd, tolerance=tolerance(cfg),
                corner={p: corner[p] for p in "mbkc"})
