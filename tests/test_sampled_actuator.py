"""The identified actuator's 10 kHz config against the sampled-data requirements it ships for:
the worst margins over every frozen set at least the config's minimums, and the frozen loops
stable up to 2 Ts (docs/verification.md, "The identified actuator")."""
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
