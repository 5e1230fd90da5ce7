"""The band of the mu_hat law (42) in the sampled formulation (adaptive_laws.band_stages,
closed_loop.estimate_updates): tau_pe and S low-passed at lambda_p before their product."""
import cmath
import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import piezoctl
from piezoctl.config import load_config
from piezoctl.symbolic import adaptive_laws as laws

EPS = np.finfo(float).eps


def _stages_fn():
    x, u, g = ca.SX.sym("x", 2), ca.SX.sym("u"), ca.SX.sym("g")
    return ca.Function("band", [x, u, g], [laws.band_stages(x, u, g)])


@pytest.mark.parametrize("wTs", [1e-3, 0.05, 0.5])
@pytest.mark.parametrize("lTs", [0.005, 0.1, 2.0])
def test_band_stages_are_the_second_order_low_pass(wTs, lTs):
    """For u = cos(w k Ts) the second stage settles to Re(G(e^{jwTs})^2 e^{jwkTs}) with
    G(z) = g/(1 - (1 - g) z^-1), g = 1 - e^{-lambda_p Ts}: two exact first-order steps."""
    g = float(laws.band_gain(lTs, 1.0))
    assert g == pytest.approx(-math.expm1(-lTs), rel=4 * EPS)
    F = _stages_fn()
    n_settle = int(math.ceil(60 / -math.log1p(-g)))  # (1 - g)^n k < 1e-24: the transient is gone
    n = n_settle + 50
    U = np.cos(wTs * np.arange(n))
    x, out = np.zeros(2), []
    for k in range(n):
        x = np.array(F(x, U[k], g)).ravel()
        out.append(x[1])
    z = cmath.exp(1j * wTs)
    G2 = (g / (1 - (1 - g) / z)) ** 2
    want = np.real(G2 * np.exp(1j * wTs * np.arange(n)))
    np.testing.assert_allclose(np.array(out)[n_settle:], want[n_settle:], rtol=0, atol=1e-12)


def test_band_of_a_product_weights_the_cross_power_by_the_gain_squared():
    """Both factors of (42) pass the same two stages, so the mean of their product keeps the
    in-phase cross power at w weighted by |G(e^{jwTs})|^4 (for one cosine, |G|^4/2 against 1/2):
    at lambda_p*Ts = 0.0158 (paper-10khz) 1 at the reference's 0.1 Hz, 6.5e-6 at a tenth of
    Nyquist (500 Hz) and less above, where the sensor noise's dither is."""
    F = _stages_fn()
    g = float(laws.band_gain(158.113e-4, 1.0))
    n_settle = int(math.ceil(60 / -math.log1p(-g)))
    for wTs in (math.pi / 10, 2 * math.pi * 0.1e-4):
        n = n_settle + 4000
        x, prod = np.zeros(2), []
        for k in range(n):
            x = np.array(F(x, math.cos(wTs * k), g)).ravel()
            prod.append(x[1] * x[1])
        G2 = (g / (1 - (1 - g) / cmath.exp(1j * wTs))) ** 2
        want = np.real(G2 * np.exp(1j * wTs * np.arange(n))) ** 2
        assert np.mean(prod[n_settle:]) == pytest.approx(np.mean(want[n_settle:]), rel=1e-9, abs=1e-24)
    assert abs(g / (1 - (1 - g) / cmath.exp(1j * math.pi / 10))) ** 4 < 1e-5
    # at 0.1 Hz: 1 - 2 (w/lambda_p)^2 to first order, w/lambda_p = 0.0040
    assert abs(g / (1 - (1 - g) / cmath.exp(2j * math.pi * 0.1e-4))) ** 4 == pytest.approx(1 - 2 * (2 * math.pi * 0.1 / 158.113) ** 2, abs=1e-8)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=40), st.floats(-1e3, 1e3), st.floats(-1e3, 1e3),
       st.floats(1e-9, 50.0))
def test_band_stages_stay_in_the_hull_of_their_inputs(us, x1, x2, lTs):
    """Each stage is a convex combination (g in (0, 1]), so both stay in the hull of their initial
    values and the inputs: the band of (42) cannot amplify tau_pe or S, whatever lambda_p*Ts."""
    F = _stages_fn()
    g = float(laws.band_gain(lTs, 1.0))
    assert 0 < g <= 1
    lo, hi = min(us + [x1, x2]), max(us + [x1, x2])
    tol = 4 * EPS * max(abs(lo), abs(hi))
    x = np.array([x1, x2])
    for u in us:
        x = np.array(F(x, u, g)).ravel()
        assert np.all(x >= lo - tol) and np.all(x <= hi + tol)


def _paper_10khz():
    from pathlib import Path
    return load_config(Path(__file__).resolve().parents[1] / "configs" / "paper-10khz.toml")


def test_paper_formulation_has_no_band_and_sampled_has_it():
    """The embedded default (formulation "paper") keeps the printed (42): no band fields."""
    fields = lambda cfg: [f for f, _ in piezoctl.build_model(cfg).layouts["x_ctrl"].fields]
    assert not set(dict(laws.MU_BAND_FIELDS)) & set(fields(load_config()))
    assert set(dict(laws.MU_BAND_FIELDS)) <= set(fields(_paper_10khz()))


def test_sampled_loop_mu_hat_moves_by_the_band_drive_only():
    """Sampled loop, paper-10khz with its pinned sensor, every sample of 0.5 s:
    - every increment of mu_hat is eta*Ts*[tau_pe]_band*[S]_band of that sample (inside the box);
    - the unfiltered product, recovered from the first stages (u = x1 + (x1' - x1)/g), would
      move mu_hat across its whole box [a_min/a_max, 1] within the run, while the band-limited
      law keeps it inside the box's interior. Fails with the printed (42) in the sampled loop."""
    from piezoctl import sim
    cfg = _paper_10khz()
    M = piezoctl.build_model(cfg)
    res = sim.simulate(cfg, loop="sampled", model=M, duration=0.5, decimate=1, progress=None)
    assert not res.diverged
    Ts, eta, lam = cfg["target"]["sample_period"], cfg["gains"]["eta"], cfg["gains"]["lambda_p"]
    g = float(laws.band_gain(lam, Ts))
    mu = res.col("mu_hat") + res.col("mu_hat_res")
    t1, t2 = res.col("tau_pe_band[0]"), res.col("tau_pe_band[1]")
    s1, s2 = res.col("S_band[0]"), res.col("S_band[1]")
    mu_lo, mu_hi = cfg["bounds"]["a_min"] / cfg["bounds"]["a_max"], 1.0
    assert np.all((mu > mu_lo) & (mu < mu_hi))
    band = eta * Ts * t2[1:] * s2[1:]
    dmu = np.diff(mu)
    # saturated samples freeze the adaptation (none expected here, but then the increment is 0)
    np.testing.assert_allclose(dmu, band, rtol=1e-9, atol=64 * EPS * np.max(mu))
    raw = eta * Ts * (t1[:-1] + (t1[1:] - t1[:-1]) / g) * (s1[:-1] + (s1[1:] - s1[:-1]) / g)
    assert np.sum(raw) > mu_hi - mu_lo
    assert abs(np.sum(band)) < 0.1 * (mu_hi - mu_lo)
