"""Identification: recovery of known parameters, predict on the shipped slice, bad data."""
from __future__ import annotations

import csv
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest

from piezoctl.cli import main
from piezoctl.config import load_config
from piezoctl.identify import fit, models, pipeline, record

ROOT = Path(__file__).resolve().parents[1]
SLICE = ROOT / "data" / "piezo_150V_1Hz.csv"
DOC = ROOT / "docs" / "identification.md"


def _write(path, t, y, v, fmt=repr):
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(("time_s", "displacement_um", "voltage_V"))
        w.writerows((fmt(float(a)), fmt(float(b)), fmt(float(c))) for a, b, c in zip(t, y, v))


def _excitation(fs=500.0, f=1.0, periods=3.6, amp=150.0, rest=0.4):
    """Rest, then a sine started mid-cycle (a step), like the measured record."""
    t = np.arange(int((rest + periods / f) * fs)) / fs
    v = np.where(t < rest, 0.0, amp * np.sin(2 * math.pi * f * (t - rest) + 4.0))
    return t, v


def test_fit_recovers_known_parameters_within_three_standard_errors(tmp_path):
    spec = models.SPECS["piezo"]()
    t, v = _excitation()
    # v_s inside the excitation, so that every parameter is identifiable
    true = np.array([0.004, 0.2, 0.12, 100.0, -1.0, -0.2])
    y_clean, _ = models.Simulator(spec, len(t))(true, v, jac=False)
    y = y_clean + np.random.default_rng(0).normal(0.0, 0.05, len(t))
    rec = record.Record("synthetic", t, y, v, [repr(x) for x in t])
    res = pipeline.identify(rec, "piezo", 975.0, 0.03)
    got = np.array([res["params"][k] for k in res["names"]])
    se = np.array([res["se"][k] for k in res["names"]])
    assert not res["not_identified"]
    assert np.all(se > 0)
    assert np.all(np.abs(got - true) <= 3 * se), (got, true, se)
    # the residual is the noise: RMS within 10 % of its std (n ~ 1800 samples: 2 % sd)
    assert abs(res["fit_rms_um"] - 0.05) < 0.005


def _documented_rows():
    """{config: (rms_um, max_um)} from the predict table of docs/identification.md."""
    rows = {}
    for line in DOC.read_text(encoding="utf-8").splitlines():
        m = re.match(r"\| `(configs/actuator-150V[^`]*\.toml)` \| predict \| ([0-9.]+) \| [0-9.]+ \| ([0-9.]+) \|", line)
        if m:
            rows[m.group(1)] = (float(m.group(2)), float(m.group(3)))
    return rows


def test_predict_with_the_committed_configs_reproduces_the_documented_errors(tmp_path):
    rows = _documented_rows()
    assert len(rows) == 3
    rec = record.load_record(SLICE)
    for cfg_path, (rms_doc, max_doc) in rows.items():
        out = tmp_path / "pred.csv"
        assert main(["identify", "predict", "--config", str(ROOT / cfg_path), str(SLICE), "--out", str(out)]) == 0
        pred = np.loadtxt(out, delimiter=",", skiprows=1)
        cfg = load_config(ROOT / cfg_path)
        seg = record.segment(rec, pipeline.settle_time(975.0, 0.03))
        _, val = fit.split(seg, seg.keep)
        e = fit.errors(pred[:, 1], rec.y, val)
        assert cfg["measurement"]["offset_y"] != 0.0
        # the table gives 4 significant digits
        assert e["rms_um"] == pytest.approx(rms_doc, rel=6e-4), cfg_path
        assert e["max_um"] == pytest.approx(max_doc, rel=6e-4), cfg_path


def test_predict_echoes_time_ignores_extra_columns(tmp_path):
    src = tmp_path / "in.csv"
    src.write_text("voltage_V,time_s,note\n0,0.000,a\n1.5,0.0010,b\n-2,2e-3,c\n", encoding="utf-8")
    out = tmp_path / "out.csv"
    assert main(["identify", "predict", "--config", str(ROOT / "configs/actuator-150V.toml"), str(src),
                 "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "time_s,displacement_um"
    assert [ln.split(",")[0] for ln in lines[1:]] == ["0.000", "0.0010", "2e-3"]
    cfg = load_config(ROOT / "configs/actuator-150V.toml")
    first = float(lines[1].split(",")[1])
    assert first == pytest.approx(cfg["initial"]["tau_pr"] + cfg["measurement"]["offset_y"], abs=1e-12)


def _good_rows():
    t, v = _excitation(fs=200.0)
    return t, 0.13 * v, v


def _bad_cases(tmp_path):
    t, y, v = _good_rows()
    cases = {}

    def text(name, s):
        p = tmp_path / name
        p.write_text(s, encoding="utf-8")
        cases[name] = p

    good = tmp_path / "good.csv"
    _write(good, t, y, v)
    body = good.read_text().splitlines()
    text("missing_column.csv", "time_s,voltage_V\n" + "\n".join(",".join(r.split(",")[::2]) for r in body[1:]) + "\n")
    text("misnamed_column.csv", "time_s,displacement,voltage_V\n" + "\n".join(body[1:]) + "\n")
    rows = body[:]
    rows[5] = rows[5].split(",")[0] + ",abc," + rows[5].split(",")[2]
    text("non_numeric.csv", "\n".join(rows) + "\n")
    rows = body[:]
    rows[7] = rows[6]
    text("time_not_increasing.csv", "\n".join(rows) + "\n")
    rows = body[:]
    rows[9] = rows[9].split(",")[0] + ",nan," + rows[9].split(",")[2]
    text("nan.csv", "\n".join(rows) + "\n")
    rows = body[:]
    rows[11] = ",".join(rows[11].split(",")[:2] + ["1e9"])
    text("out_of_range.csv", "\n".join(rows) + "\n")
    short = t < 1.4  # rest + about one loop
    p = tmp_path / "one_loop.csv"
    _write(p, t[short], y[short], v[short])
    cases["one_loop.csv"] = p
    p = tmp_path / "constant.csv"
    _write(p, t, y, np.full_like(v, 3.0))
    cases["constant.csv"] = p
    text("empty.csv", "")
    d = tmp_path / "a_directory"
    d.mkdir()
    cases["a_directory"] = d
    return cases


EXPECT = {"missing_column.csv": "column displacement_um", "misnamed_column.csv": "column displacement_um",
          "non_numeric.csv": "row 6, column displacement_um", "time_not_increasing.csv": "row 8, column time_s",
          "nan.csv": "row 10, column displacement_um", "out_of_range.csv": "row 12, column voltage_V", "one_loop.csv": "column voltage_V",
          "constant.csv": "column voltage_V", "empty.csv": "file", "a_directory": "file"}


def test_bad_data_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys):
    for name, path in _bad_cases(tmp_path).items():
        out = tmp_path / f"{name}.toml"
        rc = main(["identify", "fit", str(path), "--out", str(out), "--resonance-hz", "975", "--damping", "0.03"])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2, name
        assert len(err) == 1 and err[0].startswith(f"piezoctl: error: {path}: {EXPECT[name]}"), (name, err)
        assert not out.exists(), name
        assert not [f for f in os.listdir(tmp_path) if f.startswith(f".{name}.toml")], name


def test_bad_flags_exit_2(tmp_path, capsys):
    out = tmp_path / "x.toml"
    for flags, key in ((["--resonance-hz", "975"], "--damping"), (["--resonance-hz", "-1", "--damping", "0.1"], "--resonance-hz"),
                       (["--resonance-hz", "975", "--damping", "1.5"], "--damping")):
        assert main(["identify", "fit", str(SLICE), "--out", str(out)] + flags) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"piezoctl: error: {key}:"), err
    # the slice samples at 1 kHz: the 975 Hz ring cannot be resolved, the flags are required
    assert main(["identify", "fit", str(SLICE), "--out", str(out)]) == 2
    assert "--resonance-hz: required" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("name", ["actuator-150V", "actuator-150V-bouc_wen", "actuator-150V-prandtl_ishlinskii"])
def test_committed_actuator_configs_state_their_origin_and_meet_the_gain_conditions(name):
    """Each committed identified config: a header naming what was identified and assumed, the
    identified gain inside its own box, and gains that meet C1-C4 over that box."""
    from piezoctl.verify import gains
    path = ROOT / "configs" / f"{name}.toml"
    head = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.startswith("#")]
    text = "\n".join(head)
    for word in ("IDENTIFIED:", "ASSUMED:", "BOXES:", "VALIDATION", "GAINS:", "dv_max", "command: piezoctl identify fit"):
        assert word in text, (name, word)
    cfg = load_config(path)
    assert cfg["plant"]["c"] == 1.0 and cfg["target"]["v_max"] == 150.0 and cfg["reference"]["amplitude"] == 15.0
    b = cfg["bounds"]
    assert b["a_min"] < cfg["initial"]["K_a_hat"] < b["a_max"]
    if cfg["hysteresis"]["model"] == "prandtl_ishlinskii":
        cfg["hysteresis"]["model"] = "piezo"  # tuned on its nominal Duhem keys (the controller's)
    conds = [c for c in gains.lyapunov_conditions(cfg)]
    assert all(c["holds"] and c["margin"] >= 0.1 * (1 - 1e-3) for c in conds), conds


@pytest.mark.parametrize("name", ["actuator-150V", "actuator-150V-20khz", "actuator-150V-10khz",
                                  "actuator-150V-bouc_wen", "actuator-150V-prandtl_ishlinskii"])
def test_actuator_configs_carry_the_record_s_bouc_wen_and_play_fits(name):
    """The other hysteresis models of an actuator config (the campaign's Bouc-Wen and
    Prandtl-Ishlinskii plants) are the fits to the same record, in the config's unit of tau
    (tau-unit keys x s = 1/c), not another plant's: the same map v -> tau as the fitted configs."""
    cfg = load_config(ROOT / "configs" / f"{name}.toml")
    bw = load_config(ROOT / "configs" / "actuator-150V-bouc_wen.toml")["hysteresis"]
    pi = load_config(ROOT / "configs" / "actuator-150V-prandtl_ishlinskii.toml")["hysteresis"]
    h, s = cfg["hysteresis"], 1.0 / cfg["plant"]["c"]
    for key in ("bw_d", "bw_A"):
        assert h[key] == pytest.approx(s * bw[key], rel=1e-15), key
    assert (h["bw_beta"], h["bw_gamma"], h["pi_r_max"]) == (bw["bw_beta"], bw["bw_gamma"], pi["pi_r_max"])
    assert np.allclose(h["pi_weights"], s * np.array(pi["pi_weights"]), rtol=1e-15, atol=0)
    if h["model"] == "piezo":  # the Bouc-Wen's band slope d is the Duhem's a within the fits' spread
        assert h["bw_d"] == pytest.approx(h["a"], rel=0.05)


def test_fit_writes_the_other_plant_models_from_fits_to_the_same_record(tmp_path):
    """identify fit of one model writes the other plant models' keys (bw_*, pi_*: the
    campaign's Bouc-Wen and Prandtl-Ishlinskii plants) from their own fits to the same
    record and samples, not from the base config (the embedded default's are the paper's
    plant, in its units)."""
    from piezoctl.config import default_config
    from piezoctl.identify import to_config

    out = tmp_path / "pi.toml"
    assert main(["identify", "fit", str(SLICE), "--model", "prandtl_ishlinskii", "--resonance-hz", "975",
                 "--damping", "0.03", "--out", str(out)]) == 0
    h = load_config(out)["hysteresis"]
    rec = record.load_record(SLICE)
    seg = record.segment(rec, pipeline.settle_time(975.0, 0.03))
    others = pipeline.other_fits(rec, "prandtl_ishlinskii", seg)
    assert set(others) == {"bouc_wen"}
    bw = others["bouc_wen"]["params"]
    assert (h["bw_d"], h["bw_A"], h["bw_beta"], h["bw_gamma"]) == (bw["d"], bw["A"], bw["beta"], bw["gamma"])
    paper = default_config()["hysteresis"]
    assert all(h[k] != paper[k] for k in ("bw_d", "bw_A", "bw_beta"))
    assert "# OTHER MODELS: hysteresis.bw_* from the bouc_wen fit" in out.read_text(encoding="utf-8")
    # a piezo fit gets both, the plays with the record's thresholds
    both = to_config.other_model_keys("piezo", pipeline.other_fits(rec, "piezo", seg))
    assert set(both) == {"bw_d", "bw_A", "bw_beta", "bw_gamma", "pi_r_max", "pi_weights"}
    assert both["bw_d"] == bw["d"] and both["pi_r_max"] == models.pi_r_max(rec) == h["pi_r_max"]
    assert both["pi_weights"] == h["pi_weights"]    # the PI fit is the main fit of `out`
    with pytest.raises(ValueError, match="no fit of bouc_wen"):
        to_config.other_model_keys("prandtl_ishlinskii", {})
