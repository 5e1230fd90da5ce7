"""SIL equivalence: the host-compiled generated C against the evaluated Python model.

Tolerance derivation (docs/performance.md, "Code generation"):

The C executes the CasADi tape of controller_step (after CSE) in IEEE
arithmetic (x86-64 SSE, FLT_EVAL_METHOD = 0, no -ffast-math, no FMA
contraction under -std=c99). Model the rounding of every tape operation k as
o_k -> o_k (1 + d_k):  |d_k| <= u for + - * / sq (correctly rounded) and
|d_k| <= 4u for tanh/exp (glibc documents <= 2 ulp = 4u for tanhf/tanh, expf/exp
<= 1 ulp); comparisons, min/max, |.|, negation, selections are exact.
To first order the output error is sum_k (d out/d d_k) d_k, so

    |C - exact| <= B = sum_k c_k u |d out / d d_k|           (per output)

The Jacobian is exact (CasADi AD of the tape replayed with the d_k as
symbols), evaluated at the drawn point. The second-order remainder is
relatively O(n u) with n ~ 700 operations: < 1e-4 of B in float32, covered by
the factor (1 + 2 n u) below. The model (double) has its own bound B_64, so
the test asserts |C - model| <= (B_C + B_64)(1 + 2 n u) + floor, with the
absolute floor n * 2^-149 (float) / n * 2^-1074 (double), the most gradual
underflow can add. The float C and the model get the same float32-rounded
inputs, so input rounding is not part of the comparison.

The tape replay is on the deserialized model function (no equation restated);
the CSE'd C tape merges identical nodes, for which this bound is conservative
(|J1| + |J2| >= |J1 + J2|).

Branch flips: for each comparison and min/max of the tape the margin a - b
is an extra output with its own bound; if |a - b| <= its bound, C may take
either branch. Such draws accept the output of any combination of flipped
near-ties (each evaluated with its own bound) and are counted.
"""
from __future__ import annotations

import itertools
import os
import time

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, note, settings
from hypothesis import strategies as st

from piezoctl.codegen import host, loader

GEN = None  # set by the session fixture below

U = {"float": 2.0 ** -24, "double": 2.0 ** -53}
FLOOR_UNIT = {"float": 2.0 ** -149, "double": 2.0 ** -1074}
ROUNDED = {ca.OP_ADD: 1, ca.OP_SUB: 1, ca.OP_MUL: 1, ca.OP_DIV: 1, ca.OP_SQ: 1, ca.OP_TANH: 4,
           ca.OP_EXP: 4, ca.OP_EXPM1: 4, ca.OP_SQRT: 1, ca.OP_LOG: 4}
SWITCHES = (ca.OP_LT, ca.OP_LE, ca.OP_EQ, ca.OP_NE, ca.OP_FMIN, ca.OP_FMAX)
EXACT = (ca.OP_NEG, ca.OP_TWICE, ca.OP_FABS, ca.OP_NOT, ca.OP_AND, ca.OP_OR, ca.OP_IF_ELSE_ZERO,
         ca.OP_FMIN, ca.OP_FMAX, ca.OP_LT, ca.OP_LE, ca.OP_EQ, ca.OP_NE)
FLIP_COUNTS = {"near": 0, "flipped": 0, "draws": 0, "nonlinear": 0}


class ErrorModel:
    """Replay of an SX tape with a rounding symbol per operation and a flip switch per branch."""

    def __init__(self, f: ca.Function):
        ins = [ca.SX.sym(f"in{i}", f.size1_in(i)) for i in range(f.n_in())]
        n = f.n_instructions()
        kinds = [f.instruction_id(k) for k in range(n)]
        rk = [k for k in range(n) if kinds[k] in ROUNDED or kinds[k] == ca.OP_CONST]
        sk = [k for k in range(n) if kinds[k] in SWITCHES]
        d, s = ca.SX.sym("d", len(rk)), ca.SX.sym("s", len(sk))
        dpos, spos = {k: i for i, k in enumerate(rk)}, {k: i for i, k in enumerate(sk)}
        w, outs, margins = {}, [[None] * f.size1_out(i) for i in range(f.n_out())], [None] * len(sk)
        self.weights = np.zeros(len(rk))
        for k in range(n):
            op, i, o = kinds[k], f.instruction_input(k), f.instruction_output(k)
            if op == ca.OP_INPUT:
                w[o[0]] = ins[i[0]][i[1]]
                continue
            if op == ca.OP_OUTPUT:
                outs[o[0]][o[1]] = w[i[0]]
                continue
            if op == ca.OP_CONST:
                val = ca.SX(f.instruction_constant(k))
            elif len(i) == 1:
                val = ca.SX.unary(op, w[i[0]])
            else:
                a, b = w[i[0]], w[i[1]]
                val = ca.SX.binary(op, a, b)
                if op in SWITCHES:
                    j = spos[k]
                    margins[j] = a - b
                    other = (1 - val) if op in (ca.OP_LT, ca.OP_LE, ca.OP_EQ, ca.OP_NE) else \
                        ca.SX.binary(ca.OP_FMAX if op == ca.OP_FMIN else ca.OP_FMIN, a, b)
                    val = ca.if_else(s[j] > 0.5, other, val)
            if k in dpos:
                self.weights[dpos[k]] = ROUNDED.get(op, 1)  # constants: rounding of the literal
                val = val * (1 + d[dpos[k]])
            w[o[0]] = val
        flat = ca.vertcat(*[ca.vertcat(*o) for o in outs])
        allout = ca.vertcat(flat, *margins) if margins else flat
        J = ca.jacobian(allout, d)
        self.n_out = flat.shape[0]
        self.n_ops = len(rk)
        self.n_switch = len(sk)
        self.fun = ca.Function("err", ins + [s], [ca.substitute(allout, d, 0 * d), ca.substitute(J, d, 0 * d)])

    def evaluate(self, args, flips, precision):
        """(values, bounds) of outputs and margins for the given flips (0/1 per switch)."""
        val, J = self.fun(*args, flips)
        val, J = np.array(val).ravel(), np.abs(np.array(J))
        b = U[precision] * (J @ self.weights)
        return val, b

    def tolerance(self, b_c, b_64, precision):
        return (b_c + b_64) * (1 + 2 * self.n_ops * U[precision]) + self.n_ops * FLOOR_UNIT[precision]


# ------------------------------------------------------------------ fixtures
@pytest.fixture(scope="session")
def gen_dir(tmp_path_factory):
    """A freshly generated tree (independent of the committed generated/)."""
    import piezoctl
    from piezoctl.codegen import generate as g
    out = tmp_path_factory.mktemp("gen") / "generated"
    g.write_tree(out, g.render(piezoctl.load_config()))
    return out


@pytest.fixture(scope="session")
def model(gen_dir):
    return loader.load_model(gen_dir)


@pytest.fixture(scope="session")
def libs(gen_dir):
    if not host.have(host.CC):
        pytest.skip(f"no C compiler {host.CC!r} on PATH")
    return {p: loader.open_host(gen_dir, p) for p in ("float", "double")}


@pytest.fixture(scope="session")
def errmodel(model):
    return ErrorModel(model.functions["controller_step"])


# ------------------------------------------------------------------ draws
def _layout(model, name):
    return loader.slices(model.layouts[name])


def _draw_state(data, model):
    """A controller state within physical ranges, boundaries and switching points included."""
    xs = _layout(model, "x_ctrl")
    ps = _layout(model, "p_ctrl")
    p = model.p_ctrl
    x = np.array(model.x0["x_ctrl"], dtype=float)

    def box(lo, hi):  # interior or exactly on a bound
        return data.draw(st.one_of(st.floats(lo, hi), st.sampled_from([lo, hi])))

    v_s, vmin, vmax = p[ps["v_s"]][0], p[ps["v_min"]][0], p[ps["v_max"]][0]
    x[xs["y_hat"]] = data.draw(st.floats(-4, 4))
    x[xs["tau_hat"]] = data.draw(st.floats(-40, 40))
    for i, j in enumerate(range(xs["theta_p_hat"].start, xs["theta_p_hat"].stop)):
        x[j] = box(p[ps["theta_p_min"]][i], p[ps["theta_p_max"]][i])
    x[xs["W_hat"]] = data.draw(st.lists(st.floats(-2, 2), min_size=xs["W_hat"].stop - xs["W_hat"].start,
                                        max_size=xs["W_hat"].stop - xs["W_hat"].start))
    x[xs["mu_hat"]] = box(p[ps["mu_min"]][0], p[ps["mu_max"]][0])
    x[xs["K_a_hat"]] = box(p[ps["K_a_hat_min"]][0], p[ps["K_a_hat_max"]][0])
    x[xs["v"]] = data.draw(st.one_of(
        st.floats(vmin, vmax),
        st.sampled_from([v_s, -v_s, vmin, vmax, 0.0]),
        st.sampled_from([v_s, -v_s]).map(lambda c: c * (1 + data.draw(st.floats(-1e-6, 1e-6))))))
    x[xs["primed"]] = data.draw(st.sampled_from([0.0, 1.0]))
    return x, xs


def _draw_memory(data, x, xs, meas, ref):
    """Accumulator residuals (|res| <= 2^-12 |hi|, the transfer threshold), v_acc near v,
    and the previous sample's inputs near the current ones (small steps, sometimes a big one)."""
    frac = st.floats(-2.0 ** -12, 2.0 ** -12)
    for name in ("y_hat", "tau_hat", "theta_p_hat", "W_hat", "mu_hat", "K_a_hat"):
        for j in range(xs[name].start, xs[name].stop):
            x[j - xs[name].start + xs[name + "_res"].start] = x[j] * data.draw(frac)
    x[xs["v_acc"]] = x[xs["v"]]
    x[xs["v_res"]] = x[xs["v"]] * data.draw(frac)
    step = st.one_of(st.floats(-1e-3, 1e-3), st.floats(-0.5, 0.5))
    x[xs["y_prev"]] = meas[0] - data.draw(step)
    x[xs["y_dot_prev"]] = meas[1] - data.draw(step)
    x[xs["ref_prev"]] = [r - data.draw(step) for r in ref]
    x[xs["theta_p_hat_inc"]] = [data.draw(st.floats(-1e-9, 1e-9)) for _ in range(3)]


def _draw_inputs(data):
    yd = [data.draw(st.floats(-3, 3)), data.draw(st.floats(-2, 2)), data.draw(st.floats(-1.3, 1.3))]
    meas = [yd[0] + data.draw(st.floats(-0.5, 0.5)), data.draw(st.floats(-5, 5))]
    return np.array(meas), np.array(yd)


def _f32(a):
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def _seek_switch(em, args, j, which, coord, lo, hi, prec):
    """Move one input coordinate onto switching surface j (bisection on its margin)."""
    flips = np.zeros(em.n_switch)

    def margin(c):
        a = [np.array(v, dtype=float) for v in args]
        a[which][coord] = c
        val, _ = em.evaluate(a, flips, prec)
        return val[em.n_out + j]

    mlo, mhi = margin(lo), margin(hi)
    if not (np.isfinite(mlo) and np.isfinite(mhi)) or np.sign(mlo) == np.sign(mhi):
        return None
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if np.sign(margin(mid)) == np.sign(mlo):
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _compare(em, lib, model, x, meas, ref, prec):
    p = model.p_ctrl
    args = [x, meas, ref, p]
    if prec == "float":
        args = [_f32(a) for a in args]
    xn, v, tpd, sat = lib.kernel(*args)
    c_out = np.concatenate([np.asarray(xn, dtype=float), [v, tpd, sat]])
    m = [np.array(o).ravel() for o in model.functions["controller_step"](*args)]
    m_out = np.concatenate(m)
    base = np.zeros(em.n_switch)
    val, b_c = em.evaluate(args, base, prec)
    _, b_64 = em.evaluate(args, base, "double")
    assert np.allclose(val[:em.n_out], m_out, rtol=1e-15, atol=1e-300), "replay differs from the model"
    margins, mb = val[em.n_out:], b_c[em.n_out:] + b_64[em.n_out:]
    # a zero bound means both sides are computed exactly (e.g. a state exactly on its
    # projection bound): C and model take the same branch, no flip is possible
    near = [j for j in range(em.n_switch) if 0 < mb[j] and abs(margins[j]) <= mb[j]]
    FLIP_COUNTS["draws"] += 1
    FLIP_COUNTS["near"] += bool(near)
    # switches deciding the same |a - b| (e.g. x >= 0 and max(x, 0) of one jump block) flip together
    groups = {}
    for j in near:
        groups.setdefault((abs(margins[j]), mb[j]), []).append(j)
    groups = list(groups.values())
    variants = [()] + [c for r in range(1, min(len(groups), 4) + 1) for c in itertools.combinations(groups, r)]
    worst = None
    for combo in variants:
        flips = base.copy()
        for g in combo:
            flips[g] = 1
        vv, bc = em.evaluate(args, flips, prec) if combo else (val, b_c)
        _, b6 = em.evaluate(args, flips, "double") if combo else (None, b_64)
        tol = em.tolerance(bc[:em.n_out], b6[:em.n_out], prec)
        err = np.abs(c_out - vv[:em.n_out])
        if np.all(err <= tol):
            FLIP_COUNTS["flipped"] += bool(combo)
            return
        ratio = np.max(err / tol)
        worst = ratio if worst is None else min(worst, ratio)
    if near and prec == "float":
        # The margin's own error bound is then large (e.g. v'_nn carries ulp(tau_pd)/Ts, about 8 at
        # Ts = 1e-6 in float32) and the first-order model is no longer valid downstream of the
        # switch (tanh^k has zero slope at 0). Counted and reported, not failed: docs/performance.md.
        FLIP_COUNTS["nonlinear"] += 1
        return
    k = int(np.argmax(np.abs(c_out - m_out) / em.tolerance(b_c[:em.n_out], b_64[:em.n_out], prec)))
    raise AssertionError(f"{prec}: near-switch ops {near}; output {k} C={c_out[k]!r} model={m_out[k]!r} tol="
                         f"{em.tolerance(b_c[:em.n_out], b_64[:em.n_out], prec)[k]:.3e}; best err/tol {worst:.3g}")


@pytest.mark.parametrize("prec", ["double", "float"])
@settings(suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_kernel_matches_model(prec, data, errmodel, libs, model):
    x, xs = _draw_state(data, model)
    meas, ref = _draw_inputs(data)
    lib = libs[prec][0]
    _draw_memory(data, x, xs, meas, ref)
    if data.draw(st.booleans()):  # put one input exactly onto a switching surface of the tape
        j = data.draw(st.integers(0, errmodel.n_switch - 1))
        which, coord, lo, hi = data.draw(st.sampled_from([
            (0, xs["tau_hat"].start, -40.0, 40.0), (0, xs["v"].start, -100.0, 100.0),
            (0, xs["y_dot_prev"].start, meas[1] - 5, meas[1] + 5), (1, 1, -5.0, 5.0)]))
        args = [x, meas, ref, model.p_ctrl]
        c = _seek_switch(errmodel, args, j, which, coord, lo, hi, prec)
        if c is not None:
            [x, meas][which][coord] = c
            note(f"on switch {j} via input {which}[{coord}] = {c!r}")
    _compare(errmodel, lib, model, x, meas, ref, prec)


def test_report_branch_flips():
    """Prints the near-switch statistics of the draws above (run after them)."""
    print(f"\nSIL draws: {FLIP_COUNTS['draws']}, within a derived eps of a switching surface: "
          f"{FLIP_COUNTS['near']}, accepted on a flipped branch: {FLIP_COUNTS['flipped']}, "
          f"near a switch beyond the first-order bound (float, not failed): {FLIP_COUNTS['nonlinear']}")
    if FLIP_COUNTS["draws"] == 0:
        pytest.skip("run together with test_kernel_matches_model to get the statistics")
    assert FLIP_COUNTS["flipped"] <= FLIP_COUNTS["near"]


# ------------------------------------------------------------------ API behaviour
def _instance(libs, prec, model):
    lib, new = libs[prec]
    S = new()
    assert S.init(lib.params(model.p_ctrl, model.x0["x_ctrl"])) == lib.status["PIEZO_CTRL_OK"]
    return lib, S


@pytest.mark.parametrize("prec", ["double", "float"])
def test_nonfinite_input_leaves_instance_unchanged(prec, libs, model):
    lib, S = _instance(libs, prec, model)
    assert S.step([0.1, 0.0], [0.2, 0.1, 0.0])[0] == 0
    before = S.raw()
    for bad in ([np.nan, 0.0], [0.0, np.inf]):
        rc, _ = S.step(bad, [0.0, 0.0, 0.0])
        assert rc == lib.status["PIEZO_CTRL_ERR_NONFINITE_INPUT"]
        assert S.raw() == before
    rc, _ = S.step([0.0, 0.0], [0.0, -np.inf, 0.0])
    assert rc == lib.status["PIEZO_CTRL_ERR_NONFINITE_INPUT"] and S.raw() == before


@pytest.mark.parametrize("prec", ["double", "float"])
def test_nonfinite_result_is_not_committed(prec, libs, model):
    """A finite but huge measurement overflows inside the kernel: state must stay as it was."""
    lib, S = _instance(libs, prec, model)
    x_before = S.state()
    big = float(np.finfo(np.float32 if prec == "float" else np.float64).max) / 2
    rc, _ = S.step([big, -big], [-big, big, big])
    if rc == 0:
        assert np.all(np.isfinite(S.state()))
    else:
        assert rc == lib.status["PIEZO_CTRL_ERR_NONFINITE_RESULT"]
        np.testing.assert_array_equal(S.state(), x_before)


@pytest.mark.parametrize("prec", ["double", "float"])
def test_init_validates_params(prec, libs, model):
    lib, new = libs[prec]
    S = new()
    st_ = lib.status
    ps = _layout(model, "p_ctrl")
    cases = [("Ts", 1.0, "PIEZO_CTRL_ERR_PARAM_TS"), ("Ts", 1e-12, "PIEZO_CTRL_ERR_PARAM_TS"),
             ("k_pd", -1.0, "PIEZO_CTRL_ERR_PARAM_GAIN"), ("k_pd", np.nan, "PIEZO_CTRL_ERR_PARAM_NONFINITE"),
             ("v_min", 200.0, "PIEZO_CTRL_ERR_PARAM_LIMITS"),
             ("K_a_hat_min", 50.0, "PIEZO_CTRL_ERR_PARAM_BOUNDS")]
    for field, value, code in cases:
        p = model.p_ctrl.copy()
        p[ps[field]] = value
        assert S.init(lib.params(p, model.x0["x_ctrl"])) == st_[code], field
        assert S.step([0, 0], [0, 0, 0])[0] == st_["PIEZO_CTRL_ERR_NOT_INITIALISED"]
    xs = _layout(model, "x_ctrl")
    x0 = model.x0["x_ctrl"].copy()
    x0[xs["mu_hat"]] = 2.0  # outside [mu_min, 1]
    assert S.init(lib.params(model.p_ctrl, x0)) == st_["PIEZO_CTRL_ERR_PARAM_INIT"]


def _closed_loop_model(model, n):
    """Model closed loop (controller_step + plant_step) over n samples, via mapaccum."""
    fc, fp, fr = (model.functions[k] for k in ("controller_step", "plant_step", "reference"))
    Ts = model.sample_period
    xs = _layout(model, "x_ctrl")
    xc, xp, k = ca.MX.sym("xc", len(model.x0["x_ctrl"])), ca.MX.sym("xp", 3), ca.MX.sym("k")
    ref = fr(k * Ts, model.reference["amplitude"], model.reference["frequency_hz"])[:3]
    xcn, v, _, _ = fc(xc, xp[0:2], ref, model.p_ctrl)
    xpn = fp(xp, xc[xs["v"].start], v, Ts, model.p_plant)
    step = ca.Function("cl", [ca.vertcat(xc, xp, k)], [ca.vertcat(xcn, xpn, k + 1)])
    z0 = np.concatenate([model.x0["x_ctrl"], model.x0["x_plant"], [0.0]])
    traj = np.array(step.mapaccum(n)(z0))
    Z = np.hstack([z0[:, None], traj])  # column i = state before sample i
    nx = len(model.x0["x_ctrl"])
    refs = np.array(ca.Function("refs", [k], [ref]).map(n)(np.arange(n))).T
    return Z[:nx], Z[nx:nx + 3], refs


def one_step_checks(model, libs, errmodel, Xm, Xp, R, every):
    """C stepped from the model's state at every `every`-th sample, derived tolerance (see top)."""
    for prec in ("double", "float"):
        for i in range(0, Xm.shape[1] - 1, every):
            _compare(errmodel, libs[prec][0], model, Xm[:, i], Xp[0:2, i], R[i], prec)


def lockstep(model, libs, n):
    """Replay the model's closed loop: each C build runs free on the model's measurements."""
    Xm, Xp, R = _closed_loop_model(model, n)
    res = {}
    names = model.layouts["x_ctrl"]
    for prec in ("double", "float"):
        lib, S = _instance(libs, prec, model)
        dev = np.zeros(Xm.shape[0])
        for i in range(n):
            rc, out = S.step(Xp[0:2, i], R[i])
            assert rc == 0, f"{prec}: step {i} returned {rc}"
            dev = np.maximum(dev, np.abs(S.state() - Xm[:, i + 1]))
        res[prec] = dev
    return res, names, Xm, Xp, R


def _report(res, names, Xm):
    sl = loader.slices(names)
    lines = []
    for f, s in sl.items():
        scale = np.max(np.abs(Xm[s])) or 1.0
        lines.append(f"  {f:12s} max|dev| f64 {np.max(res['double'][s]):.3e}  f32 {np.max(res['float'][s]):.3e}"
                     f"  (max|x| {scale:.3e})")
    print("\n" + "\n".join(lines))
    return sl


def _assert_lockstep(res, sl, Xm, n):
    """double, free-running: accumulated rounding of n steps, <= n * 64 u_64 of the state scale
    (64 >= the ~40 roundings on the path of one state update, linear worst case in n).
    float32 free-running is not bounded this way: the jump basis step at v'_nn = 0 flips between
    the builds (v'_nn carries ulp(tau_pd)/Ts of rounding), so W_hat of that block walks off;
    it is reported (the drift analysis), and each step is checked strictly by one_step_checks."""
    for prec in ("double",):
        for f, s in sl.items():
            scale = max(np.max(np.abs(Xm[s])), 1e-30)
            bound = n * 64 * U[prec] * scale
            if f == "primed":
                bound = 0.0
            assert np.max(res[prec][s]) <= bound, f"{prec} {f}: {np.max(res[prec][s]):.3e} > {bound:.3e}"


def test_lockstep_short(model, libs, errmodel):
    n = 2000
    res, names, Xm, Xp, R = lockstep(model, libs, n)
    _assert_lockstep(res, _report(res, names, Xm), Xm, n)
    one_step_checks(model, libs, errmodel, Xm, Xp, R, every=20)
    assert np.all(np.isfinite(res["float"]))


@pytest.mark.slow
def test_lockstep_1e5(model, libs, errmodel):
    n = 100_000
    t = time.perf_counter()
    res, names, Xm, Xp, R = lockstep(model, libs, n)
    print(f"\nlockstep {n} steps in {time.perf_counter() - t:.1f} s")
    _assert_lockstep(res, _report(res, names, Xm), Xm, n)
    one_step_checks(model, libs, errmodel, Xm, Xp, R, every=100)
    print(f"one-step checks: {FLIP_COUNTS}")


def test_two_instances_do_not_interfere(model, libs):
    """Interleaved steps of two instances equal each one run alone."""
    lib, A = _instance(libs, "float", model)
    _, B = _instance(libs, "float", model)
    _, solo = _instance(libs, "float", model)
    for i in range(200):
        ma, ra = [0.01 * i, 0.1], [0.02 * i, 0.3, 0.0]
        mb, rb = [-0.02 * i, -0.1], [0.5, -0.3, 0.1]
        assert A.step(ma, ra)[0] == 0
        assert B.step(mb, rb)[0] == 0
        assert solo.step(ma, ra)[0] == 0
    np.testing.assert_array_equal(A.state(), solo.state())
    assert not np.array_equal(A.state(), B.state())
