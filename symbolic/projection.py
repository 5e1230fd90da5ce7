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


def box_step(theta, inc, lo, hi):
    """clip(theta + inc, lo, hi): for theta in [lo, hi] the same point as proj_step with
    inc = dt*rho (where Proj zeroes an outward rate at a bound, the clip returns that bound),
    without proj_rate's four comparisons."""
    return clip(theta + inc, lo, hi)


# --- Compensated accumulation (float32 firmware) --------------------------------
#
# In float32 an Euler increment below half an ulp of the state is lost: theta_3 ~ 1
# has ulp 1.2e-7 while Ts*beta*Y_3*r_p is ~1e-9, and at small Ts the same holds for
# v, y_hat, tau_hat and W_hat. Every integrated controller state is therefore held
# as hi + res: increments are summed into res, which moves into hi once it exceeds
# RES_TRANSFER*|hi|. Each transfer rounds once, to at most 2^-24/RES_TRANSFER of the
# amount moved, and res itself is summed with ulp(res) <= 2^-24*RES_TRANSFER*|hi|.
# (Kahan's (t - hi) - y cannot be used: CasADi simplifies it to 0 symbolically.)
# In exact arithmetic hi + res follows plain Euler exactly.

RES_TRANSFER = 2.0 ** -12


def accumulate(hi, res, inc):
    """(hi', res') with hi' + res' = hi + res + inc, elementwise."""
    s = res + inc
    move = ca.fabs(s) > RES_TRANSFER * ca.fabs(hi)
    return ca.if_else(move, hi + s, hi), ca.if_else(move, 0, s)


def proj_step_split(hi, res, rho, dt, lo, hi_bound):
    """proj_step on the split state: Euler step of Proj, accumulated, then clipped.

    Both hi' and hi' + res' stay in [lo, hi_bound]: at a violated bound the state
    is set to the bound with res' = 0. Returns (hi', res', applied increment), the
    increment being exactly (hi' + res') - (hi + res) in exact arithmetic.
    """
    eff = hi + res
    inc = dt * proj_rate(eff, rho, lo, hi_bound)
    h2, r2 = accumulate(hi, res, inc)
    over = ca.logic_or(h2 + r2 > hi_bound, h2 > hi_bound)
    under = ca.logic_or(h2 + r2 < lo, h2 < lo)
    clipped = ca.logic_or(over, under)
    h3 = ca.if_else(over, hi_bound, ca.if_else(under, lo, h2))
    return h3, ca.if_else(clipped, 0, r2), ca.if_else(clipped, h3 - eff, inc)
