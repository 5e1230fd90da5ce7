"""codegen/tape.py: which parameter-only nodes the step reads precomputed, and that the
hoisted firmware computes the very same values as the un-hoisted one, bit for bit
(same operations on the same operands in the same precision: the float32 error
analysis of the tape, codegen/f32_bound.py and tests/test_sil.py, is unchanged)."""
from __future__ import annotations

import ctypes
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import piezoctl
from piezoctl.codegen import generate as g
from piezoctl.codegen import host, loader, tape

REPO = Path(__file__).resolve().parents[1]


def _fn():
    x, m, r, p = (ca.SX.sym(n, k) for n, k in (("x", 2), ("m", 1), ("r", 1), ("p", 4)))
    e = ca.exp(-p[0] * p[1])              # costly, parameters only: hoisted (its whole cone)
    c = p[2] * p[3]                       # cheap, parameters only: stays in the step
    q = p[2] / p[3]                       # costly, read only by a comparison: hoisted
    y0 = x[0] * e + c * x[1] + ca.if_else(q < x[1], 1.0, 2.0) * m
    y1 = ca.sqrt(p[1]) + 0 * r           # a parameter-only output: computed in the step
    return ca.Function("f", [x, m, r, p], [ca.vertcat(y0, x[1] * ca.tanh(p[0] - p[1])), y1])


def test_hoisted_nodes_rule():
    f = _fn()
    nodes, outs = tape._prepared(f)
    ops = [nodes[k][0] for k in tape.hoisted_nodes(nodes, outs)]
    assert sorted(ops) == sorted([ca.OP_EXP, ca.OP_DIV, ca.OP_TANH])
    body = tape.tape_c_body(f, hoist=True)
    assert "exp(" not in body and "tanh(" not in body and "/" not in body
    assert "sqrt(" in body  # the output's own non-finite check stays with the step
    assert body.count("arg[4][") == 3 and "arg[3][2]*arg[3][3]" in body.replace("(", "").replace(")", "")
    pre, n = tape.precompute_c(f, "pre")
    assert n == 3 and "exp(" in pre and "tanh(" in pre and "c[2]=" in pre and "arg[" not in pre


def _gen(tmp, cfg, hoist):
    out = tmp / ("hoisted" if hoist else "inline")
    g.write_tree(out, g.render(cfg, hoist=hoist))
    return out


def _kernel(lib, x, meas, ref, p):
    try:
        return tuple(np.atleast_1d(np.asarray(o)).view(np.uint8).tobytes() for o in lib.kernel(x, meas, ref, p))
    except loader.LoaderError as e:  # a non-finite result: the same in both builds
        return str(e)


def _raw(lib, ins, c):
    """The raw kernel with the given precomputed values (bytes of every output)."""
    P = ctypes.POINTER(lib.ct)
    outs = [np.zeros(n, dtype=lib.np) for n in (lib.nx, 1, 1, 1)]
    argv = (P * 5)(*[a for _, a in ins], c.ctypes.data_as(P))
    resv = (P * 4)(*[o.ctypes.data_as(P) for o in outs])
    assert lib._kernel(argv, resv, (ctypes.c_int * 256)(), (lib.ct * 256)(), 0) == 0
    return tuple(o.view(np.uint8).tobytes() for o in outs)


@pytest.mark.parametrize("name", ["paper-20khz", "actuator-150V-10khz"])
def test_hoisted_firmware_is_bit_identical(name, tmp_path):
    if not host.have(host.CC):
        pytest.skip(f"{host.CC} not on PATH (Debian package: gcc)")
    cfg = piezoctl.load_config(REPO / "configs" / f"{name}.toml")
    M = piezoctl.build_model(cfg)
    dirs = {h: _gen(tmp_path, cfg, h) for h in (True, False)}
    assert "piezo_ctrl_precompute_f32(S->p, S->c)" in (dirs[True] / "c" / "piezo_ctrl_f32.c").read_text()
    assert "precompute" not in (dirs[False] / "c" / "piezo_ctrl_f32.c").read_text().replace(
        "piezo_ctrl_precompute_<sfx>", "")
    rng = np.random.default_rng(7)
    x0, p0 = M.x0("x_ctrl"), M.p_ctrl
    primed = M.layouts["x_ctrl"].index("primed")
    for prec in ("float", "double"):
        libs = {h: loader.open_host(d, prec) for h, d in dirs.items()}
        assert libs[True][0].nc > 0 and libs[False][0].nc == 0
        # raw kernel: random states, inputs and parameters (the parameters enter the hoisted values)
        vectors = []
        for i in range(300):
            x = x0 * (1 + 0.5 * rng.standard_normal(x0.size)) + 1e-3 * rng.standard_normal(x0.size)
            x[primed] = 1.0  # past the first sample, whose branch is another (the API run covers it)
            # every other vector small: most large ones saturate the command, which freezes the
            # adaptation and hides what only it reads (1/Ts of the rates, for one)
            scale = 1.0 if i % 2 else 1e-4
            meas, ref = rng.standard_normal(2) * [10.0, 1e3] * scale, rng.standard_normal(3) * [10.0, 1e2, 1e4] * scale
            p = p0 * np.exp(0.3 * rng.standard_normal(p0.size))
            a, b = (_kernel(libs[h][0], x, meas, ref, p) for h in (True, False))
            assert a == b
            vectors.append((x, meas, ref, p))
        # negative control: every precomputed value is read (doubled, each moves an output on
        # one of the last 20 random vectors: a value read only past a branch moves none on
        # some), and one ulp off moves one too: the comparison above sees them
        lib = libs[True][0]
        moved, ulp = [False] * lib.nc, [False] * lib.nc
        for x, meas, ref, p in vectors[-20:]:
            ins = [lib.arr(a) for a in (x, meas, ref, p)]
            c = np.zeros(lib.nc, dtype=lib.np)
            lib._precompute(ins[3][1], c.ctypes.data_as(ctypes.POINTER(lib.ct)))
            for i in range(lib.nc):
                cn = c.copy()
                cn[i] = cn[i] * lib.np(2)
                moved[i] |= _raw(lib, ins, cn) != _raw(lib, ins, c)
                cn[i] = np.nextafter(c[i], lib.np(np.inf))
                ulp[i] |= _raw(lib, ins, cn) != _raw(lib, ins, c)
            assert _raw(lib, ins, c) == _kernel(libs[False][0], x, meas, ref, p)
        assert all(moved) and any(ulp), (moved, ulp)
        # the API: init computes the values once, every step reads them; 2000 steps in lockstep
        A, B = libs[True][1](), libs[False][1]()
        P = libs[True][0].params(p0, x0)
        assert A.init(P) == 0 and B.init(libs[False][0].params(p0, x0)) == 0
        Ts = cfg["target"]["sample_period"]
        for k in range(2000):
            t = k * Ts
            ref = [np.sin(2 * np.pi * t), 2 * np.pi * np.cos(2 * np.pi * t), 0.0]
            meas = [A.state()[0] + 1e-3 * rng.standard_normal(), rng.standard_normal()]
            (ra, oa), (rb, ob) = A.step(meas, ref), B.step(meas, ref)
            assert ra == rb and bytes(oa) == bytes(ob)
            assert A.state().tobytes() == B.state().tobytes()


def test_paper_formulation_has_nothing_to_hoist():
    """The embedded default's parameter-only nodes are multiplies: nothing is precomputed,
    the firmware has no precompute function and no c array."""
    cfg = piezoctl.load_config()
    kf = g.kernel_function(piezoctl.build_model(cfg), "controller_step", "k")
    assert tape.hoisted_count(kf) == 0
    files = g.render(cfg)
    assert b"arg[4]" not in files["c/piezo_ctrl_f32.c"] and b" c[" not in files["c/piezo_ctrl.h"]


def test_result_check_is_nan_exactly_when_an_output_is_not_finite(tmp_path):
    """The kernel's check (z *= r over the computed outputs, from z = 0): 1 exactly when some
    computed output is NaN or +-Inf, in any position; 0 for the extreme finite outputs (+-max,
    whose product with anything but 0 would overflow, +-0, the smallest subnormal) in every
    position. Outputs are x_i*2 (computed and exact) so every one is checked."""
    if not host.have(host.CC):
        pytest.skip(f"{host.CC} not on PATH (Debian package: gcc)")
    n = 4
    x = ca.SX.sym("x", n)
    f = ca.Function("f", [x], [ca.vertcat(*[x[i] * 2 for i in range(n)])])
    body = tape.tape_c_body(f, finite_check=True)
    assert body.count("z*=") == n and "z+=" not in body
    src = tmp_path / "check.c"
    src.write_text("typedef double casadi_real;\ntypedef long long casadi_int;\n"
                   "int check(const casadi_real** arg, casadi_real** res);\n"
                   "int check(const casadi_real** arg, casadi_real** res) {\n" + body +
                   "\n  return z<=0. ? 0 : 1;\n}\n")
    lib = ctypes.CDLL(str(host.build([src], "tape_check", "double", shared=True)))
    D = ctypes.POINTER(ctypes.c_double)

    def run(v):
        xin, out = np.ascontiguousarray(v, dtype=float), np.zeros(n)
        return lib.check((D * 1)(xin.ctypes.data_as(D)), (D * 1)(out.ctypes.data_as(D)))

    big = np.finfo(float).max / 2  # its output is the largest finite double
    for pos in range(n):
        for bad in (np.nan, np.inf, -np.inf, np.finfo(float).max):  # the last overflows in the kernel
            v = np.full(n, 0.5)
            v[pos] = bad
            assert run(v) == 1, (pos, bad)
        for good in (big, -big, 0.0, -0.0, np.finfo(float).smallest_subnormal):
            v = np.full(n, -big)
            v[pos] = good
            assert run(v) == 0, (pos, good)
    assert run(np.full(n, big)) == 0 and run(np.array([big, -big, np.inf, big])) == 1


def _sampled_step_tape(observer):
    """(model, tape nodes, outputs) of the step of the default config made sampled at 20 kHz."""
    from piezoctl.config import copy_config

    cfg = copy_config(piezoctl.load_config())
    cfg["controller"]["formulation"] = "sampled"
    cfg["target"]["sample_period"] = 5e-5
    cfg["observer"]["kind"] = observer
    M = piezoctl.build_model(cfg)
    return (M, *tape._prepared(g.kernel_function(M, "controller_step", "k")))


@pytest.mark.parametrize("observer", ["paper", "plant-model"])
def test_sampled_step_divides_by_Ts_nowhere(observer):
    """The sampled formulation's rates multiply the parameter-only 1/Ts (symbolic.sampled.
    reciprocal), which the step reads precomputed: no division by Ts is left in the step with
    either observer (the plant-model observer's tau_bar takes the same 1/Ts,
    symbolic/plant_observer.py). CasADi rewrites x*(1/Ts) into x/Ts: a plain 1/Ts fails this."""
    from piezoctl.symbolic import sampled

    M, nodes, outs = _sampled_step_tape(observer)
    ts = next(k for k, (op, _, extra) in enumerate(nodes) if op == ca.OP_INPUT
              and tuple(extra) == (tape.PARAM_INPUT, M.layouts["p_ctrl"].index("Ts").start))
    hoisted = set(tape.hoisted_nodes(nodes, outs))
    live = tape._live(nodes, outs)
    step_divs = [k for k in live if nodes[k][0] == ca.OP_DIV and nodes[k][1][1] == ts and k not in hoisted
                 and not any(k in nodes[j][1] for j in hoisted)]
    assert not step_divs, step_divs
    T = ca.SX.sym("T")
    assert str(ca.SX.sym("x") * (1 / T)) == "(x/T)"  # the rewrite the helper avoids
    f = ca.Function("r", [T], [sampled.reciprocal(T)])
    for Ts in (1e-8, 2e-8, 1e-6, 5e-5, 1e-4, 3e-3):
        assert float(f(Ts)) == 1 / Ts
        assert np.float32(2) / (np.float32(2) * np.float32(Ts)) == np.float32(1) / np.float32(Ts)


@pytest.mark.parametrize("observer", ["paper", "plant-model"])
def test_sampled_step_has_no_exp_only_expm1(observer):
    """The sampled formulation's exponentials are all expm1 (the velocity gains from
    q = expm1(-omega_v Ts), symbolic.sampled.velocity_gains), so the float firmware needs
    only the generated expm1 and links no libm exp."""
    _, nodes, outs = _sampled_step_tape(observer)
    ops = [nodes[k][0] for k in tape._live(nodes, outs)]
    assert ca.OP_EXP not in ops
    assert ca.OP_EXPM1 in ops
