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
from . import linear

TS_LO, TS_HI = 1e-8, 1e-2
SCAN_PER_DECADE = 4
BISECT_RTOL = 1e-3
LOOP_D = ("y_hat", "tau_hat", "v", "y_prev", "y_dot_prev", "ref_prev")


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
        xc_n, v, tau_pd, _ = F["controller_step_eff"](xc, xp[0:2], ref, pc)
        xp_n = F["plant_step"](xp, xc[self.iv], v, pc[self.iTs], pp)
        zn = ca.vertcat(xp_n, xc_n)
        self.step = ca.Function("sampled_step", [z, ref, pc, pp], [zn, tau_pd])
        self.jac = ca.Function("sampled_jac", [z, ref, pc, pp], [ca.jacobian(zn, z)])
        # broken at the actuator input: state [xp; va; xc], input u
        va, u = ca.SX.sym("va"), ca.SX.sym("u")
        zb = ca.vertcat(xp, va, xc)
        xp_b = F["plant_step"](xp, va, u, pc[self.iTs], pp)
        zbn = ca.vertcat(xp_b, u, xc_n)
        self.open = ca.Function("sampled_open", [zb, u, ref, pc, pp],
                                [ca.jacobian(zbn, zb), ca.jacobian(zbn, u), ca.jacobian(v, zb)])
        self.loop = list(range(self.np_)) + linear.indices(LX, LOOP_D, self.np_)
        self.loop_b = list(range(self.np_ + 1)) + linear.indices(LX, LOOP_D, self.np_ + 1)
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
        the reference at t - Ts), theta_p_hat_inc = 0 (adaptation frozen), primed = 1.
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
        c.update(y_prev=xpp[0], y_dot_prev=xpp[1], ref_prev=refp[:3], theta_p_hat_inc=np.zeros(3), primed=1.0)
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
        Jall = np.array(self._maps[N](Z, R, np.tile(pc[:, None], N), np.tile(self.M.p_plant[:, None], N)))
        n = Z.shape[0]
        rows = []
        for k, (t, label, _, _) in enumerate(pts):
            J = Jall[:, k * n:(k + 1) * n]
            rho = float(np.abs(np.linalg.eigvals(J[np.ix_(self.loop, self.loop)])).max())
            row = dict(t=t, frozen=label, rho=rho)
            if detail:
                row["full_rate"] = (float(np.abs(np.linalg.eigvals(J)).max()) - 1) / Ts
            rows.append(row)
        worst = max(rows, key=lambda r: r["rho"])
        return (worst["rho"], rows) if detail else worst["rho"]

    def margins(self, cfg, Ts, n_points=8):
        """Worst margins over operating points, nominal frozen set."""
        import control
        pc, out = self.p_ctrl(Ts), []
        nominal = linear.frozen_sets(cfg, self.M)[0][1]
        for t in linear.reference_times(cfg, n_points):
            z, ref = self.state(t, nominal, Ts)
            zb = np.concatenate([z[:self.np_], [z[self.np_ + self.iv]], z[self.np_:]])
            vnext = np.array(self.step(z, ref, pc, self.M.p_plant)[0])[self.np_ + self.iv].item()
            A, B, C = (np.array(m) for m in self.open(zb, vnext, ref, pc, self.M.p_plant))
            lb = self.loop_b
            L = control.ss(A[np.ix_(lb, lb)], B[lb].reshape(-1, 1), -C[0, lb].reshape(1, -1), 0, dt=Ts)
            out.append(linear.margins_of(L))
        return dict(gain_margin=linear._min_none(m["gain_margin"] for m in out),
                    gain_margin_lower=max((m["gain_margin_lower"] for m in out if m["gain_margin_lower"]),
                                          default=None),
                    phase_margin_deg=linear._min_none(m["phase_margin_deg"] for m in out),
                    note="loop broken at the actuator input v (ramp end point); nominal frozen set")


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
               full_state_rate_max=max(r["full_rate"] for r in rows))
    if margins:
        out["margins"] = loop.margins(cfg, Ts, n_points) if rho < 1 else None
    return out
