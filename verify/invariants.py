"""Property checkers for the model's invariants, built on its casadi functions.

Nothing here restates an equation of the paper: f, g, tau', the ramp solution, the
projection, the plant and the controller are all evaluated through
``M.functions``. What is derived here are *bounds* (docs/verification.md,
"## Invariants", has the proofs):

tau bound (piezo and piecewise-linear Duhem, any absolutely continuous input v(t)
    with range V = [v_lo, v_hi])::

        B_up(V) = sup_{v in V} ( f(v) + |g(v)|/alpha)
        B_dn(V) = sup_{v in V} (-f(v) + |g(v)|/alpha)
        min(tau(0), -B_dn) <= tau(t) <= max(tau(0), B_up)

    hence |tau(t)| <= max(|tau(0)|, B(V)), B = max(B_up, B_dn). For the piezo
    case f is bounded and B(R) = a*v_s + b_bar/alpha: the printed claim holds and
    is sharp. For f_out > 0, B grows with max|v| over the input.

closed-loop bounds of the sampled loop (``closed_loop_bounds``): exact for v
    (clip), theta_p_hat / mu_hat / K_a_hat / kappa_ff, kappa_ffd (projection box), tau_pr (tau bound on
    [v_min, v_max]), BIBO for y, y' (L1 norm of the plant's impulse response from
    the plant block's exact Jacobian), e-modification ball for W_hat.

Steppers are pluggable: ``ModelStepper`` wraps the Python (casadi) model; a stepper
for the generated C only needs the same two methods (``project``, ``controller``).
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

EPS = float(np.finfo(float).eps)
HYST = ("alpha", "v_s", "f_in", "f_out", "g_in", "g_out")
PROJECTED = ("theta_p_hat", "mu_hat", "K_a_hat")


# ------------------------------------------------------------------ hysteresis parameters
def hyst_params(M):
    """(alpha, v_s, f_in, f_out, g_in, g_out) of a built model (p_plant layout)."""
    P = M.layouts["p_plant"].unpack(M.p_plant)
    return tuple(float(P[k]) for k in HYST)


def _pieces(v_lo, v_hi, v_s):
    """[v_lo, v_hi] cut at +-v_s: closed pieces on each of which f is affine and g constant."""
    cuts = sorted({v_lo, v_hi, *(c for c in (-v_s, v_s) if v_lo < c < v_hi)})
    return [(cuts[0], cuts[0])] if len(cuts) == 1 else list(zip(cuts[:-1], cuts[1:]))


def fg_sup(M, hp, v_lo, v_hi):
    """(B_up, B_dn) = sup over [v_lo, v_hi] of (+-f + |g|/alpha).

    On each piece f is affine, so +-f peaks at a piece end; g is constant on the
    open piece, read at its midpoint (its one-sided limit at a jump is what the
    supremum over the piece sees). Uses only the model's duhem_fg.
    """
    fg = M.functions["duhem_fg"]
    alpha = hp[0]
    up = dn = -math.inf
    for a, b in _pieces(v_lo, v_hi, hp[1]):
        g = abs(float(fg(0.5 * (a + b), *hp)[1])) / alpha
        for v in (a, b):
            f = float(fg(v, *hp)[0])
            up, dn = max(up, f + g), max(dn, -f + g)
    return up, dn


def tau_bound(cfg, v_range=None, model=None):
    """B with |tau(t)| <= max(|tau(0)|, B) for every input whose values stay in v_range.

    v_range=None means any input: allowed only when f is bounded (f_out = 0, the
    piezo case), where B = a*v_s + b_bar/alpha. With f_out > 0 the bound grows with
    max|v|, so a range is required (ValueError otherwise).
    """
    import piezoctl
    M = model or piezoctl.build_model(cfg)
    hp = hyst_params(M)
    if v_range is None:
        if hp[3] != 0:
            raise ValueError("tau_bound: f_out != 0 makes f unbounded; pass v_range=(v_lo, v_hi)")
        v_range = (-2 * hp[1], 2 * hp[1])  # f, g are constant beyond +-v_s: this covers R
    return max(fg_sup(M, hp, *v_range))


def tau_interval(M, hp, v_lo, v_hi, tau0):
    """Signed form: [min(tau0, -B_dn), max(tau0, B_up)] contains tau(t)."""
    up, dn = fg_sup(M, hp, v_lo, v_hi)
    return min(tau0, -dn), max(tau0, up)


def band_line_extreme(hp):
    """max |tau_lin| of the in-band relaxation lines p*v + s*(g0 - p)/alpha over |v| <= v_s.

    The alternative bound a*v_s + |a - b_bar|/alpha: looser than B when
    a > 2*b_bar and *invalid* when it is smaller than B (B is sharp); kept only
    so the tests can show both facts.
    """
    alpha, v_s, f_in, _, g_in, _ = hp
    return f_in * v_s + abs(g_in - f_in) / alpha


# ------------------------------------------------------------------ exact Duhem paths
_PATHS = {}


def duhem_path(M, hp, vs, tau0):
    """tau after each breakpoint of the piecewise-linear input through vs (exact ramps).

    One mapaccum over the model's duhem_ramp (cached per length).
    """
    vs = np.asarray(vs, dtype=float)
    n = len(vs) - 1
    if n < 1:
        return np.array([tau0])
    if n not in _PATHS:
        ramp = M.functions["duhem_ramp"]
        tau, seg, p = ca.SX.sym("tau"), ca.SX.sym("seg", 2), ca.SX.sym("hp", 6)
        one = ca.Function("ramp1", [tau, seg, p], [ramp(tau, seg[0], seg[1], *ca.vertsplit(p))])
        _PATHS[n] = one.mapaccum("ramps", n)
    segs = np.vstack([vs[:-1], vs[1:]])
    out = np.array(_PATHS[n](tau0, segs, np.asarray(hp, dtype=float))).ravel()
    return np.concatenate([[tau0], out])


def refine(vs, per_segment):
    """Breakpoints with per_segment equal sub-steps: the exact solution is then also
    sampled inside each monotone segment, where an overshoot would peak."""
    out = [vs[0]]
    for a, b in zip(vs[:-1], vs[1:]):
        out += [a + (b - a) * k / per_segment for k in range(1, per_segment + 1)]
    return out


def line_scale(hp, v_max):
    """Bound on |f|, |g|/alpha and |tau_lin| on |v| <= v_max, any region and direction."""
    alpha, v_s, f_in, f_out, g_in, g_out = hp
    return (abs(f_in) + abs(f_out)) * max(v_max, v_s) + (max(abs(g_in), abs(g_out)) + abs(f_in) + abs(f_out)) / alpha


def ramp_rounding(n_ramps, hp, v_max, tau_max):
    """Float64 error bound of n_ramps exact ramps (duhem_ramp).

    Each ramp applies three region relaxations tau_lin(v1) + (tau - tau_lin(v0))*exp(.);
    each has <= 14 roundings (two tau_lin of <= 5 ops, a difference, exp, a
    product, a sum) on quantities <= S = tau_max + line_scale, each <= eps*S, and
    exp's argument alpha*|dv| <= 2*alpha*v_max carries a relative error that
    multiplies |d| <= S. The relaxation is contracting (factor exp(.) <= 1), so
    earlier errors are not amplified: the total is the sum over the ramps.
    """
    S = tau_max + line_scale(hp, v_max)
    return n_ramps * 3 * 14 * EPS * S * (1 + 2 * hp[0] * v_max)


# ------------------------------------------------------------------ rate independence
TIME_LAWS = ("linear", "cosine", "cubic")


def time_law(name, u):
    """(h(u), h'(u)) of a monotone map [0, 1] -> [0, 1] (a reparametrization of one segment)."""
    if name == "linear":
        return u, 1.0
    if name == "cosine":   # zero speed at both ends: stop-and-go
        return 0.5 * (1 - math.cos(math.pi * u)), 0.5 * math.pi * math.sin(math.pi * u)
    if name == "cubic":    # u^3: starts at rest, ends fast
        return u ** 3, 3 * u ** 2
    raise ValueError(name)


def split_at_switches(vs, v_s):
    """Insert the crossings of +-v_s (where g jumps) as breakpoints: inside every
    segment the rate (1) is then smooth, so RK45's error control is valid."""
    out = [vs[0]]
    for a, b in zip(vs[:-1], vs[1:]):
        for c in sorted((c for c in (-v_s, v_s) if min(a, b) < c < max(a, b)), reverse=b < a):
            out.append(c)
        out.append(b)
    return out


def _region_clamp(a, b, v_s):
    """Closed range of the region holding segment [a, b], one ulp inside the outer ones
    so g is read on the segment's side of its jump at |v| = v_s."""
    mid = 0.5 * (a + b)
    if mid > v_s:
        return math.nextafter(v_s, math.inf), math.inf
    if mid < -v_s:
        return -math.inf, math.nextafter(-v_s, -math.inf)
    return -v_s, v_s


def integrate_in_time(M, hp, vs, durations, laws, tau0, rtol=1e-8, atol=1e-10):
    """RK45 (scipy) of tau' = duhem_rate(v(t), v'(t), tau) for the time law
    v(t) = vs[i] + (vs[i+1] - vs[i]) * h_i((t - t_i)/T_i) on segment i.

    Returns (tau at every breakpoint, error bound). The bound is the sum over
    accepted steps of atol + rtol*|tau| (solve_ivp's acceptance test): (1) is
    contracting in tau (d tau'/d tau = -alpha|v'| <= 0), so local errors are not
    amplified later, and RK45 propagates the higher-order solution whose error
    the embedded estimate bounds.
    """
    rate = M.functions["duhem_rate"]
    taus, bound, tau = [tau0], 0.0, tau0
    for a, b, T, law in zip(vs[:-1], vs[1:], durations, laws):
        if a == b:
            taus.append(tau)
            continue
        lo, hi = _region_clamp(a, b, hp[1])

        def rhs(t, x, a=a, b=b, T=T, law=law, lo=lo, hi=hi):
            h, dh = time_law(law, t / T)
            v = min(max(a + (b - a) * h, lo), hi)
            return [float(rate(v, (b - a) * dh / T, x[0], *hp))]

        sol = solve_ivp(rhs, (0.0, T), [tau], method="RK45", rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(sol.message)
        y = np.abs(sol.y[0])
        bound += float(np.sum(atol + rtol * np.maximum(y[:-1], y[1:])))
        tau = float(sol.y[0, -1])
        taus.append(tau)
    return np.array(taus), bound


# ------------------------------------------------------------------ projection steppers
class ModelStepper:
    """The Python model as a stepper. A stepper for the generated C must offer the
    same two methods with the same meaning (flat numpy vectors in x_ctrl / p_ctrl
    layout), so the same state machine can drive it."""

    name = "python-model"

    def __init__(self, M):
        self._proj = M.functions["projection"]
        self._ctrl = M.functions["controller_step"]

    def project(self, theta, rate, lo, hi, dt):
        """The projection block's ``step`` output: theta after one projected Euler step."""
        return float(self._proj(theta, rate, lo, hi, dt)[1])

    def controller(self, x, meas, ref, p_ctrl):
        """x_next of one firmware step."""
        return np.array(self._ctrl(x, meas, ref, p_ctrl)[0]).ravel()

    def __repr__(self):
        return f"<{self.name}>"


def projection_boxes(M, p_ctrl=None):
    """{field: (lo array, hi array)} of the projected estimates, read from p_ctrl."""
    C = M.layouts["p_ctrl"].unpack(M.p_ctrl if p_ctrl is None else p_ctrl)
    box = dict(theta_p_hat=(C["theta_p_min"], C["theta_p_max"]),
               mu_hat=(C["mu_min"], C["mu_max"]), K_a_hat=(C["K_a_hat_min"], C["K_a_hat_max"]))
    for k in ("kappa_ff", "kappa_ffd"):  # the sampled formulation's reference feedforward gains (FF)
        if k + "_min" in C:
            box[k] = (C[k + "_min"], C[k + "_max"])
    return {k: (np.atleast_1d(lo).astype(float), np.atleast_1d(hi).astype(float)) for k, (lo, hi) in box.items()}


def effective(layout, x, name):
    """Value of field *name* of x: hi + res when the firmware holds it split (a
    ``<name>_res`` field, compensated float32 accumulation), else the field itself."""
    x = np.asarray(x, dtype=float)
    sl = layout.slices()
    val = x[sl[name]]
    return val + x[sl[name + "_res"]] if name + "_res" in sl else val


def projection_violations(M, x, p_ctrl=None, layout="x_ctrl"):
    """[(label, value, lo, hi, column)] of projected estimates outside their box (or NaN).

    x is one state (vector) or a trajectory (states as columns). Both the stored
    word and, for a split state, the effective value hi + res are checked.
    """
    L = M.layouts[layout]
    X = np.asarray(x, dtype=float)
    X = X[:, None] if X.ndim == 1 else X
    out = []
    for name, (lo, hi) in projection_boxes(M, p_ctrl).items():
        for tag, vals in (("", X[L.index(name)]), ("+res", effective(L, X, name))):
            inside = (vals >= lo[:, None]) & (vals <= hi[:, None])   # False for NaN
            for i, col in zip(*np.nonzero(~inside)):
                label = (f"{name}[{i}]" if len(lo) > 1 else name) + tag
                out.append((label, float(vals[i, col]), float(lo[i]), float(hi[i]), int(col)))
                break   # the first column per field is enough to report
    return out


# ------------------------------------------------------------------ closed loop (sampled)
def smooth_reference(M, times, components):
    """Sum of the model's sinusoid reference over components [(amplitude, frequency_hz, t_shift)].

    Returns a 3 x N array (y_d, y_d', y_d''). Smooth, and |y_d| <= sum of amplitudes.
    """
    ref = M.functions["reference"].map(len(times))
    out = np.zeros((4, len(times)))
    for A, fr, shift in components:
        out += np.array(ref(np.asarray(times) + shift, A, fr))
    return out[:3]


def plant_linear(M):
    """(A, B) of x' = A x + B tau_pr, x = (y, y'), from the plant block (affine, exact Jacobian)."""
    p = M.cfg["plant"]
    F = M.functions["plant"]
    a0 = float(F(0, 0, 0, p["m"], p["b"], p["k"], p["c"])[0])
    col = [float(F(*e, p["m"], p["b"], p["k"], p["c"])[0]) - a0 for e in ((1, 0, 0), (0, 1, 0), (0, 0, 1))]
    if a0 != 0:
        raise ValueError("plant block is not linear through the origin")
    return np.array([[0.0, 1.0], [col[0], col[1]]]), np.array([0.0, col[2]])


def plant_gains(M, x0):
    """(peak |free response| per state, L1 norm of the impulse response per state).

    Sampled on a grid with omega_n*dt <= 2e-3 up to 40 decay times; the sum of
    |h| dt is a Riemann sum whose relative error is O(omega_n*dt) <= 2e-3 (|h| has
    bounded variation per oscillation), covered by the factor 1.01 applied by the
    caller; the tail beyond 40 decay times is < e^-40.
    """
    A, B = plant_linear(M)
    ev, V = np.linalg.eig(A)
    decay, wn = float(-ev.real.max()), float(np.abs(ev).max())
    if decay <= 0:
        raise ValueError("plant not asymptotically stable: no BIBO bound")
    dt = 2e-3 / wn
    t = np.arange(int(math.ceil(40 / decay / dt))) * dt
    modes = np.exp(np.outer(ev, t))                   # e^{A t} = V diag(e^{lambda t}) V^-1
    Vi = np.linalg.inv(V)
    h = np.real(V @ (modes * (Vi @ B)[:, None]))      # impulse response, 2 x len(t)
    free = np.real(V @ (modes * (Vi @ np.asarray(x0, dtype=float))[:, None]))
    l1 = np.sum(np.abs(h), axis=1) * dt
    peak = np.max(np.abs(free), axis=1)
    return peak, l1


def closed_loop_bounds(M, x0, Ts):
    """{label: bound on |state|} for the sampled loop started at z0 = [x_plant; x_ctrl].

    Exact (up to rounding): v in [v_min, v_max]; theta_p_hat, mu_hat, K_a_hat in
    their boxes. tau_pr: tau bound on [v_min, v_max]. y, y': BIBO of the plant,
    |x(t)| <= |free(t)| + ||h||_1 * max|tau_pr| (x1.01 quadrature). W_hat:
    e-modification, ||W_hat|| <= max(||W_hat(0)||, sqrt(n_theta)/k_p1) as long as
    Ts*Gamma*k_p1*|tau_pe| <= 1 (then each Euler step is a convex combination of
    W_hat and Theta*sgn(tau_pe)/k_p1, and every basis value lies in [0, 1]:
    sigmoid = (1 + tanh)/2, jump units are a step or tanh(>= 0)^k, network.py).
    The caller checks that premise on the trajectory.
    """
    LP, LX = M.layouts["x_plant"], M.layouts["x_ctrl"]
    W0 = effective(LX, x0[LP.size:], "W_hat")
    v0 = float(x0[LP.size + LX.index("v").start])
    Pc = M.layouts["p_ctrl"].unpack(M.p_ctrl)
    xp0 = LP.unpack(x0[:LP.size])
    tau_max = max(abs(xp0["tau_pr"]), tau_bound(M.cfg, (Pc["v_min"], Pc["v_max"]), model=M))
    peak, l1 = plant_gains(M, [xp0["y"], xp0["y_dot"]])
    out = dict(y=peak[0] + 1.01 * l1[0] * tau_max, y_dot=peak[1] + 1.01 * l1[1] * tau_max,
               tau_pr=tau_max * (1 + 1e3 * EPS),
               v=max(abs(Pc["v_min"]), abs(Pc["v_max"]), abs(v0)),
               W_hat_norm=max(float(np.linalg.norm(W0)), math.sqrt(M.n_theta) / Pc["k_p1"]))
    for name, (lo, hi) in projection_boxes(M).items():
        out[name] = float(np.max(np.maximum(np.abs(lo), np.abs(hi))))
    out["tau_pe_premise"] = 1.0 / (Ts * Pc["Gamma"] * Pc["k_p1"])
    return out


class SampledSimulator:
    """The firmware loop, controller_step + plant_step, over a fixed horizon (one mapaccum).

    Composed here from the model's functions exactly as the model's sampled step:
    xc+, v = controller_step(xc, xp[y, y'], ref_k); xp+ = plant_step(xp, xc[v], v, Ts).
    The firmware state (x_ctrl, split accumulators included) is simulated, not an
    idealised one; bounds are checked on effective values.
    """

    def __init__(self, M, n_steps):
        F = M.functions
        self.M, self.n = M, int(n_steps)
        LP, LX = M.layouts["x_plant"], M.layouts["x_ctrl"]
        self.np_ = LP.size
        self.Ts = float(M.layouts["p_ctrl"].unpack(M.p_ctrl)["Ts"])
        z = ca.SX.sym("z", LP.size + LX.size)
        ref, pc, pp = ca.SX.sym("ref", 3), ca.SX.sym("pc", M.p_ctrl.size), ca.SX.sym("pp", M.p_plant.size)
        xp, xc = z[:LP.size], z[LP.size:]
        xp_n, xc_n, _, tau_pd, _ = F["sampled_step"](xp, xc, xp[0:2], ref, pc, pp)
        step = ca.Function("firmware_loop_step", [z, ref, pc, pp], [ca.vertcat(xp_n, xc_n), tau_pd])
        self.acc = step.mapaccum("firmware_loop", self.n)

    def x0(self):
        return np.concatenate([self.M.x0("x_plant"), self.M.x0("x_ctrl")])

    def run(self, refs, z0=None):
        """(states after each step, n_z x n; tau_pd of each step) for a 3 x n reference array."""
        z0 = self.x0() if z0 is None else z0
        Z, tpd = self.acc(z0, refs, self.M.p_ctrl, self.M.p_plant)
        return np.array(Z), np.array(tpd).ravel()

    def violations(self, Z, tau_pd, z0=None):
        """[(what, worst value, bound)] of the derived closed-loop bounds."""
        z0 = self.x0() if z0 is None else z0
        M, LP, LX, n = self.M, self.M.layouts["x_plant"], self.M.layouts["x_ctrl"], self.np_
        bnd = closed_loop_bounds(M, z0, self.Ts)
        out = []
        if not np.all(np.isfinite(Z)):
            labels = LP.labels() + LX.labels()
            out.append(("non-finite", sorted({labels[i] for i in np.where(~np.isfinite(Z).all(axis=1))[0]}), None))
        Xc = Z[n:]
        vals = {k: Z[s] for k, s in LP.slices().items()}
        boxed = tuple(projection_boxes(M))   # PROJECTED, and kappa_ff, kappa_ffd in the sampled formulation
        vals.update({k: effective(LX, Xc, k) for k in ("W_hat", "tau_hat") + boxed})
        vals["v"] = Xc[LX.index("v")]   # the applied command (v_acc + v_res is its accumulator)
        for name in ("y", "y_dot", "tau_pr", "v") + boxed:
            worst = float(np.max(np.abs(vals[name]))) if np.all(np.isfinite(vals[name])) else math.inf
            if not worst <= bnd[name]:
                out.append((name, worst, bnd[name]))
        bad = projection_violations(M, Xc)
        if bad:
            out.append(("projection box", bad[0], "step = last item"))
        # tau_pd of step k comes from the state before it: z0, Z[:, 0], ...
        tau_hat_before = np.concatenate([np.atleast_1d(effective(LX, z0[n:], "tau_hat")),
                                         np.ravel(vals["tau_hat"])[:-1]])
        tau_pe = float(np.max(np.abs(tau_pd - tau_hat_before)))
        if not tau_pe <= bnd["tau_pe_premise"]:
            out.append(("W_hat premise Ts*Gamma*k_p1*|tau_pe| <= 1", tau_pe, bnd["tau_pe_premise"]))
        W = float(np.max(np.linalg.norm(vals["W_hat"], axis=0)))
        if not W <= bnd["W_hat_norm"] * (1 + 1e3 * EPS):
            out.append(("||W_hat||", W, bnd["W_hat_norm"]))
        return out
