"""Plant (18): second-order linear dynamics preceded by the hysteresis.

    m*y'' + b*y' + k*y = k*c*tau_pr                                    (18)

The numbers of Section 4 are used as printed (paper-notes point 11): with
m = 0.016, b = 1.2, k = 4500 this gives omega_n ~ 530 rad/s, zeta ~ 0.071.
"""
import casadi as ca


def plant_acceleration(y, y_dot, tau_pr, m, b, k, c):
    """y'' from (18)."""
    return (k * c * tau_pr - b * y_dot - k * y) / m


def theta_p_true(m, b, k, c):
    """Unknown parameter vector theta_p = [m/(kc), b/(kc), 1/c] of (22)."""
    return ca.vertcat(m / (k * c), b / (k * c), 1 / c)
