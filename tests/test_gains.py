"""verify.gains and `piezoctl check-gains`."""
import json
import subprocess
import sys

import pytest

import piezoctl
from piezoctl.config import ConfigError, dump_toml
from piezoctl.verify import gains, linear


def run(*args, cwd):
    return subprocess.run([sys.executable, "-m", "piezoctl", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=120)


def test_paper_gains_conditions():
    rep = gains.check_gains(piezoctl.load_config())
    c = {r["name"]: r for r in rep["conditions"]}
    # k_b*mu_min*K_a_hat_min - K_pr^2/2 - 1 = 100*0.2*3 - 51 = 9 (re-derived C3, point 12)
    assert c["C3"]["value"] == pytest.approx(9.0, rel=1e-15)
    assert c["C1"]["value"] == pytest.approx(50 + 1e-4 - 0.5, rel=1e-15)
    assert rep["feasible"]


def test_ultimate_bounds_rederived():
    ub = gains.check_gains(piezoctl.load_config())["bounds"]
    assert ub["tau_pe"] == pytest.approx((0.01 * 100 / 4 + 1) / 9, rel=1e-15)
    assert ub["W_tilde"] == pytest.approx(5 + (25 + 1 / 0.01) ** 0.5, rel=1e-15)
    assert "assumed" in ub["note"]


def test_failing_condition_detected():
    cfg = linear.with_gains(piezoctl.load_config(), k_b=10.0)  # 10*0.2*3 = 6 < 51
    rep = gains.check_gains(cfg)
    assert not rep["feasible"] and rep["bounds"]["tau_pe"] is None


def test_undefined_bound_is_config_error():
    cfg = piezoctl.load_config()
    cfg["bounds"]["K_a_hat_min"] = 0.0     # bypasses the loader on purpose
    with pytest.raises(ConfigError, match="bounds.K_a_hat_min"):
        gains.check_gains(cfg)
    cfg = linear.with_gains(piezoctl.load_config(), k_p1=0.0)
    with pytest.raises(ConfigError, match="gains.k_p1"):
        gains.check_gains(cfg)


def test_cli_exit_codes(tmp_path):
    r = run("check-gains", "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    js = json.loads(r.stdout)
    assert js["feasible"] and {"name", "expression", "value", "margin", "holds"} <= set(js["conditions"][0])
    bad = linear.with_gains(piezoctl.load_config(), k_b=10.0)
    (tmp_path / "f.toml").write_text(dump_toml(bad))
    assert run("check-gains", "--config", "f.toml", cwd=tmp_path).returncode == 1
    cfg = piezoctl.load_config()
    cfg["bounds"]["a_min"] = 0.0
    (tmp_path / "b.toml").write_text(dump_toml(cfg))
    r = run("check-gains", "--config", "b.toml", cwd=tmp_path)
    assert r.returncode == 2 and "bounds.a_min" in r.stderr and len(r.stderr.strip().splitlines()) == 1
