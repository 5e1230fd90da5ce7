"""On-target proof of the Cortex-M4F infrastructure (codegen.target.build).

A stand-in C step function (expf, tanhf, fabsf) plays the part of the future
generated controller: it must cross-compile warning-free under the strict
flags, need no double-precision symbol, link, run on QEMU mps2-an386 with hex
vectors in and out, and agree with numpy float32.
"""

from __future__ import annotations

import numpy as np
import pytest

from piezoctl.codegen.target import build as target

STEP_C = r"""
#include <math.h>
#include "demo_step.h"

float demo_step(const float *x, float *y)
{
    y[0] = expf(-fabsf(x[0])) * 0.5f;
    y[1] = tanhf(x[1] * x[2]);
    return y[0] + y[1];
}
"""

STEP_H = r"""
#ifndef DEMO_STEP_H
#define DEMO_STEP_H
float demo_step(const float *x, float *y);
#endif
"""

# Reads one 3-float vector per line until EOF, answers y0 y1 return; the exit
# code 40 + (vectors processed) proves exit codes come back through QEMU.
MAIN_C = r"""
#include <stdio.h>
#include "demo_step.h"
#include "harness_io.h"

int main(void)
{
    float x[3];
    float out[3];
    int lines = 0;

    while (hio_read_f32_line(stdin, x, 3u) == 3) {
        out[2] = demo_step(x, out);
        if (hio_write_f32_line(stdout, out, 3u) != 0) {
            return 2;
        }
        ++lines;
    }
    return 40 + lines;
}
"""

# Cross-check for instruction counting: with -icount shift=0 every guest
# instruction takes 1 ns of virtual time and SysTick on the CPU clock
# (25 MHz on mps2) ticks once per 40 instructions.
SYSTICK_MAIN_C = r"""
#include <stdint.h>
#include <stdio.h>
#include "demo_step.h"
#include "harness_io.h"

#define SYST_CSR (*(volatile uint32_t *)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t *)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t *)0xE000E018u)
#define CALLS 1000

int main(void)
{
    float x[3] = {1.0f, 0.5f, 2.0f};
    float y[3];
    uint32_t t[2];
    int i;

    SYST_RVR = 0x00FFFFFFu;
    SYST_CVR = 0u;
    SYST_CSR = 5u; /* enable, processor clock, no interrupt */
    while (SYST_CVR == 0u) {
    }
    t[0] = SYST_CVR;
    for (i = 0; i < CALLS; ++i) {
        y[2] = demo_step(x, y);
        __asm volatile("" ::: "memory");
    }
    t[1] = SYST_CVR;
    return hio_write_u32_line(stdout, t, 2u) == 0 ? 0 : 1;
}
"""

# Same as STEP_C but sloppy: a double libm call and a double literal.  (Not
# `1.0 * x`: gcc proves that exact and folds the double away.)
DOUBLE_STEP_C = r"""
#include <math.h>
#include "demo_step.h"

float demo_step(const float *x, float *y)
{
    y[0] = (float)exp(-fabsf(x[0])) * 0.5f;
    y[1] = (float)(2.1 * x[1]) * x[2];
    return y[0] + y[1];
}
"""


@pytest.fixture(scope="module")
def toolchain():
    target.require_toolchain()


@pytest.fixture(scope="module")
def src_dir(tmp_path_factory, toolchain):
    d = tmp_path_factory.mktemp("demo_src")
    for name, text in {
        "demo_step.c": STEP_C,
        "demo_step.h": STEP_H,
        "main.c": MAIN_C,
        "systick_main.c": SYSTICK_MAIN_C,
        "double_step.c": DOUBLE_STEP_C,
    }.items():
        (d / name).write_text(text)
    return d


@pytest.fixture(scope="module")
def step_obj(src_dir):
    return target.compile_object(src_dir / "demo_step.c", src_dir / "obj", [src_dir])


@pytest.fixture(scope="module")
def firmware(src_dir, step_obj):
    main_obj = target.compile_object(src_dir / "main.c", src_dir / "obj", [src_dir])
    return target.link_firmware([step_obj, main_obj], src_dir / "fw" / "demo.elf", [src_dir])


def _inputs(n: int = 200, seed: int = 7) -> np.ndarray:
    """Random float32 vectors plus edge cases (signed zeros, tiny, large)."""
    rng = np.random.default_rng(seed)
    x = np.empty((n, 3), dtype=np.float32)
    x[:, 0] = rng.uniform(-20.0, 20.0, n)
    x[:, 1:] = rng.uniform(-3.0, 3.0, (n, 2))
    edges = np.array(
        [[0.0, 0.0, 0.0], [-0.0, -0.0, 1.0], [1e-30, 1e-20, 1e-20], [80.0, 10.0, 10.0], [-80.0, -10.0, 10.0]],
        dtype=np.float32,
    )
    return np.vstack([edges, x])


def _reference(x: np.ndarray) -> np.ndarray:
    """numpy float32 mirror of demo_step, operation by operation."""
    x = x.astype(np.float32)
    y0 = np.exp(-np.abs(x[:, 0])) * np.float32(0.5)
    y1 = np.tanh(x[:, 1] * x[:, 2])
    return np.stack([y0, y1, y0 + y1], axis=1).astype(np.float32)


# Tolerance, derived rather than guessed: newlib's expf/tanhf and numpy's
# float32 exp/tanh are each within 2 ulp of the exact result, so two of them
# differ by at most 4 ulp of the result; *0.5f, |x|, -x are exact and x1*x2
# is one IEEE rounding on both sides (identical).  The sum inherits both
# terms' tolerances plus half an ulp of its own rounding (taken as one ulp).
LIBM_ULP = 2.0


def _tolerance(ref: np.ndarray) -> np.ndarray:
    """Per-element absolute tolerance for _reference's three outputs."""
    ulp = np.spacing(np.abs(ref)).astype(np.float64)
    tol = np.empty_like(ulp)
    tol[:, 0] = 2 * LIBM_ULP * ulp[:, 0]
    tol[:, 1] = 2 * LIBM_ULP * ulp[:, 1]
    tol[:, 2] = tol[:, 0] + tol[:, 1] + ulp[:, 2]
    return tol


# ---------------------------------------------------------------- host only


def test_toolchain_status_reports_each_tool():
    status = target.toolchain_status()
    assert set(status) >= {"arm-none-eabi-gcc", "arm-none-eabi-size", "arm-none-eabi-nm", "qemu-system-arm"}
    assert all(isinstance(v, bool) for v in status.values())


def test_missing_tool_message_names_debian_package():
    status = {"arm-none-eabi-gcc": False, "qemu-system-arm": False, "newlib": False}
    msg = target.missing_tools_message(status)
    for pkg in ("gcc-arm-none-eabi", "qemu-system-arm", "libnewlib-arm-none-eabi"):
        assert pkg in msg


def test_flags_are_strict_single_precision():
    flags = target.M4F_FLAGS
    for flag in ("-mfpu=fpv4-sp-d16", "-mfloat-abi=hard", "-Wdouble-promotion", "-Werror", "-fstack-usage"):
        assert flag in flags
    assert "-ffast-math" not in flags
    assert "-fsingle-precision-constant" not in flags


def test_double_precision_classifier():
    flagged = ["exp", "tanh", "fabs", "sqrt", "pow", "__aeabi_dmul", "__aeabi_f2d", "__aeabi_d2f",
               "__aeabi_i2d", "__aeabi_dcmplt", "__adddf3", "__extendsfdf2", "__ieee754_exp"]
    clean = ["expf", "tanhf", "fabsf", "sqrtf", "powf", "__aeabi_fmul", "__aeabi_f2iz", "__aeabi_uidiv",
             "__ieee754_expf", "__kernel_sinf", "memcpy", "demo_step", "expm1f"]
    assert target.double_precision_symbols(flagged + clean) == sorted(flagged)


def test_stack_usage_from_su_and_callgraph(tmp_path):
    su = tmp_path / "a.su"
    su.write_text("a.c:1:6:root\t24\tstatic\na.c:9:13:helper\t40\tstatic\na.c:20:6:leaf\t8\tstatic\n")
    graph = {"root": {"helper", "leaf", "libfn"}, "helper": {"leaf"}}
    report = target.stack_usage_report([su], graph, root="root")
    assert report.total == 24 + 40 + 8
    assert report.path == ["root", "helper", "leaf"]
    assert report.unknown == ["libfn"]
    assert target.stack_usage([su], graph, root="root", extra_frames={"libfn": 100}) == 124
    with pytest.raises(ValueError, match="recursion"):
        target.stack_usage([su], {"root": {"helper"}, "helper": {"root"}}, root="root")


# ------------------------------------------------------------- cross build


def test_strict_compile_is_warning_free_and_single_precision(step_obj):
    # compile_object raises on any diagnostic, so reaching here means clean.
    assert step_obj.exists()
    undefined = target.undefined_symbols(step_obj)
    assert {"expf", "tanhf"} <= set(undefined)
    assert target.double_precision_symbols(undefined) == []


def test_double_promoting_variant_is_caught(src_dir):
    with pytest.raises(target.ToolchainError, match="double-promotion"):
        target.compile_object(src_dir / "double_step.c", src_dir / "obj_strict", [src_dir])
    # Even with warnings silenced, the symbol check catches it.
    obj = target.compile_object(src_dir / "double_step.c", src_dir / "obj_sloppy", [src_dir], extra_flags=("-w",))
    flagged = target.double_precision_symbols(target.undefined_symbols(obj))
    assert "exp" in flagged
    assert "__aeabi_f2d" in flagged
    assert any(s.startswith("__aeabi_dmul") for s in flagged)


def test_firmware_links_without_double_code(firmware):
    assert firmware.exists()
    symbols = target.defined_symbols(firmware)
    assert {"Reset_Handler", "vector_table", "demo_step", "expf", "tanhf"} <= set(symbols)
    assert target.double_precision_symbols(symbols) == []


def test_qemu_runs_vectors_and_matches_numpy(firmware):
    x = _inputs()
    rc, out = target.run_qemu(firmware, target.encode_f32_lines(x), timeout=60)
    got = target.decode_f32_lines(out)
    assert rc == (40 + len(x)) % 256
    assert got.shape == (len(x), 3)
    ref = _reference(x)
    err = np.abs(got.astype(np.float64) - ref.astype(np.float64))
    tol = _tolerance(ref)
    bad = np.argwhere(err > tol)
    assert bad.size == 0, f"first mismatches (row, col): {bad[:5].tolist()} got {got[tuple(bad[0])]}"


def test_firmware_exit_code_comes_back(firmware):
    rc, out = target.run_qemu(firmware, b"", timeout=30)
    assert (rc, out) == (40, b"")
    rc, _ = target.run_qemu(firmware, target.encode_f32_lines(_inputs(3)[:3]), timeout=30)
    assert rc == 43


def test_section_sizes_are_sane(step_obj, firmware):
    obj = target.section_sizes(step_obj)
    assert 16 <= obj[".text"] <= 512
    assert obj[".data"] == obj[".bss"] == 0
    elf = target.section_sizes(firmware)
    assert 1024 <= elf[".text"] <= 64 * 1024
    assert elf[".data"] < 4096 and elf[".bss"] < 64 * 1024
    libm = target.libm_functions_with_sizes(firmware, ["expf", "tanhf", "exp"])
    assert set(libm) == {"expf", "tanhf"}
    assert all(0 < size < 4096 for size in libm.values())


def test_stack_usage_is_parsed(step_obj, firmware):
    su = [step_obj.with_suffix(".su")]
    assert su[0].exists()
    own = target.stack_usage(su, callgraph={}, root="demo_step")
    assert 0 < own <= 64
    if target.supports_callgraph_info():
        report = target.stack_usage_report(su, root="demo_step")
        assert report.unknown == ["expf", "tanhf"]  # libm ships without .su
    full = target.stack_usage_report(su, root="demo_step", elf=firmware)
    assert full.unknown == [] or not target.supports_callgraph_info()
    assert own < full.total <= 512


def test_instruction_count_per_call(firmware):
    x = _inputs(4)[:4]
    counts = target.count_instructions_qemu(firmware, "demo_step", target.encode_f32_lines(x))
    assert len(counts) == len(x)
    assert all(15 < c < 2000 for c in counts)
    assert counts == target.count_instructions_qemu(firmware, "demo_step", target.encode_f32_lines(x))


def test_instruction_count_agrees_with_icount_systick(src_dir, step_obj):
    main_obj = target.compile_object(src_dir / "systick_main.c", src_dir / "obj", [src_dir])
    elf = target.link_firmware([step_obj, main_obj], src_dir / "fw_tick" / "tick.elf", [src_dir])
    rc, out = target.run_qemu(elf, timeout=60, extra_args=["-icount", "shift=0"])
    assert rc == 0
    t0, t1 = (int(tok, 16) for tok in out.split())
    per_call_from_ticks = (t0 - t1) * 40 / 1000  # SysTick counts down
    counts = target.count_instructions_qemu(elf, "demo_step", timeout=60)
    assert len(counts) == 1000 and len(set(counts)) == 1  # same input every call
    traced = counts[0]
    # the loop adds a few caller instructions (bl, vstr, counter, branch)
    assert traced <= per_call_from_ticks <= traced + 12


ECHO_MAIN_C = r"""
#include <stdint.h>
#include <stdio.h>
#include "harness_io.h"

int main(void)
{
    uint64_t w64[4];
    uint32_t w32[4];
    int n64 = hio_read_u64_line(stdin, w64, 4u);
    int n32 = hio_read_u32_line(stdin, w32, 4u);
    int bad = hio_read_u32_line(stdin, w32, 4u); /* overlong token -> -1 */

    if (n64 < 0 || n32 < 0) {
        return 3;
    }
    hio_write_u64_line(stdout, w64, (size_t)n64);
    hio_write_u32_line(stdout, w32, (size_t)n32);
    return bad == -1 ? 0 : 4;
}
"""


def test_harness_io_hex_words_round_trip(tmp_path, toolchain):
    src = tmp_path / "echo.c"
    src.write_text(ECHO_MAIN_C)
    elf = target.link_firmware([src], tmp_path / "echo.elf")
    stdin = b"0123456789ABCDEF 1 fffffffffffffffe\nDEADbeef 7 0\n123456789\n"
    rc, out = target.run_qemu(elf, stdin, timeout=30)
    assert rc == 0
    assert out == b"0123456789abcdef 0000000000000001 fffffffffffffffe\ndeadbeef 00000007 00000000\n"


# ------------------------------------------------------------- the generated float32 tanh on the core
#
# docs/performance.md and codegen/target/pil.py bound piezo_ctrl_tanhf by an exhaustive
# host measurement; that holds for the Cortex-M4F only if the target build rounds
# every operation as the host does (no contraction under -std=c99; VMLA/VMLS are
# the unfused, twice-rounded VFP multiply-accumulates). Checked here bit for bit.
TANH_WRAP_C = "#include <math.h>\n@TANHF@\nfloat tanh_under_test(float x);\n" \
              "float tanh_under_test(float x) { return piezo_ctrl_tanhf(x); }\n"

TANH_MAIN_C = r"""
#include <stdio.h>
#include "harness_io.h"
float tanh_under_test(float x);

int main(void)
{
    float x[16], y[16];
    int n, i;
    while ((n = hio_read_f32_line(stdin, x, 16u)) > 0) {
        for (i = 0; i < n; ++i) y[i] = tanh_under_test(x[i]);
        if (hio_write_f32_line(stdout, y, (size_t)n) != 0) return 2;
    }
    return 0;
}
"""

TANH_HOST_C = r"""
#include <math.h>
#include <stdio.h>
#include <string.h>
@TANHF@
int main(void) {
    unsigned b; float x, y;
    while (scanf("%x", &b) == 1) {
        memcpy(&x, &b, 4); y = piezo_ctrl_tanhf(x); memcpy(&b, &y, 4); printf("%08x\n", b);
    }
    return 0;
}
"""


def test_generated_tanhf_bit_identical_on_target(tmp_path, toolchain):
    from piezoctl.codegen import cgen_f32, host

    rng = np.random.default_rng(3)
    bits = np.concatenate([
        rng.integers(0x39000000, 0x41800000, 12000),           # 2^-13 <= |x| < 16: the polynomial branches
        rng.integers(0, 0x7F800000, 3000),                      # any finite magnitude
        np.array([0, 0x3F3FFFFF, 0x3F400000, 0x417FFFFF, 0x41800000, 0x39800000, 0x39800001,
                  0x41102CB3, 0x41102CB4,                      # where the exp range reaches 1
                  0x7F7FFFFF, 0x7F800000, 0x7F800001, 0x7FC00000, 0x7FFFFFFF, 0x00000001],
                 dtype=np.int64)]).astype(np.uint32)
    bits = np.concatenate([bits, bits | np.uint32(0x80000000)])  # and the negatives
    bits = np.concatenate([bits, np.zeros((-len(bits)) % 16, dtype=np.uint32)])
    x = bits.view(np.float32).reshape(-1, 16)

    (tmp_path / "tanh_wrap.c").write_text(TANH_WRAP_C.replace("@TANHF@", cgen_f32.TANHF_C))
    (tmp_path / "tanh_main.c").write_text(TANH_MAIN_C)
    objs = [target.compile_object(tmp_path / n, tmp_path / "obj", [tmp_path]) for n in ("tanh_wrap.c", "tanh_main.c")]
    elf = target.link_firmware(objs, tmp_path / "fw" / "tanh.elf", [tmp_path])
    assert target.double_precision_symbols(target.defined_symbols(elf)) == []
    rc, out = target.run_qemu(elf, target.encode_f32_lines(x), timeout=120)
    assert rc == 0
    on_target = target.decode_f32_lines(out).view(np.uint32).ravel()

    if not host.have(host.CC):
        pytest.skip("host gcc not found")
    (tmp_path / "tanh_host.c").write_text(TANH_HOST_C.replace("@TANHF@", cgen_f32.TANHF_C))
    exe = tmp_path / "tanh_host"
    host.run([host.CC, "-std=c99", "-O2", "-Wall", "-Werror", tmp_path / "tanh_host.c", "-o", exe, "-lm"], "tanh host")
    words = "\n".join(f"{w:08x}" for w in x.view(np.uint32).ravel()) + "\n"
    import subprocess
    on_host = np.array([int(t, 16) for t in subprocess.run([str(exe)], input=words, capture_output=True, text=True,
                                                            check=True).stdout.split()], dtype=np.uint32)
    assert on_target.shape == on_host.shape == (x.size,)
    diff = np.flatnonzero(on_target != on_host)
    assert diff.size == 0, [(hex(int(x.view(np.uint32).ravel()[i])), hex(int(on_target[i])), hex(int(on_host[i])))
                            for i in diff[:5]]


# ------------------------------------------------------------------ static longest path
#
# codegen/target/report.py static_bounds: the longest path of a call tree under the
# trace's cycle models, over every branch at once. It must cover every traced call of
# the same ELF, be attained on a function whose every path some input takes (the
# tanh), and refuse what it cannot bound.


def test_static_bound_is_attained_on_tanhf_and_covers_its_traces(tmp_path, toolchain):
    from piezoctl.codegen import cgen_f32
    from piezoctl.codegen.target import report as target_report

    (tmp_path / "tanh_wrap.c").write_text(TANH_WRAP_C.replace("@TANHF@", cgen_f32.TANHF_C))
    (tmp_path / "tanh_main.c").write_text(TANH_MAIN_C)
    objs = [target.compile_object(tmp_path / n, tmp_path / "obj", [tmp_path]) for n in ("tanh_wrap.c", "tanh_main.c")]
    elf = target.link_firmware(objs, tmp_path / "fw" / "tanh.elf", [tmp_path])
    # both signs of every branch: tiny, polynomial, rational/exp, saturated, specials
    mags = [0.0, 1e-30, 2.0 ** -13, 1e-3, 0.1, 0.3, 0.55, 0.69, 0.71, 0.8, 1.3, 2.0, 3.7, 5.5, 8.0, 9.0,
            9.2, 50.0, np.inf]
    x = np.array(mags + [-m for m in mags] + [np.nan], dtype=np.float32)
    x = np.concatenate([x, np.zeros((-len(x)) % 16, dtype=np.float32)]).reshape(-1, 16)
    traced = target_report.traced_cycles(elf, target.encode_f32_lines(x), "tanh_under_test")
    assert len(traced) == x.size
    up, lo = target_report.static_bounds(elf, "tanh_under_test")
    assert max(t["upper"] for t in traced) == up  # straight-line code with branches: attained
    assert max(t["pipelined"] for t in traced) <= lo <= up


def test_static_bound_covers_every_traced_controller_step(tmp_path, toolchain):
    import piezoctl
    from piezoctl.codegen.target import pil, report as target_report

    cfg = piezoctl.load_config()
    gen_c = pil.render_c(cfg, tmp_path / "gen")
    _, elf = target_report._build(gen_c, tmp_path / "build", "-Os")
    S = pil.setup(cfg)
    traced = target_report.traced_cycles(elf, pil.replay_input(S, target_report.count_vectors(S)))
    assert len(traced) == target_report.N_COUNT_VECTORS
    # the kernel's loops (codegen/tape_loops.py), bounded by the trip counts the C records
    loops = target_report.kernel_loop_bounds(gen_c)
    assert loops == {"piezo_ctrl_kernel_f32_f0": [2, 2, 3]}
    with pytest.raises(target_report.StaticBoundError, match="loop"):
        target_report.static_bounds(elf)
    headers = {}
    up, lo = target_report.static_bounds(elf, loop_bounds=loops, headers=headers)
    assert sorted(headers.values()) == [2, 2, 3]  # rotated loops: the header runs once per trip
    target_report._check_loop_headers(traced, headers)  # and so often on every traced call
    with pytest.raises(target_report.StaticBoundError, match="executions traced"):
        target_report._check_loop_headers(traced, {h: n + 1 for h, n in headers.items()})
    assert up >= max(t["upper"] for t in traced) and lo >= max(t["pipelined"] for t in traced)
    assert lo <= up and up == target_report.static_wcet(elf, loop_bounds=loops)
    assert lo == target_report.static_wcet(elf, pipelined=True, loop_bounds=loops)
    # a bound of one trip more costs at least one more iteration of either loop
    more = target_report.static_bounds(elf, loop_bounds={k: [n + 1 for n in v] for k, v in loops.items()})
    assert more[0] > up + 100
    # the bound charges each callee's own bound at its call: step >= kernel >= tanh
    kernel = next(n for _, _, n in target._function_table(elf)[1] if n.startswith("piezo_ctrl_kernel_f32"))
    assert up > target_report.static_wcet(elf, kernel, loop_bounds=loops) > \
        13 * target_report.static_wcet(elf, "piezo_ctrl_tanhf")
    with pytest.raises(target_report.StaticBoundError, match="loop"):
        target_report.static_bounds(elf, "piezo_ctrl_init_f32")  # copy loops over the parameters
    # every placement of codegen/target/memory.py: the static bound covers the traces under
    # the same stalls, and a placement with more stalls never costs less
    from piezoctl.codegen.target import memory

    bounds = {m.name: target_report.static_bounds(elf, target_report.STEP, m, loops) for m in memory.PLACEMENTS}
    for m in memory.PLACEMENTS:
        assert bounds[m.name][0] >= max(t["mem"][m.name] for t in traced), m.name
        assert bounds[m.name][1] <= bounds[m.name][0]
    assert up <= bounds["sram"][0] < bounds["sram-sbus"][0] and bounds["sram"][0] < bounds["flash"][0]
    # the step's whole call tree runs from RAM (.ramfunc of mps2_an386.ld), reached by veneers
    ram = [(a, n) for a, _, n in target._function_table(elf)[1] if n.startswith("piezo_ctrl_")]
    assert {"piezo_ctrl_step_f32", "piezo_ctrl_tanhf", kernel} <= {n for _, n in ram}
    assert all(a >= 0x20000000 for a, n in ram), [n for a, n in ram if a < 0x20000000]


def test_memory_model_charges_lines_words_and_double_registers():
    """Fetch units entered, stalls per placement, and the TRM's 1 + 2N for D-register lists."""
    from piezoctl.codegen.target import memory, report as target_report

    # a 32-bit instruction at offset 14 of a 16-byte line spans two lines; in sequence the
    # first is already fetched, after a branch both are
    assert memory.units_entered(14, 4, 16, by_branch=False) == 1
    assert memory.units_entered(14, 4, 16, by_branch=True) == 2
    assert memory.units_entered(4, 2, 16, by_branch=False) == 0     # inside the line fetched before
    assert memory.units_entered(16, 2, 16, by_branch=False) == 1    # first byte of a new line
    assert memory.fetch_stall(memory.FLASH, 16, 4, False) == memory.FLASH_LINE == 6
    assert memory.fetch_stall(memory.SRAM, 16, 4, True) == 0
    assert memory.stall(memory.FLASH, "vldr", "s15, [pc, #12]", "load", False) == memory.FLASH_LINE
    assert memory.stall(memory.FLASH, "vldr", "s15, [r0, #12]", "load", False) == 0   # data in SRAM
    assert memory.stall(memory.SRAM_SBUS, "ldr", "r3, [r0, #4]", "load", False) == 1
    assert memory.EXCEPTION_CYCLES == 12 + 17 + 10 + 17 + 2 * 6
    # Cortex-M4 TRM r0p1 table 7-1: VPUSH/VPOP of N doubles 1 + 2N, of N singles 1 + N
    assert target_report._cycles("vpush", "{d8-d9}", False) == 5
    assert target_report._cycles("vpop", "{s16-s17}", False) == 3
    assert target_report._cycles("vpush", "{d8}", False) == 3
    assert target_report._cycles("push", "{r4, r5, r6, lr}", False) == 5
    assert target_report._cycles("pop", "{r4, pc}", True) == 1 + 2 + target_report.BRANCH_REFILL
    assert target_report._cycles("vldr", "d8, [r0]", False) == 3 and target_report._cycles("vldr", "s8, [r0]", False) == 2


STATIC_C = r"""
#include <stdio.h>
float loop_sum(const float *x, int n);
float fixed_sum(const float *x);
float via_pointer(float (*f)(float), float x);
float plain(float x);

float loop_sum(const float *x, int n)
{
    float s = 0.0f;
    int i;
    for (i = 0; i < n; ++i) s += x[i];
    return s;
}

/* a constant trip count, as the generated kernel's loops (codegen/tape_loops.py) */
float fixed_sum(const float *x)
{
    float s = 0.0f;
    int i;
    for (i = 0; i < 5; i++) s += x[i] * x[i];
    return s;
}

float via_pointer(float (*f)(float), float x) { return f(x) + 1.0f; }

float plain(float x) { return x > 1.0f ? x * x : x + 2.0f; }

int main(void)
{
    static volatile float v[4] = {1.0f, 2.0f, 3.0f, 4.0f};
    float x[4] = {v[0], v[1], v[2], v[3]};
    float (*volatile fp)(float) = plain;
    float y[5] = {v[0], v[1], v[2], v[3], v[0]};
    printf("%d\n", (int)(loop_sum(x, (int)v[3]) + via_pointer(fp, x[0]) + plain(x[1]) + fixed_sum(y)));
    return 0;
}
"""


def test_static_bound_refuses_loops_and_indirect_branches(tmp_path, toolchain):
    from piezoctl.codegen.target import report as target_report

    (tmp_path / "static.c").write_text(STATIC_C)
    elf = target.link_firmware([tmp_path / "static.c"], tmp_path / "fw" / "static.elf", [tmp_path])
    with pytest.raises(target_report.StaticBoundError, match="loop"):
        target_report.static_bounds(elf, "loop_sum")
    with pytest.raises(target_report.StaticBoundError, match="indirect"):
        target_report.static_bounds(elf, "via_pointer")
    up, lo = target_report.static_bounds(elf, "plain")  # branches only: bounded
    assert 5 < lo <= up < 60
    # a loop with the bound of its C loop: each trip more costs one iteration more
    with pytest.raises(target_report.StaticBoundError, match="loop"):
        target_report.static_bounds(elf, "fixed_sum")
    with pytest.raises(target_report.StaticBoundError, match="against 2 loop"):
        target_report.static_bounds(elf, "fixed_sum", loop_bounds={"fixed_sum": [5, 5]})
    headers = {}
    b5 = target_report.static_bounds(elf, "fixed_sum", loop_bounds={"fixed_sum": [5]}, headers=headers)
    b6 = target_report.static_bounds(elf, "fixed_sum", loop_bounds={"fixed_sum": [6]})
    assert list(headers.values()) in ([5], [6])  # test at the bottom, or at the top
    iteration = b6[0] - b5[0]
    assert 5 <= iteration < 30 and b5[0] > 4 * iteration


VENEER_C = r"""
#include <stdio.h>
#include "harness_io.h"
float in_flash(float x);
float in_ram(float x);

__attribute__((noinline)) float in_flash(float x) { return x > 1.0f ? x * x : x + 2.0f; }

/* linked at 0x2000xxxx (mps2_an386.ld .ramfunc): both calls cross the bl range */
__attribute__((section(".ramfunc"), noinline)) float in_ram(float x) { return in_flash(x) * 3.0f; }

int main(void)
{
    float x[1], y[1];
    while (hio_read_f32_line(stdin, x, 1u) == 1) {
        y[0] = in_ram(x[0]);
        hio_write_f32_line(stdout, y, 1u);
    }
    return 0;
}
"""


def test_ramfunc_runs_from_ram_through_veneers_and_is_bounded(tmp_path, toolchain):
    """A .ramfunc function is copied to RAM at reset and reached (and left) through linker
    veneers: it computes the same on QEMU, the counter delimits its calls across the veneer,
    and the static bound follows the veneer to the flash callee."""
    from piezoctl.codegen.target import memory, report as target_report

    (tmp_path / "veneer.c").write_text(VENEER_C)
    elf = target.link_firmware([tmp_path / "veneer.c"], tmp_path / "fw" / "veneer.elf", [tmp_path])
    funcs = {n: a for a, _, n in target._function_table(elf)[1]}
    assert funcs["in_ram"] >= 0x20000000 > funcs["in_flash"]
    assert any(n.endswith("_veneer") for n in funcs)
    x = np.array([[0.5], [3.0]], dtype=np.float32)
    rc, out = target.run_qemu(elf, target.encode_f32_lines(x))
    got = target.decode_f32_lines(out).ravel()
    assert rc == 0 and got.tolist() == [np.float32(2.5 * 3.0), np.float32(9.0 * 3.0)]
    counts = target.count_instructions_qemu(elf, "in_ram", target.encode_f32_lines(x))
    assert len(counts) == 2 and min(counts) > 5
    traced = target_report.traced_cycles(elf, target.encode_f32_lines(x), "in_ram")
    for mem in (memory.ZERO_WAIT, *memory.PLACEMENTS):
        up, lo = target_report.static_bounds(elf, "in_ram", mem)
        inner, _ = target_report.static_bounds(elf, "in_flash", mem)
        assert up > inner and lo <= up
        if mem is memory.ZERO_WAIT:
            assert up >= max(t["upper"] for t in traced)
        else:
            assert up >= max(t["mem"][mem.name] for t in traced), mem.name
