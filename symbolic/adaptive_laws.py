"""Adaptive laws (30), (31), (41)-(43), (45), re-derived from V_2.

With S = tau_pd' + F_2_hat + r_p and tau_pe_tilde of (37):

    W_1_hat'  = Gamma*Theta*tau_pe - k_p1*Gamma*|tau_pe|*W_1_hat       (41) sign corrected
    mu_hat'   = Proj(mu_hat,  eta*tau_pe*S)                            (42) re-derived
    K_a_hat'  = Proj(K_a_hat, gamma*mu_hat*tau_pe*S)                   (43) re-derived
    theta_p_hat' = Proj(theta_p_hat, beta*Y*r_p)                       (45)
    theta_p_hat' = Proj(theta_p_hat, beta*Y*r_p
                        - sigma_theta*(theta_p_hat - theta_p_hat(0)))  (45) sampled formulation, leakage
    kappa_ff'    = Proj(kappa_ff,  gamma_ff*y_d'*e_p)                  (FF) sampled formulation
    kappa_ffd'   = Proj(kappa_ffd, gamma_ffd*y_d''*e_p)                (FF) sampled formulation

(41): the printed "+k_p1|tau|W" makes the weights grow whenever tau_pe != 0;
the e-modification sign is minus (paper-notes point 2).
(42)-(43): in V_2' the (1 - mu_hat*K_a_hat)*tau_pe*S term of (40) and
-(1/eta)(1 - mu_hat*K_a)*mu_hat' leave mu_hat*(K_a - K_a_hat)*tau_pe*S, which
-(1/gamma)*K_a_tilde*K_a_hat' cancels with the law above. The printed extra
"+ v'*tau_pe" in (43) stands in for the unmeasured e_2 and is not derivable;
it is not implemented (the e_2 gap, paper-notes point 8, docs/verification.md).

(42) in the sampled formulation is driven over the loop's band: tau_pe and S each pass two
cascaded first-order low-passes at the tracking corner lambda_p of (20), and the rate is
eta*[tau_pe]_band*[S]_band. Unfiltered, the sum of tau_pe*S over the samples is the sensor
noise's dither on the hysteresis' minor loops (slope b_bar), not the reference's branch
(docs/equations.md, "The band of (42)").
"""
import casadi as ca

from .projection import proj_rate


def S_signal(tau_pd_dot, F2_hat, r_p):
    """S = tau_pd' + F_2_hat + r_p, the bracket shared by (39), (42), (43)."""
    return tau_pd_dot + F2_hat + r_p


def W_hat_rate(Theta, W_hat, tau_pe, Gamma, k_p1):
    """(41) with the e-modification sign; Gamma = Gamma*I."""
    return Gamma * (Theta * tau_pe - k_p1 * ca.fabs(tau_pe) * W_hat)


def mu_hat_raw_rate(tau_pe, S, eta):
    """Unprojected rate of (42)."""
    return eta * tau_pe * S


#: the sampled formulation's firmware state for the band of (42): two stages per factor
MU_BAND_FIELDS = (("tau_pe_band", 2), ("S_band", 2))


def band_gain(lambda_p, Ts):
    """1 - e^{-lambda_p*Ts}: one exact step of a first-order low-pass at lambda_p (expm1)."""
    return -ca.expm1(-lambda_p * Ts)


def band_stages(x, u, g):
    """[x1, x2] after one sample of two cascaded first-order stages driven by u (gain g each).

    Each stage is the exact step for u held over the sample, a convex combination for
    g in (0, 1]; x2 is u low-passed at second order, the factor that drives (42).
    """
    x1 = x[0] + g * (u - x[0])
    return ca.vertcat(x1, x[1] + g * (x1 - x[1]))


def K_a_hat_raw_rate(tau_pe, S, mu_hat, gamma):
    """Unprojected rate of (43)."""
    return gamma * mu_hat * tau_pe * S


def theta_p_hat_raw_rate(Y, r_p, beta):
    """Unprojected rate of (45)."""
    return beta * Y * r_p


def theta_p_hat_leaky_rate(Y, r_p, beta, sigma_theta, theta_p_hat, theta_p_0):
    """Unprojected rate of (45) with the sigma-modification (Ioannou & Kokotovic):
    beta*Y*r_p - sigma_theta*(theta_p_hat - theta_p_0), theta_p_0 = theta_p_hat(0).

    The scale of tau is not identifiable from v and y (plants (c, a, b) and (c/2, 2a, 2b)
    give the same run), so (45) has no restoring term along that direction and theta_p_hat
    drifts on it. The leakage adds -sigma_theta*theta_tilde^T(theta_p_hat - theta_p_0) to V',
    <= -sigma_theta/2*|theta_tilde|^2 + sigma_theta/2*|theta_p - theta_p_0|^2: theta_tilde is
    bounded without persistent excitation, at the price of a bias toward theta_p_0
    (docs/equations.md, "The leakage of (45)"). sigma_theta = 0 is (45) as printed.
    """
    return beta * Y * r_p - sigma_theta * (theta_p_hat - theta_p_0)


def feedforward_raw_rate(phi, e_p, gamma_ff):
    """Unprojected rate of (FF): gamma_ff*phi*e_p, the gradient law of a reference feedforward gain.

    The sampled formulation's command carries kappa_ff*Delta y_d + kappa_ffd*Delta y_d', i.e.
    v_ff = kappa_ff*y_d + kappa_ffd*y_d'. Below the integral path's bandwidth omega_I the error
    they leave is e_p ~ (K/omega_I)*(kappa_ff_tilde*y_d' + kappa_ffd_tilde*y_d'') (K: the
    secant of the loop the reference travels; tilde: ideal minus estimate), so phi = y_d' for
    kappa_ff and phi = y_d'' for kappa_ffd, and each converges at the rate
    gamma_ff*K/omega_I*mean(phi^2) (docs/equations.md, "The reference feedforward (FF)").
    """
    return gamma_ff * phi * e_p


def projected(theta, rho, lo, hi):
    """Continuous-time projected rate (32)/(45)."""
    return proj_rate(theta, rho, lo, hi)
