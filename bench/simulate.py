"""Benchmark: piezoctl's continuous-loop simulator against a plain SciPy baseline.

    python bench/simulate.py [--duration S] [--quick]

The loop compared is the "without compensator" loop (symbolic/closed_loop.py
baseline_rhs): plant (18) + Duhem (1) + theta_p_hat adaptation (45), v = tau_pd
(44). The compensated loop is not compared: it has a Filippov sliding surface
(v'_nn = 0, docs/reproduction.md) that neither integrator resolves to a tolerance.

The SciPy side (`scipy_rhs`, `scipy_jac`) is what a user without piezoctl would
write from docs/equations.md: it does NOT import piezoctl (the one place besides
symbolic/ where the equations are restated, to check them independently).

Accuracy is matched, not assumed: each solver runs at a ladder of tolerances,
each run is compared with an independent tight reference (SciPy Radau, rtol
1e-11, cross-checked against piezoctl at rtol 1e-12), and the fastest run of each
solver whose max |y - y_ref| on the 1-ms output grid is within the target is the
one timed. The common target is the tightest level both solvers reach (the worse
of their best errors, plus SLACK), but never below REF_MARGIN x the disagreement
of the two tight runs: an error below the reference's own uncertainty cannot be
certified. The ratio is printed from the same command.
"""
import argparse
import os
import sys
import time

import numpy as np
from scipy.integrate import solve_ivp

#: the matched-accuracy target is this many times the reference's uncertainty (the
#: max |dy| between the two independent tight runs), so the target is resolvable.
REF_MARGIN = 10.0
#: relative slack on the common target, so "reaches it" is not decided by a knife edge
SLACK = 1.25
#: timings of the matched pair: best of this many (other jobs share the 2 cores)
REPEAT = 3
#: output grid of piezoctl's continuous loop (simulate.OUTPUT_DT)
OUTPUT_DT = 1e-3
#: tolerance ladders (rtol; atol = rtol/100, as the default config's 1e-8/1e-10)
PIEZO_RTOLS = (1e-6, 1e-7, 1e-8, 1e-9, 1e-10, 1e-11)
SCIPY_RTOLS = (1e-6, 1e-7, 1e-8, 1e-9, 1e-10)


# ----------------------------------------------------------------------------- SciPy baseline
def default_params():
    """The paper scenario's numbers, copied from piezoctl/default.toml (no import)."""
    return dict(m=0.016, b=1.2, k=4500.0, c=0.9,            # plant (18)
                alpha=1.0, a=6.0, b_bar=0.5, v_s=6.0,        # piezo Duhem (10)-(11)
                lam=10.0, k_pd=50.0, beta=0.1,               # (20), (44), (45)
                th_min=np.array([1e-6, 1e-4, 0.5]), th_max=np.array([1e-5, 1e-3, 2.0]),
                th0=np.array([2e-6, 1.5e-4, 1.0]), A=3.0, f=0.1)


def reference(t, P):
    """y_d = A sin(wt) and three derivatives."""
    w = 2 * np.pi * P["f"]
    s, c = np.sin(w * t), np.cos(w * t)
    return P["A"] * s, P["A"] * w * c, -P["A"] * w**2 * s, -P["A"] * w**3 * c


def _terms(t, z, P):
    """Every intermediate of the baseline loop, shared by the RHS and its Jacobian."""
    y, yd, tau, th = z[0], z[1], z[2], z[3:6]
    r0, r1, r2, r3 = reference(t, P)
    lam = P["lam"]
    ydd = (P["k"] * P["c"] * tau - P["b"] * yd - P["k"] * y) / P["m"]            # (18)
    e, ed = r0 - y, r1 - yd                                                        # (19)
    r = ed + lam * e                                                               # (20)
    Y = np.array([r2 + lam * ed, r1 + lam * e, y])                                 # (22) corrected
    rho = P["beta"] * Y * r                                                        # (45)
    free = ~(((th >= P["th_max"]) & (rho > 0)) | ((th <= P["th_min"]) & (rho < 0)))  # standard Proj
    thd = np.where(free, rho, 0.0)
    v = P["k_pd"] * r + Y @ th                                                     # (44)
    edd = r2 - ydd
    Yd = np.array([r3 + lam * edd, r2 + lam * ed, yd])
    vd = P["k_pd"] * (edd + lam * ed) + Yd @ th + Y @ thd                           # product rule on (44)
    band = abs(v) <= P["v_s"]
    fv = P["a"] * np.clip(v, -P["v_s"], P["v_s"])                                  # (10)
    g = P["b_bar"] if band else 0.0                                                # (11)
    return locals()


def scipy_rhs(t, z, P):
    T = _terms(t, z, P)
    taud = P["alpha"] * abs(T["vd"]) * (T["fv"] - T["tau"]) + T["vd"] * T["g"]    # (1)
    return np.r_[T["yd"], T["ydd"], taud, T["thd"]]


def scipy_jac(t, z, P):
    """Analytic d(rhs)/dz (6x6), by the chain rule on _terms (rows are gradients)."""
    T = _terms(t, z, P)
    lam, I = P["lam"], np.eye(6)
    d_ydd = np.array([-P["k"], -P["b"], P["k"] * P["c"], 0, 0, 0]) / P["m"]
    d_e, d_ed = -I[0], -I[1]
    d_r = d_ed + lam * d_e
    d_Y = np.array([lam * d_ed, lam * d_e, I[0]])
    d_thd = (T["free"] * P["beta"])[:, None] * (d_Y * T["r"] + np.outer(T["Y"], d_r))
    d_v = P["k_pd"] * d_r + T["th"] @ d_Y + np.r_[0, 0, 0, T["Y"]]
    d_edd = -d_ydd
    d_Yd = np.array([lam * d_edd, lam * d_ed, I[1]])
    d_vd = (P["k_pd"] * (d_edd + lam * d_ed) + T["th"] @ d_Yd + np.r_[0, 0, 0, T["Yd"]]
            + T["thd"] @ d_Y + T["Y"] @ d_thd)
    d_fv = (P["a"] if T["band"] else 0.0) * d_v
    d_taud = (P["alpha"] * np.sign(T["vd"]) * (T["fv"] - T["tau"]) * d_vd
              + P["alpha"] * abs(T["vd"]) * (d_fv - I[2]) + T["g"] * d_vd)
    return np.vstack([I[1], d_ydd, d_taud, d_thd])


def check_jacobian(P, n=20, seed=0):
    """Max relative error of scipy_jac against central differences at random states."""
    rng = np.random.default_rng(seed)
    worst = 0.0
    for _ in range(n):
        t = rng.uniform(0, 20)
        z = np.r_[rng.normal(0, 2, 3), P["th_min"] + rng.uniform(0.1, 0.9, 3) * (P["th_max"] - P["th_min"])]
        J = scipy_jac(t, z, P)
        h = 1e-6 * np.maximum(1.0, np.abs(z))
        Jfd = np.column_stack([(scipy_rhs(t, z + h[j] * np.eye(6)[j], P)
                                - scipy_rhs(t, z - h[j] * np.eye(6)[j], P)) / (2 * h[j]) for j in range(6)])
        worst = max(worst, np.max(np.abs(J - Jfd)) / max(1.0, np.max(np.abs(J))))
    return worst


def run_scipy(P, duration, rtol, atol, method="BDF"):
    """(t, y, wall, nfev, njev) on the 1-ms output grid."""
    z0 = np.r_[0.0, 0.0, 0.0, P["th0"]]
    t_eval = OUTPUT_DT * np.arange(int(round(duration / OUTPUT_DT)) + 1)
    w = time.perf_counter()
    sol = solve_ivp(scipy_rhs, (0.0, duration), z0, method=method, t_eval=t_eval, rtol=rtol, atol=atol,
                    jac=scipy_jac, args=(P,))
    wall = time.perf_counter() - w
    if not sol.success:
        raise RuntimeError(f"solve_ivp {method} rtol={rtol:g}: {sol.message}")
    return sol.t, sol.y[0], wall, sol.nfev, sol.njev


# ----------------------------------------------------------------------------- piezoctl side
def run_piezoctl(cfg, M, duration, rtol, atol):
    """(t, y, wall, nsteps): the timed call is piezoctl.simulate.simulate (model built once)."""
    from piezoctl.simulate import simulate
    w = time.perf_counter()
    r = simulate(cfg, compensated=False, duration=duration, progress=None, rtol=rtol, atol=atol, model=M)
    wall = time.perf_counter() - w
    if r.diverged or r.solver_failed:
        raise RuntimeError(f"piezoctl rtol={rtol:g}: diverged={r.diverged} {r.solver_message}")
    return r.t, r.col("y"), wall, r.stats["nsteps"]


def _err(t, y, t_ref, y_ref):
    if len(t) != len(t_ref) or np.max(np.abs(t - t_ref)) > 1e-9:
        raise RuntimeError("output grids differ")
    return float(np.max(np.abs(y - y_ref)))


def _pick(rows, target):
    """Fastest run with err <= target (the matched-accuracy point)."""
    ok = [r for r in rows if r["err"] <= target]
    if not ok:
        raise RuntimeError(f"no run reached max|y - y_ref| <= {target:.1e}")
    return min(ok, key=lambda r: r["wall"])


def _ladder(name, rtols, run, t_ref, y_ref):
    rows = []
    for rtol in rtols:
        try:
            t, y, w, n = run(rtol)
        except RuntimeError as e:  # e.g. BDF "step size less than spacing": recorded, not fatal
            print(f"{name:9s} rtol {rtol:.0e}: failed ({e})", flush=True)
            continue
        rows.append(dict(rtol=rtol, wall=w, err=_err(t, y, t_ref, y_ref), y=y))
        print(f"{name:9s} rtol {rtol:.0e}: wall {w:7.2f} s  max|y-y_ref| {rows[-1]['err']:.2e}  {n}", flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    a = ap.parse_args(argv)
    import piezoctl  # only for the piezoctl side; the SciPy functions above do not use it
    cfg = piezoctl.load_config()
    M = piezoctl.build_model(cfg)
    P = default_params()
    print(f"host: {os.cpu_count()} cores, {os.uname().machine}; scenario: baseline loop, {a.duration:g} s")
    print(f"scipy analytic Jacobian vs central differences: max rel err {check_jacobian(P):.1e}")

    t_ref, y_ref, w_ref, _, _ = run_scipy(P, a.duration, 1e-11, 1e-13, "Radau")
    t2, y2, w2, _ = run_piezoctl(cfg, M, a.duration, 1e-12, 1e-14)
    unc = _err(t2, y2, t_ref, y_ref)
    print(f"reference: scipy Radau rtol 1e-11 atol 1e-13 ({w_ref:.1f} s); vs piezoctl rtol 1e-12 "
          f"({w2:.2f} s): max|dy| = {unc:.2e}")

    pz = _ladder("piezoctl", PIEZO_RTOLS, lambda r: _pz(cfg, M, a.duration, r), t_ref, y_ref)
    sp = _ladder("scipy BDF", SCIPY_RTOLS, lambda r: _sp(P, a.duration, r), t_ref, y_ref)

    target = max(REF_MARGIN * unc, SLACK * max(min(r["err"] for r in pz), min(r["err"] for r in sp)))
    p, s = _pick(pz, target), _pick(sp, target)
    # the host is shared (load ~3 on 2 cores): the matched pair is re-timed, best of REPEAT
    p["wall"] = min([p["wall"]] + [_pz(cfg, M, a.duration, p["rtol"])[2] for _ in range(REPEAT - 1)])
    s["wall"] = min([s["wall"]] + [_sp(P, a.duration, s["rtol"])[2] for _ in range(REPEAT - 1)])
    print(f"\nmatched accuracy (max|y - y_ref| <= {target:.1e}): piezoctl rtol {p['rtol']:.0e} "
          f"(err {p['err']:.2e}, {p['wall']:.2f} s) vs scipy BDF rtol {s['rtol']:.0e} "
          f"(err {s['err']:.2e}, {s['wall']:.2f} s)")
    print(f"max |y_piezoctl - y_scipy| = {np.max(np.abs(p['y'] - s['y'])):.2e}")
    ratio = s["wall"] / p["wall"]
    print(f"wall-time ratio scipy/piezoctl = {ratio:.1f}x   goal >= 20x: {'MET' if ratio >= 20 else 'NOT MET'}")
    print(f"piezoctl {a.duration:g}-s scenario wall {p['wall']:.2f} s   goal < 5 s: "
          f"{'MET' if p['wall'] < 5 else 'NOT MET'}")
    d = pz[[r["rtol"] for r in pz].index(1e-8)]["err"] if any(r["rtol"] == 1e-8 for r in pz) else float("nan")
    print(f"piezoctl at the default tolerance (rtol 1e-8): max|y-y_ref| = {d:.2e}")
    return 0


def _pz(cfg, M, duration, rtol):
    t, y, w, n = run_piezoctl(cfg, M, duration, rtol, rtol / 100)
    return t, y, w, f"cvodes steps {n}"


def _sp(P, duration, rtol):
    t, y, w, nf, nj = run_scipy(P, duration, rtol, rtol / 100)
    return t, y, w, f"nfev {nf} njev {nj}"


if __name__ == "__main__":
    sys.exit(main())
