"""`piezoctl tune`."""
from pathlib import Path

import pytest

import piezoctl
from piezoctl import cli
from piezoctl.verify import gains, tune


def test_tune_no_rate_keeps_feasible_gains():
    cfg, rep = tune.tune(piezoctl.load_config())
    assert rep["ok"] and all(c["margin"] >= tune.MARGIN for c in rep["conditions"] if c["kind"] == "lyapunov")


def test_tune_reports_conflict_and_writes_nothing(tmp_path, monkeypatch, capsys):
    """At 100 Hz no k_pd in the search gives sampled-data stability: exit 1, the
    conflicting constraints named, no file."""
    monkeypatch.chdir(tmp_path)
    assert cli.main(["tune", "--sample-rate", "100", "--out", "x.toml"]) == 1
    err = capsys.readouterr().err
    assert "C1-C4" in err and "sampled-data stability at 100 Hz" in err
    assert list(tmp_path.iterdir()) == []


def test_gains_for_k_pd_meet_every_condition_with_margin():
    """The closed-form minimal gains of the rate search satisfy C1-C4 with the margin."""
    cfg = piezoctl.load_config()
    for k_pd in (50.0, 0.5, 0.02, 1e-4):
        g = tune.gains_for_k_pd(cfg, k_pd)
        out = tune._with_gains(cfg, g, cfg["target"]["sample_period"])
        conds = gains.lyapunov_conditions(out)
        assert all(c["margin"] >= tune.MARGIN * (1 - 1e-6) for c in conds), (k_pd, conds)


CONFIGS = Path(__file__).resolve().parents[1] / "configs"
MCU_20KHZ = CONFIGS / "mcu-20khz.toml"


def test_mcu_20khz_config_is_feasible_and_sampled_stable():
    """configs/mcu-20khz.toml (`piezoctl tune --sample-rate 20000`, then gains.Gamma = 1)."""
    from piezoctl.verify import sampled
    cfg = piezoctl.load_config(MCU_20KHZ)
    assert cfg["target"]["sample_period"] == 5e-5
    assert gains.check_gains(cfg)["feasible"]
    loop = sampled.SampledLoop(piezoctl.build_model(cfg))
    assert loop.radius(cfg, 5e-5) < 1


def test_candidate_config_passes():
    cfg = piezoctl.load_config(CONFIGS / "mcu-candidate.toml")
    assert gains.check_gains(cfg)["feasible"]


def _sampled_metrics(cfg):
    from piezoctl import sim
    r = sim.simulate(cfg, loop="sampled", progress=None, decimate=200)
    return sim.metrics(r)


def test_mcu_20khz_config_tracks_in_the_sampled_loop():
    """The shipped 20 kHz point passes run's simulation check: the firmware loop (controller_step +
    plant_step at Ts = 50 us) over the paper's 20 s, RMS e_p of the second period <= 0.1 RMS(y_d),
    every adaptive parameter inside its box (docs/verification.md: measured 0.0766)."""
    from piezoctl import stages
    cfg = piezoctl.load_config(MCU_20KHZ)
    m = _sampled_metrics(cfg)
    ok, worst = stages._tracks(cfg, m)
    assert not m["diverged"] and ok, worst
    assert all(d.get("within", True) for d in m["adaptive"].values())


def test_first_20khz_point_fails_the_tracking_check():
    """The earlier tuned point (k_pd 0.0244, lambda_p 123, Gamma 10) is sampled-stable but drifts
    (W_hat): the simulation check must reject it, or the check would be vacuous."""
    from piezoctl import stages
    cfg = piezoctl.load_config(MCU_20KHZ)
    cfg["gains"].update(lambda_p=122.881, k_pd=0.024414, k_b=190.063, K_pr=14.2572, young_weight=0.0441252,
                        Gamma=10.0)
    ok, worst = stages._tracks(cfg, _sampled_metrics(cfg))
    assert not ok and worst > 1.0, worst


PAPER_20KHZ = CONFIGS / "paper-20khz.toml"


def _short(cfg, frequency_hz=2.0):
    """The same loop over two periods of a faster reference (20 kHz: 2e4 samples)."""
    from piezoctl.config import copy_config
    out = copy_config(cfg)
    out["reference"]["frequency_hz"] = frequency_hz
    out["simulation"]["duration"] = 2.0 / frequency_hz
    return out


def test_tracking_references_hold_out_a_second_trajectory():
    """The tracking objective is taken on the config's reference and on one it was not given: the
    same amplitude at HELD_OUT_FREQUENCY x the frequency, over the same number of periods."""
    cfg = piezoctl.load_config(PAPER_20KHZ)
    (_, own), (_, held) = tune.tracking_references(cfg)
    assert own is cfg
    r, rh = cfg["reference"], held["reference"]
    assert rh["frequency_hz"] == tune.HELD_OUT_FREQUENCY * r["frequency_hz"] and rh["amplitude"] == r["amplitude"]
    periods = lambda c: c["simulation"]["duration"] * c["reference"]["frequency_hz"]  # noqa: E731
    assert abs(periods(held) - periods(cfg)) < 1e-12 and held["measurement"] == cfg["measurement"]


def test_tracking_objective_is_the_like_for_like_comparison():
    """tracking_objective compares the firmware loop with the sampled baseline (v = tau_pd/a) of
    the same config, sensor and window periods[-1], every sample: its config-reference row is what
    two independent simulations give, and the objective is the worse reference."""
    from piezoctl import sim
    cfg = _short(piezoctl.load_config(PAPER_20KHZ))
    cfg["observer"]["kind"] = "plant-model"
    rms, mx, rows = tune.tracking_objective(cfg, tune.baseline_periods(cfg))
    own = rows[0]
    pc, pb = (sim.metrics(sim.simulate(cfg, loop="sampled", compensated=c, progress=None))["periods"][-1]
              for c in (True, False))
    assert own["reference"] == "config"
    assert own["rms_e"] == pc["rms_e"] and own["baseline_max_abs_e"] == pb["max_abs_e"]
    assert own["rms_ratio"] == pc["rms_e"] / pb["rms_e"] and own["max_ratio"] == pc["max_abs_e"] / pb["max_abs_e"]
    assert rms == max(r["rms_ratio"] for r in rows) and mx == max(r["max_ratio"] for r in rows)
    assert len(rows) == 2 and rows[1]["rms_e"] != own["rms_e"]


@pytest.mark.slow  # ~3.5 min on 2 shared cores: the first stage, margins at 6 (K_o, k_b) points, 16 runs over 20 / 10 s
def test_plant_model_tune_meets_the_margins_and_the_tracking_ratio():
    """`piezoctl tune --sample-rate 20000` on configs/paper-20khz.toml (observer.kind = "plant-model"):
    the chosen (K_o, k_b) keeps target.min_gain_margin / min_phase_margin_deg and 2 x Ts on every
    frozen set, and on both references its RMS e_p is <= 1/3 of the sampled baseline's with a max
    |e_p| no worse; no scored candidate has a smaller objective."""
    cfg = piezoctl.load_config(PAPER_20KHZ)
    new, rep = tune.tune(cfg, 20000.0)
    assert rep["ok"], rep.get("conflict")
    mw, t = rep["sampled"]["margins_worst"], cfg["target"]
    assert mw["gain_margin"] is None or mw["gain_margin"] >= t["min_gain_margin"]
    assert mw["phase_margin_deg"] >= t["min_phase_margin_deg"]
    assert rep["sampled"]["max_stable_Ts"] >= 2 * 5e-5
    chosen = [r for r in rep["observer_search"] if r["K_o"] == new["observer"]["bandwidth"]
              and r["k_b"] == new["gains"]["k_b"]]
    assert len(chosen) == 1 and chosen[0]["margins_ok"]
    assert chosen[0]["rms_ratio"] <= 1 / 3 and chosen[0]["max_ratio"] <= 1
    assert all(r["rms_ratio"] >= chosen[0]["rms_ratio"] for r in rep["observer_search"]
               if r["margins_ok"] and r["max_ratio"] <= 1)
