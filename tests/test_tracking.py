"""Regressor identity (22), corrected (paper-notes point 1), checked symbolically.

    (m/(kc)) r_p' + (b/(kc)) r_p + tau_pr - Y^T theta_p == 0   identically

The residual is assembled from the model's own blocks only: ``tracking`` gives
r_p and Y, ``plant`` gives y'' and theta_p, and r_p' is the chain-rule time
derivative of r_p (CasADi jtimes along z' = (y', y'', y_d', y_d'')); nothing of
(19)-(22) is re-typed here.

"Symbolically" is made rigorous by evaluating the SX residual graph in exact
rational arithmetic (a small interpreter over the CasADi instruction list,
``fractions.Fraction``). The residual is a rational function of the inputs; a
non-zero one, whose numerator has degree <= 4 after clearing m, k, c, vanishes
at a random point drawn from a grid of N values per coordinate with probability
<= 4/N (Schwartz-Zippel). With N ~ 2e6 and 50+ points, an exact 0 at every
point means the identity holds. A float64 check at the paper's numbers uses a
running-error tolerance: n_ops * eps * (the residual evaluated in absolute
arithmetic, |a|+|b| for a-b and so on), the textbook bound for a straight-line
program without cancellation-prone divisions.
"""
import operator
from fractions import Fraction

import casadi as ca
import numpy as np
from hypothesis import given, settings, strategies as st

import piezoctl

M = piezoctl.build_model(piezoctl.load_config())
TRACKING, PLANT = M.functions["tracking"], M.functions["plant"]
EPS = np.finfo(float).eps
NAMES = ("y", "y_dot", "tau_pr", "y_d", "y_d_dot", "y_d_ddot", "lambda_p", "m", "b", "k", "c")


def residual_function(theta_override=None):
    """casadi.Function NAMES -> residual of (22); theta_override(theta) mutates theta_p."""
    s = {n: ca.SX.sym(n) for n in NAMES}
    y_ddot, theta = PLANT(s["y"], s["y_dot"], s["tau_pr"], s["m"], s["b"], s["k"], s["c"])
    if theta_override is not None:
        theta = theta_override(theta)
    _, _, r_p, Y = TRACKING(s["y"], s["y_dot"], s["y_d"], s["y_d_dot"], s["y_d_ddot"], s["lambda_p"])
    z = ca.vertcat(s["y"], s["y_dot"], s["y_d"], s["y_d_dot"])
    z_dot = ca.vertcat(s["y_dot"], y_ddot, s["y_d_dot"], s["y_d_ddot"])
    r_p_dot = ca.jtimes(r_p, z, z_dot)
    res = theta[0] * r_p_dot + theta[1] * r_p + s["tau_pr"] - ca.dot(Y, theta)
    return ca.Function("regressor_residual", [s[n] for n in NAMES], [res])


RESIDUAL = residual_function()

_BINARY = {ca.OP_ADD: operator.add, ca.OP_SUB: operator.sub, ca.OP_MUL: operator.mul,
           ca.OP_DIV: operator.truediv}
_UNARY = {ca.OP_NEG: operator.neg, ca.OP_SQ: lambda a: a * a, ca.OP_TWICE: lambda a: 2 * a,
          ca.OP_INV: lambda a: 1 / a, ca.OP_ASSIGN: lambda a: a}


def run_exact(f, args, absolute=False):
    """Evaluate a scalar-input SX Function instruction by instruction.

    absolute=False: exact rational arithmetic (args are Fractions).
    absolute=True: the "absolute" companion of a float evaluation (every
    operand replaced by its magnitude, a - b by |a| + |b|), and the op count.
    Unknown operations raise, so the check cannot silently skip anything.
    """
    w, out, n_ops = {}, None, 0
    for k in range(f.n_instructions()):
        op, i, o = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_INPUT:
            w[o[0]] = abs(args[i[0]]) if absolute else args[i[0]]
        elif op == ca.OP_CONST:
            c = f.instruction_constant(k)
            w[o[0]] = abs(c) if absolute else Fraction(c)
        elif op == ca.OP_OUTPUT:
            out = w[i[0]]
        elif op in _BINARY:
            a, b = w[i[0]], w[i[1]]
            if absolute and op in (ca.OP_ADD, ca.OP_SUB):
                w[o[0]] = a + b
            else:
                w[o[0]] = _BINARY[op](a, b)
            n_ops += 1
        elif op in _UNARY:
            w[o[0]] = _UNARY[op](w[i[0]])
            n_ops += 1
        else:
            raise NotImplementedError(f"instruction {op} not handled by the exact evaluator")
    return (out, n_ops) if absolute else out


def rationals(scale, positive=False):
    """Random rationals scale*n/(1e6*d), |n| <= 1e6: for each d a grid of 1e6 (positive)
    or 2e6 values, the Schwartz-Zippel set."""
    num = st.integers(1 if positive else -10**6, 10**6)
    den = st.integers(1, 10**3)
    return st.builds(lambda n, d: Fraction(scale) * Fraction(n, 10**6 * d), num, den)


POINT = st.fixed_dictionaries({
    "y": rationals(10), "y_dot": rationals(100), "tau_pr": rationals(40),
    "y_d": rationals(10), "y_d_dot": rationals(100), "y_d_ddot": rationals(100),
    "lambda_p": rationals(100, positive=True), "m": rationals(1, positive=True),
    "b": rationals(10, positive=True), "k": rationals(10**4, positive=True),
    "c": rationals(2, positive=True),
})


@settings(deadline=None)
@given(point=POINT)
def test_regressor_identity_exact(point):
    """Exactly 0 in rational arithmetic at random rational points."""
    assert run_exact(RESIDUAL, [point[n] for n in NAMES]) == 0


WRONG = residual_function(lambda th: ca.vertcat(th[0], th[1], 2 * th[2]))


@settings(deadline=None)
@given(point=POINT)
def test_exact_check_detects_a_wrong_parameter_vector(point):
    """The machinery is not vacuous: theta_3 = 1/c doubled enters only through
    Y_3 = y, so the exact residual becomes -y/c, non-zero whenever y != 0."""
    value = run_exact(WRONG, [point[n] for n in NAMES])
    assert value == -point["y"] / point["c"]


def paper_points(n, seed=0):
    """Float points around Section 4's operating range (m, b, k, c as printed)."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield dict(y=rng.uniform(-4, 4), y_dot=rng.uniform(-20, 20), tau_pr=rng.uniform(-40, 40),
                   y_d=rng.uniform(-3, 3), y_d_dot=rng.uniform(-2, 2), y_d_ddot=rng.uniform(-2, 2),
                   lambda_p=10.0, m=0.016, b=1.2, k=4500.0, c=0.9)


def test_regressor_identity_float_running_error():
    """float64 at the paper's numbers: |residual| <= n_ops*eps*abs-evaluation, and
    that bound itself is below 1e-12 of the largest term (no hidden cancellation)."""
    for p in paper_points(200):
        args = [p[n] for n in NAMES]
        value = float(RESIDUAL(*args))
        magnitude, n_ops = run_exact(RESIDUAL, args, absolute=True)
        tol = n_ops * EPS * magnitude
        assert abs(value) <= tol, (p, value, tol)
        assert tol <= 1e-12 * magnitude
