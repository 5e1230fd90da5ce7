"""Sampled-data stability: plant under ZOH (ramp of v over the sample) closed with
the discrete controller step that becomes firmware.

The one-step map of the sampled loop is built symbolically from the model's
functions exactly as the simulation composes them,

    xc+, v = controller_step(xc, xp[y, y'], ref(t_k), p_ctrl)
    xp+    = plant_step(xp, xc[v], v, Ts, p_plant),

and its Jacobian is exact (CasADi). Ts enters through p_ctrl["Ts"], which the
plant step uses too, so one Function serves every Ts.

Neutral modes. The adaptation states (theta_p_hat, W_hat, mu_hat, K_a_hat) are
integrators with Euler rates O(Ts * gain * error); at the operating points they
give eigenvalues at or next to 1 whatever Ts is, and at a projection bound the
clip makes their rows exactly the identity or zero. They are frozen (held as
parameters at the vertices of their boxes and at the nominal values) and the
loop modes are the eigenvalues of the Jacobian restricted to the loop states
(y, y', tau_pr, y_hat, tau_hat, v and the input memory); "primed" is the constant 1
after the first sample (eigenvalue 0) and is dropped. The full-state spectral
radius is reported for information only, as a rate (rho_full - 1)/Ts.

Stability at Ts: max over operating points x frozen sets of rho(J_loop) < 1.
The largest stable Ts is found on [TS_LO, TS_HI]: a log-spaced scan
(SCAN_PER_DECADE points a decade) locates the first unstable grid point above
the smallest stable one, then bisection (in log Ts) narrows it to a relative
width of BISECT_RTOL. Stability need not be monotone in Ts: the scan is
reported so a user can see it.

Margins: loop broken at the actuator input. The plant side gets its own copy
va of the last applied command (v0 of the ramp) and receives u (v1); the
controller output is its v. Closing u = v gives the loop back (plus the mode
va - xc[v], eigenvalue 0). L(z) = -C (zI - A)^-1 B with dt = Ts.

Evidence, not proof (linear.DISCLAIMER).
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np

import piezoctl
from piezoctl.symbolic.adaptive_laws import MU_BAND_FIELDS
from piezoctl.symbolic.sampled import FF_FIELDS
from . import linear

TS_LO, TS_HI = 1e-8, 1e-2
SCAN_PER_DECADE = 4
BISECT_RTOL = 1e-3
#: firmware-state fields that are not loop states: the frozen adaptation, its last
#: increment, the constant "primed", the band filters of (42), which feed only mu_hat, and the
#: reference feedforward's gains (FF), which multiply only the exogenous reference's increments
NOT_LOOP = linear.ADAPT + ("theta_p_hat_inc", "primed") + tuple(f for f, _ in MU_BAND_FIELDS) + FF_FIELDS


def loop_fields(layout):
    """The loop states of a firmware-state layout (every field but NOT_LOOP): for the paper
    formulation y_hat, tau_hat, v and the input memory; the sampled one adds its estimator."""
    return tuple(f for f, _ in layout.fields if f not in NOT_LOOP)


class SampledLoop:
    def __init__(self, M):
        self.M = M
        F = M.functions
        # the effective-state step: the firmware map in exact arithmetic, without the
        # neutral modes of its float32 accumulator residuals (symbolic.model)
        LP, LX, LC = M.layouts["x_plant"], M.layouts["x_ctrl_eff"], M.layouts["p_ctrl"]
        self.np_, self.nc = LP.size, LX.size
        self.iTs = LC.index("Ts").start
        self.iv = LX.index("v").start
        z = ca.SX.sym("z", self.np_ + self.nc)
        ref = ca.SX.sym("ref", 3)
        pc = ca.SX.sym("pc", LC.size)
        pp = ca.SX.sym("pp", M.p_plant.size)
        xp, xc = z[:self.np_], z[self.np_:]
        xc_n, v, tau_pd, sat = F["controller_step_eff"](xc, xp[0:2], ref, pc)
        xp_n = F["plant_step"](xp, xc[self.iv], v, pc[self.iTs], pp)
        zn = ca.vertcat(xp_n, xc_n)
        self.step = ca.Function("sampled_step", [z, ref, pc, pp], [zn, tau_pd])
        self.jac = ca.Function("sampled_jac", [z, ref, pc, pp], [ca.jacobian(zn, z), sat])
        # broken at the actuator input: state [xp; va; xc], input u
        va, u = ca.SX.sym("va"), ca.SX.sym("u")
        zb = ca.vertcat(xp, va, xc)
        xp_b = F["plant_step"](xp, va, u, pc[self.iTs], pp)
        zbn = ca.vertcat(xp_b, u, xc_n)
        self.open = ca.Function("sampled_open", [zb, u, ref, pc, pp],
                                [ca.jacobian(zbn, zb), ca.jacobian(zbn, u), ca.jacobian(v, zb)])
        loop_d = loop_fields(LX)
        self.loop = list(range(self.np_)) + linear.indices(LX, loop_d, self.np_)
        self.loop_b = list(range(self.np_ + 1)) + linear.indices(LX, loop_d, self.np_ + 1)
        self.ct = linear.CTLinearization(M)
        self._cache, self._maps = {}, {}

    def p_ctrl(self, Ts):
        pc = self.M.p_ctrl.copy()
        pc[self.iTs] = Ts
        return pc

    def _ct_state(self, t, label, frozen):
        """Cached continuous operating point (independent of Ts)."""
        key = (t, label)
        if key not in self._cache:
            ref = linear.reference_at(self.M, t)
            self._cache[key] = (ref, self.ct.state(ref, frozen))
        return self._cache[key]

    def state(self, t, frozen, Ts, label=None):
        """Operating point (linear.CTLinearization.state) + consistent discrete memory.

        The memory holds the inputs of one sample earlier (the ideal plant state and
        the reference at t - Ts), theta_p_hat_inc = 0 (adaptation frozen), primed = 1; the
        sampled formulation's feedforward gains at their initial values (they enter no loop path).
        """
        M = self.M
        ref, xct = self._ct_state(t, label, frozen) if label else (None, None)
        if ref is None:
            ref = linear.reference_at(M, t)
            xct = self.ct.state(ref, frozen)
        LX, LCt = M.layouts["x_ctrl_eff"], M.layouts["x_ctrl_ct"]
        c = LCt.unpack(xct[self.np_:])
        refp = linear.reference_at(M, t - Ts)
        xpp = linear.ideal_plant_state(M, refp)
        c.update(y_prev=xpp[0], y_dot_prev=xpp[1], ref_prev=refp[:3], theta_p_hat_inc=np.zeros(3), primed=1.0,
                 y_est=xct[0], y_dot_est=xct[1], **{f: np.zeros(n) for f, n in MU_BAND_FIELDS})
        c.update({f: M.cfg["initial"][f] for f in FF_FIELDS})
        z = np.concatenate([xct[:self.np_], LX.pack(c)])
        return z, ref[:3]

    def points(self, cfg, Ts, n_points):
        return [(t, label, *self.state(t, fr, Ts, label))
                for t in linear.reference_times(cfg, n_points) for label, fr in linear.frozen_sets(cfg, self.M)]

    def radius(self, cfg, Ts, n_points=8, detail=False, only=None):
        """Worst loop spectral radius at Ts over all points (or frozen set *only*)."""
        pc = self.p_ctrl(Ts)
        pts = [p for p in self.points(cfg, Ts, n_points) if only is None or p[1] == only]
        N = len(pts)
        if N not in self._maps:
            self._maps[N] = self.jac.map(N)
        Z = np.column_stack([p[2] for p in pts])
        R = np.column_stack([p[3] for p in pts])
        Jall, sat = (np.array(a) for a in self._maps[N](Z, R, np.tile(pc[:, None], N),
                                                        np.tile(self.M.p_plant[:, None], N)))
        n = Z.shape[0]
        rows = []
        for k, (t, label, _, _) in enumerate(pts):
            J = Jall[:, k * n:(k + 1) * n]
            rho = float(np.abs(np.linalg.eigvals(J[np.ix_(self.loop, self.loop)])).max())
            row = dict(t=t, frozen=label, rho=rho, saturated=bool(sat.ravel()[k] > 0.5))
            if detail:
                row["full_rate"] = (float(np.abs(np.linalg.eigvals(J)).max()) - 1) / Ts
            rows.append(row)
        # a point whose command the amplifier clips is not a linear operating point: the
        # clipped command's row is the identity (an eigenvalue 1 whatever the gains); such
        # points are counted (saturated_points) and left out of the worst case
        lin = [r for r in rows if not r["saturated"]] or rows
        worst = max(lin, key=lambda r: r["rho"])
        return (worst["rho"], rows) if detail else worst["rho"]

    def reversed_state(self, z, ref, Ts):
        """The sample just after a reversal: tau_hat offset so that the command increment
        v[k+1] - v[k] has the opposite sign (tau_pr stays on the branch travelled so far,
        where the Duhem slope g - alpha|f - tau| of the new direction can be negative).
        The increment is affine in tau_hat away from the network's jumps (W_hat = 0)."""
        pc, i_th = self.p_ctrl(Ts), self.np_ + self.M.layouts["x_ctrl_eff"].index("tau_hat").start
        i_v = self.np_ + self.iv

        def dv(zz):
            return np.array(self.step(zz, ref, pc, self.M.p_plant)[0])[i_v].item() - zz[i_v]
        d0, z1 = dv(z), z.copy()
        z1[i_th] += 1.0
        slope = dv(z1) - d0
        out = z.copy()
        out[i_th] += -2 * d0 / slope if slope != 0 else 0.0
        return out

    def open_loops(self, cfg, Ts, n_points=8, sets=None, reversal=False):
        """[(t, label, A, B, C)]: the loop broken at the actuator input at every operating
        point x frozen set (all 33 by default; *sets*: labels to keep); L(z) = -C (zI - A)^-1 B."""
        pc = self.p_ctrl(Ts)
        pts = [p for p in self.points(cfg, Ts, n_points) if sets is None or p[1] in sets]
        zs, zbs, refs = [], [], []
        for t, label, z, ref in pts:
            if reversal:
                z = self.reversed_state(z, ref, Ts)
            zb = np.concatenate([z[:self.np_], [z[self.np_ + self.iv]], z[self.np_:]])
            zs.append(z), zbs.append(zb), refs.append(ref)
        N = len(pts)
        key = ("open", N)
        if key not in self._maps:
            self._maps[key] = (self.step.map(N), self.open.map(N))
        stepN, openN = self._maps[key]
        R = np.column_stack(refs)
        PC, PP = np.tile(pc[:, None], N), np.tile(self.M.p_plant[:, None], N)
        Zn = np.array(stepN(np.column_stack(zs), R, PC, PP)[0])
        U = Zn[self.np_ + self.iv, :]
        A, B, C = (np.array(m) for m in openN(np.column_stack(zbs), U[None, :], R, PC, PP))
        n, lb = zbs[0].size, self.loop_b
        out = []
        for k, (t, label, _, _) in enumerate(pts):
            Ak = A[:, k * n:(k + 1) * n]
            out.append((t, label, Ak[np.ix_(lb, lb)], B[lb, k], C[0, k * n:(k + 1) * n][lb]))
        return out

    def margins(self, cfg, Ts, n_points=8, sets=("nominal",), reversal=False):
        """Worst margins over operating points x frozen sets (*sets*; None = all 33), with the
        per-point rows: the loop broken at the actuator input (module docstring)."""
        loops = self.open_loops(cfg, Ts, n_points, sets, reversal)
        rows = []
        for (t, label, A, B, C), m in zip(loops, frequency_margins([l[2:] for l in loops], Ts)):
            rows.append(dict(t=t, frozen=label, rho=float(np.abs(np.linalg.eigvals(A + np.outer(B, C))).max()), **m))
        return dict(worst_margins(rows), rows=rows,
                    note="loop broken at the actuator input v (ramp end point); frozen sets: "
                         + ("nominal" if sets == ("nominal",) else "all" if sets is None else ", ".join(sets))
                         + ("; just after a reversal" if reversal else "; on the branch"))


def worst_margins(rows):
    """gain_margin: smallest upward (None = infinite everywhere), gain_margin_lower: largest
    downward (None = no point has one), phase_margin_deg: smallest, over *rows*."""
    up = [r["gain_margin"] for r in rows if r["gain_margin"] is not None]
    lo = [r["gain_margin_lower"] for r in rows if r["gain_margin_lower"] is not None]
    pm = [r["phase_margin_deg"] for r in rows if r["phase_margin_deg"] is not None]
    return dict(gain_margin=min(up) if up else None, gain_margin_lower=max(lo) if lo else None,
                phase_margin_deg=min(pm) if pm else None)


#: frequency grid of the margins: W_PER_DECADE log-spaced points from W_LO rad/s to the
#: Nyquist frequency pi/Ts (a crossing is interpolated linearly between two grid points)
W_LO, W_PER_DECADE = 1e-3, 200


def frequency_margins(loops, Ts):
    """[{gain_margin, gain_margin_lower, phase_margin_deg, w_gain_crossover}] of the discrete
    loops L(z) = -C (zI - A)^-1 B, (A, B, C) each, on the unit circle z = exp(j w Ts).

    Written here rather than with control.stability_margins, which takes 0.3-0.7 s per
    loop for these 15-state loops (264 per worst case, dozens of cases per tune); the
    crossings are those of its definitions (tests/test_linear.py compares the two):
    phase crossings where Im L changes sign with Re L < 0, gain margin -1/Re L there
    (the Nyquist point z = -1 included), gain crossings where |L| crosses 1, phase margin
    180 deg + arg L there, wrapped to (-180, 180]. Upward: the smallest gain margin > 1;
    downward: the largest < 1; phase: the smallest magnitude over the gain crossings (the
    phase a stable loop tolerates, lag or lead, before a crossing reaches -1).
    """
    w = np.logspace(math.log10(W_LO), math.log10(math.pi / Ts), int(W_PER_DECADE * math.log10(math.pi / Ts / W_LO)))
    zc = np.exp(1j * w * Ts)
    return [_crossings(_response(A, B, C, zc), w) for A, B, C in loops]


def _response(A, B, C, z):
    """-C (zI - A)^-1 B at every z: complex Schur form A = Q T Q^H (unitary, so exact for a
    defective A such as the estimator's double pole), then one back substitution of the
    triangular (zI - T) x = Q^H B, vectorized over z."""
    import scipy.linalg
    T, Q = scipy.linalg.schur(A, output="complex")
    b, c = Q.conj().T @ B, C @ Q
    n = T.shape[0]
    x = np.zeros((n, z.size), dtype=complex)
    for i in range(n - 1, -1, -1):
        x[i] = (b[i] + T[i, i + 1:] @ x[i + 1:]) / (z - T[i, i])
    return -(c @ x)


def _crossings(L, w):
    re, im, lm = L.real, L.imag, np.log(np.maximum(np.abs(L), 1e-300))
    gms = []
    for i in np.nonzero(np.signbit(im[:-1]) != np.signbit(im[1:]))[0]:
        f = im[i] / (im[i] - im[i + 1])
        r = re[i] + f * (re[i + 1] - re[i])
        if r < 0:
            gms.append(-1.0 / r)
    if re[-1] < 0:
        gms.append(-1.0 / re[-1])
    pms = []
    for i in np.nonzero(np.signbit(lm[:-1]) != np.signbit(lm[1:]))[0]:
        f = lm[i] / (lm[i] - lm[i + 1])
        z = L[i] + f * (L[i + 1] - L[i])
        pms.append((float(np.degrees(np.angle(-z))), float(w[i] + f * (w[i + 1] - w[i]))))
    up, lo = [g for g in gms if g > 1], [g for g in gms if g < 1]
    pm = min(pms, key=lambda p: abs(p[0])) if pms else (None, None)
    return dict(gain_margin=min(up) if up else None, gain_margin_lower=max(lo) if lo else None,
                phase_margin_deg=None if pm[0] is None else abs(pm[0]), w_gain_crossover=pm[1])


def scan(loop, cfg, lo=TS_LO, hi=TS_HI, per_decade=SCAN_PER_DECADE, n_points=8, only=None):
    n = int(round(math.log10(hi / lo) * per_decade)) + 1
    grid = np.logspace(math.log10(lo), math.log10(hi), n)
    return [(float(Ts), loop.radius(cfg, Ts, n_points, only=only)) for Ts in grid]


def max_stable_Ts(loop, cfg, grid, n_points=8, rtol=BISECT_RTOL, only=None):
    """Bisection between the last stable and first unstable scan point (None if none stable)."""
    stable = [i for i, (_, r) in enumerate(grid) if r < 1]
    if not stable:
        return None
    i = stable[0]
    while i + 1 < len(grid) and grid[i + 1][1] < 1:
        i += 1
    if i + 1 == len(grid):
        return grid[-1][0]
    a, b = grid[i][0], grid[i + 1][0]
    while b / a > 1 + rtol:
        m = math.sqrt(a * b)
        a, b = (m, b) if loop.radius(cfg, m, n_points, only=only) < 1 else (a, m)
    return a


def sampled_analysis(cfg, model=None, n_points=8, margins=True):
    M = model or piezoctl.build_model(cfg)
    loop = SampledLoop(M)
    grid = scan(loop, cfg, n_points=n_points)
    ts_max = max_stable_Ts(loop, cfg, grid, n_points)
    grid_nom = scan(loop, cfg, n_points=n_points, only="nominal")
    ts_nom = max_stable_Ts(loop, cfg, grid_nom, n_points, only="nominal")
    Ts = cfg["target"]["sample_period"]
    rho, rows = loop.radius(cfg, Ts, n_points, detail=True)
    out = dict(note=linear.DISCLAIMER, search_interval=[TS_LO, TS_HI],
               scan=[dict(Ts=t, rho=r, rho_nominal=rn) for (t, r), (_, rn) in zip(grid, grid_nom)],
               max_stable_Ts=ts_max, max_stable_Ts_nominal=ts_nom,
               configured_Ts=Ts, configured_rho=rho, configured_stable=rho < 1,
               configured_worst=max(rows, key=lambda r: r["rho"]),
               saturated_points=sum(r["saturated"] for r in rows),
               full_state_rate_max=max(r["full_rate"] for r in rows))
    if margins:
        out.update(margin_report(loop, cfg, Ts, min(n_points, MARGIN_POINTS)))
    return out


#: operating points per frozen set for the margins (phases (k + 1/2)/4 of a period: both
#: directions, both signs of y_d; the margins barely change along the branch)
MARGIN_POINTS = 4


def _summary(m):
    """A margins() result without its rows, with where the worst values are."""
    rows = m["rows"]
    stable = [r for r in rows if r["rho"] < 1]
    out = dict(worst_margins(stable), stable=len(stable) == len(rows), n=len(rows), n_unstable=len(rows) - len(stable),
               unstable=[dict(t=r["t"], frozen=r["frozen"], rho=r["rho"]) for r in rows if r["rho"] >= 1][:8],
               note=m["note"])
    for key, pick in (("gain_margin", min), ("phase_margin_deg", min)):
        cand = [r for r in stable if r[key] is not None]
        if cand:
            w = pick(cand, key=lambda r: r[key])
            out[key + "_at"] = dict(t=w["t"], frozen=w["frozen"])
    return out


def margin_report(loop, cfg, Ts, n_points=8):
    """margins (nominal frozen set), margins_worst (every frozen set: nominal and the 32 box
    vertices, on-branch operating points) and post_reversal (the same sets just after a
    reversal: reported, not part of the worst case)."""
    nominal = _summary(loop.margins(cfg, Ts, n_points))
    worst = _summary(loop.margins(cfg, Ts, n_points, sets=None))
    rev = _summary(loop.margins(cfg, Ts, n_points, sets=None, reversal=True))
    rev["note"] += (": the Duhem slope of the new direction is g - alpha|f - tau|, negative for a > 2 b_bar, "
                    "so a frozen loop may be transiently unstable there; not part of the worst case")
    return dict(margins=nominal, margins_worst=worst, post_reversal=rev)


def margin_failures(worst, min_gm, min_pm):
    """[(what, measured, required)] of the margin rules a margins_worst summary breaks."""
    out = []
    if not worst["stable"]:
        out.append(("frozen loops stable", f"{len(worst['unstable'])}+ unstable", "all"))
    gm, gl, pm = worst["gain_margin"], worst["gain_margin_lower"], worst["phase_margin_deg"]
    if gm is not None and gm < min_gm:
        out.append(("gain margin (upward)", gm, min_gm))
    if gl is not None and gl > 1.0 / min_gm:
        out.append(("gain margin (downward)", gl, 1.0 / min_gm))
    if pm is not None and pm < min_pm:
        out.append(("phase margin (deg)", pm, min_pm))
    return out


#: the sampled formulation's Ts headroom: its loop must stay stable at this multiple of Ts
#: (a firmware rate that drifts, an overrun, a slower MCU); the paper formulation's configs
#: are asked for stability at Ts only
TS_HEADROOM = {"sampled": 2.0, "paper": 1.0}


def _g(x, f="%.3g"):
    return "none" if x is None else f % x


def margin_verdict(cfg, sd):
    """{failures: [(what, measured, required)], rows: [(label, value)]} of a sampled_analysis
    result against target.min_gain_margin / min_phase_margin_deg (worst over the frozen
    sets) and the formulation's Ts headroom (TS_HEADROOM)."""
    from piezoctl.symbolic.model import formulation
    t = cfg["target"]
    gm_min, pm_min, Ts = t["min_gain_margin"], t["min_phase_margin_deg"], t["sample_period"]
    head = TS_HEADROOM[formulation(cfg)]
    worst, nom, rev = sd.get("margins_worst"), sd.get("margins"), sd.get("post_reversal")
    fails = margin_failures(worst, gm_min, pm_min) if worst else [("margins", None, "computed")]
    mts = sd["max_stable_Ts"]
    if mts is None or mts < head * Ts * (1 - BISECT_RTOL):
        fails.append(("largest stable Ts / Ts", None if mts is None else mts / Ts, head))
    rows = []
    for name, m in (("worst over the frozen sets, on the branch", worst), ("nominal", nom),
                    ("just after a reversal (reported, not in the worst case)", rev)):
        if m:
            rows.append((f"sampled margins, {name}: gain up / gain down / phase (deg)",
                         f"{_g(m['gain_margin'])} / {_g(m['gain_margin_lower'])} / {_g(m['phase_margin_deg'])}"
                         + ("" if m["stable"] else f"; {len(m['unstable'])}+ frozen loops unstable")))
    rows.append(("required: gain up >= / gain down <= / phase >= / largest stable Ts >=",
                 f"{gm_min:g} / {1 / gm_min:.3g} / {pm_min:g} deg / {head:g} x Ts"))
    return dict(failures=fails, rows=rows)
