"""`piezoctl tune`."""
import subprocess
import sys

import piezoctl
from piezoctl.verify import gains, tune


def test_tune_no_rate_keeps_feasible_gains():
    cfg, rep = tune.tune(piezoctl.load_config())
    assert rep["ok"] and all(c["margin"] >= tune.MARGIN for c in rep["conditions"] if c["kind"] == "lyapunov")


def test_tune_fast_rate_conflict(tmp_path):
    r = subprocess.run([sys.executable, "-m", "piezoctl", "tune", "--sample-rate", "20000", "--out", "x.toml"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "C1" in r.stderr and "sampled-data" in r.stderr
    assert not (tmp_path / "x.toml").exists()


def test_candidate_config_passes():
    cfg = piezoctl.load_config("configs/mcu-candidate.toml") if __import__("os").path.exists(
        "configs/mcu-candidate.toml") else None
    if cfg is None:
        import pytest
        pytest.skip("configs/mcu-candidate.toml not present (run from the repo root)")
    assert gains.check_gains(cfg)["feasible"]
