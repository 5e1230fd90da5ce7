"""Simulation: convergence, boundedness, metrics/JSON hygiene (short horizons, CI-fast).

Tolerances: the issue's 1e-6 max-norm criterion on y (amplitude 3) for both
convergence checks; projection bounds are checked exactly (CVODES may overshoot
a bound by its local error, so the continuous check allows atol).
"""
import copy
import json
import math

import numpy as np
import pytest

import piezoctl
from piezoctl import simulate as sim
from piezoctl.sim_cli import _nullify


@pytest.fixture(scope="module")
def cfg():
    return piezoctl.load_config()


@pytest.fixture(scope="module")
def model(cfg):
    return piezoctl.build_model(cfg)


def test_continuous_converges_in_tolerance(cfg, model):
    """rtol 1e-8 -> 1e-10 changes y by < 1e-6 over the first 0.5 s (before any sliding episode)."""
    a = sim.simulate(cfg, duration=0.5, model=model, progress=None)
    b = sim.simulate(cfg, duration=0.5, model=model, progress=None, rtol=1e-10, atol=1e-12)
    assert not (a.solver_failed or b.solver_failed or a.diverged or b.diverged)
    assert np.max(np.abs(a.col("y") - b.col("y"))) < 1e-6


@pytest.mark.xfail(strict=True, reason="measured: rtol 1e-8 vs 1e-10 differ by 4.1e-6 at t=1 ms, in the initial "
                   "transient (tau_pd(0) != 0 kicks v); docs/reproduction.md")
def test_baseline_converges_in_tolerance(cfg, model):
    a = sim.simulate(cfg, duration=2.0, compensated=False, model=model, progress=None)
    b = sim.simulate(cfg, duration=2.0, compensated=False, model=model, progress=None, rtol=1e-10, atol=1e-12)
    assert np.max(np.abs(a.col("y") - b.col("y"))) < 1e-6


def test_sampled_converges_in_plant_substeps(cfg, model):
    """Halving the plant RK4 step (substeps 4 -> 8, structural: a second model) at the same Ts."""
    cfg2 = copy.deepcopy(cfg)
    cfg2["simulation"]["substeps"] = 2 * cfg["simulation"]["substeps"]
    M2 = piezoctl.build_model(cfg2)
    n = 2000  # samples: short enough for CI at any default Ts
    T = n * cfg["target"]["sample_period"]
    a = sim.simulate(cfg, loop="sampled", duration=T, model=model, progress=None, decimate=100, compile_c=False)
    b = sim.simulate(cfg2, loop="sampled", duration=T, model=M2, progress=None, decimate=100, compile_c=False)
    assert len(a.t) == len(b.t) == n // 100 + 1
    assert np.max(np.abs(a.col("y") - b.col("y"))) < 1e-6


@pytest.mark.xfail(strict=True, reason="measured: CVODES steps over the discontinuous projection rate and leaves "
                   "theta_p_hat[0] ~1e-9 outside [1e-6, 1e-5] (>> atol); docs/reproduction.md")
def test_baseline_bounded_20s_within_projection(cfg, model):
    """The 'without compensator' loop over the paper's 20 s: finite, theta_p_hat inside its box."""
    r = sim.simulate(cfg, duration=20.0, compensated=False, model=model, progress=None, chunk=20.0)
    assert not r.diverged and not r.solver_failed
    assert np.all(np.isfinite(r.x))
    m = sim.metrics(r)
    for name, (lo, hi) in r.bounds.items():
        x = r.col(name)
        assert np.all(x >= lo - cfg["simulation"]["atol"]) and np.all(x <= hi + cfg["simulation"]["atol"]), name
    assert len(m["periods"]) == 1  # one full period after the first in 20 s at 0.1 Hz


def test_divergence_detected(cfg, model):
    X = np.array([[0.0, 0, 0], [1.0, 0, 0], [np.inf, 0, 0]])
    assert sim._diverged_index(X, 3.0) == 2
    X[1, 0] = 1e4
    assert sim._diverged_index(X, 3.0) == 1


def test_nonfinite_written_as_null():
    s = json.dumps(_nullify({"a": [1.0, math.inf, math.nan], "b": np.array([-math.inf])}), allow_nan=False)
    assert json.loads(s) == {"a": [1.0, None, None], "b": [None]}


def test_measurement_model_changes_the_sensor_only(cfg, model):
    """Quantized, differenced y' in the sampled loop: runs, and differs from the ideal sensor."""
    n = 500
    T = n * cfg["target"]["sample_period"]
    mm = sim.Measurement(quant_y=1e-3, y_dot_source="differenced")
    a = sim.simulate(cfg, loop="sampled", duration=T, model=model, progress=None, decimate=50, compile_c=False)
    b = sim.simulate(cfg, loop="sampled", duration=T, model=model, progress=None, decimate=50, compile_c=False,
                     measurement=mm)
    assert np.all(np.isfinite(b.x))
    assert np.max(np.abs(a.x - b.x)) > 0


@pytest.fixture(scope="module")
def paper_20s(cfg, model):
    """The paper scenario, both continuous runs (~20 s wall together on 2 cores)."""
    comp = sim.simulate(cfg, model=model, progress=None)
    base = sim.simulate(cfg, model=model, progress=None, compensated=False)
    return comp, base


def test_compensated_20s_completes_finite(paper_20s):
    """Through the Filippov stalls (LIE fallback): no divergence, no give-up, all finite."""
    comp, _ = paper_20s
    assert not comp.diverged and not comp.solver_failed
    assert comp.t[-1] == pytest.approx(20.0)
    assert np.all(np.isfinite(comp.x))
    assert comp.stats["stalled_intervals"] > 0  # the sliding is real: report, not hide


@pytest.mark.xfail(strict=True, reason="measured: the linearly implicit Euler fallback steps over the "
                   "discontinuous projection; theta_p_hat[0] reaches 1.0011e-5 > 1e-5 (a step of SLIDE_H "
                   "times the unprojected rate); docs/reproduction.md")
def test_compensated_20s_within_projection(paper_20s):
    comp, _ = paper_20s
    for name, (lo, hi) in comp.bounds.items():
        x = comp.col(name)
        assert np.all(x >= lo - 1e-10) and np.all(x <= hi + 1e-10), name


def test_compensator_does_not_beat_baseline_period2(paper_20s):
    """Paper claim (Figs. 1-2: the compensator improves tracking) FAILS in this reading:
    pinned relation RMS(comp)/RMS(base) > 1 over the period 10-20 s (docs/reproduction.md)."""
    comp, base = paper_20s
    ratio = sim.rms_ratio(comp, base)
    assert len(ratio) == 1 and ratio[0] > 1.0
