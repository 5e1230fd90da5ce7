"""The sampled formulation's reference feedforward (FF): kappa_ff*Delta y_d + kappa_ffd*Delta y_d'
in the command, its gradient law (adaptive_laws.feedforward_raw_rate) with the box step
(projection.box_step), the init checks of its keys, and the gains-off identity
(docs/equations.md, "The reference feedforward (FF)")."""
import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import piezoctl
from piezoctl.config import copy_config, load_config, validate
from piezoctl.symbolic import sampled as sf
from piezoctl.symbolic.projection import box_step, proj_step
from piezoctl.verify import invariants as inv

from _init_support import config_rejects_and_good_set_inits

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def _toy(gain_sign=1.0, T=4.0):
    """A first-order plant y' = (K v - y)/tau, ZOH on v, under an integral loop of bandwidth
    w_I and the feedforward with its law, both rates designed at lam = 1/s: the exact inverse
    is v = (y_d + tau y_d')/K, so kappa* = (1/K, tau/K). Returns (t, |kappa error| (y_d'' scaled
    by w), lam, w, w_I, kappa*) along the run (one CasADi mapaccum)."""
    Ts, K, tau, w_I, A, w, lam = 1e-4, 0.5, 2e-3, 100.0, 10.0, 2 * math.pi, 1.0
    gam = gain_sign * lam * w_I / (K * (A * w) ** 2 / 2)   # lam = gam K/w_I mean(y_d'^2)
    C = dict(Ts=Ts, gamma_ff=gam, gamma_ffd=gam / w ** 2, kappa_ff_min=-10.0, kappa_ff_max=10.0,
             kappa_ffd_min=-1.0, kappa_ffd_max=1.0)
    x, r = ca.SX.sym("x", 5), ca.SX.sym("r", 6)  # x: y, v_I, v_ff, kappa_ff, kappa_ffd; r: ref, ref_prev
    X = dict(kappa_ff=x[3], kappa_ffd=x[4])
    e = r[0] - x[0]
    v_ff = x[2] + sf.feedforward_increment(X, r[:3], r[3:], False)
    v_I = x[1] + Ts * w_I / K * e
    a = math.exp(-Ts / tau)
    g = sf.feedforward_gains_step(C, X, r[:3], e, False)
    f = ca.Function("toy", [x, r], [ca.vertcat(a * x[0] + (1 - a) * K * (v_ff + v_I), v_I, v_ff,
                                               g["kappa_ff"], g["kappa_ffd"])])
    n = int(T / Ts)
    t = np.arange(n) * Ts
    ref = np.vstack([A * np.sin(w * t), A * w * np.cos(w * t), -A * w * w * np.sin(w * t)])
    Z = np.array(f.mapaccum(n)(np.zeros(5), np.vstack([ref, np.hstack([ref[:, :1], ref[:, :-1]])])))
    star = (1 / K, tau / K)
    return t, np.hypot(Z[3] - star[0], (Z[4] - star[1]) * w), lam, w, w_I, (Z[3, -1], Z[4, -1]), star


def test_feedforward_law_converges_at_its_predicted_rate_on_a_toy_loop():
    """Both gains reach the plant's inverse (1/K, tau/K), their error decaying as exp(-lam t)
    with lam = gamma K/w_I mean(phi^2). Tolerance of the rate: the averaged error model
    neglects O(w/w_I) (the integral path's own phase at the reference) and the gains' ripple
    at 2w, O(lam/(2w)); with the law's sign reversed the error grows instead."""
    t, err, lam, w, w_I, final, star = _toy()
    tol = w / w_I + lam / (2 * w)
    for tt in (2.0, 3.0, 4.0 - 1e-3):   # after the first period's transient
        i = int(round(tt / (t[1] - t[0])))
        rate = -math.log(err[i] / err[0]) / t[i]
        assert abs(rate / lam - 1) <= tol, (tt, rate)
    assert abs(final[0] - star[0]) <= 0.05 * star[0] and abs(final[1] - star[1]) * w <= 0.05 * star[0]
    _, err_wrong, *_ = _toy(gain_sign=-1.0, T=1.0)
    assert err_wrong[-1] > err_wrong[0]


BOX = st.tuples(st.floats(-1e4, 1e4), st.floats(1e-6, 1e4)).map(lambda p: (p[0], p[0] + p[1]))


@given(box=BOX, u=st.floats(0, 1), rho=st.floats(-1e8, 1e8), dt=st.floats(0, 1e-2))
def test_box_step_is_the_projected_step_inside_the_box(box, u, rho, dt):
    """For theta in [lo, hi] the clip of the Euler step is proj_step's point, bit for bit,
    and never leaves the box (bounds drawn half the time)."""
    lo, hi = box
    theta = lo if u < 0.25 else hi if u > 0.75 else lo + (hi - lo) * (u - 0.25) * 2
    theta = min(max(theta, lo), hi)
    a, b = float(box_step(theta, dt * rho, lo, hi)), float(proj_step(theta, rho, dt, lo, hi))
    assert a == b and lo <= a <= hi


def _sampled(gamma_ff, gamma_ffd, kappa=(0.0, 0.0), name="paper-10khz"):
    cfg = copy_config(load_config(str(ROOT / "configs" / f"{name}.toml")))
    cfg["gains"].update(gamma_ff=gamma_ff, gamma_ffd=gamma_ffd)
    cfg["initial"].update(kappa_ff=kappa[0], kappa_ffd=kappa[1])
    return validate(cfg)


M_FF = piezoctl.build_model(_sampled(1e9, 1e9))
LX = M_FF.layouts["x_ctrl"]
BOXES = inv.projection_boxes(M_FF)
NUM = st.one_of(st.floats(-1e4, 1e4), st.sampled_from([0.0, 1e6, -1e6]))


def _gain_start(k):
    """A start value of feedforward gain k inside its box, the bounds drawn often."""
    lo, hi = float(BOXES[k][0][0]), float(BOXES[k][1][0])
    return st.one_of(st.sampled_from([lo, hi]), st.floats(lo, hi))


@settings(max_examples=max(10, settings().max_examples // 5))
@given(start=st.tuples(*[_gain_start(k) for k in sf.FF_FIELDS]),
       steps=st.lists(st.tuples(NUM, NUM, NUM, NUM, NUM), min_size=1, max_size=8))
def test_firmware_step_keeps_the_feedforward_gains_in_their_boxes(start, steps):
    """Firmware steps on arbitrary measurements and references at the largest gains the rules
    admit (1e9): kappa_ff and kappa_ffd stay in their boxes (projection_violations checks every
    box of the state, the compensator's too)."""
    x = M_FF.x0("x_ctrl")
    for k, v in zip(sf.FF_FIELDS, start):
        x[LX.index(k)] = v
    f = M_FF.functions["controller_step"]
    for y, y_dot, y_d, y_d_dot, y_d_ddot in steps:
        x = np.array(f(x, [y, y_dot], [y_d, y_d_dot, y_d_ddot], M_FF.p_ctrl)[0]).ravel()
        assert not inv.projection_violations(M_FF, x), inv.projection_violations(M_FF, x)
    assert set(sf.FF_FIELDS) <= set(BOXES)


def test_feedforward_off_is_the_loop_without_it(monkeypatch):
    """gamma_ff = gamma_ffd = 0 and kappa(0) = 0: the sampled loop (pinned sensor, every sample,
    0.2 s of actuator-150V-10khz) is bit for bit the loop built without the term and the law."""
    from piezoctl.sim import simulate
    cfg = _sampled(0.0, 0.0, name="actuator-150V-10khz")
    cfg["simulation"]["duration"] = 0.2
    on = simulate(cfg, loop="sampled", progress=None, compile_c=False)
    monkeypatch.setattr(sf, "feedforward_increment", lambda E, ref, ref_prev, first: ca.SX(0))
    monkeypatch.setattr(sf, "feedforward_gains_step", lambda C, X, ref, e_p, saturated: {k: X[k] for k in sf.FF_FIELDS})
    off = simulate(cfg, loop="sampled", progress=None, compile_c=False)
    assert on.x.shape == off.x.shape and np.array_equal(on.x, off.x)
    assert np.all(on.col("kappa_ff") == 0) and np.all(on.col("kappa_ffd") == 0)


@pytest.fixture(scope="module")
def ff_lib(tmp_path_factory):
    """The generated C (float, host) of paper-10khz with the feedforward off: (config, model,
    lib, new instance)."""
    import shutil
    from piezoctl.cli import main
    from piezoctl.codegen import host, loader
    from piezoctl.config import dump_toml
    if shutil.which(host.CC) is None:
        pytest.skip(f"{host.CC} not on PATH")
    cfg, d = _sampled(0.0, 0.0), tmp_path_factory.mktemp("ff")
    (d / "c.toml").write_text(dump_toml(cfg), encoding="utf-8")
    assert main(["generate", "--config", str(d / "c.toml"), "--out", str(d / "g"), "--precision", "float"]) == 0
    return (cfg, piezoctl.build_model(cfg), *loader.open_host(d / "g", "float"))


@pytest.mark.parametrize("key, value, code", [
    ("gains.gamma_ff", -1e-3, "PIEZO_CTRL_ERR_PARAM_GAIN"),
    ("gains.gamma_ffd", -1e-3, "PIEZO_CTRL_ERR_PARAM_GAIN"),
    ("bounds.kappa_ff_min", 20.0, "PIEZO_CTRL_ERR_PARAM_BOUNDS"),
    ("bounds.kappa_ffd_min", 2.0, "PIEZO_CTRL_ERR_PARAM_BOUNDS"),
    ("initial.kappa_ff", 11.0, "PIEZO_CTRL_ERR_PARAM_INIT"),
    ("initial.kappa_ffd", -1.5, "PIEZO_CTRL_ERR_PARAM_INIT"),
])
def test_init_rejects_bad_feedforward_keys_as_the_config_does(key, value, code, ff_lib):
    """Each bad value: the config rejects it naming the key, and piezo_ctrl_init (generated C,
    float) returns the error of its group for the same parameter set; the good set passes."""
    cfg, M, lib, new = ff_lib
    S = config_rejects_and_good_set_inits(cfg, M, lib, new, key, value)
    sec, name = key.split(".")
    p, x0 = np.array(M.p_ctrl, dtype=float), M.x0("x_ctrl")
    if sec == "initial":
        x0[M.layouts["x_ctrl"].index(name)] = value
    else:
        p[M.layouts["p_ctrl"].index(name)] = value
    assert S.init(lib.params(p, x0)) == lib.status[code]


def test_set_state_holds_the_feedforward_boxes(ff_lib):
    """set_state accepts each feedforward gain on its bound and rejects it one float32 step
    beyond (STATE_RANGE, the state unchanged): the init rows that bound it, applied to x."""
    cfg, M, lib, new = ff_lib
    S, st = new(), lib.status
    assert S.init(lib.params(M.p_ctrl, M.x0("x_ctrl"))) == st["PIEZO_CTRL_OK"]
    Lx, Lp, x0 = M.layouts["x_ctrl"], M.layouts["p_ctrl"], S.state()
    for k in sf.FF_FIELDS:
        for end, out in (("_min", -np.inf), ("_max", np.inf)):
            b = np.float32(M.p_ctrl[Lp.index(k + end).start])
            x = x0.copy()
            x[Lx.index(k).start] = float(b)
            assert S.set_state(x) == st["PIEZO_CTRL_OK"], (k, end)
            assert S.set_state(x0) == st["PIEZO_CTRL_OK"]
            x[Lx.index(k).start] = float(np.nextafter(b, np.float32(out)))
            assert S.set_state(x) == st["PIEZO_CTRL_ERR_STATE_RANGE"], (k, end)
            np.testing.assert_array_equal(S.state(), x0)
