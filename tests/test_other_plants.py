"""The compensator against plants of the other fitted hysteresis models (bench/other_plants.py).

The paper's sampled configs are run with ``hysteresis.model`` switched to the Bouc-Wen and the
Prandtl-Ishlinskii fits of the paper's Duhem loop (their bw_*/pi_* keys); the controller,
gains, rate, sensor and window are the config's. The goal: the compensated RMS e_p over
``periods[-1]`` is at most half the sampled baseline's, against a baseline whose frozen loop is
stable (otherwise the comparison is void, and this test fails rather than pass on it).
"""
from pathlib import Path

import pytest

from piezoctl.config import copy_config, load_config, validate

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
GOAL_RATIO = 0.5


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-10khz", "paper-20khz"])
@pytest.mark.parametrize("model", ["bouc_wen", "prandtl_ishlinskii"])
def test_compensated_halves_the_baseline_on_another_plant(tmp_path, name, model):
    from piezoctl.sim import cli
    cfg = copy_config(load_config(CONFIGS / f"{name}.toml"))
    cfg["hysteresis"]["model"] = model
    validate(cfg)
    rc, m = cli.run(cfg, str(tmp_path), loop="sampled", progress=None)
    assert rc == 0
    assert m["comparison"] == "valid", m.get("baseline_margins")
    comp, base = m["compensated"]["periods"][-1], m["baseline"]["periods"][-1]
    assert comp["samples"] == base["samples"] > 0          # the same window, every sample
    assert comp["rms_e"] <= GOAL_RATIO * base["rms_e"], (comp, base)
    assert comp["max_abs_e"] <= base["max_abs_e"]
