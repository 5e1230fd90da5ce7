"""The plant step of a Prandtl-Ishlinskii plant over a sample: the plays' switch times (PI4)
against the play operator's definition, the merged RK4 grid against a sort, and y, y' against
the exact solution of the linear plant (18) under the piecewise-linear force."""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import expm

from piezoctl.symbolic import closed_loop, prandtl_ishlinskii as pi

N, R_MAX = 12, 150.0
R = np.array([R_MAX * i / N for i in range(N)])
#: the identified actuator's plant at the campaign box's fastest, least damped corner
#: (configs/actuator-150V-20khz.toml: m, k x (1 -+ 0.2), b x 0.5), and its play weights' shape
PLANT = dict(m=2.7e-5 * 0.8, b=0.017 * 0.5, k=1000.0 * 1.2, c=0.1)
W = np.array([0.26, 0.11, 0.015, 0.025, 0.0, 0.061, 0.0023, 0.0, 0.0, 0.047, 0.028, 0.073])


def _play_np(z, v):
    """(PI1), the definition: every play after the input moved to v."""
    return np.maximum(v - R, np.minimum(v + R, z))


def _history(rng, k=40):
    """Play states reached from the demagnetized state by a random input history."""
    z = np.zeros(N)
    v = 0.0
    for _ in range(k):
        v = float(rng.uniform(-150, 150))
        z = _play_np(z, v)
    return z, v


def _fractions_fun():
    z, v0, v1 = ca.SX.sym("z", N), ca.SX.sym("v0"), ca.SX.sym("v1")
    return ca.Function("f", [z, v0, v1], [ca.vertcat(*pi.switch_fractions(z, v0, v1, R_MAX))])


def test_switch_fractions_are_where_each_play_leaves_its_rest_by_its_definition():
    """On the ramp v0 -> v1, play i (r_i > 0) equals its start value up to f_i and moves with
    v after it (on the band's edge v -+ r_i): checked by (PI1) at points either side of f_i;
    the f_i are nondecreasing; a play that does not move within the ramp has f_i = 1."""
    rng, f = np.random.default_rng(1), _fractions_fun()
    moved_inside = 0
    for _ in range(200):
        z0, v0 = _history(rng)
        v1 = v0 + float(rng.choice([-1, 1]) * rng.uniform(0, 300))
        fr = np.array(f(z0, v0, v1)).ravel()
        assert np.all(np.diff(fr) >= 0) and np.all((fr >= 0) & (fr <= 1))
        s = np.sign(v1 - v0)
        for i in range(1, N):
            fi = fr[i - 1]  # fr holds plays 1..N-1
            before, after = max(fi - 1e-6, 0.0), min(fi + 1e-6, 1.0)
            zb = _play_np(z0, v0 + (v1 - v0) * before)[i]
            assert zb == pytest.approx(z0[i], abs=1e-9)
            if fi < 1 - 1e-6:
                moved_inside += 1
                va = v0 + (v1 - v0) * after
                assert _play_np(z0, va)[i] == pytest.approx(va - s * R[i], abs=1e-9)
                assert _play_np(z0, va)[i] != pytest.approx(z0[i], abs=1e-7)
            else:
                assert _play_np(z0, v1)[i] == pytest.approx(z0[i], abs=1e-6)
    assert moved_inside > 200  # the ramps switch plays inside the sample, not only at its ends
    assert np.all(np.array(f(np.zeros(N), 3.0, 3.0)).ravel() == 1)  # no move: no switch


def test_split_grid_is_the_sorted_union_of_the_substeps_and_the_switches():
    rng = np.random.default_rng(2)
    c, Ts = ca.SX.sym("c", 5), ca.SX.sym("Ts")
    for n in (1, 3, 4):
        g = ca.Function("g", [c, Ts], [ca.vertcat(*pi.split_grid([c[i] for i in range(5)], Ts, n))])
        for _ in range(50):
            fr = np.sort(rng.choice([0.0, 1.0, 0.5, *rng.uniform(0, 1, 3)], 5))
            got = np.array(g(fr, 2e-4)).ravel()
            want = np.sort(np.concatenate([fr * 2e-4, 2e-4 * np.arange(n + 1) / n]))
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-20)


def _step_fun(substeps, split=True):
    """(y, y', z0, v0, v1, Ts) -> (y, y') after the sample, by closed_loop.plant_step; with
    split False the plant is handed to the uniform RK4 (its switches not in the grid)."""
    x, z, v = ca.SX.sym("x", 2), ca.SX.sym("z", N), ca.SX.sym("v", 3)
    P = dict(PLANT, pi_r_max=R_MAX, pi_w=ca.DM(W))
    XP = dict(y=x[0], y_dot=x[1], tau_pr=ca.dot(ca.DM(W), z), pi_z=z)
    if split:
        out = closed_loop.plant_step(P, XP, v[0], v[1], v[2], substeps)
    else:  # the same plant with tau(t) from the plays at each stage, on the uniform grid alone
        tau = lambda t: ca.dot(ca.DM(W), pi.plays(z, v[0] + (v[1] - v[0]) * t / v[2], R_MAX))
        h, y = v[2] / substeps, x
        fr = lambda t, q: ca.vertcat(q[1], (P["k"] * P["c"] * tau(t) - P["b"] * q[1] - P["k"] * q[0]) / P["m"])
        for i in range(substeps):
            a, b = i * h, (i + 1) * h
            y = closed_loop._rk4_step(fr, y, b - a, a, (a + b) / 2, b)
        out = dict(y=y[0], y_dot=y[1])
    return ca.Function("s", [x, z, v], [ca.vertcat(out["y"], out["y_dot"])])


def _exact(x0, z0, v0, v1, Ts):
    """y, y' of (18) after the sample, exactly: tau(t) is linear between the switch times, which
    are found from (PI1) alone (bisection on each play leaving its start value), and on each
    piece the plant with the force's value and slope as states is integrated by expm."""
    m, b, k, c = (PLANT[q] for q in "mbkc")
    tau = lambda t: W @ _play_np(z0, v0 + (v1 - v0) * t / Ts)
    cuts = [0.0, Ts]
    for i in range(1, N):
        if _play_np(z0, v1)[i] == z0[i]:
            continue
        lo, hi = 0.0, Ts
        for _ in range(80):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if _play_np(z0, v0 + (v1 - v0) * mid / Ts)[i] == z0[i] else (lo, mid)
        cuts.append(hi)
    cuts = np.unique(cuts)
    A = np.array([[0, 1, 0, 0], [-k / m, -b / m, k * c / m, 0], [0, 0, 0, 1], [0, 0, 0, 0]])
    x = np.array(x0, dtype=float)
    for a, e in zip(cuts[:-1], cuts[1:]):
        slope = (tau(e) - tau(a)) / (e - a)
        x = (expm(A * (e - a)) @ np.array([x[0], x[1], tau(a), slope]))[:2]
    return x, len(cuts) - 2


def test_plant_step_converges_as_rk4_on_samples_with_switches_inside():
    """Samples whose ramps switch several plays inside them: the split step's error against the
    exact solution falls as n^-4 (2 -> 4 -> 8 substeps divide it by 16 within a factor 2);
    the uniform grid alone does not (the kinks of tau cost it its order)."""
    rng, Ts = np.random.default_rng(3), 5e-5
    steps = {(n, s): _step_fun(n, s) for n in (2, 4, 8) for s in (True, False)}
    err = {key: 0.0 for key in steps}
    switched = 0
    for _ in range(30):
        z0, v0 = _history(rng)
        v1 = v0 + float(rng.choice([-1, 1]) * rng.uniform(20, 60))
        x0 = np.array([rng.uniform(-10, 10), rng.uniform(-1e4, 1e4)])
        want, kinks = _exact(x0, z0, v0, v1, Ts)
        switched += kinks
        for key, f in steps.items():
            got = np.array(f(x0, z0, np.array([v0, v1, Ts]))).ravel()
            err[key] = max(err[key], abs(got[0] - want[0]))
    assert switched >= 30
    for split in (True, False):
        assert err[(8, split)] > 1e-13  # above the rounding of y, so the ratios measure the method
    r = [err[(2, True)] / err[(4, True)], err[(4, True)] / err[(8, True)]]
    assert all(8 <= q <= 32 for q in r), (r, err)
    ru = [err[(2, False)] / err[(4, False)], err[(4, False)] / err[(8, False)]]
    assert min(ru) < 8, (ru, err)
    assert err[(4, True)] < err[(4, False)] / 10, err


def test_plant_step_moves_the_plays_to_their_definition_at_the_sample_end():
    rng = np.random.default_rng(4)
    x, z, v = ca.SX.sym("x", 2), ca.SX.sym("z", N), ca.SX.sym("v", 3)
    P = dict(PLANT, pi_r_max=R_MAX, pi_w=ca.DM(W))
    out = closed_loop.plant_step(P, dict(y=x[0], y_dot=x[1], tau_pr=ca.dot(ca.DM(W), z), pi_z=z),
                                 v[0], v[1], v[2], 3)
    f = ca.Function("p", [x, z, v], [out["pi_z"], out["tau_pr"]])
    for _ in range(20):
        z0, v0 = _history(rng)
        v1 = v0 + float(rng.uniform(-80, 80))
        zn, tn = f([0, 0], z0, [v0, v1, 5e-5])
        np.testing.assert_array_equal(np.array(zn).ravel(), _play_np(z0, v1))
        assert float(tn) == pytest.approx(W @ _play_np(z0, v1), rel=1e-15, abs=1e-13)
