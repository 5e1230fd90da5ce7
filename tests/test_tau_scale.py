"""The common scale of tau is not identifiable from v and y (docs/equations.md, "The common
scale is not identifiable"; docs/reproduction.md, "The unscaled estimate of tau")."""
from pathlib import Path

import numpy as np

import piezoctl
from piezoctl.config import copy_config, load_config, validate

ROOT = Path(__file__).resolve().parents[1]


def test_one_loop_for_two_plants_of_the_same_v_to_y_map():
    """paper-10khz's sampled loop (pinned sensor, every sample, 0.3 s) against the plant
    (c, a, b_bar) and against (c/2, 2a, 2b_bar), the same map v -> y. A factor 2 is exact in
    binary floating point, so the two runs are equal bit for bit in y, in every controller
    state (tau_hat and theta_hat_3 included), while the true tau_pr doubles: the loop's data
    are the same, the truths differ, and tau_hat equals at most one of them."""
    from piezoctl import sim
    base = load_config(ROOT / "configs" / "paper-10khz.toml")
    scaled = copy_config(base)
    scaled["plant"]["c"] = base["plant"]["c"] / 2
    scaled["hysteresis"]["a"] = 2 * base["hysteresis"]["a"]
    scaled["hysteresis"]["b_bar"] = 2 * base["hysteresis"]["b_bar"]
    scaled = validate(scaled)
    runs = [sim.simulate(c, loop="sampled", duration=0.3, decimate=1, progress=None) for c in (base, scaled)]
    a, b = runs
    assert not a.diverged and not b.diverged
    np.testing.assert_array_equal(a.col("y"), b.col("y"))
    ctrl = [lab for lab in a.labels if lab not in ("y", "y_dot", "tau_pr")]
    assert "tau_hat" in ctrl and "theta_p_hat[2]" in ctrl
    for lab in ctrl:
        np.testing.assert_array_equal(a.col(lab), b.col(lab), err_msg=lab)
    np.testing.assert_array_equal(b.col("tau_pr"), 2 * a.col("tau_pr"))
    tau_hat = a.col("tau_hat") + a.col("tau_hat_res")
    w = a.t > 0.1
    err = [np.sqrt(np.mean((r.col("tau_pr")[w] - tau_hat[w]) ** 2)) / np.sqrt(np.mean(r.col("tau_pr")[w] ** 2))
           for r in runs]
    # the consequence, for any tau_hat: |tau_1 - tau_hat| + |2 tau_1 - tau_hat| >= |tau_1| gives
    # e_1 + 2 e_2 >= 1, so the worse of the two relative errors is >= 1/3 (rounding aside)
    assert max(err) >= 1 / 3 - 1e-12
