"""The identified actuator's 10 kHz config against the sampled-data requirements it ships for:
the worst margins over every frozen set at least the config's minimums, the frozen loops
stable up to 2 Ts, and the tracking goal (docs/verification.md, "The identified actuator")."""
from pathlib import Path

import pytest

import piezoctl
from piezoctl.verify import sampled

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "actuator-150V-10khz.toml"


@pytest.mark.slow  # 132 frozen loops, 10-25 s
def test_actuator_10khz_keeps_its_margins_on_every_frozen_set():
    """Nominal and the 32 box vertices at the stability command's on-branch points: every
    frozen loop stable, gain margin >= target.min_gain_margin, phase >= min_phase_margin_deg."""
    cfg = piezoctl.load_config(str(CONFIG))
    loop = sampled.SampledLoop(piezoctl.build_model(cfg))
    Ts = cfg["target"]["sample_period"]
    rows = loop.margins(cfg, Ts, sampled.MARGIN_POINTS, sets=None)["rows"]
    assert len(rows) == 33 * sampled.MARGIN_POINTS
    assert all(r["rho"] < 1 for r in rows)
    worst = sampled.worst_margins(rows)
    assert worst["gain_margin"] is None or worst["gain_margin"] >= cfg["target"]["min_gain_margin"]
    assert worst["gain_margin_lower"] is None or worst["gain_margin_lower"] <= 1 / cfg["target"]["min_gain_margin"]
    assert worst["phase_margin_deg"] >= cfg["target"]["min_phase_margin_deg"]


def test_actuator_10khz_frozen_loops_are_stable_up_to_twice_its_sample_period():
    """The spectral radius over every frozen set and the stability command's 8 points, at Ts,
    at the scan's grid point inside (Ts, 2 Ts] (10^(-3.75) s) and at 2 Ts: below 1 at each.
    The 2 Ts headroom is what caps lambda_p*Ts in this config (docs/verification.md)."""
    cfg = piezoctl.load_config(str(CONFIG))
    loop = sampled.SampledLoop(piezoctl.build_model(cfg))
    Ts = cfg["target"]["sample_period"]
    for t in (Ts, 10 ** -3.75, 2 * Ts):
        assert loop.radius(cfg, t, 8) < 1, t


@pytest.mark.parametrize("rate", ["10khz", "20khz"])
def test_actuator_tracks_to_its_goal_over_the_last_period(rate):
    """The sampled loop with its pinned sensor (noise_y 0.05 um, quant_y 40 um/2^16), y' from
    the formulation's estimator, over periods[-1] (every sample): RMS e_p <= 0.5 % and max
    |e_p| <= 2 % of the 15 um amplitude (the reference feedforward (FF) adapted from 0), the
    command within the amplifier, and both feedforward gains inside their boxes. The hysteresis
    estimate over the observer's window (4, 5] s, in the plant's unit of tau: RMS(tau_pr -
    tau_hat) <= 5 % of RMS tau_pr and the scaled gain in [0.95, 1.05], the leakage of (45)
    holding theta_p_hat_3 at its start (gains.sigma_theta > 0)."""
    from piezoctl.sim import metrics, simulate
    cfg = piezoctl.load_config(str(CONFIG).replace("10khz", rate))
    assert cfg["gains"]["gamma_ff"] > 0 and cfg["initial"]["kappa_ff"] == 0 == cfg["initial"]["kappa_ffd"]
    res = simulate(cfg, loop="sampled", progress=None)
    m = metrics(res)
    A, last = cfg["reference"]["amplitude"], m["periods"][-1]
    assert m["periods_resolution"] == "every sample" and last["t1"] == pytest.approx(cfg["simulation"]["duration"])
    assert last["rms_e"] <= 0.005 * A and last["max_abs_e"] <= 0.02 * A, last
    assert m["max_abs_v"] <= cfg["target"]["v_max"]
    for k in ("kappa_ff", "kappa_ffd"):
        assert m["adaptive"][k]["within"], (k, m["adaptive"][k])
    assert cfg["gains"]["sigma_theta"] > 0 and m["observer_samples"] > 0
    assert m["rms_e2"] <= 0.05 * m["rms_tau_pr"], (m["rms_e2"], m["rms_tau_pr"])
    assert 0.95 <= m["tau_hat_scaled_gain"] <= 1.05, m["tau_hat_scaled_gain"]
