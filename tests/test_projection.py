"""Standard projection operator (31), (32), (42), (43), (45) (paper-notes point 8).

Two properties, both exact (no tolerance: only comparisons, fmin/fmax and one
rounded theta + dt*rate are involved):
- the discrete update (Euler step of Proj, then clip) never leaves [lo, hi],
  whatever the rate and however large the step;
- Proj zeroes a rate only when it points outward at a bound; inward rates at a
  bound, and every rate in the interior, pass unchanged.
"""
from hypothesis import assume, example, given, settings, strategies as st

import piezoctl

PROJ = piezoctl.build_model(piezoctl.load_config()).functions["projection"]

FINITE = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e300, max_value=1e300)
RATE = st.one_of(FINITE, st.sampled_from([0.0, -0.0, 1e-300, -1e-300, 1e300, -1e300]))
DT = st.one_of(st.floats(min_value=1e-300, max_value=1e300, allow_nan=False), st.sampled_from([1e-9, 1.0, 1e12]))


@st.composite
def box_and_theta(draw):
    """(lo, hi, theta) with lo <= hi and theta in [lo, hi], bounds themselves drawn often."""
    lo, hi = sorted(draw(st.lists(st.floats(-1e6, 1e6), min_size=2, max_size=2)))
    theta = draw(st.one_of(st.floats(lo, hi), st.sampled_from([lo, hi])))
    return lo, hi, theta


def proj(theta, rho, lo, hi, dt=1.0):
    rate, step = PROJ(theta, rho, lo, hi, dt)
    return float(rate), float(step)


@settings(deadline=None)
@given(box=box_and_theta(), rho=RATE, dt=DT)
@example(box=(0.0, 1.0, 1.0), rho=1e300, dt=1e300)
@example(box=(0.0, 1.0, 0.0), rho=-1e300, dt=1e300)
@example(box=(0.0, 1.0, 0.5), rho=-1e300, dt=1e300)
def test_euler_step_never_leaves_the_box(box, rho, dt):
    lo, hi, theta = box
    # dt*rho may overflow to +-inf: the clip must still land on the bound.
    _, step = proj(theta, rho, lo, hi, dt)
    assert lo <= step <= hi


@settings(deadline=None)
@given(box=box_and_theta(), rho=RATE)
def test_rate_zeroed_only_when_outward_at_a_bound(box, rho):
    lo, hi, theta = box
    rate, _ = proj(theta, rho, lo, hi)
    outward = (theta >= hi and rho > 0) or (theta <= lo and rho < 0)
    assert rate == (0.0 if outward else rho)


@settings(deadline=None)
@given(lo=st.floats(-1e6, 1e6), width=st.floats(1e-3, 1e6), rho=st.floats(1e-300, 1e300))
def test_inward_rates_at_the_bounds_pass_unchanged(lo, width, rho):
    hi = lo + width
    assert proj(hi, -rho, lo, hi)[0] == -rho   # at the upper bound, pointing down
    assert proj(lo, rho, lo, hi)[0] == rho     # at the lower bound, pointing up
    assert proj(hi, rho, lo, hi)[0] == 0.0     # outward: blocked
    assert proj(lo, -rho, lo, hi)[0] == 0.0


@settings(deadline=None)
@given(box=box_and_theta(), rho=st.floats(-1e3, 1e3), dt=st.floats(1e-12, 1e-3))
def test_interior_step_is_plain_euler(box, rho, dt):
    """Where the Euler step stays inside, the clip is inactive: step == theta + dt*rho exactly."""
    lo, hi, theta = box
    free = theta + dt * rho
    assume(lo < theta < hi and lo <= free <= hi)
    assert proj(theta, rho, lo, hi, dt)[1] == free


# --- compensated accumulation (float32 firmware) ----------------------------------
def _split_fn():
    import casadi as ca
    from piezoctl.symbolic import projection
    hi, res, rho, dt, lo, up = (ca.SX.sym(n) for n in ("hi", "res", "rho", "dt", "lo", "up"))
    h, r, inc = projection.proj_step_split(hi, res, rho, dt, lo, up)
    return ca.Function("split", [hi, res, rho, dt, lo, up], [h, r, inc])


SPLIT = _split_fn()


@settings(deadline=None)
@given(lo=st.floats(-10, 0), width=st.floats(1e-6, 10), u=st.floats(0, 1),
       rho=st.floats(-1e6, 1e6), dt=st.floats(1e-9, 1e2))
def test_split_step_never_leaves_bounds(lo, width, u, rho, dt):
    """hi and hi + res both stay in the box, whatever the rate and step."""
    up = lo + width
    hi = lo + u * width
    h, r, _ = (float(z) for z in SPLIT(hi, 0.0, rho, dt, lo, up))
    assert lo <= h <= up and lo <= h + r <= up
