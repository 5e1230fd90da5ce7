"""Standard projection operator for (31), (32), (42), (43), (45).

Continuous time, per component (the print of (45) is inverted and (32) is
missing: paper-notes point 8)::

    Proj(theta, rho) = 0    if theta >= theta_max and rho > 0
                       0    if theta <= theta_min and rho < 0
                       rho  otherwise

It zeroes a rate only when it points outward at a bound. In discrete time an
explicit Euler step from the interior can still overshoot, so the discrete
update is the Euler step of Proj followed by a clip to the box; the clip is
the Euclidean projection of the step onto the box, so no step leaves it.
"""
import casadi as ca


def proj_rate(theta, rho, lo, hi):
    """Proj(theta, rho) of the standard projection, elementwise."""
    outward = ca.logic_or(ca.logic_and(theta >= hi, rho > 0),
                          ca.logic_and(theta <= lo, rho < 0))
    return ca.if_else(outward, 0, rho)


def clip(x, lo, hi):
    return ca.fmin(ca.fmax(x, lo), hi)


def proj_step(theta, rho, dt, lo, hi):
    """One Euler step of theta' = Proj(theta, rho), kept inside [lo, hi]."""
    return clip(theta + dt * proj_rate(theta, rho, lo, hi), lo, hi)
