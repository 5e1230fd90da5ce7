"""`piezoctl tune`: gains satisfying every Lyapunov condition with a margin.

Without a sample rate: CasADi nlpsol (ipopt) over log k_pd, log k_b, log K_pr,
log L1, log L2, nearest to the configured gains in log distance, subject to the
relative margin 1 - rhs/lhs of C1-C4 >= MARGIN (verify.gains.condition_sides,
the same worst case over the box).

With a sample rate: the fastest loop mode grows like k_pd*(kc/m)*a, so the
search lowers k_pd (search_k_pd) and takes the smallest gains meeting C1-C4 at
that k_pd in closed form (gains_for_k_pd: eps from C1, K_pr from C2, k_b from
C3), until the frozen-parameter sampled loop is stable at the rate (spectral
radius < 1 is not smooth in the gains, so it is searched, not optimized). If no
k_pd works, the conflicting constraints are named and the exit code is 1.

Lowering k_pd is not free: C1 ties the Young weight eps to k_pd, so C2 and C3 raise
K_pr ~ 1/(2 eps) and k_b ~ K_pr^2/2, and k_b*mu*K_a is itself a fast loop. Below
about half the k_pd found, no lambda_p is stable at 20 kHz (docs/verification.md).
Among the stable points near it, search_lambda_p takes the one with the largest
proportional gain k_pd*lambda_p: for a slow compensation error d_tau, (22) gives
r_p ~ d_tau/(k_pd + b/(kc)), hence e_p ~ d_tau/(k_pd*lambda_p), so that product
sets the tracking error the loop can reach at the rate.

For controller.formulation = "sampled" (tune_sampled) the margins on every frozen set are the
objectives; with observer.kind = "plant-model" a second stage (tune_plant_model) chooses K_o and
k_b with that observer in the loop, under the same margins, by the firmware loop's tracking
against the sampled baseline on two references (docs/verification.md says why that objective
does not tune to the reference).
"""
from __future__ import annotations

import itertools
import math

import casadi as ca
import numpy as np

from piezoctl.config import copy_config

from . import gains

MARGIN = 0.1
NAMES = ("k_pd", "k_b", "K_pr", "L1", "L2")


def solve_gains(cfg, margin=MARGIN):
    """(gains dict, success) from ipopt: the gains of NAMES nearest (in log distance)
    to the configured ones meeting C1-C4 with *margin*; eps stays as configured.
    The conditions are re-checked numerically after."""
    x = ca.SX.sym("logg", len(NAMES))
    g = dict(cfg["gains"], **{n: ca.exp(x[i]) for i, n in enumerate(NAMES)})
    g0 = np.log([max(cfg["gains"][n], 1e-6) for n in NAMES])
    cons = ca.vertcat(*[1 - rhs / lhs for _, _, lhs, rhs in gains.condition_sides(cfg, g)])
    solver = ca.nlpsol("tune", "ipopt", dict(x=x, f=ca.sumsqr(x - g0), g=cons),
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"})
    # aim 0.1 % above the margin: ipopt meets constraints only to its tolerance
    sol = solver(x0=g0, lbg=margin * (1 + 1e-3), ubg=1.0)
    ok = solver.stats()["success"]
    vals = np.exp(np.array(sol["x"]).ravel())
    return {n: float(v) for n, v in zip(NAMES, vals)}, bool(ok)


def _up(x, digits=6):
    """x rounded up to *digits* significant digits (tidy config values that keep the margin)."""
    e = 10.0 ** (math.floor(math.log10(abs(x))) - digits + 1)
    return float(f"{math.ceil(x / e) * e:.{digits}g}")


def _down(x, digits=6):
    e = 10.0 ** (math.floor(math.log10(abs(x))) - digits + 1)
    return float(f"{math.floor(x / e) * e:.{digits}g}")


def gains_for_k_pd(cfg, k_pd, margin=MARGIN):
    """The smallest gains, at or above the configured ones, meeting C1-C4 with *margin*
    at a given k_pd: eps (young_weight) from C1, then K_pr from C2, k_b from C3,
    L1 from C4; lambda_p is raised so that k_pd*lambda_p keeps the stiffness
    correction of a wrong theta_3 estimate (up to theta_p_max[2] - theta_p_min[2],
    the y-term of Y) dominated (factor 2)."""
    g, box, s = dict(cfg["gains"]), gains.uncertainty_box(cfg), 1.0 - margin
    b = cfg["bounds"]
    g["k_pd"] = k_pd = _down(k_pd)
    g["lambda_p"] = _up(max(g["lambda_p"], 2.0 * (b["theta_p_max"][2] - b["theta_p_min"][2]) / k_pd))
    g["young_weight"] = eps = _down(2.0 * (box["b_over_kc"][0] + k_pd) * s)
    g["K_pr"] = _up(max(g["K_pr"], (1.5 + 1.0 / (2.0 * eps)) / s))
    g["k_b"] = _up(max(g["k_b"], (g["K_pr"] ** 2 / 2 + 1) / (s * box["mu_hat"][0] * box["K_a_hat"][0])))
    g["L1"] = _up(max(g["L1"], 1.5 * g["L2"] ** 2 / s))
    return g


def _with_gains(cfg, g, Ts):
    out = copy_config(cfg)
    out["gains"].update(g)
    out["target"]["sample_period"] = Ts
    return out


def _loop_rho(cfg, n_points=4):
    from . import sampled
    import piezoctl
    return sampled.SampledLoop(piezoctl.build_model(cfg)).radius(cfg, cfg["target"]["sample_period"], n_points)


TS_MARGIN = 1.0  #: stability demanded at TS_MARGIN * Ts (2.0 finds nothing at 20 kHz: docs/verification.md)


def search_k_pd(cfg, Ts, margin=MARGIN, shrink=4.0, max_tries=12, refine=4, ts_margin=TS_MARGIN):
    """Largest k_pd (from the configured one, down by *shrink*, then bisected in log)
    whose gains_for_k_pd are sampled-stable at ts_margin*Ts; returns (gains or None, trace)."""
    trace, k_hi, k_lo, g_lo = [], None, None, None
    k = cfg["gains"]["k_pd"]
    for _ in range(max_tries):
        g = gains_for_k_pd(cfg, k, margin)
        rho = _loop_rho(_with_gains(cfg, g, ts_margin * Ts))
        trace.append((k, rho))
        if rho < 1:
            k_lo, g_lo = k, g
            break
        k_hi, k = k, k / shrink
    if g_lo is None:
        return None, trace
    for _ in range(refine if k_hi is not None else 0):
        k = (k_lo * k_hi) ** 0.5
        g = gains_for_k_pd(cfg, k, margin)
        rho = _loop_rho(_with_gains(cfg, g, ts_margin * Ts))
        trace.append((k, rho))
        if rho < 1:
            k_lo, g_lo = k, g
        else:
            k_hi = k
    return g_lo, trace


#: k_pd candidates below the largest stable one, tried for a larger k_pd*lambda_p
K_PD_STEPS = (1.0, 2.0 ** -0.5, 0.5)
LAMBDA_SPAN = 64.0     #: lambda_p searched in [rule value, LAMBDA_SPAN * rule value]
LAMBDA_BISECT = 6      #: bisection steps in log lambda_p (a factor 64**(1/64) ~ 7 % at the end)


def _largest_stable_lambda(cfg, g, Ts, trace, ts_margin=TS_MARGIN):
    """Largest lambda_p in [g's, LAMBDA_SPAN * g's] (log bisection) with the loop stable at
    ts_margin*Ts, or None when g's own lambda_p is not stable."""
    lo, hi = g["lambda_p"], g["lambda_p"] * LAMBDA_SPAN
    rho = _loop_rho(_with_gains(cfg, g, ts_margin * Ts))
    trace.append((g["k_pd"], lo, rho))
    if rho >= 1:
        return None
    for _ in range(LAMBDA_BISECT):
        mid = _down((lo * hi) ** 0.5)
        rho = _loop_rho(_with_gains(cfg, dict(g, lambda_p=mid), ts_margin * Ts))
        trace.append((g["k_pd"], mid, rho))
        lo, hi = (mid, hi) if rho < 1 else (lo, mid)
    return lo


def search_lambda_p(cfg, g, Ts, margin=MARGIN):
    """(gains, trace): from gains g stable at Ts, the candidate k_pd in K_PD_STEPS * g's k_pd
    (each with its gains_for_k_pd) and its largest stable lambda_p that maximise k_pd*lambda_p."""
    best, trace = None, []
    for f in K_PD_STEPS:
        cand = g if f == 1.0 else gains_for_k_pd(cfg, g["k_pd"] * f, margin)
        lam = _largest_stable_lambda(cfg, cand, Ts, trace)
        if lam is not None and (best is None or cand["k_pd"] * lam > best["k_pd"] * best["lambda_p"]):
            best = dict(cand, lambda_p=lam)
    return best, trace


# ------------------------------------------------------------ the sampled formulation
#: search grid around the analytic centre (sampled_centre): factors on lambda_p and k_pd, and
#: omega_v*Ts of the velocity estimator (1: poles at exp(-1); 2: less phase lag at a resonance
#: inside the loop's band, at twice the velocity noise gain). The smaller lambda_p and k_pd are
#: for a plant whose lightly damped resonance lies inside the band (the actuator of
#: configs/actuator-150V.toml), where the derivative gain must damp it rather than cross over.
LAMBDA_FACTORS, K_PD_FACTORS, OMEGA_V_TS = (1.0, 0.5, 0.25), (1.0, 0.8, 0.64, 1 / 3), (1.0, 2.0)
#: the paper observer's tau_hat does not follow tau_pr, so k_b*tau_pe integrates tau_pd
#: (docs/verification.md): a small k_b keeps that integral from fighting the r_p one
K_B_SAMPLED = 1.0


def sampled_centre(cfg, Ts):
    """(k_pd, lambda_p) at the centre of the search, from the frozen loop's low-order model.

    With v ~ mu_hat (tau_pd + int r_p), the loop from y to the actuator is a PID
    K [D s + P + I/s] with K = a mu_hat c in [a c mu_min, a c], D = k_pd + lambda_p theta_1,
    P = lambda_p (k_pd + theta_2) + 1 - theta_3 and I = lambda_p (docs/verification.md). The
    worst vertex theta_3 = theta_p_max[2] needs P >= 0, lambda_p (k_pd + theta_2) >= theta_3 - 1;
    the crossover K D k/m at the largest K and theta_1 = theta_p_max[0] sets the rate. The
    smallest D meeting P >= 0 is at lambda_p = sqrt(P*/theta_1,max), k_pd = P*/lambda_p.
    """
    b = cfg["bounds"]
    p_star = max(b["theta_p_max"][2] - 1.0, 0.05)
    lam = math.sqrt(p_star / b["theta_p_max"][0])
    return _down(max(p_star / lam - b["theta_p_min"][1], 1e-6)), _down(lam)


def _sampled_candidate(cfg, Ts, k_pd, lam, wTs=1.0):
    out = copy_config(cfg)
    out["gains"].update(k_pd=k_pd, lambda_p=lam, k_b=K_B_SAMPLED)
    out["controller"]["velocity_bandwidth"] = _down(wTs / Ts)
    out["target"]["sample_period"] = Ts
    return out


def _sampled_score(cand, n_points=1):
    """(feasible, worst margins, radius at 2 Ts) of a candidate: the margins of every frozen set."""
    from . import sampled
    import piezoctl
    loop = sampled.SampledLoop(piezoctl.build_model(cand))
    Ts = cand["target"]["sample_period"]
    m = sampled._summary(loop.margins(cand, Ts, n_points, sets=None))
    rho2 = loop.radius(cand, sampled.TS_HEADROOM["sampled"] * Ts, n_points)
    t = cand["target"]
    ok = not sampled.margin_failures(m, t["min_gain_margin"], t["min_phase_margin_deg"]) and rho2 < 1
    return ok, m, rho2


def tune_sampled(cfg, sample_rate):
    """(new cfg, report) for controller.formulation = "sampled": the grid LAMBDA_FACTORS x
    K_PD_FACTORS around sampled_centre, each scored by its worst sampled-data margins over
    every frozen set and its stability at TS_HEADROOM x Ts; of the candidates meeting
    target.min_gain_margin / min_phase_margin_deg and the headroom, the largest lambda_p
    (the integral gain of the loop), then the largest k_pd, then the slower estimator
    (OMEGA_V_TS). With observer.kind = "plant-model", the observer's K_o and k_b are then chosen
    with that observer in the loop (tune_plant_model). Then the full analysis at every
    operating point."""
    from . import sampled
    Ts = 1.0 / sample_rate
    k0, l0 = sampled_centre(cfg, Ts)
    trace, best = [], None
    def key(c):
        return c["gains"]["lambda_p"], c["gains"]["k_pd"], -c["controller"]["velocity_bandwidth"]
    for fl, fk, wTs in itertools.product(LAMBDA_FACTORS, K_PD_FACTORS, OMEGA_V_TS):
        cand = _sampled_candidate(cfg, Ts, _down(k0 * fk), _down(l0 * fl), wTs)
        if best is not None and key(cand) <= key(best):
            continue  # cannot win: the grid is walked from the largest lambda_p down
        ok, m, rho2 = _sampled_score(cand)
        g = cand["gains"]
        trace.append(dict(k_pd=g["k_pd"], lambda_p=g["lambda_p"], omega_v=cand["controller"]["velocity_bandwidth"],
                          gain_margin=m["gain_margin"], gain_margin_lower=m["gain_margin_lower"],
                          phase_margin_deg=m["phase_margin_deg"], stable=m["stable"], rho_headroom=rho2, ok=ok))
        if ok:
            best = cand
    report = dict(search=trace, centre=dict(k_pd=k0, lambda_p=l0), formulation="sampled")
    if best is None:
        out = _sampled_candidate(cfg, Ts, k0, l0)
        b = cfg["bounds"]
        report.update(ok=False, gains=out["gains"], conflict=[
            f"no (k_pd, lambda_p) near ({k0:.3g}, {l0:.3g}) meets gain margin >= {cfg['target']['min_gain_margin']:g}, "
            f"phase margin >= {cfg['target']['min_phase_margin_deg']:g} deg and stability at "
            f"{sampled.TS_HEADROOM['sampled']:g} x Ts on every frozen set at {sample_rate:g} Hz: the vertex "
            f"theta_3 = {b['theta_p_max'][2]:g} with mu_hat = 1 needs lambda_p (k_pd + theta_2) >= theta_3 - 1, "
            f"and theta_1 = {b['theta_p_max'][0]:g} makes that lambda_p a derivative gain the rate does not allow "
            "(a tighter theta_p box closes it)"])
        return out, report
    if best["observer"]["kind"] == "plant-model":
        best, report["observer_search"] = tune_plant_model(best)
    s = sampled.sampled_analysis(best)
    fails = sampled.margin_verdict(best, s)["failures"]
    report.update(gains={k: best["gains"][k] for k in ("k_pd", "lambda_p", "k_b")},
                  velocity_bandwidth=best["controller"]["velocity_bandwidth"],
                  observer=dict(best["observer"]),
                  sampled=dict(Ts=Ts, rho=s["configured_rho"], max_stable_Ts=s["max_stable_Ts"],
                               margins_worst=s["margins_worst"]), solver_success=True,
                  conditions=gains.check_gains(best)["conditions"])
    if fails:
        report.update(ok=False, conflict=[f"{w}: {m} (need {r})" for w, m, r in fails])
        return best, report
    report["ok"] = True
    return best, report


# ------------------------------------------------------- the plant-model observer in the loop
#: K_o (observer.bandwidth) searched as these multiples of the configured one, and k_b among
#: these values: the two gains of the loop tau_pd -> v -> tau_pr -> tau_hat that the paper
#: observer's search (K_B_SAMPLED) leaves alone
K_O_FACTORS, K_B_PLANT_MODEL = (0.5, 1.0, 2.0), (1.0, 10.0)
#: the second reference of the tracking objective: the config's amplitude at this multiple of
#: its frequency, over the same number of periods. The objective is the worse of the two
#: ratios, so no choice rests on one trajectory's samples (docs/verification.md)
HELD_OUT_FREQUENCY = 2.0


def tracking_references(cfg):
    """[(label, cfg)]: the config's reference over its duration, and the held-out one
    (HELD_OUT_FREQUENCY x the frequency, the same number of periods)."""
    held = copy_config(cfg)
    held["reference"]["frequency_hz"] = cfg["reference"]["frequency_hz"] * HELD_OUT_FREQUENCY
    held["simulation"]["duration"] = cfg["simulation"]["duration"] / HELD_OUT_FREQUENCY
    return [("config", cfg), (f"{HELD_OUT_FREQUENCY:g} x frequency", held)]


def _last_period(cfg, compensated):
    """periods[-1] of the sampled firmware loop (compensated) or the sampled baseline, the
    window, sensor and every-sample maxima of `piezoctl run`; None when it diverged. The
    baseline's carries `stable`: its frozen loops at its own states (verify.baseline_margins),
    without which a comparison against it is void."""
    import piezoctl
    from piezoctl import sim
    from . import baseline_margins
    M = piezoctl.build_model(cfg)
    res = sim.simulate(cfg, loop="sampled", compensated=compensated, progress=None, model=M)
    m = sim.metrics(res)
    if m["diverged"] or not m["periods"]:
        return None
    out = dict(m["periods"][-1])
    if not compensated:
        out["stable"] = baseline_margins.margins(M, res)["stable"]
    return out


def baseline_periods(cand):
    """The sampled baseline's periods[-1] on each tracking reference. The baseline (v = tau_pd/a)
    has no observer or compensator, so one run per reference serves every (K_o, k_b)."""
    return [_last_period(c, False) for _, c in tracking_references(cand)]


def tracking_objective(cand, base):
    """(worst RMS ratio, worst max ratio, rows): compensated / sampled baseline over periods[-1],
    like for like (the same loop, gains, Ts, sensor and window), on each tracking reference;
    *base* from baseline_periods. inf where a run diverged or the baseline has no error."""
    rows = []
    for (label, c), b in zip(tracking_references(cand), base):
        p = _last_period(c, True)
        ok = p is not None and b is not None and b["rms_e"] and b["max_abs_e"]
        rows.append(dict(reference=label, rms_e=p and p["rms_e"], max_abs_e=p and p["max_abs_e"],
                         baseline_rms_e=b and b["rms_e"], baseline_max_abs_e=b and b["max_abs_e"],
                         rms_ratio=p["rms_e"] / b["rms_e"] if ok else math.inf,
                         max_ratio=p["max_abs_e"] / b["max_abs_e"] if ok else math.inf))
    return max(r["rms_ratio"] for r in rows), max(r["max_ratio"] for r in rows), rows


def tune_plant_model(cfg):
    """(cfg, trace): K_o in K_O_FACTORS x the configured one and k_b in K_B_PLANT_MODEL, with the
    plant-model observer in the loop. Each candidate must meet the same sampled-data margins and
    2 x Ts headroom as the first stage (_sampled_score); of those, the smallest worst RMS ratio
    compensated / baseline (tracking_objective) whose max |e_p| is no worse than the baseline's on
    every reference, else the smallest worst RMS ratio. The candidate at the configured K_o and
    the first stage's k_b is always scored, so a choice never loses margin or tracking to it.
    When the baseline diverges or is not a stable loop on a reference, the comparison is void
    and cfg is returned unchanged."""
    base = baseline_periods(cfg)
    if not all(b and b["stable"] for b in base):
        # a baseline that diverges or is not a stable loop voids the comparison: no tracking choice
        return cfg, [dict(void="the sampled baseline is not a stable loop on every tracking reference",
                          baseline=base)]
    trace, best, best_key = [], cfg, None
    for f, k_b in itertools.product(K_O_FACTORS, K_B_PLANT_MODEL):
        cand = copy_config(cfg)
        cand["observer"]["bandwidth"] = _down(cfg["observer"]["bandwidth"] * f)
        cand["gains"]["k_b"] = k_b
        ok, m, rho2 = _sampled_score(cand)
        row = dict(K_o=cand["observer"]["bandwidth"], k_b=k_b, gain_margin=m["gain_margin"],
                   phase_margin_deg=m["phase_margin_deg"], rho_headroom=rho2, margins_ok=ok)
        if ok:
            rms, mx, refs = tracking_objective(cand, base)
            row.update(rms_ratio=rms, max_ratio=mx, references=refs)
            key = (mx > 1.0, rms)
            if best_key is None or key < best_key:
                best, best_key = cand, key
        trace.append(row)
    return best, trace


def tune(cfg, sample_rate=None, margin=MARGIN):
    """Return (new cfg, report dict). report["ok"] is False with report["conflict"] when no gains work.

    Without a sample rate: ipopt, gains near the configured ones (eps fixed).
    With one: the largest k_pd whose minimal gains (gains_for_k_pd) are stable in
    sampled data at TS_MARGIN*Ts (search_k_pd), the largest k_pd*lambda_p stable near it
    (search_lambda_p), then the full checks at the rate.
    """
    from piezoctl.symbolic.model import formulation
    if sample_rate is not None and formulation(cfg) == "sampled":
        return tune_sampled(cfg, sample_rate)
    if sample_rate is None:
        out = copy_config(cfg)
        new, ok = solve_gains(cfg, margin=margin)
        out["gains"].update(new)
        report = dict(gains=new, margin=margin, solver_success=ok)
    else:
        Ts = 1.0 / sample_rate
        new, trace = search_k_pd(cfg, Ts, margin)
        report = dict(margin=margin, search=[dict(k_pd=k, rho=r) for k, r in trace])
        if new is None:
            out = _with_gains(cfg, gains_for_k_pd(cfg, trace[-1][0], margin), Ts)
            report.update(ok=False, gains=out["gains"], conflict=[
                f"C1-C4 with margin {margin:g} need k_pd + b/(kc) > young_weight/2 and K_pr > 3/2 + 1/(2 young_weight): "
                f"no k_pd in [{trace[-1][0]:.3g}, {trace[0][0]:.3g}] also gives sampled-data stability at "
                f"{sample_rate:g} Hz (loop spectral radius {min(r for _, r in trace):.4g} at best)"])
            return out, report
        new, lam_trace = search_lambda_p(cfg, new, Ts, margin)
        report["lambda_search"] = [dict(k_pd=k, lambda_p=l, rho=r) for k, l, r in lam_trace]
        out = _with_gains(cfg, new, Ts)
        report.update(gains=new, solver_success=True)
    rep = gains.check_gains(out)
    report["conditions"] = rep["conditions"]
    failing = [c["name"] for c in rep["conditions"] if c["margin"] < margin * (1 - 1e-6) and c["kind"] == "lyapunov"]
    failing += [c["name"] for c in rep["conditions"] if not c["holds"] and c["kind"] == "assumption"]
    if failing or not report["solver_success"]:
        report.update(ok=False, conflict=failing or ["solver did not converge"])
        return out, report
    if sample_rate is not None:
        from . import sampled
        s = sampled.sampled_analysis(out, margins=False)
        report["sampled"] = dict(Ts=1.0 / sample_rate, rho=s["configured_rho"], max_stable_Ts=s["max_stable_Ts"])
        if not s["configured_stable"]:
            report.update(ok=False, conflict=[
                "sampled-data stability at %g Hz over all frozen sets (spectral radius %.4g; largest stable Ts %s s)"
                % (sample_rate, s["configured_rho"], s["max_stable_Ts"])])
            return out, report
    report["ok"] = True
    return out, report
