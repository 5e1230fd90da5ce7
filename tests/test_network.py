"""Augmented MLP basis Theta(h, v_s) of (17), (26), (27) (paper-notes points 5, 6).

Theta = [n_sigmoid sigmoid units; n_jump jump units at v' = 0; at v = +v_s; at v = -v_s],
jump units phi_k, k = 0..n_jump-1: k = 0 the right-continuous unit step,
k >= 1 tanh(shape*max(x, 0)/2)^k.
"""
import copy
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import piezoctl
from piezoctl.symbolic.network import n_basis

CFG = piezoctl.load_config()
M = piezoctl.build_model(CFG)
NET = M.functions["network"]
N_SIG, N_JUMP = int(CFG["network"]["n_sigmoid"]), int(CFG["network"]["n_jump"])
V_S, SHAPE = CFG["hysteresis"]["v_s"], CFG["network"]["jump_shape"]
TINY = math.ulp(0.0)  # 5e-324: the closest a float gets to 0 from either side

# (1 + tanh(x/2))/2 stays strictly inside (0, 1) in float64 while 2*exp(-|x|)
# exceeds the spacing of floats next to -1 and 1 (eps/2): |x| < ln(4/eps) ~ 36.7.
SIGMOID_STRICT_ARG = 30.0
H_STRICT = SIGMOID_STRICT_ARG / max(1.0, float(np.abs(M.V_2).sum(axis=0).max()))


def theta(h, v_s=V_S, shape=SHAPE):
    out, _ = NET(h, v_s, M.V_2, shape, np.zeros(M.n_theta))
    return np.asarray(out).ravel()


def sigmoid_part(t):
    return t[:N_SIG]


def jump_part(t, which):
    """Jump units of switching point which in ("v_dot", "+v_s", "-v_s")."""
    j = ("v_dot", "+v_s", "-v_s").index(which)
    start = N_SIG + j * N_JUMP
    return t[start:start + N_JUMP]


def h_at(which, x):
    """An input h whose v' switching variable equals x exactly (which == "v_dot")."""
    assert which == "v_dot"
    return [1.0, 0.0, 0.3, x]


# ---------------------------------------------------------------- size

def test_size_is_25_with_the_paper_settings():
    assert (N_SIG, N_JUMP) == (10, 5)
    assert M.n_theta == n_basis(N_SIG, N_JUMP) == 25
    assert NET.size1_out("Theta") == 25
    assert M.layouts["x_ctrl"].slices()["W_hat"].stop - M.layouts["x_ctrl"].slices()["W_hat"].start == 25


@pytest.mark.parametrize("n_sigmoid,n_jump", [(1, 1), (4, 2), (7, 3)])
def test_size_is_n_sigmoid_plus_three_jump_blocks(n_sigmoid, n_jump):
    cfg = copy.deepcopy(CFG)
    cfg["network"].update(n_sigmoid=n_sigmoid, n_jump=n_jump)
    m = piezoctl.build_model(cfg)
    assert m.n_theta == n_sigmoid + 3 * n_jump
    assert m.functions["network"].size1_out("Theta") == n_sigmoid + 3 * n_jump


# ---------------------------------------------------------------- boundedness

H_ANY = st.lists(st.floats(-1e300, 1e300), min_size=4, max_size=4)


@settings(deadline=None)
@given(h=H_ANY)
def test_every_unit_is_in_the_unit_interval_for_any_input(h):
    t = theta(h)
    assert np.all(np.isfinite(t))
    assert np.all((0.0 <= t) & (t <= 1.0))


@settings(deadline=None)
@given(h=st.lists(st.floats(-H_STRICT, H_STRICT), min_size=4, max_size=4))
def test_sigmoids_strictly_inside_zero_one_where_float_can_represent_it(h):
    s = sigmoid_part(theta(h))
    assert np.all((0.0 < s) & (s < 1.0))


# ---------------------------------------------------------------- jump units

def neighbours(which):
    """h just left of, at, and just right of the switching point (exact floats:
    the v' unit takes x = -/+ 5e-324; the v units move v by one ulp)."""
    if which == "v_dot":
        return [h_at(which, x) for x in (-TINY, 0.0, TINY)]
    edge = V_S if which == "+v_s" else -V_S
    return [[1.0, 0.0, v, 0.5] for v in (math.nextafter(edge, -math.inf), edge, math.nextafter(edge, math.inf))]


@pytest.mark.parametrize("which", ["v_dot", "+v_s", "-v_s"])
def test_k0_unit_is_right_continuous_step_with_a_real_jump(which):
    """phi_0 = 1 at the switching point and just right of it, 0 just left of it."""
    left, at, right = (jump_part(theta(h), which)[0] for h in neighbours(which))
    assert (left, at, right) == (0.0, 1.0, 1.0)


@settings(deadline=None)
@given(x=st.one_of(st.floats(-1e3, 1e3), st.sampled_from([0.0, -0.0, 1e-300, -1e-300])))
def test_higher_units_are_continuous_at_zero(x):
    """k >= 1: phi_k = 0 for x <= 0 and 0 <= phi_k(x) <= (shape*x/2)^k for x > 0
    (tanh z <= z; 4k eps for the k rounded products), so phi_k(x) -> 0 = phi_k(0)."""
    units = jump_part(theta(h_at("v_dot", x)), "v_dot")
    for k in range(1, N_JUMP):
        if x <= 0:
            assert units[k] == 0.0
        else:
            assert 0.0 <= units[k] <= (SHAPE * x / 2) ** k * (1 + 4 * k * np.finfo(float).eps)


@pytest.mark.parametrize("which", ["+v_s", "-v_s"])
def test_higher_units_at_band_edges(which):
    """At v = +-v_s exactly and one ulp either side every k >= 1 unit is 0 or ulp-small."""
    edge = V_S if which == "+v_s" else -V_S
    for v in (math.nextafter(edge, -math.inf), edge, math.nextafter(edge, math.inf)):
        units = jump_part(theta([1.0, 0.0, v, 0.5]), which)
        x = v - edge
        for k in range(1, N_JUMP):
            assert 0.0 <= units[k] <= max(SHAPE * x / 2, 0.0) ** k * (1 + 4 * k * np.finfo(float).eps)
    assert jump_part(theta([1.0, 0.0, edge, 0.5]), which)[1:].tolist() == [0.0] * (N_JUMP - 1)


@settings(deadline=None)
@given(x1=st.floats(-1e3, 1e3), x2=st.floats(-1e3, 1e3))
def test_jump_units_nondecreasing(x1, x2):
    """phi_k is a non-decreasing function of its switching variable (a basis of steps)."""
    lo, hi = sorted((x1, x2))
    a, b = jump_part(theta(h_at("v_dot", lo)), "v_dot"), jump_part(theta(h_at("v_dot", hi)), "v_dot")
    assert np.all(a <= b)
