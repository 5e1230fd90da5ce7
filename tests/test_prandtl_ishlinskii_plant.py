"""Prandtl-Ishlinskii hysteresis as the simulator's plant (x_plant gains the plays pi_z):
the quasi-static limit against identify predict, the Duhem controller against it, the CLI."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

import piezoctl
from piezoctl import sim
from piezoctl.config import copy_config, load_config, validate
from piezoctl.identify import pipeline

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PI_CFG = os.path.join(ROOT, "configs", "actuator-150V-prandtl_ishlinskii.toml")
EPS = np.finfo(float).eps


def _with_pi(path):
    cfg = copy_config(load_config(path))
    cfg["hysteresis"]["model"] = "prandtl_ishlinskii"
    return validate(cfg)


def _open_loop(M, v, Ts):
    """x_plant at every sample under the voltage samples v (ramps between them), from x0."""
    nx = M.layouts["x_plant"].size
    x, vv = ca.SX.sym("x", nx), ca.SX.sym("vv", 2)
    f = ca.Function("f", [x, vv], [M.functions["plant_step"](x, vv[0], vv[1], Ts, M.p_plant)])
    x0 = M.x0("x_plant")
    X = np.array(f.mapaccum("run", len(v) - 1)(x0, np.vstack([v[:-1], v[1:]])))
    return np.hstack([x0[:, None], X]).T


def test_layouts_gain_the_plays_only_for_a_prandtl_ishlinskii_plant():
    duhem = piezoctl.build_model(load_config())
    assert duhem.layouts["x_plant"].labels() == ["y", "y_dot", "tau_pr"]
    M = piezoctl.build_model(load_config(PI_CFG))
    n = len(M.cfg["hysteresis"]["pi_weights"])
    assert M.layouts["x_plant"].labels()[:3] == ["y", "y_dot", "tau_pr"]
    assert M.layouts["x_plant"].size == 3 + n and M.layouts["x_base"].size == 6 + n
    assert M.layouts["p_plant"].size == duhem.layouts["p_plant"].size + 1 + n
    # the controller side stays the Duhem's
    assert M.layouts["x_ctrl"].labels() == duhem.layouts["x_ctrl"].labels()


def test_quasi_static_plant_reproduces_identify_predict():
    """Ramps of v between holds: tau_pr equals predict's (y - offset)/c on every sample (the
    same plays (PI1), so only rounding differs), and at the end of each hold y has settled
    onto c tau_pr, the static loop predict gives, within the plant's own transient bound."""
    cfg = load_config(PI_CFG)
    M = piezoctl.build_model(cfg)
    pl, Ts = cfg["plant"], cfg["target"]["sample_period"]
    sigma = pl["b"] / (2 * pl["m"])                        # decay rate of (18)
    w_d = math.sqrt(pl["k"] / pl["m"] - sigma ** 2)        # damped frequency
    n_hold = int(math.ceil(25.0 / sigma / Ts))             # exp(-25) ~ 1e-11 of the ring left
    n_ramp = 200
    corners = [0.0, 120.0, -80.0, 60.0, -140.0, 30.0, 10.0, 90.0, -20.0, 0.0]
    v, ends = [0.0], []
    for a, b in zip(corners[:-1], corners[1:]):
        v += list(np.linspace(a, b, n_ramp + 1)[1:])
        ramp_end = len(v) - 1
        v += [b] * n_hold
        ends.append((ramp_end, len(v) - 1))
    v = np.array(v)
    X = _open_loop(M, v, Ts)
    c, off = pl["c"], cfg["measurement"]["offset_y"]
    y_static = pipeline.predict(cfg, v)
    assert len(y_static) == len(v)
    w = np.asarray(cfg["hysteresis"]["pi_weights"])
    # rounding of two sums of N terms in different order: N eps sum_i w_i |z_i|, and the offset
    tol_tau = len(w) * EPS * (np.abs(X[:, 3:]) @ w) * c + 4 * EPS * abs(off)
    assert np.all(np.abs(c * X[:, 2] + off - y_static) <= tol_tau + 4 * EPS * np.abs(y_static))
    assert np.ptp(X[:, 2]) > 0.5 * np.ptp(y_static)  # the plays moved: a real loop
    for ramp_end, hold_end in ends:
        # after the ramp y - c tau is the free response of (18): its envelope is
        # exp(-sigma t) sqrt(A^2 + B^2), A = e0, B = (e0' + sigma e0)/w_d; RK4 at h = Ts/substeps
        # only damps an oscillation more (|R(i w h)| < 1), so the bound holds for the discrete map
        e0, e0d = X[ramp_end, 0] - c * X[ramp_end, 2], X[ramp_end, 1]
        env = math.exp(-sigma * Ts * (hold_end - ramp_end)) * math.hypot(e0, (e0d + sigma * e0) / w_d)
        assert abs(X[hold_end, 0] + off - y_static[hold_end]) <= env + 1e-9 * np.max(np.abs(y_static))
    assert np.isfinite(X).all()


def test_initial_plays_are_demagnetized_moved_to_initial_v():
    cfg = copy_config(load_config(PI_CFG))
    cfg["initial"]["v"] = 40.0
    M = piezoctl.build_model(validate(cfg))
    X = M.layouts["x_plant"].unpack(M.x0("x_plant"))
    r = [cfg["hysteresis"]["pi_r_max"] * i / len(X["pi_z"]) for i in range(len(X["pi_z"]))]
    assert np.allclose(X["pi_z"], [max(0.0, 40.0 - ri) for ri in r])
    assert X["tau_pr"] == pytest.approx(float(np.dot(cfg["hysteresis"]["pi_weights"], X["pi_z"])))


def test_duhem_controller_against_a_prandtl_ishlinskii_plant_on_the_paper_config():
    """configs/paper.toml (Ts = 20 ns) for 1 ms, and the paper's plant at 10 kHz over two
    seconds, where the plays turn: no divergence, every state finite."""
    r = sim.simulate(_with_pi(os.path.join(ROOT, "configs", "paper.toml")), loop="sampled",
                     duration=1e-3, progress=None)
    assert not r.diverged and np.isfinite(r.x).all()
    cfg = _with_pi(os.path.join(ROOT, "configs", "paper-10khz.toml"))
    r = sim.simulate(cfg, loop="sampled", duration=2.0, progress=None)
    assert not r.diverged and np.isfinite(r.x).all()
    z = r.x[:, [i for i, name in enumerate(r.labels) if name.startswith("pi_z")]]
    assert np.ptp(z, axis=0).max() > cfg["hysteresis"]["pi_r_max"]  # the plays did move
    assert np.max(np.abs(r.signals["e_p"])) < cfg["reference"]["amplitude"]


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "piezoctl", *args], capture_output=True, text=True, cwd=ROOT)


def test_simulate_sampled_cli_runs_a_prandtl_ishlinskii_plant(tmp_path):
    out = tmp_path / "pi"
    p = _cli("simulate", "--loop", "sampled", "--config", PI_CFG, "--duration", "0.2", "--out", str(out))
    assert p.returncode == 0, p.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["loop"] == "sampled" and not m["compensated"]["diverged"]


def test_continuous_loop_refuses_a_prandtl_ishlinskii_plant_with_one_line(tmp_path):
    out = tmp_path / "ct"
    p = _cli("simulate", "--config", PI_CFG, "--duration", "0.01", "--out", str(out))
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [
        "piezoctl: error: hysteresis.model: prandtl_ishlinskii runs in the sampled loop only (--loop sampled): "
        "the continuous loop does not locate the plays' switches (PI3)"]
    assert not out.exists()


@pytest.mark.parametrize("argv", [("stability",), ("run", "--out", "{out}"),
                                  ("tune", "--sample-rate", "20000", "--out", "{out}")])
def test_frozen_loop_analyses_refuse_a_prandtl_ishlinskii_plant_with_one_line(tmp_path, argv):
    """The frozen-loop analyses place operating points on the (y, y', tau_pr) state; a plant
    with plays is refused up front, with one line naming the key, and nothing is written."""
    out = tmp_path / "out"
    p = _cli(*[a.format(out=out) for a in argv], "--config", PI_CFG)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("piezoctl: error: hysteresis.model: the frozen-loop")
    assert not out.exists()


def test_frozen_loop_linearization_refuses_plays_in_the_state():
    """The mechanism, not only the CLI: the linearization every frozen-loop analysis builds."""
    from piezoctl.config import ConfigError
    from piezoctl.verify import linear
    M = piezoctl.build_model(load_config(PI_CFG))
    with pytest.raises(ConfigError, match="hysteresis.model"):
        linear.CTLinearization(M)


def test_baseline_margins_freeze_the_plays_without_losing_an_eigenvalue():
    """verify.baseline_margins drops the plays from the frozen loop: the full closed frozen loop's
    eigenvalues are the reduced loop's plus one per play, 1 (inside its band) or 0 (on an edge)."""
    from piezoctl.verify import baseline_margins
    cfg = _with_pi(os.path.join(ROOT, "configs", "paper-10khz.toml"))
    M = piezoctl.build_model(cfg)
    r = sim.simulate(cfg, loop="sampled", duration=2.0, compensated=False, progress=None)
    LP, LB = M.layouts["x_plant"], M.layouts["x_base_d"]
    fun, loop = baseline_margins.open_loop_function(M), baseline_margins.loop_indices(M)
    plays = list(range(LP.index("pi_z").start, LP.index("pi_z").stop))
    assert not set(plays) & set(loop)
    full = sorted(set(range(LP.size + 1)) | set(loop))
    for k in np.linspace(1, len(r.t) - 1, 5).astype(int):
        xp, xb = r.x[k, :LP.size], r.x[k, LP.size:]
        zb = np.concatenate([xp, [xb[LB.index("v").start]], xb])
        ref = np.array(M.functions["reference"](r.t[k], cfg["reference"]["amplitude"],
                                                 cfg["reference"]["frequency_hz"])).ravel()[:3]
        u = float(fun(zb, 0.0, ref)[3])
        A, B, C, _ = (np.array(a) for a in fun(zb, u, ref))
        Acl = A + B @ C
        play_eigs = np.diag(Acl)[plays]
        assert set(np.round(play_eigs, 12)) <= {0.0, 1.0}
        ev_full = np.sort_complex(np.linalg.eigvals(Acl[np.ix_(full, full)]))
        ev_red = np.linalg.eigvals(Acl[np.ix_(loop, loop)])
        expect = np.sort_complex(np.concatenate([ev_red, play_eigs]))
        assert np.allclose(ev_full, expect, atol=1e-9 * max(1.0, np.max(np.abs(ev_full))))
