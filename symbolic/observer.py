"""Hysteresis observer (33)-(35).

    e_1 = y - y_hat                                                    (33)
    y_hat' = y' + L1*e_1                                               (34) (printed "y_hat = ...": point 3)
    tau_hat_pr' = K_a_hat*v' - F_2_hat + L2*e_1 - K_pr*tau_hat_pr      (35)

With y' measured, e_1' = -L1*e_1 whatever tau_pr does, so e_1 carries no
information about tau_pr into (35) (paper-notes point 3); measured, not assumed,
in docs/reproduction.md.
"""


def observer_rates(y, y_dot, y_hat, tau_hat_pr, v_dot, K_a_hat, F2_hat, L1, L2, K_pr):
    """(y_hat', tau_hat_pr') of (34)-(35)."""
    e_1 = y - y_hat
    y_hat_dot = y_dot + L1 * e_1
    tau_hat_dot = K_a_hat * v_dot - F2_hat + L2 * e_1 - K_pr * tau_hat_pr
    return y_hat_dot, tau_hat_dot
