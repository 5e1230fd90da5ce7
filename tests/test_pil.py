"""Processor-in-the-loop on QEMU mps2-an386: the generated float32
controller and plant step, cross-compiled for a Cortex-M4F, against the model.

Tolerances come from codegen.f32_bound.f32_bound (running float32 error analysis
over the CasADi tape the C was generated from; derivation in codegen/f32_bound.py
and docs/performance.md), never from a tuned constant. Without the cross
toolchain these tests skip naming the Debian package (fail under CI=true).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import piezoctl
from piezoctl.codegen.target import pil, build as target, report as target_report
from piezoctl.config import ConfigError

N_REPLAY = 1000


@pytest.fixture(scope="module")
def setup():
    return pil.setup(piezoctl.load_config())


@pytest.fixture(scope="module")
def gen_c(tmp_path_factory):
    target.require_toolchain()
    return pil.render_c(piezoctl.load_config(), tmp_path_factory.mktemp("pil_gen"))


@pytest.fixture(scope="module")
def firmware(gen_c, tmp_path_factory):
    return pil.build_pil_firmware(gen_c, tmp_path_factory.mktemp("pil_build"))


# ---------------------------------------------------------------- host only


def test_f32_bound_covers_float32_evaluation_and_catches_one_ulp_more():
    """The bound of a small tape contains numpy's float32 result, and a
    result one float32 ulp beyond the bound is rejected (the check can fail)."""
    x = ca.SX.sym("x", 2)
    f = ca.Function("f", [x], [ca.vertcat(x[0] * x[1] + 0.1, ca.tanh(x[0]) / x[1])])
    rng = np.random.default_rng(1)
    X = pil.f32(rng.uniform(0.5, 2.0, (500, 2)))
    B = pil.f32_bound(f, [X])
    a, b = X[:, 0].astype(np.float32), X[:, 1].astype(np.float32)
    got = np.stack([a * b + np.float32(0.1), np.tanh(a) / b], axis=1).astype(np.float64)
    assert pil.within(got, B.values[0], B.errors[0]).all()
    beyond = B.values[0] + B.errors[0] + np.spacing(np.abs(B.values[0] + B.errors[0]).astype(np.float32))
    assert not pil.within(beyond, B.values[0], B.errors[0]).any()
    assert not B.near.any()


def test_f32_bound_flags_comparison_within_its_error():
    x = ca.SX.sym("x")
    f = ca.Function("f", [x], [ca.if_else(x * 3.0 >= 0.3, 1.0, 0.0)])
    B = pil.f32_bound(f, [np.array([[0.1], [0.5], [0.0]])])
    # 0.1*3 vs 0.3 is a rounding-level tie; 1.5 and 0 are decided exactly
    assert B.near.tolist() == [True, False, False]
    assert {float(a[0][0, 0]) for a, _ in B.alt} == {0.0}  # the other branch of the tie


def test_joint_flip_of_two_surfaces_is_found_and_nothing_else():
    """Two comparisons within rounding of their surfaces, taken on the other side together,
    while a third (another output) stays on the model's side: neither one flip nor the flip
    of all explains it; the search per group of shared outputs does, and only that."""
    from piezoctl.codegen.target import surfaces

    x = ca.SX.sym("x", 3)
    f = ca.Function("f", [x], [ca.vertcat(*[ca.if_else(x[i] * 3.0 >= 0.3, 1.0, 0.0) for i in range(3)])])
    cones = surfaces.comparison_cones(f)
    assert sorted(map(tuple, (c.astype(int) for c in cones.values()))) == [(0, 0, 1), (0, 1, 0), (1, 0, 0)]
    X = np.array([[0.1, 0.1, 0.1]] * 3)   # 0.1*3 vs 0.3: a rounding-level tie in each
    B = pil.f32_bound(f, [X])
    assert B.near.all() and np.all(B.values[0] == 1.0)
    got = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 0.5]])
    alone_or_all = np.any([pil.within(got, a[0], e[0]) for a, e in B.alt], axis=0)
    assert alone_or_all.tolist() == [False, True, False]
    found = surfaces.joint_flips(f, [X], got, np.eye(3), pil.LIBM_ULP)
    k0, k1 = sorted(cones)[:2]
    assert found == {0: [k0, k1], 1: [k0]}   # the fewest flips; 0.5 is on no branch


def test_replay_vectors_cover_every_edge(setup):
    vec = pil.replay_vectors(setup, N_REPLAY)
    assert len(vec.x) == N_REPLAY
    kinds = set(vec.kind)
    for kind in ("closed-loop trajectory", "v=+-v_s", "v'_nn reversal", "command limits", "random",
                 "projection theta_p_hat", "projection mu_hat", "projection K_a_hat"):
        assert kind in kinds, kind
    th_max = pil.f32(setup.p_ctrl[setup.M.layouts["p_ctrl"].index("theta_p_max")])
    th = vec.x[:, setup.M.layouts["x_ctrl"].index("theta_p_hat")]
    assert np.any(th == th_max)  # exactly on an upper projection bound
    assert np.all(vec.x == pil.f32(vec.x))  # the firmware receives exactly these


def test_random_draws_stay_in_their_projection_boxes_with_their_residuals(setup):
    """A drawn estimate near a bound with the trajectory's residual kept would leave its box
    (estimate + residual > max): the draws carry no residual, so set_state accepts every one."""
    L = setup.M.layouts["x_ctrl"]
    x = np.array(pil._trajectory_samples(setup, 50)[0])
    boxes = pil._bounds(setup)
    for name, (lo, hi) in boxes.items():
        x[:, L.index(name + "_res")] = np.maximum(np.abs(np.asarray(hi) - np.asarray(lo)), 1.0)  # a carry as wide as the box
    meas, ref = np.zeros((len(x), 2)), np.zeros((len(x), 3))
    rows, _ = pil._random_near(setup, x, meas, ref, np.random.default_rng(0), 200)
    for name, (lo, hi) in boxes.items():
        est = np.array([r[0][L.index(name)] for r in rows])
        tot = est + np.array([r[0][L.index(name + "_res")] for r in rows])
        for v in (est, tot):
            assert np.all((v >= pil.f32(lo)) & (v <= pil.f32(hi))), name


# ---------------------------------------------------------------- cross build


def test_m4f_build_is_warning_free_under_the_host_strict_flags(gen_c):
    from piezoctl.codegen import host

    assert set(host.STRICT) | set(host.warning_flags("float")) <= set(target.M4F_FLAGS)
    for name in ("piezo_ctrl_f32.c", "piezo_plant_f32.c"):
        obj = target.compile_object(gen_c / name, gen_c.parent / "strict", [gen_c])  # raises on any diagnostic
        assert obj.exists()


def test_symbol_check_passes_on_the_float_build(gen_c, firmware):
    obj = target.compile_object(gen_c / "piezo_ctrl_f32.c", gen_c.parent / "sym_ok", [gen_c])
    assert target_report.double_symbols(obj, firmware) == ([], [])


def test_symbol_check_fails_on_a_double_promoting_build(gen_c, tmp_path):
    """A generator regression that calls double libm (tanh, fmax) from the float
    kernel, built with warnings muted: the check must flag object and ELF."""
    from piezoctl.codegen import cgen_f32

    src = (gen_c / "piezo_ctrl_f32.c").read_text()
    call = f"={cgen_f32.TANHF_NAME}("  # a kernel statement r<k>=piezo_ctrl_tanhf(...)
    assert call in src
    sloppy = tmp_path / "piezo_ctrl_f32.c"
    sloppy.write_text(src.replace(call, "=tanh(", 1).replace(call, "=(float)fmax(0.5,", 1))
    obj = target.compile_object(sloppy, tmp_path / "obj", [gen_c], ("-w",))
    plant = target.compile_object(gen_c / "piezo_plant_f32.c", tmp_path / "obj", [gen_c])
    main = target.compile_object(pil.PIL_MAIN, tmp_path / "obj", [gen_c])
    elf = target.link_firmware([obj, plant, main], tmp_path / "fw" / "sloppy.elf", [gen_c])
    in_obj, in_elf = target_report.double_symbols(obj, elf)
    assert {"tanh", "fmax", "__aeabi_f2d", "__aeabi_d2f"} <= set(in_obj)
    assert "tanh" in in_elf and any(s.startswith("__aeabi_d") for s in in_elf)


# ---------------------------------------------------------------- on target


@pytest.fixture(scope="module")
def replay(setup, firmware):
    vec = pil.replay_vectors(setup, N_REPLAY)
    rows = pil._qemu_rows(firmware, pil.replay_input(setup, vec), len(vec.x), timeout=120)
    return vec, rows


def _check_replay(res: pil.ReplayResult):
    """Agreement that means something: every vector agrees; >= 95 % on the model's own
    branch; every operating point (trajectory, random) there; each vector answered on a
    flipped branch sits on a named surface whose flip moves a compared output."""
    print(f"\nreplay: {res.passed}/{res.n} agree, {res.main_branch} on the model branch, {res.flipped} flipped, "
          f"{res.strict} far from every surface, {res.flips} near one, {res.consequential} near a consequential "
          f"one; max strict |dev|/tol {res.max_rel_of_tol:.3f}; operating {res.operating}; flipped {res.flipped_at}")
    assert res.ok, res.failures
    assert res.main_branch >= 0.95 * res.n, (res.main_branch, res.n)
    assert res.operating["n"] > res.n // 2 and res.operating["main_branch"] == res.operating["n"], res.operating
    assert len(res.flipped_at) == res.flipped
    consequential = {r.name for r in res.surfaces if r.consequential}
    for i, names in res.flipped_at.items():
        assert names and set(names) <= consequential, (i, names)
    assert res.max_rel_of_tol <= 1.0


def test_replay_agrees_with_model(setup, replay):
    vec, rows = replay
    res = pil.compare_replay(setup, vec, rows)
    _check_replay(res)
    # not vacuous: far from every switching surface (strict), or within the
    # tolerance on the model's own branch. Accumulator transfer tests
    # (|res| > 2^-12|hi|) make many vectors "near" although hi + res, the value
    # compared, is continuous across them: no flip of theirs moves a compared output.
    assert res.strict >= 150, res.strict
    transfer = [r for r in res.surfaces if r.name.startswith("accumulator transfer")]
    assert transfer and all(r.consequential == 0 for r in transfer if r.name.endswith("(W_hat)"))


@pytest.mark.parametrize("name", ["mcu-20khz", "paper-20khz",   # the paper and the sampled formulation
                                  *[pytest.param(n, marks=pytest.mark.slow)
                                    for n in ("paper-10khz", "actuator-150V-10khz", "actuator-150V-20khz")]])
def test_replay_at_the_mcu_rate_agrees_on_the_model_branch(tmp_path, name):
    """The same replay at the MCU rates (Ts = 50 or 100 us): the goal is >= 95 % on the model's
    branch, every flip explained by its surface."""
    target.require_toolchain()
    path = Path(__file__).resolve().parents[1] / "configs" / f"{name}.toml"
    if not path.exists():
        pytest.skip(f"{path.name} is not in this tree")
    cfg = piezoctl.load_config(str(path))
    S = pil.setup(cfg)
    elf = pil.build_pil_firmware(pil.render_c(cfg, tmp_path / "gen"), tmp_path / "build")
    vec = pil.replay_vectors(S, N_REPLAY)
    res = pil.compare_replay(S, vec, pil._qemu_rows(elf, pil.replay_input(S, vec), len(vec.x), timeout=120))
    _check_replay(res)


def test_surfaces_name_every_comparison_of_the_tape(setup):
    """Every comparison of the controller tape is named by what it tests; one accumulator
    transfer per split state component (symbolic.projection.accumulate)."""
    names = pil.surface_names(setup)
    f = setup.ctrl
    n_cmp = sum(1 for k in range(f.n_instructions())
                if f.instruction_id(k) in (ca.OP_LE, ca.OP_LT, ca.OP_EQ, ca.OP_NE))
    assert len(names) == n_cmp
    generic = [n for n in names.values() if n.startswith(("comparison of", "threshold", "sign test (other)"))]
    assert not generic, generic
    L = setup.M.layouts["x_ctrl"]
    n_split = sum(size for name, size in L.fields if name.endswith("_res"))
    assert sum(n.startswith("accumulator transfer") for n in names.values()) == n_split
    for surface in ("hysteresis band v = +-v_s", "sign of v'_nn (direction-reversal unit phi_0)",
                    "projection bound (theta_p_hat)", "amplifier limit (level v_min/v_max or rate dv_max*Ts)"):
        assert surface in names.values(), surface


def test_replay_check_detects_a_one_ulp_corruption(setup, replay):
    """v one float32 step outside its bound in one strictly compared vector: it must fail."""
    vec, rows = replay
    B = pil.f32_bound(setup.ctrl, [vec.x, vec.meas, vec.ref, np.tile(setup.p_ctrl, (len(vec.x), 1))],
                      pil.TANH_F32_ULP)
    nx = setup.M.layouts["x_ctrl"].size
    i = int(np.flatnonzero(~B.near)[0])
    bad = rows.copy()
    # the first float32 above the bound's upper end
    up = np.float32(B.values[1][i, 0] + B.errors[1][i, 0])
    while float(up) <= B.values[1][i, 0] + B.errors[1][i, 0]:
        up = np.nextafter(up, np.float32(np.inf))
    bad[i, 1 + nx] = float(up)
    res = pil.compare_replay(setup, vec, bad)
    assert res.passed == res.n - 1 and res.failures[0][0] == i


@pytest.fixture(scope="module")
def loop(setup, firmware):
    return pil.run_loop(setup, firmware, pil.MIN_LOOP_SAMPLES)


def test_closed_loop_on_target_every_step_is_the_model_map(loop):
    print(f"\nclosed loop on target: {loop}")
    assert loop.n >= 10_000
    assert loop.status_ok
    assert loop.shadow_passed == loop.n
    assert loop.shadow_max_ratio <= 1.0


def test_closed_loop_trajectory_within_propagated_float32_bound(loop):
    """y and v of the target loop stay within the first-order propagated
    float32 bound of the model's sampled loop (pil.loop_bound)."""
    assert np.isfinite(loop.max_bound_y) and np.isfinite(loop.max_bound_v)
    assert loop.ratio_y <= 1.0
    assert loop.ratio_v <= 1.0


MCU_RATE_CONFIGS = ["mcu-20khz", "paper-10khz", "paper-20khz", "actuator-150V-10khz", "actuator-150V-20khz"]


@pytest.mark.slow
@pytest.mark.parametrize("name", MCU_RATE_CONFIGS)
def test_closed_loop_at_the_mcu_rate_every_step_is_the_model_map(tmp_path, name):
    """10 000 on-target steps of each MCU-rate config against the model's one-step map. A step
    near several surfaces at once (theta_p_hat components on their box bounds with rates within
    rounding of 0) is answered on a joint flip; without it paper-10khz fails step 8760 and
    actuator-150V-20khz step 5027."""
    target.require_toolchain()
    path = Path(__file__).resolve().parents[1] / "configs" / f"{name}.toml"
    cfg = piezoctl.load_config(str(path))
    S = pil.setup(cfg)
    elf = pil.build_pil_firmware(pil.render_c(cfg, tmp_path / "gen"), tmp_path / "build")
    loop = pil.run_loop(S, elf, pil.MIN_LOOP_SAMPLES)
    print(f"\n{name}: {loop.shadow_passed}/{loop.n} steps, max strict |dev|/tol {loop.shadow_max_ratio:.3f}, "
          f"flipped {[(r.name, r.flipped, r.joint) for r in loop.shadow_surfaces if r.flipped]}")
    assert loop.status_ok and loop.shadow_passed == loop.n and loop.shadow_max_ratio <= 1.0


def test_newlib_exp_on_target_is_within_the_libm_bound():
    """newlib's expf/expm1f on the M4F (the plant step's, and init's parameter-only exp) at the
    arguments a sampled config's tapes evaluate (+-2 ulp) and a sample of each binade of that
    range, against newlib's double exp on the target: within f32_bound.LIBM_ULP. A correctly
    rounded result is off by up to 0.5 ulp, so a maximum below 0.25 would mean the harness
    measures nothing (bench/libm_target.py has the full-size run)."""
    import importlib.util

    target.require_toolchain()
    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("libm_target", root / "bench" / "libm_target.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    res = bench.measure(piezoctl.load_config(str(root / "configs" / "paper-20khz.toml")), 300, 128)
    worst = {k: v for k, v in res.items() if isinstance(k, tuple)}
    print(f"\nnewlib on target, float32 ulp: {worst}")
    assert all(0.25 < ulp <= pil.LIBM_ULP for ulp, _ in worst.values()), worst


# ---------------------------------------------------------------- commands


def test_pil_rejects_bad_vector_count():
    from piezoctl.codegen.target import cli as target_cli

    with pytest.raises(ConfigError, match="--vectors"):
        target_cli.cmd_pil(argparse.Namespace(config=None, vectors=0))


def test_report_writes_md_and_json(tmp_path, gen_c):
    from piezoctl.codegen.target import cli as target_cli

    rc = target_cli.cmd_report(argparse.Namespace(target="cortex-m4f", out=str(tmp_path)))
    doc = json.loads((tmp_path / "target.json").read_text())
    md = (tmp_path / "target.md").read_text()
    assert rc == 0 and doc["double_free"]
    obj = doc["controller_object"]
    # flash is the controller object's code and constants plus the libm it pulls in
    assert doc["flash_bytes"] == obj[".text"] + obj[".rodata"] + obj[".data"] + sum(doc["libm"].values())
    assert obj[".text"] <= doc["firmware"][".text"] and obj[".bss"] == 0   # no mutable globals
    # the stack is the worst path from the step, within the goal
    assert doc["stack_path"][0] == "piezo_ctrl_step_f32" and doc["stack_unknown"] == []
    assert 0 < doc["stack_bytes"] <= target_report.GOALS["stack_bytes"]
    assert doc["goals"]["flash <= 8 KB (controller + libm)"] == (doc["flash_bytes"] <= 8 * 1024)
    assert all(c >= n for c, n in zip(doc["cycles"], doc["instructions"]))   # at least 1 cycle each
    # the controller calls no library function (own tanh, inline min/max, no memcpy/memset)
    assert doc["libm"] == {} and doc["external_symbols"] == []
    assert len(doc["instructions"]) == target_report.N_COUNT_VECTORS
    assert "assumed CPI" in md and "kHz" in md and doc["cpi"] >= 1.0
    # cycles by code placement: each the static bound plus the exception entry and exit, never
    # below the zero-wait bound; the SRAM goal decided on the documented build's figure
    from piezoctl.codegen.target import memory

    assert set(doc["placements"]) == {m.name for m in memory.PLACEMENTS}
    for p in doc["placements"].values():
        assert p["per_step"] == p["static_upper"] + memory.EXCEPTION_CYCLES >= doc["static_cycles"]
        assert p["static_upper"] >= p["traced_upper_max"]
    sram = doc["variants"][doc["sram_build"]]["placements"]["sram"]
    assert doc["sram_cycles"] == max(sram["per_step"], sram["traced_upper_max"] + memory.EXCEPTION_CYCLES)
    goal = next(k for k in doc["goals"] if k.startswith(f"<= {target_report.SRAM_GOAL_CYCLES} cycles"))
    assert doc["goals"][goal] == (doc["sram_cycles"] <= target_report.SRAM_GOAL_CYCLES)
    assert doc["placements"]["flash"]["per_step"] > doc["placements"]["sram"]["per_step"]
    assert not list(tmp_path.glob(".*tmp*"))  # atomic writes leave no temp file
