"""Pre-inversion compensator (28)/(39).

    v' = mu_hat * (k_b*tau_pe_tilde + tau_pd' + F_2_hat + r_p)         (39)
    tau_pe_tilde = tau_pd - tau_hat_pr                                 (37)

(28) is the same law with the unmeasurable tau_p_tilde = tau_pd - tau_pr;
Section 3.3 replaces it with tau_pe_tilde, which is what is implemented.
mu_hat = a_min/a_hat in [a_min/a_max, 1].
"""


def tau_pe_tilde(tau_pd, tau_hat_pr):
    """Signal error (37) between the desired and the observed hysteresis output."""
    return tau_pd - tau_hat_pr


def v_dot_before_network(mu_hat, k_b, tau_pe_t, tau_pd_dot, r_p):
    """(39) without the network term: the v' fed to the network input h.

    Using it in h breaks the algebraic loop v' <-> F_2_hat(h) (paper-notes
    point 4) without a delay, identically in both loops.
    """
    return mu_hat * (k_b * tau_pe_t + tau_pd_dot + r_p)


def v_dot(mu_hat, k_b, tau_pe_t, tau_pd_dot, F2_hat, r_p):
    """Compensator output v' of (39)."""
    return mu_hat * (k_b * tau_pe_t + tau_pd_dot + F2_hat + r_p)
