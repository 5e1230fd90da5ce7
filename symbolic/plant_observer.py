"""Plant-model hysteresis observer (observer.kind = "plant-model"): tau_pr from the measured y.

(18) divided by k*c is linear in theta_p = [m/(kc), b/(kc), 1/c] of (22):

    theta_1*y'' + theta_2*y' + theta_3*y = tau_pr                          (18)/(kc)

The unknown input tau_pr is estimated through this model with the current theta_hat_p of
(45): a first-order disturbance observer in momentum form (p = theta_1*y', so that no y''
is needed),

    tau_hat = K_o*(theta_hat_1*y' - z),   z' = tau_hat - theta_hat_2*y' - theta_hat_3*y   (CT)

which for a constant theta_hat_p = theta_p gives tau_hat' = K_o*(tau_pr - tau_hat): tau_hat is
tau_pr through the low-pass K_o/(s + K_o), whatever the hysteresis does. The information
comes from y (the paper's (34)-(35) has e_1' = -L1*e_1 whatever tau_pr does).

Discrete, designed for Ts. Over the sample [k-1, k] the model gives the sample mean of
tau_pr exactly from the two ends of the momentum and the integral of y,

    tau_bar[k] = theta_hat_1*(y'_k - y'_{k-1})/Ts + theta_hat_2*(y_k - y_{k-1})/Ts
                 + theta_hat_3*(y_k + y_{k-1})/2                              (trapezoid on y)

and the low-pass is integrated exactly for a forcing held at that mean:

    tau_hat[k] = tau_hat[k-1] + (1 - e^{-K_o*Ts})*(tau_bar[k] - tau_hat[k-1]).

So the estimate used at sample k already contains y_k (no sample of delay), it is stable
for every K_o*Ts > 0, and the 1/Ts of the differences is cancelled by the factor
(1 - e^{-K_o Ts}) ~ K_o*Ts: the noise gain of tau_hat on y' is theta_hat_1*K_o, on y
theta_hat_2*K_o. The differences are formed from the inputs (exact in float32 for close
samples, Sterbenz), as in closed_loop.tau_pd_increment. y' is the measured velocity in the
paper formulation and the velocity estimator's in the sampled one (symbolic.sampled); the
previous sample's values are the controller's memory (y_prev, y_dot_prev). On the first
sample (primed = 0) there is no previous sample and tau_hat keeps its initial value.

The observer has no state of its own beyond tau_hat: y_hat is set to the measured y (its
output estimate is the measurement). K_o = observer.bandwidth. It must exceed the
compensator's inner loop tau_pd -> v -> tau_pr -> tau_hat (crossover k_b*mu_hat*K_a), and
theta_1*K_o bounds its noise gain (docs/equations.md).
"""
import casadi as ca

KINDS = ("paper", "plant-model")


def tau_bar(theta_p_hat, y, y_dot, y_prev, y_dot_prev, Ts, inv_Ts=None):
    """Sample mean of tau_pr over [k-1, k] from (18)/(kc): momentum difference + trapezoid on y.

    inv_Ts: 1/Ts as a node of its own (sampled.reciprocal, hoisted to init in the firmware):
    the two differences are then multiplied by it instead of divided by Ts; None divides
    (the paper formulation's firmware, unchanged)."""
    if inv_Ts is None:
        return (theta_p_hat[0] * (y_dot - y_dot_prev) / Ts + theta_p_hat[1] * (y - y_prev) / Ts
                + theta_p_hat[2] * (y + y_prev) / 2)
    return ((theta_p_hat[0] * (y_dot - y_dot_prev) + theta_p_hat[1] * (y - y_prev)) * inv_Ts
            + theta_p_hat[2] * (y + y_prev) / 2)


def tau_hat_update(tau_hat, tau_mean, K_o, Ts):
    """tau_hat + (1 - e^{-K_o Ts})*(tau_mean - tau_hat): the exact low-pass step (expm1, no cancellation)."""
    return tau_hat - ca.expm1(-K_o * Ts) * (tau_mean - tau_hat)


def tau_hat_rate(theta_p_hat, y, y_dot, y_ddot, tau_hat, K_o):
    """Continuous loop: tau_hat' = K_o*(theta_hat^T [y'', y', y] - tau_hat).

    The continuous loop takes y'' from the plant (18), as it does for tau_pd' (the oracle of
    the paper's ideal loop); the momentum form above realises it without y'' (it differs by
    K_o*theta_hat_1'*y', the rate of the estimate itself).
    """
    return K_o * (theta_p_hat[0] * y_ddot + theta_p_hat[1] * y_dot + theta_p_hat[2] * y - tau_hat)


def firmware_increment(C, X, E, y, y_dot, inv_Ts=None):
    """tau_hat[k] - tau_hat[k-1] of the update above for the firmware steps (0 when not primed).

    Returned as the increment, so that the split state tau_hat + tau_hat_res accumulates it
    without the rounding of tau_hat[k] itself (projection.accumulate). X: the raw firmware
    state (memory y_prev, y_dot_prev, primed); E: effective states (tau_hat, theta_p_hat);
    C: p_ctrl with Ts and K_o; inv_Ts: as in tau_bar.
    """
    t_bar = tau_bar(E["theta_p_hat"], y, y_dot, X["y_prev"], X["y_dot_prev"], C["Ts"], inv_Ts)
    inc = -ca.expm1(-C["K_o"] * C["Ts"]) * (t_bar - E["tau_hat"])
    return ca.if_else(X["primed"] > 0.5, inc, 0)
