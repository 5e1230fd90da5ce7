"""Tracking error, filtered error and regressor: (19)-(22), corrected.

    e_p = y_d - y                                                      (19)
    r_p = e_p' + lambda_p*e_p                                          (20)
    (m/(kc)) r_p' = -(b/(kc)) r_p - tau_pr + Y^T theta_p               (22)
    Y = [y_d'' + lambda_p*e_p',  y_d' + lambda_p*e_p,  y]              (22) corrected

The printed Y_d = [y_d'' + (Lambda_p - k/b) e_p', ...] needs the unknown k/b;
the Y above follows from (18) and (20) exactly (paper-notes point 1), and (21)
agrees with it once y = y_d - e_p is substituted.
"""
import casadi as ca


def tracking_errors(y, y_dot, y_d, y_d_dot, lambda_p):
    """(e_p, e_p', r_p) of (19)-(20)."""
    e_p = y_d - y
    e_p_dot = y_d_dot - y_dot
    r_p = e_p_dot + lambda_p * e_p
    return e_p, e_p_dot, r_p


def regressor(y, y_d_dot, y_d_ddot, e_p, e_p_dot, lambda_p):
    """Corrected regressor Y of (22)."""
    return ca.vertcat(y_d_ddot + lambda_p * e_p_dot, y_d_dot + lambda_p * e_p, y)


def regressor_rate(y_dot, y_d_ddot, y_d_dddot, e_p_dot, e_p_ddot, lambda_p):
    """Y' (needs the reference jerk and e_p'' = y_d'' - y'': paper-notes point 7)."""
    return ca.vertcat(y_d_dddot + lambda_p * e_p_ddot, y_d_ddot + lambda_p * e_p_dot, y_dot)
