"""Least-squares identification: fit, standard errors, leave-one-loop-out spread,
validation on loops the fit did not see, and the linear baseline.

The fit minimizes sum (y_model - y_measured)^2 over the kept samples
(``record.segment``) with ``scipy.optimize.least_squares`` (trust-region
reflective, bounds, ``x_scale="jac"``) and the CasADi forward-sensitivity
Jacobian (``models.Simulator``); a Prandtl-Ishlinskii model, linear in its weights, by
``scipy.optimize.nnls``. The model always runs over the whole record from
rest at the first sample; leaving samples out only removes their residuals.

Standard errors: s^2 (J^T J)^-1 at the optimum, s^2 = RSS/(n - p). The residuals
are correlated (the model error is periodic, not white), so these are too small;
the leave-one-loop-out (jackknife) spread, refitting with each complete loop's
residuals removed, is the honest one: sd_LOO = sqrt((L-1)/L * sum (x_i - mean)^2).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares, nnls

from . import models
from .record import Record, Segments


@dataclass
class Fit:
    spec: models.Spec
    x: np.ndarray            # params..., offset
    names: tuple[str, ...]
    se: np.ndarray           # Jacobian standard errors
    rms: float               # on the fitted samples
    nfev: int
    success: bool

    def as_dict(self):
        return dict(zip(self.names, map(float, self.x)))


def _bounds(spec, rec):
    lo = list(spec.lower(rec)) + [-np.ptp(rec.y) - np.max(np.abs(rec.y))]
    hi = list(spec.upper(rec)) + [np.ptp(rec.y) + np.max(np.abs(rec.y))]
    return np.array(lo, float), np.array(hi, float)


def fit_linear_model(spec, rec: Record, mask, sim) -> Fit:
    """Weights >= 0 and a free offset by NNLS (offset = o+ - o-) on the design matrix."""
    Z = sim.design(rec.v)[mask]
    A = np.hstack([Z, np.ones((len(Z), 1)), -np.ones((len(Z), 1))])
    sol, _ = nnls(A, rec.y[mask], maxiter=50 * A.shape[1])
    x = np.append(sol[:-2], sol[-2] - sol[-1])
    J = np.hstack([Z, np.ones((len(Z), 1))])
    r = J @ x - rec.y[mask]
    s2 = float(r @ r) / max(len(r) - len(x), 1)
    se = np.sqrt(np.clip(np.diag(s2 * np.linalg.pinv(J.T @ J)), 0, None))
    return Fit(spec, x, spec.params + ("offset",), se, float(np.sqrt(np.mean(r ** 2))), 1, True)


def fit_model(spec, rec: Record, mask, x0=None, sim=None) -> Fit:
    """One bounded least-squares fit of *spec* on the samples where *mask* is true."""
    sim = sim or models.simulator(spec, rec.n)
    if getattr(spec, "linear", False):
        return fit_linear_model(spec, rec, mask, sim)
    lo, hi = _bounds(spec, rec)
    if x0 is None:
        x0 = np.array(list(spec.guess(rec)) + [float(np.mean(rec.y[mask]))])
    x0 = np.clip(x0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))
    cache = {}

    def run(x):
        key = x.tobytes()
        if key not in cache:
            cache.clear()
            y, J = sim(x, rec.v)
            cache[key] = (y[mask] - rec.y[mask], J[mask])
        return cache[key]

    sol = least_squares(lambda x: run(x)[0], x0, jac=lambda x: run(x)[1], bounds=(lo, hi),
                        x_scale="jac", method="trf", xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=200)
    r, J = run(sol.x)
    dof = max(len(r) - len(sol.x), 1)
    s2 = float(r @ r) / dof
    cov = s2 * np.linalg.pinv(J.T @ J)
    names = spec.params + ("offset",)
    return Fit(spec, sol.x, names, np.sqrt(np.clip(np.diag(cov), 0, None)),
               float(np.sqrt(np.mean(r ** 2))), sol.nfev, bool(sol.success))


def leave_one_loop_out(spec, rec, seg: Segments, fit: Fit, keep, sim=None):
    """Jackknife sd of every parameter over the complete loops (module docstring)."""
    sim = sim or models.simulator(spec, rec.n)
    xs = []
    for a, b in seg.loops:
        mask = keep.copy()
        mask[a:b] = False
        xs.append(fit_model(spec, rec, mask, x0=fit.x, sim=sim).x)
    xs = np.array(xs)
    L = len(xs)
    return np.sqrt((L - 1) / L * np.sum((xs - xs.mean(0)) ** 2, axis=0)), xs


def linear_fit(rec, mask):
    """The baseline: y = gain*v + offset by least squares."""
    A = np.column_stack([rec.v[mask], np.ones(mask.sum())])
    (gain, offset), *_ = np.linalg.lstsq(A, rec.y[mask], rcond=None)
    return float(gain), float(offset)


def errors(y_model, y, window):
    """RMS and max |error| on *window*, in µm and in % of the measured span there."""
    e = (y_model - y)[window]
    span = float(np.ptp(y[window]))
    rms, mx = float(np.sqrt(np.mean(e ** 2))), float(np.max(np.abs(e)))
    return dict(rms_um=rms, max_um=mx, span_um=span, rms_pct=100 * rms / span, max_pct=100 * mx / span)


def split(seg: Segments, keep):
    """(fit mask, validation mask) within *keep*: the fit sees the first half of the
    complete loops (and what precedes them), validation is everything after."""
    cut = seg.loops[(len(seg.loops) + 1) // 2][0] if len(seg.loops) > 2 else seg.loops[-1][0]
    fit_mask = keep.copy()
    fit_mask[cut:] = False
    val = np.zeros(len(keep), bool)
    val[cut:] = True
    return fit_mask, val & seg.keep
