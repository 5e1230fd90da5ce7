"""The leakage of the sampled formulation's (45) (adaptive_laws.theta_p_hat_leaky_rate):
theta_p_hat' = Proj(beta*Y*r_p - sigma_theta*(theta_p_hat - theta_p_hat(0))). Off, it is the law
as printed bit for bit; on, it pulls theta_p_hat toward theta_p_hat(0) at the rate sigma_theta;
the box holds at the largest rate the rules admit; init and the config reject the same bad values
(docs/equations.md, "The leakage of (45)")."""
import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import piezoctl
from piezoctl.config import copy_config, load_config, validate
from piezoctl.symbolic import adaptive_laws as laws
from piezoctl.verify import invariants as inv

from _init_support import config_rejects_and_good_set_inits

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def _sampled(sigma, name="actuator-150V-10khz"):
    cfg = copy_config(load_config(str(ROOT / "configs" / f"{name}.toml")))
    cfg["gains"]["sigma_theta"] = sigma
    return validate(cfg)


def test_leakage_off_is_the_law_as_printed(monkeypatch):
    """sigma_theta = 0: the sampled loop (pinned sensor, every sample, 0.2 s of
    actuator-150V-10khz) is bit for bit the loop built with (45) as printed; with sigma_theta
    on, theta_p_hat moves differently (the term is in the loop)."""
    from piezoctl.sim import simulate
    cfg = _sampled(0.0)
    cfg["simulation"]["duration"] = 0.2
    off = simulate(cfg, loop="sampled", progress=None, compile_c=False)
    on_cfg = copy_config(cfg)
    on_cfg["gains"]["sigma_theta"] = 10.0
    on = simulate(validate(on_cfg), loop="sampled", progress=None, compile_c=False)
    monkeypatch.setattr(laws, "theta_p_hat_leaky_rate",
                        lambda Y, r_p, beta, sigma, theta, theta_0: laws.theta_p_hat_raw_rate(Y, r_p, beta))
    printed = simulate(cfg, loop="sampled", progress=None, compile_c=False)
    assert off.x.shape == printed.x.shape and np.array_equal(off.x, printed.x)
    assert not np.array_equal(on.col("theta_p_hat[2]"), off.col("theta_p_hat[2]"))


M_ON = piezoctl.build_model(_sampled(10.0))


def _params(M, **vals):
    p, L = M.p_ctrl.copy(), M.layouts["p_ctrl"]
    for k, v in vals.items():
        p[L.index(k)] = v
    return p


def test_leakage_pulls_theta_p_hat_toward_its_start_at_the_rate_sigma():
    """With beta = 0 (the gradient term off) every firmware step is
    theta - theta_0 -> (1 - sigma*Ts)*(theta - theta_0), the Euler step of a decay at the rate
    sigma: after n steps (1 - sigma*Ts)^n, e^-1 here (sigma*n*Ts = 1). Tolerance: the split
    accumulator's rounding, a few ulp of theta per step, n*8*eps*|theta| in all."""
    M, L = M_ON, M_ON.layouts["x_ctrl"]
    C = M.layouts["p_ctrl"].unpack(M.p_ctrl)
    sigma, Ts = float(C["sigma_theta"]), float(C["Ts"])
    th0, lo, hi = (np.asarray(C[k], dtype=float) for k in ("theta_p_0", "theta_p_min", "theta_p_max"))
    start = (th0 + lo) / 2  # inside the box, below theta_0: the decay is away from the bound
    x = M.x0("x_ctrl")
    x[L.index("theta_p_hat")] = start
    p, f = _params(M, beta=0.0), M.functions["controller_step"]
    n = int(round(1 / (sigma * Ts)))
    for _ in range(n):
        x = np.array(f(x, [0.0, 0.0], [0.0, 0.0, 0.0], p)[0]).ravel()
    theta = inv.effective(L, x[:, None], "theta_p_hat").ravel()
    expect = th0 + (1 - sigma * Ts) ** n * (start - th0)
    tol = n * 8 * np.finfo(float).eps * np.abs(th0)
    assert np.all(np.abs(theta - expect) <= tol), (theta, expect, tol)
    assert np.all(np.abs(theta - th0) < np.abs(start - th0))
    rate = -np.log((theta - th0) / (start - th0)) / (n * Ts)
    assert np.allclose(rate, -math.log(1 - sigma * Ts) / Ts, rtol=1e-9)


M_MAX = piezoctl.build_model(_sampled(1e9))
LX, LP = M_MAX.layouts["x_ctrl"], M_MAX.layouts["p_ctrl"]
BOX = inv.projection_boxes(M_MAX)["theta_p_hat"]
NUM = st.one_of(st.floats(-1e4, 1e4), st.sampled_from([0.0, 1e6, -1e6]))


def _in_box():
    """A theta_p in the box, each element's bounds drawn often."""
    return st.tuples(*[st.one_of(st.sampled_from([float(BOX[0][i]), float(BOX[1][i])]),
                                 st.floats(float(BOX[0][i]), float(BOX[1][i]))) for i in range(3)])


@settings(max_examples=max(10, settings().max_examples // 5))
@given(start=_in_box(), anchor=_in_box(), Ts=st.sampled_from([1e-6, 1e-4, 1e-2]),
       steps=st.lists(st.tuples(NUM, NUM, NUM, NUM, NUM), min_size=1, max_size=8))
def test_firmware_step_keeps_theta_p_hat_in_its_box_at_the_largest_leakage(start, anchor, Ts, steps):
    """sigma_theta = 1e9 (GAIN_MAX), sigma*Ts up to 1e7: the leakage's Euler step overshoots
    theta_p_0 by far, and the projection keeps every box of the state (projection_violations)."""
    x = M_MAX.x0("x_ctrl")
    x[LX.index("theta_p_hat")] = start
    p = _params(M_MAX, theta_p_0=np.array(anchor), Ts=Ts)
    f = M_MAX.functions["controller_step"]
    for y, y_dot, y_d, y_d_dot, y_d_ddot in steps:
        x = np.array(f(x, [y, y_dot], [y_d, y_d_dot, y_d_ddot], p)[0]).ravel()
        assert not inv.projection_violations(M_MAX, x, p), inv.projection_violations(M_MAX, x, p)


@pytest.fixture(scope="module")
def leak_lib(tmp_path_factory):
    """The generated C (float, host) of actuator-150V-10khz: (config, model, lib, new instance)."""
    import shutil
    from piezoctl.cli import main
    from piezoctl.codegen import host, loader
    from piezoctl.config import dump_toml
    if shutil.which(host.CC) is None:
        pytest.skip(f"{host.CC} not on PATH")
    cfg, d = _sampled(10.0), tmp_path_factory.mktemp("leak")
    (d / "c.toml").write_text(dump_toml(cfg), encoding="utf-8")
    assert main(["generate", "--config", str(d / "c.toml"), "--out", str(d / "g"), "--precision", "float"]) == 0
    return (cfg, piezoctl.build_model(cfg), *loader.open_host(d / "g", "float"))


@pytest.mark.parametrize("key, value, field, code", [
    ("gains.sigma_theta", -1e-3, "sigma_theta", "PIEZO_CTRL_ERR_PARAM_GAIN"),
    ("gains.sigma_theta", 2e9, "sigma_theta", "PIEZO_CTRL_ERR_PARAM_GAIN"),
    ("initial.theta_p_hat", "below", "theta_p_0", "PIEZO_CTRL_ERR_PARAM_INIT"),
    ("initial.theta_p_hat", "above", "theta_p_0", "PIEZO_CTRL_ERR_PARAM_INIT"),
])
def test_init_rejects_bad_leakage_parameters_as_the_config_does(key, value, field, code, leak_lib):
    """Each bad value: the config rejects it naming the key, and piezo_ctrl_init (generated C,
    float) returns the error of its group when the same value is in the params' member
    (theta_p_0 is initial.theta_p_hat: out of its box, with the init struct's start in it)."""
    cfg, M, lib, new = leak_lib
    lo, hi = (np.asarray(cfg["bounds"][k], dtype=float) for k in ("theta_p_min", "theta_p_max"))
    if value == "below":
        value = [float(lo[0]), float(lo[1]), float(lo[2]) * (1 - 1e-3)]
    elif value == "above":
        value = [float(hi[0]) * (1 + 1e-3), float(hi[1]), float(hi[2])]
    S = config_rejects_and_good_set_inits(cfg, M, lib, new, key, value)
    p = _params(M, **{field: np.asarray(value, dtype=float)})
    assert S.init(lib.params(p, M.x0("x_ctrl"))) == lib.status[code]


def test_leakage_symbolic_rate_is_the_printed_rate_plus_the_pull():
    """The law's expression: beta*Y*r_p - sigma*(theta - theta_0), and (45) at sigma = 0."""
    Y, th, th0 = (ca.SX.sym(n, 3) for n in ("Y", "th", "th0"))
    r, b, s = ca.SX.sym("r"), ca.SX.sym("b"), ca.SX.sym("s")
    f = ca.Function("f", [Y, r, b, s, th, th0], [laws.theta_p_hat_leaky_rate(Y, r, b, s, th, th0)])
    args = ([1.0, -2.0, 3.0], 0.5, 0.1, 7.0, [2.0, 1.0, 0.0], [1.0, 1.0, 1.0])
    np.testing.assert_allclose(np.array(f(*args)).ravel(), [0.05 - 7.0, -0.1, 0.15 + 7.0], rtol=1e-15)
    printed = ca.Function("g", [Y, r, b], [laws.theta_p_hat_raw_rate(Y, r, b)])
    args0 = args[:3] + (0.0,) + args[4:]
    np.testing.assert_array_equal(np.array(f(*args0)).ravel(), np.array(printed(*args[:3])).ravel())
