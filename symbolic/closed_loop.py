"""Closed loops assembled from the block functions (never re-typed).

Three assemblies share the blocks of plant, hysteresis, tracking, network,
controller, compensator, observer and adaptive_laws:

continuous_rhs
    Plant (18) + Duhem (1) + every controller state, for the reproduction.
    tau_pd' is evaluated exactly from the closed-loop state (y'' from the
    plant, y_d''' from the reference). For the compensator and the observer
    this equals the implementable form v = mu_hat*tau_pd + xi (the tau_pd'
    term integrates exactly); only the mu_hat and K_a_hat laws use tau_pd'
    itself, which the firmware realises as an increment (below).
    No amplifier limits: this is the paper's ideal loop.

controller_step (the firmware)
    One sample at Ts from measurements (y, y') and reference (y_d, y_d',
    y_d''). tau_pd' * Ts is replaced by the increment Delta tau_pd =
    tau_pd[k] - tau_pd[k-1]: the compensator integrates v exactly as
    v[k+1] = v[k] + mu_hat*(Ts*(k_b*tau_pe + F_2_hat + r_p) + Delta tau_pd),
    so no 1/Ts-amplified difference enters the command, and the mu_hat /
    K_a_hat laws take Stieltjes increments tau_pe*Delta tau_pd. On the first
    sample (primed = 0) Delta tau_pd = 0: tau_pd of the "previous sample"
    equals tau_pd(0), the consistent initial state.
    Observer and adaptive states: explicit Euler over Ts, with the projection
    step (Euler then clip), with compensated accumulation for float32 (hi + res,
    projection.accumulate). Amplifier limits: v[k+1] is clipped to
    [v_min, v_max] and to |v[k+1] - v[k]| <= dv_max*Ts. Anti-windup: when the
    command saturates, the compensator adaptation (W_1_hat, mu_hat, K_a_hat)
    is frozen for that sample, and the observer is driven by the applied
    rate (v[k+1] - v[k])/Ts, i.e. by what the actuator really received.

plant_step
    The plant + Duhem over one sample under a ramp of v from v[k] to v[k+1]
    (zero-order hold on v'): tau_pr is exact (explicit solution, hysteresis
    module), y and y' are integrated by RK4 with a fixed number of substeps.
    A Prandtl-Ishlinskii plant carries its plays (x_plant.pi_z), exact on the
    ramp by (PI1) (prandtl_ishlinskii module); its RK4 grid adds the plays' switch
    times (PI4) to the substeps, so every piece sees a smooth force.
"""
import casadi as ca

from . import adaptive_laws as laws
from . import bouc_wen, compensator, controller, hysteresis, network, observer, plant, plant_observer, prandtl_ishlinskii, tracking
from .projection import accumulate, clip, proj_step_split


def _hyst_args(P):
    return (P["alpha"], P["v_s"], P["f_in"], P["f_out"], P["g_in"], P["g_out"])


def _bw_args(P):
    return (P["bw_d"], P["bw_A"], P["bw_beta"], P["bw_gamma"])


def _plant_tau_rate(P, v, v_dot, tau):
    """tau_pr' of the plant's hysteresis: Duhem (1), or Bouc-Wen when p_plant has its fields."""
    if "bw_d" in P:
        return bouc_wen.bouc_wen_tau_rate(v, v_dot, tau, *_bw_args(P))
    return hysteresis.duhem_rate(v, v_dot, tau, *_hyst_args(P))


def _plant_tau_ramp(P, tau0, v0, v1, direction=None, regions=hysteresis.REGIONS):
    """tau_pr after a monotone ramp v0 -> v1 (exact Duhem, or Bouc-Wen by RK4 in v);
    *direction*, *regions*: the sign of v1 - v0 and the Duhem regions the ramp lies in,
    when the caller knows them (hysteresis.duhem_ramp)."""
    if "bw_d" in P:
        return bouc_wen.bouc_wen_tau_ramp(tau0, v0, v1, *_bw_args(P))
    return hysteresis.duhem_ramp(tau0, v0, v1, *_hyst_args(P), direction=direction, regions=regions)


def _plant_hysteresis_ramp(P, XP, v0, v1, direction=None, regions=hysteresis.REGIONS):
    """The plant hysteresis' states after a monotone ramp v0 -> v1: tau_pr (Duhem, Bouc-Wen),
    or tau_pr and the plays pi_z when p_plant has pi_w (Prandtl-Ishlinskii: (PI1) at v1, exact)."""
    if "pi_w" in P:
        z = prandtl_ishlinskii.plays(XP["pi_z"], v1, P["pi_r_max"])
        return dict(tau_pr=prandtl_ishlinskii.pi_output(z, P["pi_w"]), pi_z=z)
    return dict(tau_pr=_plant_tau_ramp(P, XP["tau_pr"], v0, v1, direction, regions))


def _plant_hysteresis_rates(P, XP, v, v_dot):
    """d/dt of the plant hysteresis' states: tau_pr', and pi_z' of (PI3) for Prandtl-Ishlinskii."""
    if "pi_w" in P:
        dz = prandtl_ishlinskii.play_rates(XP["pi_z"], v, v_dot, P["pi_r_max"])
        return dict(tau_pr=prandtl_ishlinskii.pi_output(dz, P["pi_w"]), pi_z=dz)
    return dict(tau_pr=_plant_tau_rate(P, v, v_dot, XP["tau_pr"]))


def _controller_core(C, X, y, y_dot, y_d, y_d_dot, y_d_ddot):
    """Shared front half: errors, regressor, tau_pd, tau_pe (19)-(22), (37), (44)."""
    e_p, e_p_dot, r_p = tracking.tracking_errors(y, y_dot, y_d, y_d_dot, C["lambda_p"])
    Y = tracking.regressor(y, y_d_dot, y_d_ddot, e_p, e_p_dot, C["lambda_p"])
    t_pd = controller.tau_pd(r_p, Y, X["theta_p_hat"], C["k_pd"])
    t_pe = compensator.tau_pe_tilde(t_pd, X["tau_hat"])
    return dict(e_p=e_p, e_p_dot=e_p_dot, r_p=r_p, Y=Y, tau_pd=t_pd, tau_pe=t_pe)


def _network(C, X, V_2, n_jump, tau_pd, v_dot_nn):
    """Theta and F_2_hat (27) at h = [tau_pd, tau_p0, v, v'_nn]."""
    h = ca.vertcat(tau_pd, C["tau_p0"], X["v"], v_dot_nn)
    Theta = network.basis(h, C["v_s"], V_2, n_jump, C["jump_shape"])
    return Theta, network.F2_hat(X["W_hat"], Theta)


def _projection(proj):
    """proj(name, theta, rho, lo, hi) -> rate: the projection (32)/(45) by default; the
    simulator passes a locked one (piezoctl.simulate: the face a state is held on is a
    mode, switched at located events, so an implicit step never sees the jump)."""
    return proj or (lambda name, theta, rho, lo, hi: laws.projected(theta, rho, lo, hi))


def continuous_rhs(C, P, X, XP, ref, V_2, n_jump, proj=None, observer_kind="paper"):
    """d/dt of (plant state XP, controller state X); returns (dXP, dX, signals).

    observer_kind "plant-model": tau_hat' of plant_observer.tau_hat_rate (y'' from the
    plant, like tau_pd'), y_hat' = y'; "paper": (34)-(35)."""
    proj = _projection(proj)
    y, y_dot, tau_pr = XP["y"], XP["y_dot"], XP["tau_pr"]
    y_d, y_d_dot, y_d_ddot, y_d_dddot = (ref[i] for i in range(4))
    y_ddot = plant.plant_acceleration(y, y_dot, tau_pr, P["m"], P["b"], P["k"], P["c"])
    s = _controller_core(C, X, y, y_dot, y_d, y_d_dot, y_d_ddot)
    e_p_ddot = y_d_ddot - y_ddot
    r_p_dot = e_p_ddot + C["lambda_p"] * s["e_p_dot"]
    Y_dot = tracking.regressor_rate(y_dot, y_d_ddot, y_d_dddot, s["e_p_dot"], e_p_ddot, C["lambda_p"])
    theta_dot = proj("theta_p_hat", X["theta_p_hat"], laws.theta_p_hat_raw_rate(s["Y"], s["r_p"], C["beta"]),
                     C["theta_p_min"], C["theta_p_max"])
    t_pd_dot = controller.tau_pd_rate(r_p_dot, s["Y"], Y_dot, X["theta_p_hat"], theta_dot, C["k_pd"])
    v_dot_nn = compensator.v_dot_before_network(X["mu_hat"], C["k_b"], s["tau_pe"], t_pd_dot, s["r_p"])
    Theta, F2 = _network(C, X, V_2, n_jump, s["tau_pd"], v_dot_nn)
    v_dot = compensator.v_dot(X["mu_hat"], C["k_b"], s["tau_pe"], t_pd_dot, F2, s["r_p"])
    hyst_dot = _plant_hysteresis_rates(P, XP, X["v"], v_dot)
    if observer_kind == "plant-model":
        y_hat_dot = y_dot
        tau_hat_dot = plant_observer.tau_hat_rate(X["theta_p_hat"], y, y_dot, y_ddot, X["tau_hat"], C["K_o"])
    else:
        y_hat_dot, tau_hat_dot = observer.observer_rates(y, y_dot, X["y_hat"], X["tau_hat"], v_dot,
                                                         X["K_a_hat"], F2, C["L1"], C["L2"], C["K_pr"])
    S = laws.S_signal(t_pd_dot, F2, s["r_p"])
    dX = dict(
        y_hat=y_hat_dot, tau_hat=tau_hat_dot, theta_p_hat=theta_dot,
        W_hat=laws.W_hat_rate(Theta, X["W_hat"], s["tau_pe"], C["Gamma"], C["k_p1"]),
        mu_hat=proj("mu_hat", X["mu_hat"], laws.mu_hat_raw_rate(s["tau_pe"], S, C["eta"]),
                    C["mu_min"], C["mu_max"]),
        K_a_hat=proj("K_a_hat", X["K_a_hat"], laws.K_a_hat_raw_rate(s["tau_pe"], S, X["mu_hat"], C["gamma"]),
                     C["K_a_hat_min"], C["K_a_hat_max"]),
        v=v_dot)
    dXP = dict(y=y_dot, y_dot=y_ddot, **hyst_dot)
    sig = dict(s, tau_pd_dot=t_pd_dot, v_dot=v_dot, F2_hat=F2, Theta=Theta, S=S,
               e_2=tau_pr - X["tau_hat"], e_1=y - X["y_hat"])
    return dXP, dX, sig


def baseline_rhs(C, P, XB, ref, proj=None):
    """'Without compensator' loop: the same (44)-(45) driving v = tau_pd directly.

    No observer, no network, no compensator; tau_pd' (hence v') from the plant
    state as in continuous_rhs. States: plant (y, y', tau_pr) and theta_p_hat.
    """
    proj = _projection(proj)
    y, y_dot, tau_pr = XB["y"], XB["y_dot"], XB["tau_pr"]
    y_d, y_d_dot, y_d_ddot, y_d_dddot = (ref[i] for i in range(4))
    y_ddot = plant.plant_acceleration(y, y_dot, tau_pr, P["m"], P["b"], P["k"], P["c"])
    e_p, e_p_dot, r_p = tracking.tracking_errors(y, y_dot, y_d, y_d_dot, C["lambda_p"])
    Y = tracking.regressor(y, y_d_dot, y_d_ddot, e_p, e_p_dot, C["lambda_p"])
    e_p_ddot = y_d_ddot - y_ddot
    Y_dot = tracking.regressor_rate(y_dot, y_d_ddot, y_d_dddot, e_p_dot, e_p_ddot, C["lambda_p"])
    theta_dot = proj("theta_p_hat", XB["theta_p_hat"], laws.theta_p_hat_raw_rate(Y, r_p, C["beta"]),
                     C["theta_p_min"], C["theta_p_max"])
    v = controller.tau_pd(r_p, Y, XB["theta_p_hat"], C["k_pd"])
    v_dot = controller.tau_pd_rate(e_p_ddot + C["lambda_p"] * e_p_dot, Y, Y_dot,
                                   XB["theta_p_hat"], theta_dot, C["k_pd"])
    dXB = dict(y=y_dot, y_dot=y_ddot, theta_p_hat=theta_dot, **_plant_hysteresis_rates(P, XB, v, v_dot))
    return dXB, dict(e_p=e_p, r_p=r_p, v=v, v_dot=v_dot, tau_pd=v)


#: controller states integrated with compensated accumulation (field f has f_res)
SPLIT = ("y_hat", "tau_hat", "theta_p_hat", "W_hat", "mu_hat", "K_a_hat")


def effective(X, name):
    """The value of a split state: hi + res (exact arithmetic: the Euler state)."""
    return X[name] + X[name + "_res"]


def tau_pd_increment(C, X, meas, ref, theta_now):
    """tau_pd[k] - tau_pd[k-1] of (44), formed from differences of the inputs.

    By linearity of (19)-(20), (22) and (44) in the signals:
    Delta tau_pd = k_pd*Delta r_p + Delta Y^T theta_hat[k] + Y[k-1]^T Delta theta_hat,
    with Delta r_p, Delta Y the same blocks evaluated on the input differences.
    Differencing two rounded tau_pd ~ 100 would leave ulp(tau_pd)/Ts of noise in
    tau_pd' (about 8 at Ts = 1 us in float32); the input differences are exact.
    """
    lam = C["lambda_p"]
    d = [meas[0] - X["y_prev"], meas[1] - X["y_dot_prev"]] + [ref[i] - X["ref_prev"][i] for i in range(3)]
    de, de_dot, dr = tracking.tracking_errors(d[0], d[1], d[2], d[3], lam)
    dY = tracking.regressor(d[0], d[3], d[4], de, de_dot, lam)
    e0, e0_dot, _ = tracking.tracking_errors(X["y_prev"], X["y_dot_prev"], X["ref_prev"][0], X["ref_prev"][1], lam)
    Y0 = tracking.regressor(X["y_prev"], X["ref_prev"][1], X["ref_prev"][2], e0, e0_dot, lam)
    return controller.tau_pd(dr, dY, theta_now, C["k_pd"]) + ca.dot(Y0, X["theta_p_hat_inc"])


def _command(C, X, dv_cmd):
    """Amplifier limits on the integrated command; returns (v_acc, v_res, v, saturated).

    v is the command sent (the accumulator rounded to the working precision); the
    plant ramps from the previous v to this one, so (v - v_prev)/Ts is the applied
    rate (exact in float32: both are representable and close). The limits are tested on
    the very sum that is sent unsaturated, acc + res: (v_acc + v_res) + dv rounds
    differently from v_acc + (v_res + dv), and a test on it let v_max + 1 ulp through.
    """
    Ts, v_prev = C["Ts"], X["v"]
    upper = ca.fmin(C["v_max"], v_prev + C["dv_max"] * Ts)
    lower = ca.fmax(C["v_min"], v_prev - C["dv_max"] * Ts)
    acc, res = accumulate(X["v_acc"], X["v_res"], dv_cmd)
    v_free = acc + res
    saturated = ca.logic_or(v_free > upper, v_free < lower)
    acc = ca.if_else(saturated, clip(v_free, lower, upper), acc)
    res = ca.if_else(saturated, 0, res)
    return acc, res, acc + res, saturated


def estimate_updates(C, X, E, s, Theta, S, adapt, d_y_hat, d_tau_hat, y_hat_set=None):
    """The sample's update of every estimate, shared by both formulations' firmware steps.

    y_hat, tau_hat by their increments and W_hat (41) by its Euler step, with compensated
    accumulation; theta_p_hat (45), mu_hat (42), K_a_hat (43) by the projected step
    (proj_step_split). adapt = 0 freezes the compensator's adaptation on a saturated sample.
    A state with the band fields (adaptive_laws.MU_BAND_FIELDS: the sampled formulation)
    drives (42) with tau_pe and S low-passed at lambda_p; the band filters run every sample,
    and (45) with the leakage sigma_theta toward theta_p_0 = theta_p_hat(0).
    y_hat_set: y_hat set to this value instead (the plant-model observer, whose output
    estimate is the measurement). Returns the dict of new states, theta_p_hat_inc included.
    """
    Ts, Xn = C["Ts"], {}
    for name, inc in (("y_hat", d_y_hat), ("tau_hat", d_tau_hat),
                      ("W_hat", adapt * Ts * laws.W_hat_rate(Theta, E["W_hat"], s["tau_pe"], C["Gamma"], C["k_p1"]))):
        Xn[name], Xn[name + "_res"] = accumulate(X[name], X[name + "_res"], inc)
    if y_hat_set is not None:
        Xn["y_hat"], Xn["y_hat_res"] = y_hat_set, ca.SX(0)
    tau_pe_mu, S_mu = s["tau_pe"], S
    if "tau_pe_band" in X:  # the sampled formulation: (42) over the loop's band (adaptive_laws)
        g = laws.band_gain(C["lambda_p"], Ts)
        Xn["tau_pe_band"] = laws.band_stages(X["tau_pe_band"], s["tau_pe"], g)
        Xn["S_band"] = laws.band_stages(X["S_band"], S, g)
        tau_pe_mu, S_mu = Xn["tau_pe_band"][1], Xn["S_band"][1]
    rho_theta = laws.theta_p_hat_raw_rate(s["Y"], s["r_p"], C["beta"])
    if "tau_pe_band" in X:  # the sampled formulation: (45) with the leakage toward theta_p_hat(0)
        rho_theta = laws.theta_p_hat_leaky_rate(s["Y"], s["r_p"], C["beta"], C["sigma_theta"],
                                                E["theta_p_hat"], C["theta_p_0"])
    projected = (
        ("theta_p_hat", rho_theta, "theta_p_min", "theta_p_max"),
        ("mu_hat", adapt * laws.mu_hat_raw_rate(tau_pe_mu, S_mu, C["eta"]), "mu_min", "mu_max"),
        ("K_a_hat", adapt * laws.K_a_hat_raw_rate(s["tau_pe"], S, E["mu_hat"], C["gamma"]),
         "K_a_hat_min", "K_a_hat_max"))
    for name, rho, lo, hi in projected:
        Xn[name], Xn[name + "_res"], inc = proj_step_split(X[name], X[name + "_res"], rho, Ts, C[lo], C[hi])
        if name == "theta_p_hat":
            Xn["theta_p_hat_inc"] = inc
    return Xn


def controller_step(C, X, meas, ref, V_2, n_jump, observer_kind="paper"):
    """One firmware sample: returns (X_next dict, signals dict incl. v command).

    observer_kind "plant-model": tau_hat at this sample moves by plant_observer.firmware_increment
    (from y and y' through the plant model), formed before tau_pe; "paper": (34)-(35).
    """
    Ts = C["Ts"]
    y, y_dot = meas[0], meas[1]
    E = {k: effective(X, k) for k in SPLIT}
    E.update(v=X["v"], primed=X["primed"])
    if observer_kind == "plant-model":
        tau_hat_inc = plant_observer.firmware_increment(C, X, E, y, y_dot)
        E["tau_hat"] = E["tau_hat"] + tau_hat_inc
    s = _controller_core(C, E, y, y_dot, ref[0], ref[1], ref[2])
    d_tau_pd = ca.if_else(X["primed"] > 0.5, tau_pd_increment(C, X, meas, ref, E["theta_p_hat"]), 0)
    t_pd_dot = d_tau_pd / Ts
    v_dot_nn = compensator.v_dot_before_network(E["mu_hat"], C["k_b"], s["tau_pe"], t_pd_dot, s["r_p"])
    Theta, F2 = _network(C, E, V_2, n_jump, s["tau_pd"], v_dot_nn)
    # (39) integrated over the sample with the tau_pd' term as an exact increment.
    dv_cmd = E["mu_hat"] * (Ts * (C["k_b"] * s["tau_pe"] + F2 + s["r_p"]) + d_tau_pd)
    v_acc, v_res, v_next, saturated = _command(C, X, dv_cmd)
    adapt = ca.if_else(saturated, 0, 1)
    v_dot_applied = (v_next - X["v"]) / Ts
    if observer_kind == "plant-model":
        d_y_hat, d_tau_hat = y - E["y_hat"], tau_hat_inc
    else:
        y_hat_dot, tau_hat_dot = observer.observer_rates(y, y_dot, E["y_hat"], E["tau_hat"], v_dot_applied,
                                                         E["K_a_hat"], F2, C["L1"], C["L2"], C["K_pr"])
        d_y_hat, d_tau_hat = Ts * y_hat_dot, Ts * tau_hat_dot
    S = laws.S_signal(t_pd_dot, F2, s["r_p"])
    Xn = estimate_updates(C, X, E, s, Theta, S, adapt, d_y_hat, d_tau_hat, y if observer_kind == "plant-model" else None)
    Xn.update(v=v_next, v_acc=v_acc, v_res=v_res, y_prev=y, y_dot_prev=y_dot, ref_prev=ref,
              primed=ca.SX(1))
    sig = dict(s, v=v_next, v_dot=v_dot_applied, F2_hat=F2, saturated=saturated, Theta=Theta)
    return Xn, sig


def plant_step(P, XP, v0, v1, Ts, substeps, direction=None, regions=hysteresis.REGIONS, switches=True):
    """Plant + its hysteresis over one sample, v ramping from v0 to v1 (ZOH on v').

    Every point of the ramp moves from v0 in the direction of v1 - v0, so *direction*
    (+1 / -1, when the caller knows that sign) holds for every stage's hysteresis ramp,
    and *regions* (the Duhem regions that hold v0 and v1, when the caller knows them) too.
    *switches* False: a Prandtl-Ishlinskii plant's grid without the plays' switch times, the
    same values when no play switches inside the sample (prandtl_ishlinskii.interior_switches)."""
    h = Ts / substeps

    def tau_at(t):  # the hysteresis output along the ramp (exact for the Duhem and the plays)
        return _plant_hysteresis_ramp(P, XP, v0, v0 + (v1 - v0) * (t / Ts), direction, regions)["tau_pr"]

    def f(t, z):
        return ca.vertcat(z[1], plant.plant_acceleration(z[0], z[1], tau_at(t), P["m"], P["b"], P["k"], P["c"]))

    z = ca.vertcat(XP["y"], XP["y_dot"])
    if "pi_w" in P:  # RK4 between the plays' switches too: the force is linear on every piece (PI4)
        fractions = prandtl_ishlinskii.switch_fractions(XP["pi_z"], v0, v1, P["pi_r_max"]) if switches else []
        grid = prandtl_ishlinskii.split_grid(fractions, Ts, substeps)
        for a, b in zip(grid[:-1], grid[1:]):
            z = _rk4_step(f, z, b - a, a, (a + b) / 2, b)
        return dict(y=z[0], y_dot=z[1], **_plant_hysteresis_ramp(P, XP, v0, v1, direction, regions))
    for i in range(substeps):
        t = i * h
        z = _rk4_step(f, z, h, t, t + h / 2, t + h)
    return dict(y=z[0], y_dot=z[1], **_plant_hysteresis_ramp(P, XP, v0, v1, direction, regions))


def _rk4_step(f, z, h, t0, t_mid, t1):
    """One RK4 step of z' = f(t, z) of length h, with its stage times given as the caller forms
    them: the uniform grid's t, t + h/2, t + h, and a switch-split piece's a, (a + b)/2, b (the
    end is the next piece's start, so its force is evaluated once). Either way the expressions,
    and so the rounding, are those each grid had on its own."""
    k1 = f(t0, z)
    k2 = f(t_mid, z + h / 2 * k1)
    k3 = f(t_mid, z + h / 2 * k2)
    k4 = f(t1, z + h * k3)
    return z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
