"""The sampled-data formulation of the controller (config controller.formulation = "sampled").

The same blocks and the same architecture as the paper's loop: tracking (19)-(22),
controller (44), compensator (39), network (26)-(27), observer (33)-(35), adaptive laws
(41)-(45) with projection. What changes is how each is put into one sample of length
Ts (docs/equations.md, "The sampled-data formulation"):

velocity
    y' is not measured: a kinematic estimator of (y, y') designed at Ts
    (:func:`velocity_gains`, :func:`velocity_update`), driven by the reference
    acceleration y_d'' as a known input, with both error poles at exp(-omega_v*Ts).
    It replaces the measured y' in (19)-(22) and (34).

tau_pd and its rate
    tau_pd is algebraic each sample, (44) on the estimated state; its rate enters only
    as the exact increment Delta tau_pd = tau_pd[k] - tau_pd[k-1]
    (closed_loop.tau_pd_increment), as in the paper formulation's firmware.

the compensator's fast loop
    In (39) the k_b*tau_pe term closes, through the observer (35), the internal loop
    tau_pe' = -k_b*mu_hat*K_a_hat*tau_pe + ... . Explicit Euler on it is stable only for
    k_b*mu_hat*K_a_hat*Ts < 2; the formulation integrates that mode exactly instead:
    Ts*k_b is replaced by :func:`tau_pe_gain` = (1 - exp(-k_b*mu_hat*K_a_hat*Ts))/(mu_hat*K_a_hat),
    which is Ts*k_b to first order and tends to the deadbeat 1/(mu_hat*K_a_hat) for a
    large k_b. The same exact (exponential) integration is used for the observer's own
    fast decays, L1 in (34) and K_pr in (35) (:func:`paper_observer_step`).

the reference feedforward (FF)
    the command's increment carries kappa_ff*Delta y_d + kappa_ffd*Delta y_d'
    (:func:`feedforward_increment`): the inversion of the reference's secant, and its phase,
    that the integral of r_p would otherwise supply with a lag. Both gains are adapted by the
    projected gradient law (FF) of adaptive_laws (:func:`feedforward_gains_step`), regressors
    y_d' and y_d''. The reference is exogenous: the term adds no path inside the loop.

amplifier limits, anti-windup
    as the paper formulation's firmware (closed_loop._command): the command is clipped
    to [v_min, v_max] and to the rate limit, the accumulator is set to the clipped value
    (back-calculation), the compensator's adaptation is frozen on a saturated sample,
    and the observer is driven by the increment actually applied.

The observer is a pluggable step (``observer=`` of :func:`controller_step`) with the
signature of :func:`paper_observer_step`, so that another estimate of tau_pr can feed
the same compensator and adaptive laws.
"""
import casadi as ca

from . import adaptive_laws as laws
from . import closed_loop, compensator, plant_observer
from .projection import box_step

#: estimator states added to the firmware state (no accumulator split: the estimator is
#: contracting, so a rounding error of one sample is forgotten at the rate omega_v)
ESTIMATOR_FIELDS = (("y_est", 1), ("y_dot_est", 1))
#: parameters added to p_ctrl
PARAM_FIELDS = ("omega_v",)
#: the leakage of (45) (adaptive_laws.theta_p_hat_leaky_rate): its rate and theta_p_hat(0),
#: a member of p_ctrl as tau_p0 is (the step reads p_ctrl only; init checks it in the box)
LEAK_FIELDS = (("sigma_theta", 1), ("theta_p_0", 3))
#: the reference feedforward (FF): its gains on Delta y_d and Delta y_d' (firmware states), and
#: the laws' gains and projection boxes in p_ctrl. Not split (hi + res): an increment
#: Ts*gamma*phi*e_p is lost in float32 only below ulp(kappa)/2, a dead zone in |e_p| of
#: 2^-25*|kappa|/(Ts*gamma*|phi|) (5e-5 um on actuator-150V-10khz: 3e-6 of A)
FF_FIELDS = ("kappa_ff", "kappa_ffd")
FF_GAINS = ("gamma_ff", "gamma_ffd")
FF_PARAM_FIELDS = FF_GAINS + tuple(f"{k}_{e}" for k in FF_FIELDS for e in ("min", "max"))


def phi1(x):
    """(1 - exp(-x))/x, = 1 at x = 0, written with expm1 (no cancellation at small x)."""
    return ca.if_else(x > 1e-12, -ca.expm1(-x) / ca.fmax(x, 1e-12), 1 - x / 2)


def reciprocal(Ts):
    """1/Ts, as a node of its own: every rate of the step is a product with it.

    A parameter-only division, which the firmware computes once at init
    (codegen/tape.py hoisted_nodes) instead of one division per rate per step. Written
    2/(2*Ts): CasADi rewrites x*(1/Ts) into x/Ts, not x*(2/(2*Ts)); the value is 1/Ts
    exactly, in every precision (the factors 2 are exact).
    """
    return 2 / (2 * Ts)


def velocity_gains(omega_v, Ts):
    """(l1, l2) of the estimator: both poles of (I - l C) A at p = exp(-omega_v*Ts).

    With A = [[1, Ts], [0, 1]], C = [1, 0] and l = [l1, l2], det((I - lC)A) = 1 - l1 and
    trace = 2 - l1 - l2*Ts; a double pole at p gives l1 = 1 - p^2, l2 = (1 - p)^2/Ts
    (the alpha-beta filter at that bandwidth).

    Formed from q = p - 1 = expm1(-omega_v*Ts): l1 = -q*(2 + q), l2 = q^2/Ts. The same
    values without the cancellation of 1 - p at omega_v*Ts << 1, and the firmware needs
    no exp of its own (expm1 is already generated for :func:`tau_pe_gain`).
    """
    q = ca.expm1(-omega_v * Ts)
    return -q * (2 + q), q * q / Ts


def velocity_update(y_est, y_dot_est, y_meas, y_d_ddot, omega_v, Ts):
    """One sample of the estimator: predict with the reference acceleration, correct with y.

    On the ideal manifold (y = y_d) the prediction is exact to O(Ts^3 y_d'''), so the
    estimate has no lag there; off it, the tracking error's acceleration is the
    unknown input the poles at exp(-omega_v*Ts) reject.
    """
    l1, l2 = velocity_gains(omega_v, Ts)
    dv_ref = Ts * y_d_ddot  # the velocity's predicted increment, shared by both predictions
    y_pred = y_est + Ts * (y_dot_est + dv_ref / 2)
    yd_pred = y_dot_est + dv_ref
    innov = y_meas - y_pred
    return y_pred + l1 * innov, yd_pred + l2 * innov


def tau_pe_gain(k_b, mu_hat, K_a_hat, Ts):
    """The sample's weight of tau_pe in the command: exact for the mode k_b*mu_hat*K_a_hat.

    Under the observer's model tau_hat' = K_a_hat*v' (+ slow terms), the increment
    mu_hat*g*tau_pe moves tau_pe by the factor 1 - mu_hat*K_a_hat*g, which with
    g = Ts*k_b*phi1(k_b*mu_hat*K_a_hat*Ts) is exp(-k_b*mu_hat*K_a_hat*Ts) in (0, 1) for
    every Ts and k_b. Formed as -expm1(-x)/(mu_hat*K_a_hat), the same value without phi1's
    series branch: mu_hat*K_a_hat >= mu_min*K_a_hat_min > 0 on the projection boxes, and
    expm1 keeps the small-x end exact (g -> Ts*k_b).
    """
    return -ca.expm1(-k_b * mu_hat * K_a_hat * Ts) / (mu_hat * K_a_hat)


def paper_observer_step(C, E, y, y_dot, dv, F2, Ts):
    """(33)-(35) over one sample, driven by the applied increment dv of the command.

    Returns the increments (d y_hat, d tau_hat). The decays L1*e_1 and K_pr*tau_hat are
    integrated exactly (exponential integrator, forcing held over the sample), the rest
    as in (34)-(35): y_hat' = y' + L1 e_1, tau_hat' = K_a_hat v' - F2 + L2 e_1 - K_pr tau_hat.
    """
    e_1 = y - E["y_hat"]
    d_y_hat = Ts * y_dot + Ts * C["L1"] * phi1(C["L1"] * Ts) * e_1
    forcing = E["K_a_hat"] * dv * reciprocal(Ts) - F2 + C["L2"] * e_1
    d_tau_hat = Ts * phi1(C["K_pr"] * Ts) * (forcing - C["K_pr"] * E["tau_hat"])
    return d_y_hat, d_tau_hat


def feedforward_increment(E, ref, ref_prev, first):
    """kappa_ff*(y_d[k] - y_d[k-1]) + kappa_ffd*(y_d'[k] - y_d'[k-1]) of (FF) in the command's
    increment; 0 on the first sample (no previous reference). The differences of the inputs are
    exact in float32 for close samples."""
    return ca.if_else(first, 0, E["kappa_ff"] * (ref[0] - ref_prev[0]) + E["kappa_ffd"] * (ref[1] - ref_prev[1]))


def feedforward_gains_step(C, X, ref, e_p, saturated):
    """{kappa_ff, kappa_ffd} after the projected Euler step of (FF) (projection.box_step),
    regressors y_d' and y_d''; frozen on a saturated sample, as the compensator's adaptation."""
    step = ca.if_else(saturated, 0, C["Ts"] * e_p)  # Ts*e_p, shared by both laws
    out = {}
    for name, gain, phi in zip(FF_FIELDS, FF_GAINS, (ref[1], ref[2])):
        out[name] = box_step(X[name], laws.feedforward_raw_rate(phi, step, C[gain]), C[name + "_min"],
                             C[name + "_max"])
    return out


def controller_step(C, X, meas, ref, V_2, n_jump, observer=None, observer_kind="paper"):
    """One sample of the sampled formulation: (X_next dict, signals dict).

    meas = (y, y'); only y is used (the velocity is the estimator's). The state holds the
    paper formulation's fields plus ESTIMATOR_FIELDS; p_ctrl holds PARAM_FIELDS too.
    """
    observer = observer or paper_observer_step
    Ts = C["Ts"]
    inv_Ts = reciprocal(Ts)
    y_m = meas[0]
    E = {k: closed_loop.effective(X, k) for k in closed_loop.SPLIT}
    E.update(v=X["v"], primed=X["primed"], **{k: X[k] for k in FF_FIELDS})
    first = X["primed"] < 0.5
    # the estimator starts on the first measurement, at rest (the plant's y' = 0 at reset)
    y_e0 = ca.if_else(first, y_m, X["y_est"])
    yd_e0 = ca.if_else(first, 0, X["y_dot_est"])
    y_est, y_dot_est = velocity_update(y_e0, yd_e0, y_m, ref[2], C["omega_v"], Ts)
    y_est = ca.if_else(first, y_m, y_est)
    y_dot_est = ca.if_else(first, 0, y_dot_est)
    est = ca.vertcat(y_m, y_dot_est)
    if observer_kind == "plant-model":  # tau_hat of this sample, before tau_pe (symbolic.plant_observer)
        tau_hat_inc = plant_observer.firmware_increment(C, X, E, y_m, y_dot_est, inv_Ts)
        E["tau_hat"] = E["tau_hat"] + tau_hat_inc
    s = closed_loop._controller_core(C, E, y_m, y_dot_est, ref[0], ref[1], ref[2])
    d_tau_pd = ca.if_else(first, 0, closed_loop.tau_pd_increment(C, X, est, ref, E["theta_p_hat"]))
    t_pd_dot = d_tau_pd * inv_Ts
    g_b = tau_pe_gain(C["k_b"], E["mu_hat"], E["K_a_hat"], Ts)
    v_dot_nn = compensator.v_dot_before_network(E["mu_hat"], g_b * inv_Ts, s["tau_pe"], t_pd_dot, s["r_p"])
    Theta, F2 = closed_loop._network(C, E, V_2, n_jump, s["tau_pd"], v_dot_nn)
    # (39) over the sample: tau_pd' as its exact increment, k_b*tau_pe with the exact gain;
    # plus the reference feedforward (FF)
    dv_cmd = (E["mu_hat"] * (d_tau_pd + g_b * s["tau_pe"] + Ts * (F2 + s["r_p"]))
              + feedforward_increment(E, ref, X["ref_prev"], first))
    v_acc, v_res, v_next, saturated = closed_loop._command(C, X, dv_cmd)
    adapt = ca.if_else(saturated, 0, 1)
    if observer_kind == "plant-model":
        d_y_hat, d_tau_hat = y_m - E["y_hat"], tau_hat_inc
    else:
        d_y_hat, d_tau_hat = observer(C, E, y_m, y_dot_est, v_next - X["v"], F2, Ts)
    S = laws.S_signal(t_pd_dot, F2, s["r_p"])
    Xn = closed_loop.estimate_updates(C, X, E, s, Theta, S, adapt, d_y_hat, d_tau_hat,
                                      y_m if observer_kind == "plant-model" else None)
    Xn.update(feedforward_gains_step(C, X, ref, s["e_p"], saturated))
    Xn.update(v=v_next, v_acc=v_acc, v_res=v_res, y_prev=y_m, y_dot_prev=y_dot_est, ref_prev=ref,
              primed=ca.SX(1), y_est=y_est, y_dot_est=y_dot_est)
    sig = dict(s, v=v_next, v_dot=(v_next - X["v"]) * inv_Ts, F2_hat=F2, saturated=saturated, Theta=Theta,
               y_dot_est=y_dot_est)
    return Xn, sig
