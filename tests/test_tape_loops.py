"""codegen/tape_loops.py: the step's repeated statements (the W_hat update (41) with its
compensated accumulation, per element; the sigmoid units of (26)-(27) with F_2_hat's running
sum over them) found on the tape and emitted as C loops of constant
trip count, which compute the very same values as the flat statements, bit for bit; the
trip counts are recorded in the C where the static cycle bound reads them."""
from __future__ import annotations

import re
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import piezoctl
from piezoctl.codegen import generate as g
from piezoctl.codegen import host, loader, tape, tape_loops

REPO = Path(__file__).resolve().parents[1]


def _plan(cfg):
    M = piezoctl.build_model(cfg)
    nodes, outs = tape._prepared(g.kernel_function(M, "controller_step", "k"))
    live = tape._live(nodes, outs)
    is_bool = [op in tape._BOOL_OPS for op, _, _ in nodes]
    nob = {k for k in live if nodes[k][0] == ca.OP_NOT and is_bool[nodes[k][1][0]]}
    virtual = {k for k in live if nodes[k][0] in (ca.OP_INPUT, ca.OP_CONST)} | nob
    return M, tape_loops.plan(nodes, outs, live, virtual, is_bool, nob)


def test_default_step_loops_are_the_W_hat_update():
    """The default (10 sigmoid units, 3 jump points x 5 units): the sigmoid units' elements as
    2 iterations of 5, the jump units k >= 1 as 3 iterations (one per point) of 4; the k = 0
    units (a step, whose product with tau_pe CasADi forms otherwise) stay flat. Each
    iteration writes W_hat and W_hat_res of its elements."""
    cfg = piezoctl.load_config()
    M, loops = _plan(cfg)
    w, wr = (M.layouts["x_ctrl"].index(n).start for n in ("W_hat", "W_hat_res"))
    n_sig, n_jump = cfg["network"]["n_sigmoid"], cfg["network"]["n_jump"]
    assert [(lp.trips, lp.unroll) for lp in loops] == [(2, n_sig // 2), (3, n_jump - 1)]
    outs = [sorted(j0 + r[2] * t for r in lp.refs if r[0] == "out" for j0 in r[1] for t in range(lp.trips))
            for lp in loops]
    assert outs[0] == sorted([w + e for e in range(n_sig)] + [wr + e for e in range(n_sig)])
    jumps = [n_sig + p * n_jump + k for p in range(3) for k in range(1, n_jump)]
    assert outs[1] == sorted([w + e for e in jumps] + [wr + e for e in jumps])


def test_default_step_sum_loop_is_the_sigmoid_units():
    """The sigmoid units of (26)-(27) and F_2_hat's running sum over them: one loop, two
    iterations of n_sigmoid / 2 units, the sum started at -0 (the chain starts at the first
    unit's term) and carried in one local, each unit's Theta written to the array the W_hat
    loop of those units reads; the jump units (a different shape each power) stay flat."""
    cfg = piezoctl.load_config()
    text = g.render(cfg, ("float",))["c/piezo_ctrl_f32.c"].decode()
    half = cfg["network"]["n_sigmoid"] // 2
    m = re.search(r"\n  (r\d+)=\(-0\.f\);\n  /\* loop bound: 2 trips .*?\n  for\(i=0; i<2; i\+\+\) \{\n(.*?)\n  \}\n",
                  text, flags=re.S)
    acc, body = m.group(1), m.group(2)
    assert body.count("piezo_ctrl_tanhf(") == half
    assert sorted(re.findall(r"t0_0\[([^]]+)\]=", body)) == sorted([f"{half}*i"] + [f"{u}+{half}*i" for u in range(1, half)])
    assert len(re.findall(rf"\n      {acc}=\({acc}\+q\d+\);", body)) == half
    assert text.count("piezo_ctrl_tanhf(") == 1 + half + 3  # definition, the loop, a jump point each
    cfg["network"]["n_sigmoid"] = 3  # fewer units than a loop is worth: flat
    assert "=piezo_ctrl_tanhf(q" not in g.render(cfg, ("float",))["c/piezo_ctrl_f32.c"].decode()


def test_recorded_trips_are_the_loops_of_the_C():
    text = g.render(piezoctl.load_config(), ("float",))["c/piezo_ctrl_f32.c"].decode()
    assert tape_loops.recorded_trips(text) == [2, 2, 3]
    assert text.count("for(i=0;") == 3
    with pytest.raises(ValueError, match="trips"):
        tape_loops.recorded_trips(text.replace("i<3; i++", "i<4; i++"))
    with pytest.raises(ValueError, match="without its loop"):
        tape_loops.recorded_trips(text.replace("for(i=0; i<3;", "for(i=1; i<3;"))


def _kernel(lib, x, meas, ref, p):
    try:
        return tuple(np.atleast_1d(np.asarray(o)).view(np.uint8).tobytes() for o in lib.kernel(x, meas, ref, p))
    except loader.LoaderError as e:  # a non-finite result: the same in both builds
        return str(e)


@pytest.mark.parametrize("name", [None, "paper-20khz"])
def test_looped_firmware_is_bit_identical(name, tmp_path):
    """Looped against flat C of the same tape, both precisions: the raw kernel on 200 random
    states, inputs and parameters (half of them small, so the adaptation is not frozen by a
    saturated command), and 1000 API steps in lockstep."""
    if not host.have(host.CC):
        pytest.skip(f"{host.CC} not on PATH (Debian package: gcc)")
    cfg = piezoctl.load_config(REPO / "configs" / f"{name}.toml" if name else None)
    M = piezoctl.build_model(cfg)
    dirs = {}
    for loops in (True, False):
        dirs[loops] = tmp_path / str(loops)
        g.write_tree(dirs[loops], g.render(cfg, loops=loops))
    looped = (dirs[True] / "c" / "piezo_ctrl_f32.c").read_text()
    assert looped.count("for(i=0;") == 3 and "=piezo_ctrl_tanhf(q" in looped  # the sum loop too
    assert "for(i=0;" not in (dirs[False] / "c" / "piezo_ctrl_f32.c").read_text()
    rng = np.random.default_rng(11)
    x0, p0 = M.x0("x_ctrl"), M.p_ctrl
    primed = M.layouts["x_ctrl"].index("primed")
    for prec in ("float", "double"):
        libs = {h: loader.open_host(d, prec) for h, d in dirs.items()}
        for i in range(200):
            x = x0 * (1 + 0.5 * rng.standard_normal(x0.size)) + 1e-3 * rng.standard_normal(x0.size)
            x[primed] = 1.0
            scale = 1.0 if i % 2 else 1e-4
            meas, ref = rng.standard_normal(2) * [10.0, 1e3] * scale, rng.standard_normal(3) * [10.0, 1e2, 1e4] * scale
            p = p0 * np.exp(0.3 * rng.standard_normal(p0.size))
            assert _kernel(libs[True][0], x, meas, ref, p) == _kernel(libs[False][0], x, meas, ref, p), i
        A, B = libs[True][1](), libs[False][1]()
        assert A.init(libs[True][0].params(p0, x0)) == 0 and B.init(libs[False][0].params(p0, x0)) == 0
        Ts = cfg["target"]["sample_period"]
        moved = 0
        for k in range(1000):
            t = k * Ts
            ref = [np.sin(2 * np.pi * t), 2 * np.pi * np.cos(2 * np.pi * t), 0.0]
            meas = [A.state()[0] + 1e-3 * rng.standard_normal(), rng.standard_normal()]
            before = A.state().copy()
            (ra, oa), (rb, ob) = A.step(meas, ref), B.step(meas, ref)
            assert ra == rb and bytes(oa) == bytes(ob)
            assert A.state().tobytes() == B.state().tobytes()
            w = M.layouts["x_ctrl"].index("W_hat")
            moved += bool(np.any(A.state()[w] != before[w]))
        assert moved > 0  # the looped weights did move: the comparison above saw them
