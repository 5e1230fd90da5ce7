"""Adaptive controller (44) and its time derivative.

    tau_pd = k_pd*r_p + Y^T theta_p_hat                                (44)
    tau_pd' = k_pd*r_p' + Y'^T theta_p_hat + Y^T theta_p_hat'

tau_pd' needs e_p'' = y_d'' - y'' and the reference jerk (paper-notes point 7).
The continuous loop evaluates it from the plant state; the discrete step uses
the increment of tau_pd over the sample instead (see closed_loop).
"""
import casadi as ca


def tau_pd(r_p, Y, theta_p_hat, k_pd):
    """Desired control signal (44)."""
    return k_pd * r_p + ca.dot(Y, theta_p_hat)


def tau_pd_rate(r_p_dot, Y, Y_dot, theta_p_hat, theta_p_hat_dot, k_pd):
    """tau_pd' by the product rule on (44)."""
    return k_pd * r_p_dot + ca.dot(Y_dot, theta_p_hat) + ca.dot(Y, theta_p_hat_dot)
