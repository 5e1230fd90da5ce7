"""`piezoctl tune`: gains satisfying every Lyapunov condition with a margin (CasADi nlpsol).

Decision variables: log k_pd, log k_b, log K_pr, log L1, log L2 (logs keep them
positive and the problem well scaled). Constraints: the relative margin
1 - rhs/lhs of C1-C4 (verify.gains, same worst case over the box) >= MARGIN.
Objective: stay close to the configured gains in log distance; with a sample
rate, k_pd is pushed to its smallest admissible value (C1 + margin), because
the fastest loop mode grows like k_pd*k*c/m (docs/verification.md). The
sampled-data condition itself (spectral radius < 1, not smooth in the gains) is
then *checked* on the result with verify.sampled; if it fails, the conflicting
constraints are named and the exit code is 1.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from piezoctl.config import copy_config

from . import gains

MARGIN = 0.1
NAMES = ("k_pd", "k_b", "K_pr", "L1", "L2")
K_PD_WEIGHT = 1.0


def _conditions_sym(cfg, g):
    """Symbolic (lhs, rhs) of C1-C4 with the gains g (dict of SX) and the box of cfg."""
    box = gains.uncertainty_box(cfg)
    return [(box["b_over_kc"][0] + g["k_pd"], 0.5), (g["K_pr"], 2.0),
            (g["k_b"] * box["mu_hat"][0] * box["K_a_hat"][0], g["K_pr"] ** 2 / 2 + 1),
            (g["L1"], 1.5 * g["L2"] ** 2)]


def solve_gains(cfg, fast=False, margin=MARGIN):
    """(gains dict, success) from ipopt; conditions are re-checked numerically after."""
    x = ca.SX.sym("logg", len(NAMES))
    g = {n: ca.exp(x[i]) for i, n in enumerate(NAMES)}
    g0 = np.log([max(cfg["gains"][n], 1e-6) for n in NAMES])
    w = np.ones(len(NAMES))
    if fast:
        w[0] = 0.0   # k_pd is not held near its configured value...
    obj = ca.sumsqr(ca.sqrt(w) * (x - g0))
    if fast:
        # ...but pulled toward a tenth of the C1 bound (quadratic: a linear pull
        # sends ipopt's Newton step to log k_pd -> -inf, where C1's gradient vanishes);
        # the C1 margin constraint stops it at its bound.
        target = np.log(0.1 * max(gains.k_pd_min(cfg), 1e-12))
        obj += K_PD_WEIGHT * (x[0] - target) ** 2
    cons = ca.vertcat(*[1 - rhs / lhs for lhs, rhs in _conditions_sym(cfg, g)])
    solver = ca.nlpsol("tune", "ipopt", dict(x=x, f=obj, g=cons),
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"})
    # aim 0.1 % above the margin: ipopt meets constraints only to its tolerance
    sol = solver(x0=g0, lbg=margin * (1 + 1e-3), ubg=1.0)
    ok = solver.stats()["success"]
    vals = np.exp(np.array(sol["x"]).ravel())
    return {n: float(v) for n, v in zip(NAMES, vals)}, bool(ok)


def tune(cfg, sample_rate=None, margin=MARGIN):
    """Return (new cfg, report dict). report["ok"] is False with report["conflict"] when no gains work."""
    out = copy_config(cfg)
    new, ok = solve_gains(cfg, fast=sample_rate is not None, margin=margin)
    out["gains"].update(new)
    if sample_rate is not None:
        out["target"]["sample_period"] = 1.0 / sample_rate
    report = dict(gains=new, margin=margin, solver_success=ok)
    rep = gains.check_gains(out)
    report["conditions"] = rep["conditions"]
    failing = [c["name"] for c in rep["conditions"] if c["margin"] < margin and c["kind"] == "lyapunov"]
    failing += [c["name"] for c in rep["conditions"] if not c["holds"] and c["kind"] == "assumption"]
    if failing or not ok:
        report.update(ok=False, conflict=failing or ["solver did not converge"])
        return out, report
    if sample_rate is not None:
        from . import sampled
        s = sampled.sampled_analysis(out, margins=False)
        report["sampled"] = dict(Ts=1.0 / sample_rate, rho=s["configured_rho"], max_stable_Ts=s["max_stable_Ts"])
        if not s["configured_stable"]:
            report.update(ok=False, conflict=[
                "C1 (k_pd > 1/2 - b/(kc), margin %g)" % margin,
                "sampled-data stability at %g Hz (spectral radius %.4g; largest stable Ts %s s)"
                % (sample_rate, s["configured_rho"], s["max_stable_Ts"])])
            return out, report
    report["ok"] = True
    return out, report
