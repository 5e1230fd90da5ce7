"""The sampled-data formulation (symbolic/sampled.py) and the margins of verify/sampled.py."""
import math

import numpy as np
import pytest

import piezoctl
from piezoctl.config import copy_config, load_config
from piezoctl.symbolic import sampled as sf
from piezoctl.verify import gains, sampled


def _sampled_cfg(Ts=1e-4):
    cfg = copy_config(load_config())
    cfg["controller"]["formulation"] = "sampled"
    cfg["target"]["sample_period"] = Ts
    return cfg


@pytest.mark.parametrize("wTs", [1e-3, 0.3, 1.0, 5.0])
def test_velocity_estimator_has_its_double_pole(wTs):
    """(I - lC)A has both eigenvalues at exp(-omega_v Ts): the characteristic polynomial
    (z - p)^2, checked on its coefficients (a double root is ill-conditioned, its
    coefficients are not)."""
    Ts = 1e-4
    l1, l2 = (float(g) for g in sf.velocity_gains(wTs / Ts, Ts))
    E = (np.eye(2) - np.outer([l1, l2], [1.0, 0.0])) @ np.array([[1.0, Ts], [0.0, 1.0]])
    p = math.exp(-wTs)
    assert np.trace(E) == pytest.approx(2 * p, rel=1e-12, abs=1e-15)
    assert np.linalg.det(E) == pytest.approx(p * p, rel=1e-12, abs=1e-15)


def test_velocity_estimator_is_exact_on_a_parabola():
    """Driven by the true acceleration, a trajectory y = a0 + a1 t + a2 t^2/2 is a fixed point."""
    Ts, w = 1e-4, 1e4
    y_e, yd_e = 0.3, -2.0
    for k in range(1, 50):
        t = k * Ts
        y_e, yd_e = (float(v) for v in sf.velocity_update(y_e, yd_e, 0.3 - 2.0 * t + 7.0 * t * t / 2, 7.0, w, Ts))
        assert y_e == pytest.approx(0.3 - 2.0 * t + 3.5 * t * t, abs=1e-12)
        assert yd_e == pytest.approx(-2.0 + 7.0 * t, abs=1e-9)


@pytest.mark.parametrize("x", [0.0, 1e-9, 1e-3, 0.7, 30.0])
def test_tau_pe_gain_is_the_exact_mode(x):
    """1 - mu K_a g_b = exp(-k_b mu K_a Ts): the mode is integrated exactly; g_b -> Ts k_b."""
    Ts, mu, Ka = 1e-4, 0.4, 5.0
    k_b = x / (mu * Ka * Ts)
    g = float(sf.tau_pe_gain(k_b, mu, Ka, Ts))
    assert 1 - mu * Ka * g == pytest.approx(math.exp(-x), rel=1e-12, abs=1e-15)
    if x < 1e-6:
        assert g == pytest.approx(Ts * k_b, rel=1e-6, abs=1e-300)


def test_paper_layouts_unchanged_and_sampled_adds_the_estimator():
    """The sampled firmware state adds the reference feedforward's gains after v (initial-state
    fields), the velocity estimator and the band filters of (42) at the end; its p_ctrl adds the
    estimator's, the feedforward's and the leakage's parameters of (45)."""
    from piezoctl.symbolic.adaptive_laws import MU_BAND_FIELDS
    paper = piezoctl.build_model(load_config())
    samp = piezoctl.build_model(_sampled_cfg())
    fp, fs = paper.layouts["x_ctrl"].fields, samp.layouts["x_ctrl"].fields
    iv = fp.index(("v", 1)) + 1
    ff = [(f, 1) for f in sf.FF_FIELDS]
    assert fs[:iv] == fp[:iv] and fs[iv:iv + len(ff)] == ff
    rest = fs[iv + len(ff):]
    assert rest[:len(fp) - iv] == fp[iv:] and rest[len(fp) - iv:] == list(sf.ESTIMATOR_FIELDS + MU_BAND_FIELDS)
    pp, ps = [f for f, _ in paper.layouts["p_ctrl"].fields], [f for f, _ in samp.layouts["p_ctrl"].fields]
    assert [f for f in ps if f not in pp] == list(sf.PARAM_FIELDS + sf.FF_PARAM_FIELDS) + [f for f, _ in sf.LEAK_FIELDS]
    assert "omega_v" not in pp and "sigma_theta" not in pp
    assert [(f, n) for f, n in samp.layouts["p_ctrl"].fields if f in dict(sf.LEAK_FIELDS)] == list(sf.LEAK_FIELDS)


@pytest.mark.parametrize("form", ["paper", "sampled"])
def test_effective_step_command_is_the_command_sent(form):
    """controller_step_eff's state v is the command controller_step sends (v_res is v_acc's)."""
    cfg = load_config() if form == "paper" else _sampled_cfg()
    M = piezoctl.build_model(cfg)
    LX, LE = M.layouts["x_ctrl"], M.layouts["x_ctrl_eff"]
    x = M.x0("x_ctrl")
    x[LX.index("primed")] = 1.0
    xe = LE.pack({k: x[LX.index(k)] for k, _ in LE.fields})
    meas, ref = np.array([0.1, 0.2]), np.array([0.3, 1.0, -0.5])
    _, v, _, _ = M.functions["controller_step"](x, meas, ref, M.p_ctrl)
    xn, ve, _, _ = M.functions["controller_step_eff"](xe, meas, ref, M.p_ctrl)
    assert float(np.asarray(xn).ravel()[LE.index("v")][0]) == float(v) == float(ve)


def test_frequency_margins_of_a_discrete_integrator():
    """L(z) = K/(z - 1): GM = 2/K at z = -1, PM = 90 - theta/2 deg with 2 sin(theta/2) = K.
    Tolerance: linear interpolation between grid points 10^(1/W_PER_DECADE) apart, on a
    curve whose angle changes by at most the step's theta/2 (~0.3 % of the value)."""
    Ts, K = 1e-4, 0.5
    m = sampled.frequency_margins([(np.array([[1.0]]), np.array([1.0]), np.array([-K]))], Ts)[0]
    theta = 2 * math.asin(K / 2)
    assert m["gain_margin"] == pytest.approx(2 / K, rel=1e-9)
    assert m["gain_margin_lower"] is None
    assert m["phase_margin_deg"] == pytest.approx(90 - math.degrees(theta) / 2, rel=3e-3)
    assert m["w_gain_crossover"] == pytest.approx(theta / Ts, rel=3e-3)


def test_frequency_margins_match_python_control():
    import control
    rng = np.random.default_rng(3)
    Ts = 1e-3
    A = np.diag([0.9, 0.5, -0.3]) + 0.05 * rng.standard_normal((3, 3))
    B, C = rng.standard_normal(3), rng.standard_normal(3)
    A = np.block([[A, np.zeros((3, 1))], [C[None, :] * 0, np.ones((1, 1))]])  # an integrator as the loop's
    A[3, :3] = 0.2 * rng.standard_normal(3)
    B, C = np.r_[B, 1.0], np.r_[0.3 * C, -0.05]
    ours = sampled.frequency_margins([(A, B, C)], Ts)[0]
    gm, pm, _, _, _, _ = control.stability_margins(control.ss(A, B[:, None], -C[None, :], 0, dt=Ts))
    if np.isfinite(gm) and gm > 1:
        assert ours["gain_margin"] == pytest.approx(gm, rel=1e-2)
    if np.isfinite(pm):
        assert ours["phase_margin_deg"] == pytest.approx(abs(pm), rel=1e-2, abs=0.2)


def test_warning_rows_name_each_condition():
    rows = gains.warning_rows(gains.check_gains(load_config()))
    assert [n for n, _ in rows] == ["C1", "C2", "C3", "C4"]
    assert all(t.startswith("holds") for _, t in rows)
    bad = copy_config(load_config())
    bad["gains"]["K_pr"] = 1.0
    assert dict(gains.warning_rows(gains.check_gains(bad)))["C2"].startswith("fails")


def test_margin_failures_reads_each_rule():
    ok = dict(stable=True, unstable=[], gain_margin=2.5, gain_margin_lower=0.3, phase_margin_deg=40.0)
    assert sampled.margin_failures(ok, 2.0, 30.0) == []
    assert [w for w, _, _ in sampled.margin_failures(dict(ok, gain_margin=1.9), 2.0, 30.0)] == ["gain margin (upward)"]
    assert [w for w, _, _ in sampled.margin_failures(dict(ok, gain_margin_lower=0.6), 2.0, 30.0)] == \
        ["gain margin (downward)"]
    assert [w for w, _, _ in sampled.margin_failures(dict(ok, phase_margin_deg=29.0), 2.0, 30.0)] == \
        ["phase margin (deg)"]
    assert sampled.margin_failures(dict(ok, gain_margin=None, gain_margin_lower=None), 2.0, 30.0) == []
    assert sampled.margin_failures(dict(ok, stable=False, unstable=[{}]), 1.0, 0.0)[0][0] == "frozen loops stable"


def test_sampled_step_first_sample_is_consistent():
    """Reset state: the estimator starts on the measurement at rest, no tau_pd increment."""
    M = piezoctl.build_model(_sampled_cfg())
    LX = M.layouts["x_ctrl"]
    x = M.x0("x_ctrl")
    xn, v, _, _ = M.functions["controller_step"](x, np.array([0.25, 99.0]), np.zeros(3), M.p_ctrl)
    X = LX.unpack(np.asarray(xn).ravel())
    assert X["y_est"] == 0.25 and X["y_dot_est"] == 0.0 and X["primed"] == 1.0
    assert X["y_dot_prev"] == 0.0  # the measured y' (99) is not used


def test_sampled_centre_meets_the_stiffness_rule():
    """The tune centre: lambda_p (k_pd + theta_2,min) = theta_3,max - 1 (P = 0 at the worst
    vertex) with the smallest D = k_pd + lambda_p theta_1,max, i.e. lambda_p = sqrt(P*/theta_1,max)."""
    from piezoctl.verify import tune
    cfg = _sampled_cfg()
    cfg["bounds"]["theta_p_max"][2] = 1.25
    k, lam = tune.sampled_centre(cfg, 1e-4)
    b = cfg["bounds"]
    assert lam == pytest.approx(math.sqrt(0.25 / b["theta_p_max"][0]), rel=1e-5)
    assert lam * (k + b["theta_p_min"][1]) == pytest.approx(0.25, rel=1e-4)


def _sd(gm, gl, pm, mts, Ts, stable=True):
    m = dict(gain_margin=gm, gain_margin_lower=gl, phase_margin_deg=pm, stable=stable,
             unstable=[] if stable else [dict(t=0.0, frozen="vertex00", rho=1.1)])
    return dict(margins=m, margins_worst=m, post_reversal=dict(m, stable=False, unstable=[{}]),
                max_stable_Ts=mts, configured_Ts=Ts)


def test_margin_verdict_applies_the_config_and_the_headroom():
    cfg = _sampled_cfg(1e-4)
    cfg["target"].update(min_gain_margin=2.0, min_phase_margin_deg=30.0)
    assert sampled.margin_verdict(cfg, _sd(2.2, 0.4, 35.0, 2.5e-4, 1e-4))["failures"] == []
    f = sampled.margin_verdict(cfg, _sd(2.2, 0.4, 35.0, 1.5e-4, 1e-4))["failures"]
    assert [w for w, _, _ in f] == ["largest stable Ts / Ts"]
    # the post-reversal set is reported, never failed on
    rows = dict(sampled.margin_verdict(cfg, _sd(2.2, None, 35.0, 2.5e-4, 1e-4))["rows"])
    assert any("reversal" in k for k in rows)
    paper = load_config()  # the paper formulation: stability at Ts, its own minimums
    assert sampled.margin_verdict(paper, _sd(1.3, None, 15.0, 2.6e-8, 2e-8))["failures"] == []


@pytest.mark.slow
def test_points_with_a_clipped_command_are_counted_not_linearized():
    """The actuator's major-branch operating points near the peaks put v beyond the amplifier
    (v_s = 300 V against v_max = 150 V): the clipped command is an eigenvalue 1 whatever the
    gains, so those points are counted and the worst case is taken over the others."""
    cfg = load_config("configs/actuator-150V-20khz.toml")
    loop = sampled.SampledLoop(piezoctl.build_model(cfg))
    rho, rows = loop.radius(cfg, cfg["target"]["sample_period"], 8, detail=True)
    sat = [r for r in rows if r["saturated"]]
    assert sat and max(r["rho"] for r in sat) >= 1.0 - 1e-15
    assert rho == max(r["rho"] for r in rows if not r["saturated"]) and rho < 1


#: the quantities in units of tau: each is s times the identified config's in the sampled
#: actuator configs (docs/equations.md, "The unit of tau"); c is s times smaller
_TAU_UNIT_KEYS = (("hysteresis", "a"), ("hysteresis", "b_bar"), ("bounds", "a_min"), ("bounds", "a_max"),
                  ("bounds", "K_a_hat_min"), ("bounds", "K_a_hat_max"), ("initial", "tau_pr"))


@pytest.mark.parametrize("name", ["actuator-150V-10khz", "actuator-150V-20khz"])
def test_actuator_configs_are_the_identified_plant_in_their_unit_of_tau(name):
    """The sampled actuator configs re-express configs/actuator-150V.toml with tau in a unit s
    times smaller: every tau-unit quantity is s times the identified one, c is s times smaller,
    the volt- and um-unit keys and mu_hat's box are the same, and the plant step moves y as the
    identified plant's does under the same commands (one reversal in each direction)."""
    from pathlib import Path
    root = Path(__file__).resolve().parents[1] / "configs"
    ident, cfg = load_config(str(root / "actuator-150V.toml")), load_config(str(root / f"{name}.toml"))
    s = ident["plant"]["c"] / cfg["plant"]["c"]
    assert s > 1
    for sec, key in _TAU_UNIT_KEYS:
        assert cfg[sec][key] == pytest.approx(s * ident[sec][key], rel=1e-14), (sec, key)
    for sec in ("bounds",):
        for key in ("theta_p_min", "theta_p_max"):
            assert np.allclose(cfg[sec][key], s * np.array(ident[sec][key]), rtol=1e-14, atol=0), key
    assert np.allclose(cfg["initial"]["theta_p_hat"], s * np.array(ident["initial"]["theta_p_hat"]), rtol=1e-14)
    for sec, key in (("plant", "m"), ("plant", "b"), ("plant", "k"), ("hysteresis", "alpha"),
                     ("hysteresis", "v_s"), ("initial", "y"), ("target", "v_max")):
        assert cfg[sec][key] == ident[sec][key], (sec, key)
    # mu_hat is unit-free, so its box is the same; mu_hat(0) within it is a controller choice, as the gains
    assert cfg["bounds"]["a_min"] / cfg["bounds"]["a_max"] == pytest.approx(
        ident["bounds"]["a_min"] / ident["bounds"]["a_max"], rel=1e-14)
    Ts = cfg["target"]["sample_period"]
    runs = []
    for c in (ident, cfg):
        M = piezoctl.build_model(c)
        x, v0, ys = M.x0("x_plant"), 0.0, []
        for k in range(400):  # up to 90 V, down to -60 V, up again: both reversals
            v1 = 90.0 * math.sin(2 * math.pi * k / 300) - 0.1 * k
            x = np.array(M.functions["plant_step"](x, v0, v1, Ts, M.p_plant)).ravel()
            v0 = v1
            ys.append(x[0])
        runs.append(np.array(ys))
    # the two plants differ by the rounding of s: a few ulp of y per step, contracting in tau
    tol = 400 * 64 * np.finfo(float).eps * np.abs(runs[0]).max()
    assert np.abs(runs[0]).max() > 10  # the commands move the stage by tens of um
    assert np.abs(runs[0] - runs[1]).max() <= tol
