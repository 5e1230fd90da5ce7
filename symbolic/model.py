"""build_model(cfg): every block and both closed loops as named casadi.Functions.

Parameters are symbolic inputs (``p_ctrl``, ``p_plant``), so one generated
artifact serves any gains; the sizes (n_sigmoid, n_jump, substeps) are
structural and fixed at build time.
"""
from dataclasses import dataclass

import casadi as ca
import numpy as np

from . import adaptive_laws as laws
from . import baseline
from . import closed_loop, compensator, controller, hysteresis, network, observer, plant, sampled, tracking
from . import prandtl_ishlinskii
from .layout import Layout
from .projection import proj_rate, proj_step
from .reference import reference


FORMULATIONS = ("paper", "sampled")


def formulation(cfg):
    """controller.formulation of a validated config: "paper" or "sampled" (symbolic.sampled)."""
    return cfg["controller"]["formulation"]


def controller_param_layout(n_sigmoid, form="paper", observer_kind="paper"):
    L = Layout("p_ctrl")
    for name in ("lambda_p", "k_pd", "k_b", "eta", "gamma", "beta", "K_pr", "L1", "L2", "Gamma", "k_p1"):
        L.add(name)
    L.add("theta_p_min", 3).add("theta_p_max", 3)
    for name in ("mu_min", "mu_max", "K_a_hat_min", "K_a_hat_max", "v_s", "tau_p0", "jump_shape",
                 "Ts", "v_min", "v_max", "dv_max"):
        L.add(name)
    if form == "sampled":
        for name in sampled.PARAM_FIELDS + sampled.FF_PARAM_FIELDS:
            L.add(name)
        for name, n in sampled.LEAK_FIELDS:
            L.add(name, n)
    if observer_kind == "plant-model":
        L.add("K_o")  # symbolic.plant_observer
    L.add("V_2", (network.N_INPUTS + 1) * n_sigmoid)
    return L


#: the plant-side Bouc-Wen parameters (symbolic/bouc_wen.py), in p_plant after the Duhem's
BOUC_WEN_FIELDS = ("bw_d", "bw_A", "bw_beta", "bw_gamma")


def plant_param_layout(hysteresis_model="piezo", n_plays=0):
    """p_plant; the Duhem fields always (the controller side's nominal model reads them),
    the Bouc-Wen fields when the plant's hysteresis is Bouc-Wen, pi_r_max and the n_plays
    weights pi_w (PI2) when it is Prandtl-Ishlinskii."""
    L = Layout("p_plant")
    for name in ("m", "b", "k", "c", "alpha", "v_s", "f_in", "f_out", "g_in", "g_out"):
        L.add(name)
    if hysteresis_model == "bouc_wen":
        for name in BOUC_WEN_FIELDS:
            L.add(name)
    if hysteresis_model == "prandtl_ishlinskii":
        L.add("pi_r_max").add("pi_w", n_plays)
    return L


def n_plays(cfg):
    """The number of play operators of a Prandtl-Ishlinskii plant (0 for the other models)."""
    hy = cfg["hysteresis"]
    return len(hy["pi_weights"]) if hy["model"] == "prandtl_ishlinskii" else 0


def _split_sizes(n_theta):
    return dict(y_hat=1, tau_hat=1, theta_p_hat=3, W_hat=n_theta, mu_hat=1, K_a_hat=1)


def _memory_fields():
    """Discrete memory: last inputs (for Delta tau_pd), last theta_hat increment, primed."""
    return [("y_prev", 1), ("y_dot_prev", 1), ("ref_prev", 3), ("theta_p_hat_inc", 3), ("primed", 1)]


def controller_state_layout(n_theta, discrete, effective=False, form="paper"):
    """x_ctrl (firmware: split accumulators + memory), x_ctrl_eff (same without the
    accumulator residuals: what the state means in exact arithmetic), x_ctrl_ct.
    The sampled formulation's firmware state adds its velocity estimator and the band
    filters of (42) (adaptive_laws.MU_BAND_FIELDS), and the gains of its reference feedforward
    (sampled.FF_FIELDS) after v: initial-state fields, which lead the layout."""
    name = "x_ctrl_ct" if not discrete else ("x_ctrl_eff" if effective else "x_ctrl")
    L = Layout(name)
    for f, n in _split_sizes(n_theta).items():
        L.add(f, n)
    L.add("v")
    if discrete and form == "sampled":
        for f in sampled.FF_FIELDS:
            L.add(f)
    if discrete and not effective:
        for f, n in _split_sizes(n_theta).items():
            L.add(f + "_res", n)
        L.add("v_acc").add("v_res")
    if discrete:
        for f, n in _memory_fields():
            L.add(f, n)
    if discrete and form == "sampled":
        for f, n in sampled.ESTIMATOR_FIELDS + laws.MU_BAND_FIELDS:
            L.add(f, n)
    return L


def plant_state_layout(n_plays=0):
    """x_plant: y, y', tau_pr, and a Prandtl-Ishlinskii plant's plays pi_z (tau_pr = (PI2) of them)."""
    L = Layout("x_plant").add("y").add("y_dot").add("tau_pr")
    return L.add("pi_z", n_plays) if n_plays else L


def baseline_state_layout(n_plays=0):
    L = Layout("x_base").add("y").add("y_dot").add("tau_pr").add("theta_p_hat", 3)
    return L.add("pi_z", n_plays) if n_plays else L


@dataclass
class Model:
    cfg: dict
    functions: dict
    layouts: dict
    p_ctrl: np.ndarray
    p_plant: np.ndarray
    V_2: np.ndarray
    n_theta: int

    def x0(self, name):
        """Initial state vector for layout *name* from the config [initial] table."""
        ini, L = self.cfg["initial"], self.layouts[name]
        vals = dict(y_hat=ini["y_hat"], tau_hat=ini["tau_hat"], theta_p_hat=ini["theta_p_hat"],
                    W_hat=np.full(self.n_theta, ini["W_hat"]), mu_hat=ini["mu_hat"],
                    K_a_hat=ini["K_a_hat"], v=ini["v"], v_acc=ini["v"], v_res=0.0, primed=0.0,
                    y_prev=0.0, y_dot_prev=0.0, ref_prev=np.zeros(3), theta_p_hat_inc=np.zeros(3),
                    y=ini["y"], y_dot=ini["y_dot"], tau_pr=ini["tau_pr"], y_est=0.0, y_dot_est=0.0,
                    tau_pe_band=np.zeros(2), S_band=np.zeros(2),
                    kappa_ff=ini["kappa_ff"], kappa_ffd=ini["kappa_ffd"])
        vals.update({f + "_res": np.zeros(n) for f, n in _split_sizes(self.n_theta).items()})
        vals.update(_plays_x0(self.cfg))
        return L.pack({k: vals[k] for k, _ in L.fields})


def _plays_x0(cfg):
    """A Prandtl-Ishlinskii plant starts demagnetized (z = 0 at v = 0) and moved to initial.v,
    with tau_pr = (PI2) of those plays (initial.tau_pr is the Duhem's remanent state)."""
    hy, v = cfg["hysteresis"], cfg["initial"]["v"]
    if hy["model"] != "prandtl_ishlinskii":
        return {}
    z = prandtl_ishlinskii.demagnetized_plays(v, hy["pi_r_max"], len(hy["pi_weights"]))
    return dict(pi_z=np.array(z).ravel(), tau_pr=float(prandtl_ishlinskii.pi_output(z, hy["pi_weights"])))


def _controller_params(cfg, V_2):
    g, bnd, hy, net, tgt = cfg["gains"], cfg["bounds"], cfg["hysteresis"], cfg["network"], cfg["target"]
    vals = {k: g[k] for k in ("lambda_p", "k_pd", "k_b", "eta", "gamma", "beta", "K_pr", "L1", "L2",
                              "Gamma", "k_p1")}
    vals.update(theta_p_min=bnd["theta_p_min"], theta_p_max=bnd["theta_p_max"],
                mu_min=bnd["a_min"] / bnd["a_max"], mu_max=1.0,
                K_a_hat_min=bnd["K_a_hat_min"], K_a_hat_max=bnd["K_a_hat_max"],
                v_s=hy["v_s"], tau_p0=cfg["initial"]["tau_hat"], jump_shape=net["jump_shape"],
                Ts=tgt["sample_period"], v_min=tgt["v_min"], v_max=tgt["v_max"], dv_max=tgt["dv_max"],
                V_2=V_2.ravel(order="F"))
    if formulation(cfg) == "sampled":
        vals.update(omega_v=cfg["controller"]["velocity_bandwidth"])
        vals.update({k: g[k] for k in ("gamma_ff", "gamma_ffd")})
        vals.update({f"{k}_{e}": bnd[f"{k}_{e}"] for k in sampled.FF_FIELDS for e in ("min", "max")})
        vals.update(sigma_theta=g["sigma_theta"], theta_p_0=cfg["initial"]["theta_p_hat"])
    if cfg["observer"]["kind"] == "plant-model":
        vals.update(K_o=cfg["observer"]["bandwidth"])
    return vals


def _plant_params(cfg):
    pl, hy = cfg["plant"], cfg["hysteresis"]
    f_in, f_out, g_in, g_out = hysteresis.shape_params(hy["model"], hy)
    out = dict(m=pl["m"], b=pl["b"], k=pl["k"], c=pl["c"], alpha=hy["alpha"], v_s=hy["v_s"],
               f_in=f_in, f_out=f_out, g_in=g_in, g_out=g_out)
    if hy["model"] == "bouc_wen":
        out.update({k: hy[k] for k in BOUC_WEN_FIELDS})
    if hy["model"] == "prandtl_ishlinskii":
        out.update(pi_r_max=hy["pi_r_max"], pi_w=hy["pi_weights"])
    return out


def _V2_matrix(Cs, n_sigmoid):
    return ca.reshape(Cs["V_2"], network.N_INPUTS + 1, n_sigmoid)


def _locked_projection(layout, clamp):
    """The projection of (32)/(45) with its face as a mode: the rate is rho where the
    state is free (clamp 0), also past a bound, and 0 where it is held on one (clamp
    -1: lower, +1: upper). Proj(theta, rho) is the locked rate of the clamp that
    piezoctl.simulate sets at each located event: held where theta is on a bound and rho
    points out, else free. clamp: one entry per element of *layout*. Returns (proj
    hook for closed_loop, rho(): the raw rates in layout order, 0 where not projected)."""
    c, raw = layout.split(clamp), {}

    def proj(name, theta, rho, lo, hi):
        raw[name] = rho
        return (1 - c[name] * c[name]) * rho

    def rho():
        return ca.vertcat(*[raw.get(k, ca.SX.zeros(n)) for k, n in layout.fields])
    return proj, rho


def _dict_vec(layout, d):
    return ca.vertcat(*[d[k] for k, _ in layout.fields])


def _block_functions(n_sigmoid, n_jump, n_theta):
    """Each block of the paper on its own, with named inputs and outputs."""
    S = ca.SX.sym
    F = {}
    y, yd, tau, m, b, k, c = (S(n) for n in ("y", "y_dot", "tau_pr", "m", "b", "k", "c"))
    F["plant"] = ca.Function("plant", [y, yd, tau, m, b, k, c],
                             [plant.plant_acceleration(y, yd, tau, m, b, k, c), plant.theta_p_true(m, b, k, c)],
                             ["y", "y_dot", "tau_pr", "m", "b", "k", "c"], ["y_ddot", "theta_p"])
    v, vdot, v0, v1, t0 = S("v"), S("v_dot"), S("v0"), S("v1"), S("tau0")
    hp = [S(n) for n in ("alpha", "v_s", "f_in", "f_out", "g_in", "g_out")]
    hn = ["alpha", "v_s", "f_in", "f_out", "g_in", "g_out"]
    F["duhem_rate"] = ca.Function("duhem_rate", [v, vdot, tau] + hp,
                                  [hysteresis.duhem_rate(v, vdot, tau, *hp)],
                                  ["v", "v_dot", "tau_pr"] + hn, ["tau_pr_dot"])
    F["duhem_fg"] = ca.Function("duhem_fg", [v] + hp,
                                [hysteresis.f_duhem(v, hp[1], hp[2], hp[3]), hysteresis.g_duhem(v, hp[1], hp[4], hp[5])],
                                ["v"] + hn, ["f", "g"])
    F["duhem_ramp"] = ca.Function("duhem_ramp", [t0, v0, v1] + hp, [hysteresis.duhem_ramp(t0, v0, v1, *hp)],
                                  ["tau0", "v0", "v1"] + hn, ["tau1"])
    y_d, y_d_dot, y_d_ddot, lam = S("y_d"), S("y_d_dot"), S("y_d_ddot"), S("lambda_p")
    e_p, e_p_dot, r_p = tracking.tracking_errors(y, yd, y_d, y_d_dot, lam)
    F["tracking"] = ca.Function("tracking", [y, yd, y_d, y_d_dot, y_d_ddot, lam],
                                [e_p, e_p_dot, r_p, tracking.regressor(y, y_d_dot, y_d_ddot, e_p, e_p_dot, lam)],
                                ["y", "y_dot", "y_d", "y_d_dot", "y_d_ddot", "lambda_p"],
                                ["e_p", "e_p_dot", "r_p", "Y"])
    h, V_2, vs, shape, W = S("h", network.N_INPUTS), S("V_2", network.N_INPUTS + 1, n_sigmoid), S("v_s"), \
        S("jump_shape"), S("W_hat", n_theta)
    Theta = network.basis(h, vs, V_2, n_jump, shape)
    F["network"] = ca.Function("network", [h, vs, V_2, shape, W], [Theta, network.F2_hat(W, Theta)],
                               ["h", "v_s", "V_2", "jump_shape", "W_hat"], ["Theta", "F2_hat"])
    th, rho, lo, hi, dt = S("theta"), S("rho"), S("lo"), S("hi"), S("dt")
    F["projection"] = ca.Function("projection", [th, rho, lo, hi, dt],
                                  [proj_rate(th, rho, lo, hi), proj_step(th, rho, dt, lo, hi)],
                                  ["theta", "rho", "lo", "hi", "dt"], ["rate", "step"])
    Y, thp, kpd = S("Y", 3), S("theta_p_hat", 3), S("k_pd")
    rp = S("r_p")
    F["controller"] = ca.Function("controller", [rp, Y, thp, kpd], [controller.tau_pd(rp, Y, thp, kpd)],
                                  ["r_p", "Y", "theta_p_hat", "k_pd"], ["tau_pd"])
    mu, kb, tpd, that, tpd_dot, F2 = S("mu_hat"), S("k_b"), S("tau_pd"), S("tau_hat_pr"), S("tau_pd_dot"), S("F2_hat")
    tpe = compensator.tau_pe_tilde(tpd, that)
    F["compensator"] = ca.Function("compensator", [mu, kb, tpd, that, tpd_dot, F2, rp],
                                   [compensator.v_dot(mu, kb, tpe, tpd_dot, F2, rp), tpe],
                                   ["mu_hat", "k_b", "tau_pd", "tau_hat_pr", "tau_pd_dot", "F2_hat", "r_p"],
                                   ["v_dot", "tau_pe_tilde"])
    yh, Kah, L1, L2, Kpr = S("y_hat"), S("K_a_hat"), S("L1"), S("L2"), S("K_pr")
    F["observer"] = ca.Function("observer", [y, yd, yh, that, vdot, Kah, F2, L1, L2, Kpr],
                                list(observer.observer_rates(y, yd, yh, that, vdot, Kah, F2, L1, L2, Kpr)),
                                ["y", "y_dot", "y_hat", "tau_hat_pr", "v_dot", "K_a_hat", "F2_hat", "L1", "L2", "K_pr"],
                                ["y_hat_dot", "tau_hat_pr_dot"])
    Th, tpe_s, Gam, kp1, eta, gam, beta = S("Theta", n_theta), S("tau_pe"), S("Gamma"), S("k_p1"), S("eta"), \
        S("gamma"), S("beta")
    Ssig = laws.S_signal(tpd_dot, F2, rp)
    F["adaptive_laws"] = ca.Function(
        "adaptive_laws", [Th, W, tpe_s, tpd_dot, F2, rp, mu, Y, Gam, kp1, eta, gam, beta],
        [laws.W_hat_rate(Th, W, tpe_s, Gam, kp1), laws.mu_hat_raw_rate(tpe_s, Ssig, eta),
         laws.K_a_hat_raw_rate(tpe_s, Ssig, mu, gam), laws.theta_p_hat_raw_rate(Y, rp, beta)],
        ["Theta", "W_hat", "tau_pe", "tau_pd_dot", "F2_hat", "r_p", "mu_hat", "Y", "Gamma", "k_p1", "eta",
         "gamma", "beta"],
        ["W_hat_dot", "mu_hat_rate", "K_a_hat_rate", "theta_p_hat_rate"])
    return F


def _effective_step(step, LXd, LXe, n_theta):
    """controller_step on x_ctrl_eff: residuals enter as 0 and leave summed into hi.

    In exact arithmetic this is the same map as controller_step (hi + res is the
    Euler state); its Jacobian has no neutral modes from the residuals, so the
    sampled-data analysis uses it.
    """
    xe, XE = LXe.sym()
    full = dict(XE)
    full.update({f + "_res": ca.SX.zeros(n) for f, n in _split_sizes(n_theta).items()})
    full.update(v_acc=XE["v"], v_res=ca.SX(0))
    meas, ref, pc = ca.SX.sym("meas", 2), ca.SX.sym("ref", 3), ca.SX.sym("p_ctrl", step.size1_in(3))
    xn, v, tau_pd, sat = step(_dict_vec(LXd, full), meas, ref, pc)
    N = LXd.split(xn)
    # v is the command sent (= v_acc + v_res already); v_res is v_acc's residual, not v's
    eff = {k: (N[k] + N[k + "_res"]) if k + "_res" in N and k != "v" else N[k] for k, _ in LXe.fields}
    return ca.Function("controller_step_eff", [xe, meas, ref, pc], [_dict_vec(LXe, eff), v, tau_pd, sat],
                       ["x", "meas", "ref", "p_ctrl"], ["x_next", "v", "tau_pd", "saturated"])


def _sampled_step(F, LXP, LXd, LC):
    """One sample of the sampled closed loop: the firmware step on the measurement
    *meas* (= (y, y') of x_plant for an ideal sensor), then the plant + Duhem over Ts
    (p_ctrl["Ts"]) under the ramp from the state's command v to the new one."""
    xp, xc = ca.SX.sym("x_plant", LXP.size), ca.SX.sym("x_ctrl", LXd.size)
    meas, ref = ca.SX.sym("meas", 2), ca.SX.sym("ref", 3)
    pc, pp = ca.SX.sym("p_ctrl", LC.size), ca.SX.sym("p_plant", F["plant_step"].size1_in(4))
    xc_n, v, tau_pd, sat = F["controller_step"](xc, meas, ref, pc)
    xp_n = F["plant_step"](xp, xc[LXd.index("v").start], v, pc[LC.index("Ts").start], pp)
    return ca.Function("sampled_step", [xp, xc, meas, ref, pc, pp], [xp_n, xc_n, v, tau_pd, sat],
                       ["x_plant", "x_ctrl", "meas", "ref", "p_ctrl", "p_plant"],
                       ["x_plant_next", "x_ctrl_next", "v", "tau_pd", "saturated"])


def build_model(cfg):
    """All blocks and loops for a validated config (see piezoctl.config)."""
    net, sim = cfg["network"], cfg["simulation"]
    n_sig, n_jump = int(net["n_sigmoid"]), int(net["n_jump"])
    n_theta = network.n_basis(n_sig, n_jump)
    V_2 = network.sigmoid_weights(n_sig, int(net["seed"]), net["sigmoid_weight_scale"])

    form, obs = formulation(cfg), cfg["observer"]["kind"]
    n_pi = n_plays(cfg)
    LC, LP = controller_param_layout(n_sig, form, obs), plant_param_layout(cfg["hysteresis"]["model"], n_pi)
    LXd, LXc = controller_state_layout(n_theta, True, form=form), controller_state_layout(n_theta, False)
    LXe = controller_state_layout(n_theta, True, effective=True, form=form)
    LXP, LXB = plant_state_layout(n_pi), baseline_state_layout(n_pi)
    layouts = dict(p_ctrl=LC, p_plant=LP, x_ctrl=LXd, x_ctrl_eff=LXe, x_ctrl_ct=LXc, x_plant=LXP,
                   x_base=LXB)

    F = _block_functions(n_sig, n_jump, n_theta)
    pc, C = LC.sym()
    pp, P = LP.sym()
    V2s = _V2_matrix(C, n_sig)

    # continuous closed loop: x = [x_plant; x_ctrl_ct]
    xp, XP = LXP.sym()
    xc, XC = LXc.sym()
    ref4 = ca.SX.sym("ref", 4)
    dXP, dXC, sig = closed_loop.continuous_rhs(C, P, XC, XP, ref4, V2s, n_jump, observer_kind=obs)
    x_cl = ca.vertcat(xp, xc)
    F["closed_loop_ct"] = ca.Function(
        "closed_loop_ct", [x_cl, ref4, pc, pp], [ca.vertcat(_dict_vec(LXP, dXP), _dict_vec(LXc, dXC))],
        ["x", "ref", "p_ctrl", "p_plant"], ["x_dot"])
    outs = ["tau_pd", "tau_pd_dot", "v_dot", "F2_hat", "e_p", "r_p", "tau_pe", "e_2", "e_1", "S"]
    F["closed_loop_ct_signals"] = ca.Function(
        "closed_loop_ct_signals", [x_cl, ref4, pc, pp], [sig[k] for k in outs],
        ["x", "ref", "p_ctrl", "p_plant"], outs)

    # the same loops with the projection locked (_locked_projection): clamp in {-1, 0, +1}
    # per state element (held on its lower bound, free, held on its upper bound)
    clamp = ca.SX.sym("clamp", x_cl.numel())
    lp, rho = _locked_projection(LXc, clamp[LXP.size:])
    dXPl, dXCl, sigl = closed_loop.continuous_rhs(C, P, XC, XP, ref4, V2s, n_jump, proj=lp, observer_kind=obs)
    F["closed_loop_ct_locked"] = ca.Function(
        "closed_loop_ct_locked", [x_cl, ref4, pc, pp, clamp],
        [ca.vertcat(_dict_vec(LXP, dXPl), _dict_vec(LXc, dXCl)), ca.vertcat(ca.SX.zeros(LXP.size), rho())],
        ["x", "ref", "p_ctrl", "p_plant", "clamp"], ["x_dot", "rho"])
    F["closed_loop_ct_signals_locked"] = ca.Function(
        "closed_loop_ct_signals_locked", [x_cl, ref4, pc, pp, clamp], [sigl[k] for k in outs],
        ["x", "ref", "p_ctrl", "p_plant", "clamp"], outs)

    xb, XB = LXB.sym()
    clamp_b = ca.SX.sym("clamp", xb.numel())
    lp, rho = _locked_projection(LXB, clamp_b)
    dXBl, _ = closed_loop.baseline_rhs(C, P, XB, ref4, proj=lp)
    F["baseline_ct_locked"] = ca.Function("baseline_ct_locked", [xb, ref4, pc, pp, clamp_b],
                                          [_dict_vec(LXB, dXBl), rho()], ["x", "ref", "p_ctrl", "p_plant", "clamp"],
                                          ["x_dot", "rho"])
    dXB, bsig = closed_loop.baseline_rhs(C, P, XB, ref4)
    F["baseline_ct"] = ca.Function("baseline_ct", [xb, ref4, pc, pp], [_dict_vec(LXB, dXB)],
                                   ["x", "ref", "p_ctrl", "p_plant"], ["x_dot"])
    F["baseline_ct_signals"] = ca.Function("baseline_ct_signals", [xb, ref4, pc, pp],
                                           [bsig["v"], bsig["v_dot"], bsig["e_p"]],
                                           ["x", "ref", "p_ctrl", "p_plant"], ["v", "v_dot", "e_p"])

    # discrete controller step (the firmware) of the configured formulation, and plant step
    xd, XD = LXd.sym()
    meas, ref3 = ca.SX.sym("meas", 2), ca.SX.sym("ref", 3)
    step = sampled.controller_step if form == "sampled" else closed_loop.controller_step
    XDn, dsig = step(C, XD, meas, ref3, V2s, n_jump, observer_kind=obs)
    F["controller_step"] = ca.Function(
        "piezo_ctrl_step", [xd, meas, ref3, pc],
        [_dict_vec(LXd, XDn), dsig["v"], dsig["tau_pd"], dsig["saturated"]],
        ["x", "meas", "ref", "p_ctrl"], ["x_next", "v", "tau_pd", "saturated"])
    F["controller_step_eff"] = _effective_step(F["controller_step"], LXd, LXe, n_theta)
    xp2, XP2 = LXP.sym()
    v0, v1 = ca.SX.sym("v0"), ca.SX.sym("v1")
    Ts = ca.SX.sym("Ts")
    XPn = closed_loop.plant_step(P, XP2, v0, v1, Ts, int(sim["substeps"]))
    F["plant_step"] = ca.Function("piezo_plant_step", [xp2, v0, v1, Ts, pp], [_dict_vec(LXP, XPn)],
                                  ["x", "v0", "v1", "Ts", "p_plant"], ["x_next"])
    F["sampled_step"] = _sampled_step(F, LXP, LXd, LC)
    layouts["x_base_d"], Fb = baseline.functions(form, LC, LXP, F["plant_step"])  # sampled baseline
    F.update(Fb)
    t = ca.SX.sym("t")
    A, fr = ca.SX.sym("amplitude"), ca.SX.sym("frequency_hz")
    F["reference"] = ca.Function("reference", [t, A, fr], [reference(t, A, fr)],
                                 ["t", "amplitude", "frequency_hz"], ["ref"])

    return Model(cfg=cfg, functions=F, layouts=layouts,
                 p_ctrl=LC.pack(_controller_params(cfg, V_2)), p_plant=LP.pack(_plant_params(cfg)),
                 V_2=V_2, n_theta=n_theta)
