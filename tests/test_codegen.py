"""piezoctl generate: determinism, --check, stamps, C hygiene (warnings, libm, globals), loaders."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import piezoctl
from piezoctl.cli import main
from piezoctl.codegen import cgen_f32, host, loader
from piezoctl.codegen import generate as g
from piezoctl.config import config_hash

import _fp_harness

REPO = Path(__file__).resolve().parents[1]
DOUBLE_LIBM = set(cgen_f32.LIBM_F32)  # exp, tanh, fabs, fmin, ... (double names)


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    out = tmp_path_factory.mktemp("g") / "generated"
    assert main(["generate", "--out", str(out)]) == 0
    return out


def need(tool):
    if not host.have(tool):
        pytest.skip(f"{tool} not on PATH (Debian package: {'cppcheck' if tool == 'cppcheck' else tool})")


def test_deterministic_and_check(tree, tmp_path, capsys):
    again = tmp_path / "again"
    assert main(["generate", "--out", str(again)]) == 0
    assert g.existing_tree(tree) == g.existing_tree(again)
    assert main(["generate", "--check", "--out", str(tree)]) == 0  # its wall time: bench/run.py (per stage)
    (again / "c" / "piezo_ctrl_f32.c").write_text("stale\n")
    (again / "extra.txt").write_text("x\n")
    capsys.readouterr()
    assert main(["generate", "--check", "--out", str(again)]) == 1
    err = capsys.readouterr().err
    assert "c/piezo_ctrl_f32.c (differs)" in err and "extra.txt (not generated)" in err


def test_check_ignores_only_the_byte_code_cache(tree, tmp_path, capsys):
    """An installed tree has python/__pycache__ (pip compiles piezo_model.py): not a stale
    file. A stray file anywhere else still is."""
    import shutil
    inst = tmp_path / "installed"
    shutil.copytree(tree, inst)
    (inst / "python" / "__pycache__").mkdir()
    (inst / "python" / "__pycache__" / "piezo_model.cpython-311.pyc").write_bytes(b"\0")
    assert main(["generate", "--check", "--out", str(inst)]) == 0
    (inst / "python" / "piezo_model.pyc").write_bytes(b"\0")
    capsys.readouterr()
    assert main(["generate", "--check", "--out", str(inst)]) == 1
    assert "python/piezo_model.pyc (not generated)" in capsys.readouterr().err


def test_committed_tree_is_current():
    """CI: generated/ in the repo must equal what the generator writes now."""
    if not (REPO / "generated" / "c").is_dir():
        pytest.skip("generated/ has not been generated in this checkout yet")
    assert main(["generate", "--check", "--out", str(REPO / "generated")]) == 0


def test_stamps(tree):
    cfg = piezoctl.load_config()
    want = g.stamp(cfg)
    assert config_hash(cfg) in want and ca.__version__ in want and piezoctl.__version__ in want
    for p in tree.rglob("*"):
        if p.is_file():
            text = p.read_text(encoding="utf-8")
            assert want in text, f"{p.name} lacks the stamp"
            assert not re.search(r"20\d\d-\d\d-\d\d", text), f"{p.name} stamps a date"


def test_bad_config_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(piezoctl.config.dump_toml(piezoctl.load_config()).replace("k_pd = 50.0", "k_pd = -1.0"))
    out = tmp_path / "out"
    assert main(["generate", "--config", str(bad), "--out", str(out)]) == 2
    assert "gains.k_pd" in capsys.readouterr().err
    assert not out.exists()


def test_precision_float_only(tmp_path):
    out = tmp_path / "f"
    assert main(["generate", "--precision", "float", "--out", str(out)]) == 0
    assert (out / "c" / "piezo_ctrl_f32.c").exists() and not (out / "c" / "piezo_ctrl_f64.c").exists()
    assert "#define PIEZO_CTRL_HAVE_F64 0" in (out / "c" / "piezo_ctrl.h").read_text()


def test_float_source_audit(tree):
    """Every literal carries f, only float libm names are called, casadi_int is int."""
    for name in ("piezo_ctrl_f32.c", "piezo_plant_f32.c"):
        text = (tree / "c" / name).read_text()
        cgen_f32.audit_float32(text)
        assert not (set(cgen_f32.libm_calls(text)) & DOUBLE_LIBM)
        assert "#define casadi_int int" in text
        assert "ffast-math" not in text or "Never" in text


@pytest.mark.parametrize("prec", ["float", "double"])
def test_strict_build_and_symbols(tree, tmp_path, prec):
    need(host.CC)
    sfx = host.SFX[prec]
    for stem in ("piezo_ctrl", "piezo_plant"):
        src = tree / "c" / f"{stem}_{sfx}.c"
        obj = tmp_path / f"{stem}.o"
        # only -I generated/c: each file compiles on its own
        host.run([host.CC, *host.warning_flags(prec), "-O2", f"-I{tree / 'c'}", "-c", src, "-o", obj],
                 f"compile {src.name}")
        syms = subprocess.run(["nm", str(obj)], capture_output=True, text=True, check=True).stdout
        mutable = [ln for ln in syms.splitlines() if re.match(r"\S*\s+[BbDdCcGgSs] ", ln)]
        assert not mutable, f"mutable globals in {src.name}: {mutable}"
        undef = set(subprocess.run(["nm", "-u", str(obj)], capture_output=True, text=True,
                                   check=True).stdout.split()) - {"U"}
        if prec == "float":
            assert not (undef & DOUBLE_LIBM), f"{src.name} calls double libm: {undef & DOUBLE_LIBM}"


def test_cxx_header(tree):
    need("g++")
    host.run(["g++", "-std=c++11", "-Wall", "-Wextra", "-Werror", "-x", "c++", "-fsyntax-only",
              f"-I{tree / 'c'}", tree / "c" / "piezo_ctrl.h"], "g++ header")


@pytest.mark.slow  # minutes: cppcheck's value flow over the long straight-line kernels; .ci/run runs -m slow
def test_cppcheck(tree):
    need("cppcheck")
    # one preprocessor configuration (the plain C build; the only #ifdef is the
    # extern "C" guard) and both cores: the generated kernels are long straight-line
    # functions and cppcheck's value flow over every configuration takes minutes.
    proc = subprocess.run(["cppcheck", "--enable=warning,portability", "--error-exitcode=1", "-q",
                           "--max-configs=1", "-j", "2", f"-I{tree / 'c'}", str(tree / "c")],
                          capture_output=True, text=True)
    assert proc.returncode == 0 and not proc.stderr.strip(), proc.stderr


def test_python_model_loads_without_symbolic(tree):
    """The serialized functions equal the symbolic ones (run in a process that never imports symbolic/)."""
    code = ("import sys, json; sys.path.insert(0, sys.argv[1]); import piezo_model; m = piezo_model.load();"
            "r = m.functions['controller_step'](m.x0['x_ctrl'], [0.1, 0.2], [0.3, 0.1, 0.0], m.p_ctrl);"
            "print(json.dumps([float(v) for v in r[0].full().ravel()]));"
            "print('symbolic' in ' '.join(sys.modules))")
    out = subprocess.run([sys.executable, "-c", code, str(tree / "python")], capture_output=True, text=True,
                         check=True).stdout.split("\n")
    M = piezoctl.build_model(piezoctl.load_config())
    ref = np.array(M.functions["controller_step"](M.x0("x_ctrl"), [0.1, 0.2], [0.3, 0.1, 0.0], M.p_ctrl)[0]).ravel()
    np.testing.assert_array_equal(np.array(eval(out[0])), ref)
    assert out[1] == "False"


def test_loader_refuses_size_mismatch(tree):
    need(host.CC)
    lib64 = host.shared_lib(tree, "double")
    with pytest.raises(loader.LoaderError, match="casadi_real is 8 bytes, expected 4"):
        # the f64 library has no _f32 probe: rename-free check via a library built as double but read as float
        h = loader.HostLib.__new__(loader.HostLib)
        h.ct, h.np, _, h.sfx = loader._CT["double"]
        h.precision = "float"
        import ctypes
        h.lib = ctypes.CDLL(str(lib64))
        h._check_abi(4)
    with pytest.raises(loader.LoaderError, match="not exported"):
        loader.HostLib(lib64, "float", tree)  # f64 library opened as float: no _f32 probes


SAN_HARNESS = r"""
#include <math.h>
#include <stdio.h>
#include "piezo_ctrl.h"
#include "piezo_plant.h"
/* Closed loop of two instances per precision, error paths, under ASan/UBSan. */
static const double PP[PIEZO_PLANT_NP] = PLANT_P;
#define RUN(SFX, SFXU, REAL)                                                                 \
static int run_##SFX(void) {                                                           \
    piezo_ctrl_instance_##SFX A, B;                                                    \
    piezo_ctrl_params_##SFX P = PIEZO_CTRL_PARAMS_DEFAULT_##SFXU;                     \
    piezo_ctrl_out_##SFX o;                                                            \
    REAL xp[PIEZO_PLANT_NX] = {0, 0, 0}, xn[PIEZO_PLANT_NX], pp[PIEZO_PLANT_NP];       \
    REAL meas[2], ref[3], v0, nanv = (REAL)NAN;                                        \
    int i, k;                                                                          \
    for (i = 0; i < PIEZO_PLANT_NP; ++i) pp[i] = (REAL)PP[i];                          \
    if (piezo_ctrl_init_##SFX(&A, &P) || piezo_ctrl_init_##SFX(&B, &P)) return 1;       \
    for (k = 0; k < 3000; ++k) {                                                       \
        REAL t = (REAL)k * P.Ts;                                                       \
        ref[0] = (REAL)(3.0 * sin(0.6283185307179586 * (double)t));                    \
        ref[1] = (REAL)(1.884955592153876 * cos(0.6283185307179586 * (double)t));      \
        ref[2] = (REAL)(-1.1843525281307283 * sin(0.6283185307179586 * (double)t));    \
        meas[0] = xp[0]; meas[1] = xp[1];                                              \
        v0 = piezo_ctrl_state_##SFX(&A)[PIEZO_CTRL_X_v];                               \
        if (piezo_ctrl_step_##SFX(&A, meas, ref, &o) != PIEZO_CTRL_OK) return 2;        \
        if (piezo_ctrl_step_##SFX(&B, meas, ref, &o) != PIEZO_CTRL_OK) return 3;        \
        piezo_plant_step_##SFX(xp, v0, o.v, P.Ts, pp, xn);                             \
        for (i = 0; i < PIEZO_PLANT_NX; ++i) xp[i] = xn[i];                            \
    }                                                                                  \
    for (i = 0; i < PIEZO_CTRL_NX; ++i)                                                \
        if (!(piezo_ctrl_state_##SFX(&A)[i] >= piezo_ctrl_state_##SFX(&B)[i] &&        \
              piezo_ctrl_state_##SFX(&A)[i] <= piezo_ctrl_state_##SFX(&B)[i])) return 4; \
    meas[0] = nanv;                                                                    \
    if (piezo_ctrl_step_##SFX(&A, meas, ref, &o) != PIEZO_CTRL_ERR_NONFINITE_INPUT) return 5; \
    if (piezo_ctrl_step_##SFX(0, meas, ref, &o) != PIEZO_CTRL_ERR_NULL) return 6;       \
    P.Ts = (REAL)1.0;                                                                  \
    if (piezo_ctrl_init_##SFX(&A, &P) != PIEZO_CTRL_ERR_PARAM_TS) return 7;            \
    if (piezo_ctrl_reset_##SFX(&B) != PIEZO_CTRL_OK) return 8;                         \
    return 0;                                                                          \
}
RUN(f32, F32, float)
RUN(f64, F64, double)
int main(void) { int a = run_f32(), b = run_f64(); printf("%d %d\n", a, b); return a || b; }
"""


def test_sanitizers(tree, tmp_path):
    need(host.CC)
    M = piezoctl.build_model(piezoctl.load_config())
    src = tmp_path / "san.c"
    src.write_text(SAN_HARNESS.replace("PLANT_P", "{" + ", ".join(repr(float(v)) for v in M.p_plant) + "}"))
    c = tree / "c"
    exe = tmp_path / "san"
    srcs = [src] + [c / f"{s}_{p}.c" for s in ("piezo_ctrl", "piezo_plant") for p in ("f32", "f64")]
    host.run([host.CC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-O1", *host.SANITIZE, f"-I{c}",
              *srcs, "-o", exe, "-lm"], "sanitizer build")
    env = dict(os.environ, ASAN_OPTIONS="detect_leaks=1:abort_on_error=1", UBSAN_OPTIONS="halt_on_error=1")
    proc = subprocess.run([str(exe)], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "0 0", proc.stdout + proc.stderr
    assert "runtime error" not in proc.stderr and "ERROR: AddressSanitizer" not in proc.stderr


# ------------------------------------------------------------------ the generated float32 tanh
#
# codegen/cgen_f32.py TANHF_C is what the f32 kernel calls for every tape tanh; its
# error bound (codegen/f32_bound.py TANH_F32_ULP, TANH_F32_U) is what the float tolerances
# use. These tests measure it against glibc's double tanh (<= 1 double ulp, i.e.
# ~2^-29 float32 ulp): every positive float32 in the slow profile, every float32 of
# the non-trivial branches (2^-13 <= |x| < 16) plus random bit patterns and the
# special values in the default profile. Odd by construction: checked, then only
# positive x are enumerated.
TANH_HARNESS = r"""
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
@TANHF@
static float f_of(uint32_t b) { float x; memcpy(&x, &b, 4); return x; }
static uint32_t bits(float x) { uint32_t b; memcpy(&b, &x, 4); return b; }
static double maxulp, maxu; static float wulp, wu; static long bad_odd, bad_range, bad_mono;
static void one(float x) {
    float t = piezo_ctrl_tanhf(x), rf;
    double r = tanh((double)x), e = fabs((double)t - r), s;
    rf = (float)r;
    s = (double)nextafterf(rf, INFINITY) - (double)rf; /* np.spacing(float32(|r|)), r >= 0 */
    if (e / s > maxulp) { maxulp = e / s; wulp = x; }
    if (r > 0 && e / (r * 0x1p-24) > maxu) { maxu = e / (r * 0x1p-24); wu = x; }
    if (bits(piezo_ctrl_tanhf(-x)) != (bits(t) ^ 0x80000000u)) bad_odd++;
    if (!(t >= 0.0f && t <= 1.0f)) bad_range++;
}
int main(int argc, char **argv) {
    uint32_t lo, hi, b, s = 12345u; long n, i; float prev = 0.0f;
    if (argc == 4 && argv[1][0] == 'r') {          /* r LO HI: every bit pattern in [LO, HI) */
        sscanf(argv[2], "%x", &lo); sscanf(argv[3], "%x", &hi);
        for (b = lo; b < hi; ++b) {
            float x = f_of(b), t = piezo_ctrl_tanhf(x);
            one(x);
            if (t < prev) bad_mono++;
            prev = t;
        }
    } else if (argc == 3 && argv[1][0] == 's') {   /* s N: N random positive finite floats */
        sscanf(argv[2], "%ld", &n);
        for (i = 0; i < n; ++i) {
            s ^= s << 13; s ^= s >> 17; s ^= s << 5;
            b = s & 0x7fffffffu;
            if (b < 0x7f800000u) one(f_of(b));
        }
    } else return 2;
    printf("%.6f %a %.6f %a %ld %ld %ld\n", maxulp, (double)wulp, maxu, (double)wu, bad_odd, bad_range, bad_mono);
    return 0;
}
"""


@pytest.fixture(scope="module")
def tanh_exe(tmp_path_factory):
    need(host.CC)
    return _fp_harness.build(TANH_HARNESS.replace("@TANHF@", cgen_f32.TANHF_C), tmp_path_factory.mktemp("tanh"),
                             "tanh_check")


def _tanh_runs(exe, argsets):
    return _fp_harness.runs(exe, argsets, timeout=600)


def _assert_within_bound(rows):
    from piezoctl.codegen.target import pil

    ulp = max(r[0] for r in rows)
    u = max(r[2] for r in rows)
    print(f"\npiezo_ctrl_tanhf: max {ulp:.4f} ulp, {u:.4f} u (bounds {pil.TANH_F32_ULP}, {pil.TANH_F32_U})")
    assert ulp <= pil.TANH_F32_ULP and u <= pil.TANH_F32_U
    assert all(r[4:] == (0, 0, 0) for r in rows), rows  # odd, in [-1, 1], monotone
    return ulp, u


def test_generated_tanhf_is_in_the_float_kernel(tree):
    text = (tree / "c" / "piezo_ctrl_f32.c").read_text()
    assert cgen_f32.TANHF_C in text  # the function measured below, verbatim
    # every tape tanh (13): the 3 jump points' flat, the sigmoid units' in the first loop
    # (codegen/tape_loops.py reductions: 2 trips of 5), plus the definition
    looped = text.split("/* loop bound: 2 trips")[1].split("\n  }\n")[0].count(f"{cgen_f32.TANHF_NAME}(")
    assert looped == 5 and text.count(f"{cgen_f32.TANHF_NAME}(") == 1 + 3 + looped and 3 + 2 * looped == 13
    assert "tanhf(" not in text.replace(f"{cgen_f32.TANHF_NAME}(", "")
    f64 = (tree / "c" / "piezo_ctrl_f64.c").read_text()
    assert f"{cgen_f32.TANHF_NAME}(" not in f64 and f64.count("=tanh(") == 3 + looped  # f64 keeps libm tanh


def test_generated_tanhf_special_values(tanh_exe, tmp_path):
    src = tmp_path / "sp.c"
    src.write_text("#include <math.h>\n#include <float.h>\n#include <stdio.h>\n" + cgen_f32.TANHF_C + r"""
int main(void) {
    const float xs[] = {0.0f, -0.0f, 1e-45f, -1e-45f, 1e-38f, 2.44140625e-4f, 0.7f, 0.75f, 9.1f, 16.0f,
                        -16.0f, 20.0f, FLT_MAX, -FLT_MAX, INFINITY, -INFINITY};
    unsigned i;
    for (i = 0; i < sizeof xs / sizeof xs[0]; ++i) printf("%a %a\n", (double)xs[i], (double)piezo_ctrl_tanhf(xs[i]));
    printf("nan %d\n", isnan(piezo_ctrl_tanhf(NAN)) ? 1 : 0);
    return 0;
}
""")
    exe = tmp_path / "sp"
    host.run([host.CC, "-std=c99", "-O2", "-Wall", "-Werror", src, "-o", exe, "-lm"], "tanh specials")
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.splitlines()
    for ln in out[:-1]:
        x, t = (float.fromhex(v) for v in ln.split())
        if abs(x) <= 2.0 ** -12:
            assert t == x and np.signbit(t) == np.signbit(x)  # +-0 keep their sign, tiny x -> x
        elif abs(x) >= 9.1:
            assert t == np.sign(x)  # saturated, +-Inf included
    assert out[-1] == "nan 1"


def test_generated_tanhf_error_bound_sampled(tanh_exe):
    """Default profile: every float32 with 2^-13 <= x < 16 (all non-trivial branches,
    1.4e8 values) and 4e6 random positive bit patterns; 2 processes."""
    _assert_within_bound(_tanh_runs(tanh_exe, [("r", "39000000", "3d000000"), ("r", "3d000000", "41800000"),
                                               ("s", "4000000")]))


@pytest.mark.slow  # ~35 s of CPU: every positive float32
def test_generated_tanhf_error_bound_exhaustive(tanh_exe):
    """The measurement behind pil.TANH_F32_ULP / TANH_F32_U: all 2^31 - 2^23 positive
    finite float32 (and, by the oddness check, their negatives)."""
    ulp, u = _assert_within_bound(_tanh_runs(tanh_exe, [("r", "00000001", "3f000000"),
                                                         ("r", "3f000000", "7f800000")]))
    assert ulp > 1.0  # the constants are this measurement, rounded up: not loose


@pytest.mark.parametrize("prec", ["float", "double"])
def test_step_rejects_exactly_the_nonfinite_inputs(tree, prec):
    """The step tests its five inputs at once (a product from 0): NaN, +Inf or -Inf in any one
    position is rejected with the instance byte for byte unchanged; the extreme finite values
    (+-max, +-0, the smallest subnormal) in every position pass that test."""
    need(host.CC)
    lib, new = loader.open_host(tree, prec)
    M = piezoctl.build_model(piezoctl.load_config())
    S = new()
    assert S.init(lib.params(M.p_ctrl, M.x0("x_ctrl"))) == lib.status["PIEZO_CTRL_OK"]
    bad_input = lib.status["PIEZO_CTRL_ERR_NONFINITE_INPUT"]
    info = np.finfo(lib.np)
    for pos in range(5):
        for v in (np.nan, np.inf, -np.inf):
            x = np.zeros(5)
            x[pos] = v
            before = S.raw()
            assert S.step(x[:2], x[2:])[0] == bad_input and S.raw() == before
        for v in (info.max, -info.max, 0.0, -0.0, info.smallest_subnormal):
            x = np.full(5, 1e-3)
            x[pos] = v
            assert S.step(x[:2], x[2:])[0] != bad_input
            assert S.reset() == lib.status["PIEZO_CTRL_OK"]


@pytest.mark.parametrize("prec", ["float", "double"])
def test_reset_and_set_state_buffers(tree, prec):
    """reset selects the initial state (no copy; steps never write it), set_state loads
    through the scratch buffer (all-or-nothing), both across many steps."""
    need(host.CC)
    lib, new = loader.open_host(tree, prec)
    M = piezoctl.build_model(piezoctl.load_config())
    S = new()
    ok = lib.status["PIEZO_CTRL_OK"]
    assert S.init(lib.params(M.p_ctrl, M.x0("x_ctrl"))) == ok
    x0 = S.state()
    np.testing.assert_array_equal(x0, np.asarray(M.x0("x_ctrl"), dtype=lib.np))
    for k in range(5):
        assert S.step([0.1 * k, 0.0], [0.2, 0.1, 0.0])[0] == ok
    x5 = S.state()
    assert not np.array_equal(x5, x0)
    assert S.reset() == ok
    np.testing.assert_array_equal(S.state(), x0)  # the initial state survived five steps
    bad = x5.copy()
    bad[-3] = np.nan
    assert S.set_state(bad) == lib.status["PIEZO_CTRL_ERR_NONFINITE_INPUT"]
    np.testing.assert_array_equal(S.state(), x0)  # unchanged, although the scratch was written
    assert S.set_state(x5) == ok
    np.testing.assert_array_equal(S.state(), x5)
    rc1, o1 = S.step([0.3, 0.0], [0.2, 0.1, 0.0])
    assert S.set_state(x5) == ok and S.reset() == ok and S.set_state(x5) == ok
    rc2, o2 = S.step([0.3, 0.0], [0.2, 0.1, 0.0])
    assert rc1 == rc2 == ok and o1.v == o2.v
    assert S.reset() == ok
    np.testing.assert_array_equal(S.state(), x0)


def test_controller_objects_need_no_library_function(tree):
    """No memcpy/memset (early-exit copy loops, reset by buffer selection), no fminf/fmaxf
    (inline selects) and, in the float build, no tanhf: nm -u of the host objects is empty
    apart from libm's tanh in the double build."""
    need(host.CC)
    for prec, allowed in (("float", set()), ("double", {"tanh"})):
        obj = host.compile_object(tree / "c" / f"piezo_ctrl_{host.SFX[prec]}.c", prec, "-O2")
        undef = set(subprocess.run(["nm", "-u", str(obj)], capture_output=True, text=True,
                                   check=True).stdout.split()) - {"U"}
        assert undef <= allowed, (prec, undef)
