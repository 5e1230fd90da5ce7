"""Linearized stability of the continuous closed loop (frozen time, frozen parameters).

Everything is derived from the symbolic model's functions: A = d(closed_loop_ct)/dx
and the actuator channel are exact CasADi Jacobians; nothing here restates an
equation of the paper.

Operating points. For a time t on the reference (phases (k + 1/2)/n of a period, n != 2 mod 4,
so y_d' != 0 and the Duhem branch is well defined), the loop is put on its ideal
manifold: y = y_d, y' = y_d', tau_pr such that the plant's y'' equals y_d'' (the
plant block is affine in tau_pr, so one secant solves it), e_1 = 0, tau_hat = tau_pd
(tau_pe = 0, the compensator at rest), W_hat at its initial value, and v such that
tau_pr lies on the major Duhem branch of the reference's direction (traced with
the exact duhem_ramp block; branch_voltage). The sign of v' at that point
(= sign of tau_pd') is the Duhem branch actually linearized; both branches occur
along a period and are reported separately.

Frozen parameters. theta_p_hat, mu_hat and K_a_hat are frozen at every vertex of
their projection boxes, and at the nominal values (true theta_p, mu = a_min/a,
K_a_hat = a). Their adaptation states are then removed: the "loop" matrix is A
restricted to the loop states (y, y', tau_pr, y_hat, tau_hat, v). The full
36-state Jacobian is reported as well: its adaptation rows are bilinear in the
errors (tau_pe*S, Y*r_p), so at a large-error state they can contribute
right-half-plane eigenvalues (the +299 at t = 0 of the default config is the
tau_hat / mu_hat / K_a_hat triangle driven by tau_pe*S), and at a vertex the
projection zeroes rows (exact zero eigenvalues).

These linearizations are evidence, not proof: the loop is time-varying and
adaptive, and only the Lyapunov conditions (verify.gains) are a proof.
"""
from __future__ import annotations

import itertools

import casadi as ca
import numpy as np

import piezoctl
from . import gains

LOOP_CT = ("y", "y_dot", "tau_pr", "y_hat", "tau_hat", "v")
ADAPT = ("theta_p_hat", "W_hat", "mu_hat", "K_a_hat")
DISCLAIMER = ("frozen-time, frozen-parameter linearizations are evidence, not a proof, for this "
              "time-varying adaptive loop; the Lyapunov conditions (check-gains) are the proof")


# ----------------------------------------------------------------- set-up helpers
def with_gains(cfg, **changes):
    """Copy of cfg with [gains] (and dotted 'table.key') entries replaced."""
    from piezoctl.config import copy_config
    out = copy_config(cfg)
    for k, v in changes.items():
        t, key = k.split(".") if "." in k else ("gains", k)
        out[t][key] = v
    return out


def hyst_params(M):
    P = M.layouts["p_plant"].unpack(M.p_plant)
    return [P[k] for k in ("alpha", "v_s", "f_in", "f_out", "g_in", "g_out")]


def reference_times(cfg, n_points):
    """Phases (k + 1/2)/n of one reference period; n = 2 mod 4 would hit a turning point."""
    if n_points % 4 == 2:
        raise ValueError(f"n_points = {n_points} puts a point on a reference turning point (y_d' = 0)")
    period = 1.0 / cfg["reference"]["frequency_hz"]
    return [(k + 0.5) / n_points * period for k in range(n_points)]


def reference_at(M, t):
    r = M.cfg["reference"]
    return np.array(M.functions["reference"](t, r["amplitude"], r["frequency_hz"])).ravel()


#: Hysteresis models whose plant state is (y, y', tau_pr): the frozen-loop analyses place
#: their operating points on that state's ideal manifold and Duhem branches.
FROZEN_LOOP_MODELS = ("piezo", "piecewise_linear", "bouc_wen")


def require_frozen_loop_plant(cfg):
    """ConfigError unless the plant's hysteresis has the (y, y', tau_pr) state these analyses use.

    A Prandtl-Ishlinskii plant carries its plays in the state, and where they sit on the
    reference depends on the whole history, not on the reference point; such a plant is
    checked in the sampled simulation, by the sampled baseline's margins along a run, and
    in the campaign."""
    from piezoctl.config import ConfigError
    model = cfg["hysteresis"]["model"]
    if model not in FROZEN_LOOP_MODELS:
        raise ConfigError("hysteresis.model", f"the frozen-loop stability analysis needs one of "
                          f"{', '.join(FROZEN_LOOP_MODELS)}, got {model!r} (its plays' positions depend "
                          f"on the history: use simulate --loop sampled or campaign)")


def ideal_plant_state(M, ref):
    """(y, y', tau_pr) on the reference: tau_pr from the (affine) plant block."""
    p = M.cfg["plant"]
    acc = [float(M.functions["plant"](ref[0], ref[1], tau, p["m"], p["b"], p["k"], p["c"])[0]) for tau in (0.0, 1.0)]
    tau = (ref[2] - acc[0]) / (acc[1] - acc[0])
    return np.array([ref[0], ref[1], tau])


def branch_voltage(M, tau, direction):
    """v in [-v_s, v_s] where the major Duhem branch of *direction* (+1 up, -1 down) has tau.

    The branch is traced with the model's exact duhem_ramp from v = -direction*v_s
    (tau = f there), so at the returned v the hysteresis state sits on the
    curve the loop actually travels (where d tau/dv -> f'(v), not the g of the
    anhysteretic point). Bisection; clipped to the band ends.
    """
    hp = hyst_params(M)
    v_s = hp[1]
    start = -direction * v_s
    tau0 = float(M.functions["duhem_fg"](start, *hp)[0])
    branch = lambda v: float(M.functions["duhem_ramp"](tau0, start, v, *hp))  # noqa: E731
    lo, hi = -v_s, v_s   # branch(v) is increasing in v on both branches
    if tau <= branch(lo):
        return lo
    if tau >= branch(hi):
        return hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if branch(mid) < tau else (lo, mid)
    return 0.5 * (lo + hi)


def frozen_sets(cfg, M):
    """[(label, {theta_p_hat, mu_hat, K_a_hat})]: nominal first, then the 32 vertices."""
    p = cfg["plant"]
    theta = np.array(M.functions["plant"](0, 0, 0, p["m"], p["b"], p["k"], p["c"])[1]).ravel()
    box = gains.uncertainty_box(cfg)
    a = M.layouts["p_plant"].unpack(M.p_plant)["f_in"]
    nominal = dict(theta_p_hat=[float(np.clip(t, *box["theta_p"][i])) for i, t in enumerate(theta)],
                   mu_hat=float(np.clip(cfg["bounds"]["a_min"] / a, *box["mu_hat"])),
                   K_a_hat=float(np.clip(a, *box["K_a_hat"])))
    out = [("nominal", nominal)]
    for i, v in enumerate(gains.box_vertices(cfg)):
        out.append((f"vertex{i:02d}", v))
    return out


def indices(layout, names, offset=0):
    sl = layout.slices()
    return [offset + i for n in names for i in range(sl[n].start, sl[n].stop)]


# ----------------------------------------------------------- continuous-time loop
class CTLinearization:
    """Exact Jacobians of closed_loop_ct and of its actuator channel (v')."""

    def __init__(self, M):
        require_frozen_loop_plant(M.cfg)
        self.M = M
        F = M.functions
        LP, LC = M.layouts["x_plant"], M.layouts["x_ctrl_ct"]
        self.np_, self.n = LP.size, LP.size + LC.size
        x = ca.SX.sym("x", self.n)
        r = ca.SX.sym("ref", 4)
        pc = ca.SX.sym("pc", M.p_ctrl.size)
        pp = ca.SX.sym("pp", M.p_plant.size)
        f = F["closed_loop_ct"](x, r, pc, pp)
        sig = F["closed_loop_ct_signals"](x=x, ref=r, p_ctrl=pc, p_plant=pp)
        self.jac = ca.Function("ct_jac", [x, r, pc, pp],
                               [f, ca.jacobian(f, x), ca.jacobian(sig["v_dot"], x), sig["v_dot"], sig["tau_pd"],
                                ca.jacobian(f, r)],
                               ["x", "ref", "p_ctrl", "p_plant"], ["f", "A", "K", "v_dot", "tau_pd", "B_ref"])
        self.loop = indices(LP, ("y", "y_dot", "tau_pr")) + indices(LC, ("y_hat", "tau_hat", "v"), self.np_)
        self.i_tau = LP.index("tau_pr").start
        self.i_v = self.np_ + LC.index("v").start
        vv, vd, tt = ca.SX.sym("v"), ca.SX.sym("vd"), ca.SX.sym("tau")
        hp = hyst_params(M)
        self.dduhem = ca.Function("dduhem", [vv, vd, tt],
                                  [ca.jacobian(F["duhem_rate"](vv, vd, tt, *hp), vd)])

    def state(self, ref, frozen, reversed_=False):
        """Operating point on the ideal manifold (module docstring).

        reversed_: tau_pr stays on the branch travelled so far, but tau_hat is
        offset so that v' has the opposite sign (the instant after a reversal,
        where d tau/dv = g - alpha*|f - tau| can be negative when g < f').
        """
        M = self.M
        xp = ideal_plant_state(M, ref)
        LC = M.layouts["x_ctrl_ct"]
        c = dict(y_hat=xp[0], tau_hat=0.0, theta_p_hat=frozen["theta_p_hat"],
                 W_hat=M.x0("x_ctrl_ct")[LC.index("W_hat")], mu_hat=frozen["mu_hat"],
                 K_a_hat=frozen["K_a_hat"], v=branch_voltage(M, xp[2], 1 if ref[1] >= 0 else -1))
        x = np.concatenate([xp, LC.pack(c)])
        i_th = self.np_ + LC.index("tau_hat").start
        x[i_th] = np.array(self.jac(x, ref, M.p_ctrl, M.p_plant)[4]).item()
        if reversed_:
            vd0 = np.array(self.jac(x, ref, M.p_ctrl, M.p_plant)[3]).item()
            k_b = M.layouts["p_ctrl"].unpack(M.p_ctrl)["k_b"]
            x[i_th] += 2 * vd0 / (frozen["mu_hat"] * k_b)   # tau_pe = -2 v'_0/(mu k_b): v' -> -v'_0
        return x

    def evaluate(self, x, ref, p_ctrl=None, p_plant=None):
        M = self.M
        pc = M.p_ctrl if p_ctrl is None else p_ctrl
        pp = M.p_plant if p_plant is None else p_plant
        f, A, K, vdot, _, Br = (np.array(o) for o in self.jac(x, ref, pc, pp))
        return dict(f=f.ravel(), A=A, K=K.ravel(), v_dot=vdot.item(), B_ref=Br)

    def actuator_channel(self, x, lin):
        """(A_open, B_u, K): the loop broken at the actuator input u = v'.

        The actuator is the v integrator plus the Duhem element, so u enters the
        v row (gain 1) and the tau_pr row (d duhem_rate / d v'); the controller's
        output is K x = d v'/dx. Closing u = K x gives back A exactly.
        """
        B = np.zeros(self.n)
        B[self.i_v] = 1.0
        B[self.i_tau] = float(self.dduhem(x[self.i_v], lin["v_dot"], x[self.i_tau]))
        A_open = lin["A"] - np.outer(B, lin["K"])
        return A_open, B, lin["K"]


def _damping(ev):
    w = np.abs(ev)
    cplx = np.abs(ev.imag) > 1e-9 * np.maximum(w, 1.0)
    return float(np.min(-ev.real[cplx] / w[cplx])) if np.any(cplx) else 1.0


def ct_margins(A_open, B, K, loop):
    """Gain/phase margins of L = -K (sI - A_open)^-1 B (positive feedback u = Kx)."""
    import control
    Al = A_open[np.ix_(loop, loop)]
    L = control.ss(Al, B[loop].reshape(-1, 1), -K[loop].reshape(1, -1), 0)
    return margins_of(L)


def margins_of(L):
    """Margins from every crossover of L, ignoring the w = 0 phase crossing.

    The actuator integrator puts an open-loop pole at s = 0 (z = 1): its phase
    at DC is numerically +-180 and python-control reports a meaningless
    crossing there. Upper gain margin: smallest gm > 1 (None = infinite);
    lower: largest gm < 1 (None = none), phase margin: smallest |pm|.
    """
    import control
    gm, pm, _, wg, wp, _ = (np.atleast_1d(a) for a in control.stability_margins(L, returnall=True))
    keep = np.isfinite(gm) & (wg > 0)
    up = [g for g in gm[keep] if g > 1]
    lo = [g for g in gm[keep] if g < 1]
    pmf = pm[np.isfinite(pm)]
    return dict(gain_margin=min(up) if up else None, gain_margin_lower=max(lo) if lo else None,
                phase_margin_deg=float(pmf[np.argmin(np.abs(pmf))]) if pmf.size else None,
                w_phase_crossover=float(wp[np.isfinite(pm)][np.argmin(np.abs(pmf))]) if pmf.size else None)


def _finite(x):
    x = float(x)
    return x if np.isfinite(x) else None


def ct_analysis(cfg, n_points=8, model=None):
    """Poles over operating points x frozen sets, per Duhem branch; worst cases."""
    M = model or piezoctl.build_model(cfg)
    lin = CTLinearization(M)
    rows = []
    for t in reference_times(cfg, n_points):
        ref = reference_at(M, t)
        for (label, frozen), rev in itertools.product(frozen_sets(cfg, M), (False, True)):
            x = lin.state(ref, frozen, rev)
            ev = lin.evaluate(x, ref)
            loop_ev = np.linalg.eigvals(ev["A"][np.ix_(lin.loop, lin.loop)])
            full_ev = np.linalg.eigvals(ev["A"])
            row = dict(t=t, frozen=label, branch="up" if ev["v_dot"] > 0 else "down", reversal=rev,
                       abscissa=float(loop_ev.real.max()), damping=_damping(loop_ev),
                       fastest=float(np.abs(loop_ev).max()), full_abscissa=float(full_ev.real.max()),
                       poles=loop_ev)
            if label == "nominal" and not rev:
                row.update(ct_margins(*lin.actuator_channel(x, ev), lin.loop))
            rows.append(row)
    return summarize_ct(rows)


def summarize_ct(rows):
    out = dict(note=DISCLAIMER, n_points=len({r["t"] for r in rows}), branches={})
    for br in ("up", "down"):
        sel = [r for r in rows if r["branch"] == br]
        if not sel:
            out["branches"][br] = None
            continue
        w = max(sel, key=lambda r: r["abscissa"])
        out["branches"][br] = dict(
            n=len(sel), spectral_abscissa=w["abscissa"],
            worst_at=dict(t=w["t"], frozen=w["frozen"], just_after_reversal=w["reversal"]),
            min_damping=min(r["damping"] for r in sel), fastest_pole=max(r["fastest"] for r in sel),
            full_state_abscissa=max(r["full_abscissa"] for r in sel))
    nom = [r for r in rows if r["frozen"] == "nominal" and not r["reversal"]]
    out["spectral_abscissa"] = max(r["abscissa"] for r in rows)
    out["min_damping"] = min(r["damping"] for r in rows)
    out["fastest_pole"] = max(r["fastest"] for r in rows)
    out["stable"] = out["spectral_abscissa"] < 0
    out["margins_nominal"] = dict(
        gain_margin=_min_none(r.get("gain_margin") for r in nom),
        phase_margin_deg=_min_none(r.get("phase_margin_deg") for r in nom),
        w_phase_crossover=_min_none(r.get("w_phase_crossover") for r in nom),
        note="loop broken at the actuator input u = v' (v integrator + Duhem); nominal frozen set")
    out["nominal_poles_t0"] = [complex(p) for p in nom[0]["poles"]]
    return out


def _min_none(vals):
    vals = [v for v in vals if v is not None]
    return min(vals) if vals else None


def nlsys_crosscheck(cfg, t=None, model=None, tau_pe=1.0):
    """A, B from control.linearize (forward differences) vs exact, with the error bound.

    The bound per entry is the forward-difference error: eps/2 * |d2f_j/dx_i^2|
    (the larger of both ends of the step plus their difference, which covers a
    linearly varying second derivative) plus the rounding of the two
    evaluations of f divided by eps. The rounding is bounded as for a backward
    stable evaluation with inputs perturbed by kappa = 100 ulps (a few hundred
    operations per rhs): kappa*u*(sum_i |df_j/dz_i| |z_i| + |f_j|) per evaluation.
    Returns (max violation ratio, details); ratio <= 1 means agreement.
    """
    import control
    M = model or piezoctl.build_model(cfg)
    lin = CTLinearization(M)
    F = M.functions["closed_loop_ct"]
    ref = reference_at(M, reference_times(cfg, 8)[1] if t is None else t)
    x0 = lin.state(ref, dict(theta_p_hat=cfg["initial"]["theta_p_hat"], mu_hat=cfg["initial"]["mu_hat"],
                             K_a_hat=cfg["initial"]["K_a_hat"]))
    # tau_hat = tau_pd - tau_pe: keeps v'_nn and tau_pe away from the jump/|.| kinks,
    # which a 1e-6 forward step would otherwise straddle (exact Jacobian: one side).
    x0[lin.np_ + M.layouts["x_ctrl_ct"].index("tau_hat").start] -= tau_pe
    sys = control.nlsys(lambda t_, x, u, params: np.array(F(x, u, M.p_ctrl, M.p_plant)).ravel(),
                        None, states=lin.n, inputs=4, outputs=lin.n, name="closed_loop_ct")
    eps = 1e-6
    fd = control.linearize(sys, x0, ref, eps=eps)
    ex = lin.evaluate(x0, ref)
    xs, us = ca.SX.sym("x", lin.n), ca.SX.sym("u", 4)
    fx = F(xs, us, M.p_ctrl, M.p_plant)
    H = ca.Function("d2", [xs, us], [ca.vertcat(*[ca.diag(ca.hessian(fx[j], ca.vertcat(xs, us))[0]).T
                                                  for j in range(lin.n)])])
    z0 = np.concatenate([x0, ref])
    ulp = 100 * np.finfo(float).eps
    J = np.hstack([ex["A"], ex["B_ref"]])
    f0 = np.abs(ex["f"])
    scale = np.abs(J) @ np.abs(z0) + f0   # first-order sensitivity to input rounding
    worst, where = 0.0, None
    for name, exact, approx, cols in (("A", ex["A"], fd.A, range(lin.n)), ("B", ex["B_ref"], fd.B, range(lin.n, lin.n + 4))):
        for jj, i in enumerate(cols):
            z1 = z0.copy()
            z1[i] += eps
            h = np.maximum(np.abs(np.array(H(z0[:lin.n], z0[lin.n:]))[:, i]),
                           np.abs(np.array(H(z1[:lin.n], z1[lin.n:]))[:, i]))
            h = h + np.abs(np.array(H(z1[:lin.n], z1[lin.n:]))[:, i] - np.array(H(z0[:lin.n], z0[lin.n:]))[:, i])
            tol = eps / 2 * h + 2 * ulp * scale / eps
            r = np.abs(approx[:, jj] - exact[:, jj]) / np.maximum(tol, np.finfo(float).tiny)
            if r.max() > worst:
                worst, where = float(r.max()), (name, int(np.argmax(r)), jj)
    return worst, dict(where=where, max_abs_A=float(np.abs(ex["A"]).max()), x0=x0, ref=ref)
