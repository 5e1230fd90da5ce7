"""Simulation: convergence, projection bounds, the LIE fallback, metrics/JSON hygiene.

Convergence criterion: a 10x tighter tolerance changes y(t) (amplitude
3) by < 1e-6 in max norm, here over the whole 20 s scenario (both loops; the compensated
one slides on v'_nn = 0 in 7 windows). Projection bounds are checked exactly: the
continuous loop locates every bound crossing and projects the state onto the box there
(docs/reproduction.md, "Projection"), so no tolerance is needed or allowed.
"""
import copy
import json
import math
import os

import casadi as ca
import numpy as np
import pytest

import piezoctl
from piezoctl import sim
from piezoctl.sim import common, fields, hybrid, lie
from piezoctl.sim.cli import _nullify


@pytest.fixture(scope="module")
def cfg():
    return piezoctl.load_config()


@pytest.fixture(scope="module")
def model(cfg):
    return piezoctl.build_model(cfg)


@pytest.fixture(scope="module")
def paper_20s(cfg, model):
    """The paper scenario, both continuous runs at their default tolerances (~2.5 s wall)."""
    comp = sim.simulate(cfg, model=model, progress=None)
    base = sim.simulate(cfg, model=model, progress=None, compensated=False)
    return comp, base


@pytest.fixture(scope="module")
def tight_20s(cfg, model):
    """Both loops at 10x tighter rtol and atol than their defaults (~3.5 s wall)."""
    out = []
    for compensated in (True, False):
        r, a = sim.ct_tolerances(cfg, compensated)
        out.append(sim.simulate(cfg, model=model, progress=None, compensated=compensated,
                                rtol=r / 10, atol=a / 10))
    return tuple(out)


def _clean(r):
    return not (r.diverged or r.solver_failed) and r.stats["fallback_intervals"] == 0


def test_continuous_converges_in_tolerance(paper_20s, tight_20s):
    """Compensated loop, 0-20 s, through all its sliding episodes: rtol/atol 1e-11/1e-13 ->
    1e-12/1e-14 changes y by < 1e-6 (measured 2.8e-8), with the same mode changes."""
    a, b = paper_20s[0], tight_20s[0]
    assert _clean(a) and _clean(b)
    assert a.stats["sliding_entries"] > 0 and b.stats["sliding_entries"] == a.stats["sliding_entries"]
    assert np.max(np.abs(a.col("y") - b.col("y"))) < 1e-6


def test_baseline_converges_in_tolerance(paper_20s, tight_20s):
    """Baseline loop, 0-20 s: rtol/atol 1e-11/1e-13 -> 1e-12/1e-14 changes y by < 1e-6
    (measured 4.1e-8; at rtol 1e-10 the change is 3.6e-6, at the old default 1e-8 1.9e-3)."""
    a, b = paper_20s[1], tight_20s[1]
    assert _clean(a) and _clean(b)
    assert np.max(np.abs(a.col("y") - b.col("y"))) < 1e-6


def test_config_tolerance_is_an_upper_bound(cfg):
    """simulation.rtol/atol (1e-8/1e-10 shipped) only tighten the per-loop defaults."""
    assert sim.ct_tolerances(cfg, True) == sim.CT_TOLERANCES["compensated"]
    assert sim.ct_tolerances(cfg, False) == sim.CT_TOLERANCES["baseline"]
    c = copy.deepcopy(cfg)
    c["simulation"].update(rtol=1e-13, atol=1e-15)
    assert sim.ct_tolerances(c, True) == (1e-13, 1e-15)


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


def _assert_in_box(r):
    for name, (lo, hi) in r.bounds.items():
        x = r.col(name)
        assert np.all(x >= lo) and np.all(x <= hi), (name, x.min() - lo, x.max() - hi)


def test_baseline_bounded_20s_within_projection(paper_20s):
    """The 'without compensator' loop over the paper's 20 s: finite, theta_p_hat inside its
    box exactly. A BDF step over a bound lands outside it by its local error (the rate
    beyond is 0, so it would stay there: measured 1.8e-9 over theta_max[0] = 1e-5 at rtol
    1e-8 before); the crossing is now located (to EVENT_T_TOL) and the state projected."""
    _, r = paper_20s
    assert not r.diverged and not r.solver_failed
    assert np.all(np.isfinite(r.x))
    assert r.stats["projection_events"] > 0      # the bounds are reached: the check is not vacuous
    _assert_in_box(r)
    assert len(sim.metrics(r)["periods"]) == 1   # one full period after the first in 20 s at 0.1 Hz


def test_compensated_20s_completes_finite(paper_20s):
    """Through the sliding episodes (Filippov sliding mode), with no fallback: all finite."""
    comp, _ = paper_20s
    assert not comp.diverged and not comp.solver_failed
    assert comp.t[-1] == pytest.approx(20.0)
    assert np.all(np.isfinite(comp.x))
    assert comp.stats["sliding_entries"] > 0 and comp.stats["sliding_time_s"] > 0  # reported, not hidden
    assert comp.stats["fallback_intervals"] == 0


def test_compensated_20s_within_projection(paper_20s):
    """theta_p_hat, mu_hat, K_a_hat inside their boxes exactly (the LIE fallback used to step
    over the bound, theta_p_hat[0] = 1.0011e-5 > 1e-5; the fallback is no longer needed)."""
    comp, _ = paper_20s
    assert comp.stats["projection_events"] > 0
    _assert_in_box(comp)
    assert all(d["within"] for d in sim.metrics(comp)["adaptive"].values() if "within" in d)


def _lie_window(model, x0, t0, t1, h, S):
    x, t, ode, *_ = fields._ct_setup(model, True)
    n = int(round((t1 - t0) / h))
    Z = np.array(lie._lie_block(x, t, ode, h, n, S.box_idx, S.box_lo, S.box_hi)(np.r_[x0, t0]))
    return Z[:-1].T   # (n, nx): the states after each step


def test_lie_fallback_first_order_to_the_filippov_solution(model, paper_20s, tight_20s):
    """The fallback (projected linearly implicit Euler on the raw discontinuous f, h = SLIDE_H)
    over the sliding window 6.228-6.234 s, from the hybrid solution at 6.22 s, against the
    hybrid (Filippov sliding mode) solution to 6.24 s.

    LIE is order 1: its error is E(h) = C*h + O(h^2), so E(h/2)/E(h) = 1/2 up to the
    higher-order term (measured with h/4 too: the ratios are 0.498 and 0.497, at most 0.7 %
    off 1/2; allowed: twice that, 1.4 %). The reference (the 10x tighter hybrid run) has an
    error below eps = its distance to the default-tolerance run on the window (errors
    shrink with the tolerance: 3.3e-8 vs 1.4e-7 over 20 s; eps = 1.1e-10 here), so the
    measured e_i = E_i +- eps and the measured ratio lies in
    [(1/2 - q)/(1 + q), (1/2 + q)/(1 - q)], q = eps/e(h), widened by the 1.4 %.
    Measured: e = 1.42e-6, 7.06e-7 (ratio 0.498). A different method converging at its
    order to the same solution checks both; the fallback at h = SLIDE_H is not within
    1e-6 here, which is why it is a last resort (and is not used in the default run)."""
    comp, ref = paper_20s[0], tight_20s[0]
    i0, i1 = 6220, 6240
    t0, t1 = comp.t[i0], comp.t[i1]
    assert any(a < t1 and b > t0 for a, b in ref.stats["sliding_windows"])   # a sliding episode
    S = hybrid._CtSolver(model, True, *sim.CT_TOLERANCES["compensated"], 1)
    y_ref = ref.col("y")[i0 + 1:i1 + 1]
    eps = np.max(np.abs(comp.col("y")[i0:i1 + 1] - ref.col("y")[i0:i1 + 1]))
    e = []
    for h in (common.SLIDE_H, common.SLIDE_H / 2):
        X = _lie_window(model, ref.x[i0], t0, t1, h, S)
        k = int(round(sim.OUTPUT_DT / h))
        e.append(np.max(np.abs(X[k - 1::k, 0] - y_ref)))
        box = X[:, S.box_idx]
        assert np.all(box >= S.box_lo) and np.all(box <= S.box_hi)
    q = eps / e[0]
    assert q < 0.25, "the reference must resolve the LIE error"
    lo, hi = (0.5 - q) / (1 + q) * (1 - 0.014), (0.5 + q) / (1 - q) * (1 + 0.014)
    assert lo <= e[1] / e[0] <= hi, (e, eps)


def test_lie_fallback_steps_are_projected(model, paper_20s):
    """Each fallback step is a projected step: from theta_p_hat[0] just below its bound with
    an outward rate, the unprojected LIE steps over the bound, the fallback does not."""
    comp, _ = paper_20s
    S = hybrid._CtSolver(model, True, *sim.CT_TOLERANCES["compensated"], 1)
    i = comp.labels.index("theta_p_hat[0]")
    k = 6220                                        # riding on theta_max[0] here
    x0 = comp.x[k].copy()
    hi = comp.bounds["theta_p_hat[0]"][1]
    assert x0[i] == hi
    x0[i] = hi - 1e-12
    x, t, ode, *_ = fields._ct_setup(model, True)
    free = np.array(lie._lie_block(x, t, ode, common.SLIDE_H, 10, [], [], [])(np.r_[x0, comp.t[k]]))
    proj = np.array(lie._lie_block(x, t, ode, common.SLIDE_H, 10, S.box_idx, S.box_lo, S.box_hi)(
        np.r_[x0, comp.t[k]]))
    assert np.max(free[i]) > hi
    assert np.max(proj[i]) <= hi and np.all(proj[S.box_idx] >= S.box_lo[:, None])


def test_divergence_detected(cfg, model):
    X = np.array([[0.0, 0, 0], [1.0, 0, 0], [np.inf, 0, 0]])
    assert common._diverged_index(X, 3.0) == 2
    X[1, 0] = 1e4
    assert common._diverged_index(X, 3.0) == 1


def test_nonfinite_written_as_null():
    s = json.dumps(_nullify({"a": [1.0, math.inf, math.nan], "b": np.array([-math.inf])}), allow_nan=False)
    assert json.loads(s) == {"a": [1.0, None, None], "b": [None]}


def test_measurement_model_changes_the_sensor_only(cfg, model):
    """Quantized, differenced y' in the sampled loop changes what the controller sees and
    nothing else: two plant states with the same sensor reading (y within one
    quantization step, any y', y_prev = the reading so the differenced y' is 0) give the
    same next controller state, bit for bit, and different next plant states; through
    the ideal sensor the same two states give different controller states. A run with
    it stays finite and departs from the ideal run."""
    from piezoctl.sim import sampled as smp
    q = 1e-3
    mm = sim.Measurement(quant_y=q, y_dot_source="differenced")
    ideal, sensed = smp._sampled_step(model, None), smp._sampled_step(model, mm)
    nxp, nxc = model.layouts["x_plant"].size, model.layouts["x_ctrl"].size
    ctrl, plant = slice(1 + nxp, 1 + nxp + nxc), slice(1, 1 + nxp)
    pad = np.zeros(ideal.size1_in(0) - (2 + nxp + nxc))  # the period accumulators
    rng = np.random.default_rng(5)
    for k in (0.0, 1.0, 17.0):
        for reading in (0.0, 3 * q, -7 * q):
            xc = np.array(model.x0("x_ctrl"), dtype=float)
            xc[:3] += rng.uniform(-0.1, 0.1, 3)
            ys = reading + np.array([-0.3, 0.4]) * q
            assert np.all(q * np.floor(ys / q + 0.5) == reading)
            z = [np.r_[k, y, rng.uniform(-1, 1), rng.uniform(-1, 1), xc, reading, pad] for y in ys]
            out = {f: [np.array(f(zi, [0.0, 0.0])).ravel() for zi in z] for f in (ideal, sensed)}
            np.testing.assert_array_equal(out[sensed][0][ctrl], out[sensed][1][ctrl],
                                          err_msg=f"k={k}: same reading {reading}, different controller")
            assert not np.array_equal(out[sensed][0][plant], out[sensed][1][plant])
            assert not np.array_equal(out[ideal][0][ctrl], out[ideal][1][ctrl])
    n = 500
    T = n * cfg["target"]["sample_period"]
    a = sim.simulate(cfg, loop="sampled", duration=T, model=model, progress=None, decimate=50, compile_c=False)
    b = sim.simulate(cfg, loop="sampled", duration=T, model=model, progress=None, decimate=50, compile_c=False,
                     measurement=mm)
    assert np.all(np.isfinite(b.x)) and not np.array_equal(a.x, b.x)


def test_noise_realization_does_not_depend_on_decimate(cfg, model):
    """Sample k's sensor noise is the same whatever the output decimation: two runs with
    one seed and different decimate reach the same final state, bit for bit (the noise
    is drawn sample-major; drawn per block as two rows it changed with decimate)."""
    mm = sim.Measurement(noise_y=1e-3, noise_y_dot=1e-2, seed=3)
    T = 600 * cfg["target"]["sample_period"]
    runs = [sim.simulate(cfg, loop="sampled", duration=T, model=model, progress=None, decimate=d,
                         compile_c=False, measurement=mm) for d in (2, 50)]
    assert runs[0].t[-1] == runs[1].t[-1]
    np.testing.assert_array_equal(runs[0].x[-1], runs[1].x[-1])
    clean = sim.simulate(cfg, loop="sampled", duration=T, model=model, progress=None, decimate=50,
                         compile_c=False)
    assert not np.array_equal(clean.x[-1], runs[1].x[-1])


def test_compensator_does_not_beat_baseline_period2(paper_20s):
    """Paper claim (Figs. 1-2: the compensator improves tracking) FAILS in this reading:
    pinned relation RMS(comp)/RMS(base) > 1 over the period 10-20 s (docs/reproduction.md)."""
    comp, base = paper_20s
    ratio = sim.rms_ratio(comp, base)
    assert len(ratio) == 1 and ratio[0] > 1.0


# ----------------------------------------------------------------------------- engines
HAVE_SUNDIALS = os.path.exists("/usr/include/cvode/cvode.h") or bool(os.environ.get("PIEZOCTL_SUNDIALS_INCLUDE"))


def _require_sundials():
    """Skip without SUNDIALS, naming the package; fail under CI=true (.ci/run installs it)."""
    if HAVE_SUNDIALS:
        return
    msg = "SUNDIALS CVODE headers not installed (apt-get install libsundials-dev)"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(msg)
    pytest.skip(msg)


def test_native_engine_is_used(paper_20s):
    """The compiled BDF core (gcc only) must be what ran, not the fallback, with no interval
    handed to the CasADi path. And its in-core arming works: every crossing and every exit
    disarms the crossing test, and in the paper scenario each is re-armed (sigma*s rises
    above the band) before the next event (19 = 12 + 7; an arm indicator with the wrong
    root direction re-arms too rarely)."""
    assert all(r.stats["engine"] == "native-bdf" for r in paper_20s)
    assert all("native_failures" not in r.stats and r.stats["fallback_intervals"] == 0 for r in paper_20s)
    st = paper_20s[0].stats
    assert st["jump_crossings"] > 0 and st["sliding_exits"] > 0
    assert st["arm_events"] == st["jump_crossings"] + st["sliding_exits"]
    # held states released in the core (rewound to the root, no restart; ct_core.h), and
    # none leaves its box unseen afterwards: no output needed clipping (a released state's
    # indicator started inactive at 0 and missed a graze back out: 2e-6 over theta_max[0])
    assert all(r.stats["releases"] >= 1 for r in paper_20s)
    assert all("output_clip_max" not in r.stats for r in paper_20s)


def test_states_held_on_a_bound_do_not_stall_the_core(cfg, model):
    """Regression: with the projection evaluated live, a state held on its bound drifted a
    few ulp into the box by rounding, where its rate is the full outward one; the implicit
    step across the bound then has no solution and the step size collapsed (baseline, rtol
    1e-9, t = 5.47 s: 'step too small', the interval redone by the CasADi path). With the
    bound as a mode (clamps, _CtSolver._native_core) the core runs through."""
    r = sim.simulate(cfg, model=model, progress=None, compensated=False, duration=6.0, rtol=1e-9, atol=1e-11)
    assert r.stats["engine"] == "native-bdf" and "native_failures" not in r.stats
    assert r.stats["projection_events"] >= 3
    Z = r.x[:, [r.labels.index(k) for k in r.bounds]]
    lo, hi = (np.array([r.bounds[k][i] for k in r.bounds]) for i in (0, 1))
    assert np.all((Z >= lo) & (Z <= hi))
    assert np.any(Z == lo) and np.any(Z == hi)     # held exactly on a bound for a while


@pytest.mark.parametrize("engine", ["native", "cvode"])
def test_engines_agree(cfg, model, engine):
    """The compiled cores (the driver's BDF, SUNDIALS' CVODE) and CasADi's CVODES
    integrate fields generated from the same model: over [0, 3] s (the initial transient,
    projection events and a crossing of v'_nn = 0) they agree to the convergence
    criterion, 1e-6, with the same crossings."""
    if engine == "cvode":
        _require_sundials()
    a = sim.simulate(cfg, model=model, progress=None, duration=3.0, engine=engine)
    b = sim.simulate(cfg, model=model, progress=None, duration=3.0, engine="casadi")
    assert (a.stats["engine"], b.stats["engine"]) == (common.NATIVE_ENGINES["bdf" if engine == "native" else "cvode"],
                                                      "casadi-cvodes")
    assert a.stats["jump_crossings"] == b.stats["jump_crossings"] >= 1
    assert np.max(np.abs(a.col("y") - b.col("y"))) < 1e-6
    for k in ("v_dot_nn", "e_2", "tau_pd"):
        assert np.allclose(a.signals[k], b.signals[k], rtol=0, atol=1e-3 * max(1.0, np.max(np.abs(b.signals[k]))))


def test_unavailable_core_falls_back_with_a_note(cfg, model, monkeypatch, capsys):
    from piezoctl.sim import native as native_ct

    def unavailable(*a, **k):
        raise native_ct.NativeUnavailable("test: no compiler")

    monkeypatch.setattr(native_ct, "build", unavailable)
    # a tolerance no other test uses, so the solver is built here, not taken from the cache
    r = sim.simulate(cfg, model=model, progress=None, duration=0.05, rtol=3e-11, atol=3e-13)
    assert r.stats["engine"] == "casadi-cvodes" and not r.solver_failed
    assert "native bdf core unavailable (test: no compiler)" in capsys.readouterr().err
    for engine in ("native", "cvode"):
        with pytest.raises(native_ct.NativeUnavailable):
            sim.simulate(cfg, model=model, progress=None, duration=0.05, rtol=4e-11, atol=4e-13, engine=engine)


@pytest.mark.parametrize("engine", ["native", "cvode"])
def test_native_failure_is_redone_by_the_casadi_path(cfg, model, engine):
    """A failure in a compiled core (here: a 20-step budget, far below the first
    transient's need) redoes that output interval by the CasADi path, and then by the
    projected LIE fallback; the rows stay finite and in the box, and it is counted."""
    if engine == "cvode":
        _require_sundials()
    r, a = sim.ct_tolerances(cfg, True)
    S = hybrid._CtSolver(model, True, r, a, 5, max_steps=20, engine=engine)
    assert S.native is not None
    X, fl = S.advance(S.x0, 0.0, 5)
    assert X.shape == (5, S.x0.size) and np.all(np.isfinite(X))
    Z = X[:, S.box_idx]
    assert np.all((Z >= S.box_lo) & (Z <= S.box_hi))
    assert S.stats["failed_cvodes_calls"] >= 1 and S.stats["fallback_intervals"] >= 1


def test_core_lu_is_backward_stable(cfg, model):
    """The compiled core's own LU (partial pivoting, zero skipping) on matrices like the ones
    CVODE hands it, I - gamma*J at states of the run (gamma from 1e-9 to 1e-3, so the pivots
    change), and on random ones: Wilkinson's bound |Pb - PA x| <= gamma_3n |L||U| |x| (gamma_k =
    k u / (1 - k u), computed factors) holds row by row, plus gamma_(n+1) (|PA||x| + |Pb|) for
    evaluating the residual itself in floating point; and |l_ij| <= 1 (partial pivoting)
    except below a unit-row pivot, whose unknown solves exactly (ct_dense_lu.h)."""
    r, a = sim.ct_tolerances(cfg, True)
    S = hybrid._CtSolver(model, True, r, a, 5)
    n = S.x0.size
    u = np.finfo(float).eps / 2
    gam = 3 * n * u / (1 - 3 * n * u)
    x_sym, t_sym, ode, *_ = fields._ct_setup(model, True)
    Jf = ca.Function("J", [x_sym, t_sym], [ca.jacobian(ode, x_sym)])
    res = sim.simulate(cfg, model=model, progress=None, duration=0.5)
    rng = np.random.default_rng(1)
    mats = [np.eye(n) - g * np.array(Jf(res.x[k], res.t[k])) for k in (0, 3, 250, 500) for g in (1e-9, 1e-6, 1e-3)]
    mats += [rng.standard_normal((n, n)) for _ in range(3)]
    Z = rng.standard_normal((n, n)); Z[:, 5] = 0.0; Z[5, 5] = 1.0   # a zero row/column pattern
    mats.append(Z)
    # a unit row e_7 (a state held on a bound) whose column has entries > 1 below it:
    # partial pivoting would swap it, the rule keeps it
    U7 = rng.standard_normal((n, n)); U7[7] = 0.0; U7[7, 7] = 1.0; U7[8:, 7] = 5.0
    mats.append(U7)
    g_res = (n + 1) * u / (1 - (n + 1) * u)
    for A in mats:
        b = rng.standard_normal(n)
        x, LU, piv = S.native.lu_solve(A, b)
        L, U = np.tril(LU, -1) + np.eye(n), np.triu(LU)
        bound = gam * (np.abs(L) @ np.abs(U) @ np.abs(x))
        # the residual against A with its rows swapped as the factorization did (P A = L U)
        PA, Pb = A.copy(), b.copy()
        for k, p in enumerate(piv):
            PA[[k, p]] = PA[[p, k]]
            Pb[[k, p]] = Pb[[p, k]]
        bound += g_res * (np.abs(PA) @ np.abs(x) + np.abs(Pb))
        assert np.all(np.abs(Pb - PA @ x) <= bound), np.max(np.abs(Pb - PA @ x) / bound)
        unit = [k for k in range(n) if piv[k] == k and np.array_equal(PA[k], np.eye(n)[k])]
        Lk = np.tril(LU, -1)
        Lk[:, unit] = 0.0
        assert np.all(np.abs(Lk) <= 1.0)          # partial pivoting: |l_ij| <= 1
        for k in unit:                            # a unit row's unknown: exactly b_k
            assert x[k] == Pb[k]
    assert S.native.lu_solve(U7, np.arange(n, dtype=float))[0][7] == 7.0


def test_solvers_of_one_model_run_interleaved(cfg, model):
    """Two solvers built from the same cached core each own an integrator instance: advancing them
    alternately, from different initial states, gives exactly what each gives alone (a shared
    integrator would continue one run from the other's state)."""
    r, a = sim.ct_tolerances(cfg, True)
    x0 = hybrid._CtSolver(model, True, r, a, 25).x0
    starts = [x0, x0 + np.r_[1e-3, np.zeros(x0.size - 1)]]

    def run(solvers, x_starts, chunks=4, m=25):
        out = {id(S): [] for S in solvers}
        state = {id(S): (xs, 0.0) for S, xs in zip(solvers, x_starts)}
        for _ in range(chunks):
            for S in solvers:
                x, t = state[id(S)]
                X, _ = S.advance(x, t, m)
                out[id(S)].append(X)
                state[id(S)] = (X[-1], t + X.shape[0] * sim.OUTPUT_DT)
        return [np.vstack(out[id(S)]) for S in solvers]

    S1, S2 = hybrid._CtSolver(model, True, r, a, 25), hybrid._CtSolver(model, True, r, a, 25)
    assert S1.native.h != S2.native.h
    a1, a2 = run([S1, S2], starts)
    (b1,) = run([hybrid._CtSolver(model, True, r, a, 25)], starts[:1])
    (b2,) = run([hybrid._CtSolver(model, True, r, a, 25)], starts[1:])
    assert np.array_equal(a1, b1) and np.array_equal(a2, b2) and not np.array_equal(b1, b2)
