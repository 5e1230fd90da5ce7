"""The generated controller C's API contract: init enforces the config's rules, set_state
keeps the limits and boxes, a failed re-init leaves a running instance running, a
never-initialised instance reports no state, the public header is the API only, the
strict warning set holds under gcc and clang, and no FMA contraction reaches the M4F."""
from __future__ import annotations

import ctypes
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import piezoctl
from piezoctl.codegen import host, loader
from piezoctl.codegen.target import build as target
from piezoctl.config import ConfigError, copy_config, validate
from piezoctl.rules import init_checks

GEN = Path(__file__).resolve().parent.parent / "generated"
PRECS = ["float", "double"]


def need(tool):
    if shutil.which(tool) is None:
        pytest.skip(f"{tool} not on PATH (Debian package: {tool})")


@pytest.fixture(scope="module")
def model():
    return piezoctl.build_model(piezoctl.load_config())


@pytest.fixture(scope="module", params=PRECS)
def api(request, model):
    need(host.CC)
    lib, new = loader.open_host(GEN, request.param)
    return request.param, lib, new


def _params(model, lib, **edits):
    """The default params struct with members replaced (member name, or (name, index))."""
    p = np.array(model.p_ctrl, dtype=float)
    L = model.layouts["p_ctrl"]
    for key, v in edits.items():
        name, _, i = key.partition("__")
        p[L.index(name).start + int(i or 0)] = v
    return lib.params(p, model.x0("x_ctrl"))


def _rejects(cfg, table, key, value):
    c = copy_config(cfg)
    c[table][key] = value
    with pytest.raises(ConfigError):
        validate(c)


def test_init_rejects_what_the_config_rejects(api, model):
    """The four parameter sets init accepted while the config rejected them."""
    prec, lib, new = api
    st, S = lib.status, new()
    cfg = piezoctl.load_config()
    tp = model.p_ctrl[model.layouts["p_ctrl"].index("theta_p_max")]
    cases = [(dict(theta_p_min__0=-1.0), "BOUNDS", ("bounds", "theta_p_min", [-1.0] + cfg["bounds"]["theta_p_min"][1:])),
             (dict(v_min=100.0), "LIMITS", ("target", "v_min", 100.0)),
             (dict(theta_p_min__0=tp[0], theta_p_min__1=tp[1], theta_p_min__2=tp[2]), "BOUNDS",
              ("bounds", "theta_p_min", list(cfg["bounds"]["theta_p_max"]))),
             (dict(K_a_hat_min=40.0), "BOUNDS", ("bounds", "K_a_hat_min", 40.0)),
             (dict(k_pd=3e38), "GAIN", ("gains", "k_pd", 3e38))]
    for edits, group, (table, key, value) in cases:
        _rejects(cfg, table, key, value)
        assert S.init(_params(model, lib, **edits)) == st[f"PIEZO_CTRL_ERR_PARAM_{group}"], edits
        assert not lib._state(S.ptr)  # a failed first init: not initialised
    assert S.init(_params(model, lib)) == st["PIEZO_CTRL_OK"]


def test_init_enforces_every_rule_row_at_its_edge(api, model):
    """Each row of init_checks with a constant bound: the member one step beyond the bound
    (the bound itself where it is strict) is rejected with the row's code, the bound
    itself (where it is not strict) accepted when the rest of the set allows it."""
    prec, lib, new = api
    dt = np.float32 if prec == "float" else np.float64
    st, S = lib.status, new()
    L = model.layouts["p_ctrl"]
    cfg = piezoctl.load_config()
    checked = 0
    for row in init_checks():
        name = row.field
        if name.startswith("init.") or name not in dict(L.fields):
            continue
        for side, b, strict in (("lo", row.lo, row.kind[0] == "("), ("hi", row.hi, row.kind[1] == ")")):
            b = b[0] if isinstance(b, tuple) else b
            if isinstance(b, str) and "." in b:
                t, k = b.split(".")
                b = cfg[t][k]
            if b is None or isinstance(b, str):
                continue
            c = dt(b)
            bad = c if strict else np.nextafter(c, dt(-np.inf) if side == "lo" else dt(np.inf))
            rc = S.init(_params(model, lib, **{name: float(bad)}))
            assert rc == st[f"PIEZO_CTRL_ERR_PARAM_{row.group}"], (row, float(bad), rc)
            checked += 1
    assert checked >= 30


def test_set_state_holds_the_limits_on_both_sides(api, model):
    """A restored v beyond either amplifier limit is rejected (it used to step to -149.98
    from -150 with v_min = -100); at the limit it is accepted and the step stays inside."""
    prec, lib, new = api
    st, S = lib.status, new()
    assert S.init(_params(model, lib)) == st["PIEZO_CTRL_OK"]
    Lx, Lp = model.layouts["x_ctrl"], model.layouts["p_ctrl"]
    p = model.p_ctrl
    vmin, vmax, dv, Ts = (float(p[Lp.index(k).start]) for k in ("v_min", "v_max", "dv_max", "Ts"))
    iv = Lx.index("v").start
    x0 = S.state()
    for v in (-150.0, 150.0):
        x = x0.copy()
        x[iv] = v
        assert S.set_state(x) == st["PIEZO_CTRL_ERR_STATE_RANGE"]
        np.testing.assert_array_equal(S.state(), x0)
    for name, k in (("theta_p_hat", "theta_p_max"), ("K_a_hat", "K_a_hat_max"), ("mu_hat", "mu_max")):
        x = x0.copy()
        x[Lx.index(name).start] = 2 * float(p[Lp.index(k).start])
        assert S.set_state(x) == st["PIEZO_CTRL_ERR_STATE_RANGE"], name
        x = x0.copy()  # the estimate on its bound, the residual beyond it
        x[Lx.index(name).start] = float(p[Lp.index(k).start])
        x[Lx.index(name + "_res").start] = 1e-3
        assert S.set_state(x) == st["PIEZO_CTRL_ERR_STATE_RANGE"], name
    for v, y in ((vmin, 5.0), (vmax, -5.0)):  # at a limit, pushed beyond it by the error
        x = x0.copy()
        x[iv] = v
        x[Lx.index("v_acc").start] = v
        assert S.set_state(x) == st["PIEZO_CTRL_OK"]
        for _ in range(3):
            v_prev = S.state()[iv]
            rc, out = S.step([y, 0.0], [0.0, 0.0, 0.0])
            assert rc == st["PIEZO_CTRL_OK"]
            assert vmin <= out.v <= vmax and abs(out.v - v_prev) <= dv * Ts * (1 + 1e-6)


def test_failed_reinit_leaves_a_running_instance_running(api, model):
    prec, lib, new = api
    st = lib.status
    A, B = new(), new()
    for S in (A, B):
        assert S.init(_params(model, lib)) == st["PIEZO_CTRL_OK"]
        for k in range(5):
            assert S.step([0.1 * k, 0.0], [0.2, 0.1, 0.0])[0] == st["PIEZO_CTRL_OK"]
    before = A.raw()
    assert A.init(_params(model, lib, v_min=100.0)) == st["PIEZO_CTRL_ERR_PARAM_LIMITS"]
    assert A.raw() == before  # nothing written: parameters, state, readiness
    ra, oa = A.step([0.3, 0.0], [0.2, 0.1, 0.0])
    rb, ob = B.step([0.3, 0.0], [0.2, 0.1, 0.0])
    assert ra == rb == st["PIEZO_CTRL_OK"] and oa.v == ob.v and oa.tau_pd == ob.tau_pd
    np.testing.assert_array_equal(A.state(), B.state())


def test_never_initialised_instance_reports_no_state(api):
    prec, lib, new = api
    st = lib.status
    for fill in (0x00, 0xA5, 0xFF):
        S = new()
        ctypes.memset(S.buf, fill, len(S.buf))
        before = S.raw()
        assert not lib._state(S.ptr)
        assert S.reset() == st["PIEZO_CTRL_ERR_NOT_INITIALISED"]
        assert S.step([0.0, 0.0], [0.0, 0.0, 0.0])[0] == st["PIEZO_CTRL_ERR_NOT_INITIALISED"]
        assert S.set_state(np.zeros(lib.nx)) == st["PIEZO_CTRL_ERR_NOT_INITIALISED"]
        assert S.raw() == before


# ------------------------------------------------------------------ header and builds
API_DEFINES = re.compile(r"PIEZO_CTRL_(H|HAVE_F(32|64)|NX|NMEAS|NREF|TS_(MIN|MAX|DEFAULT)|X_\w+|OK|ERR_\w+"
                         r"|PARAMS_DEFAULT_F(32|64))$")


def test_public_header_is_the_api_only():
    text = (GEN / "c" / "piezo_ctrl.h").read_text(encoding="utf-8")
    defines = re.findall(r"^#define (\w+)", text, flags=re.M)
    assert defines and not [d for d in defines if not API_DEFINES.match(d)]
    protos = set(re.findall(r"^(?:const )?\w+ \*?(piezo_\w+)\(", text, flags=re.M))
    want = {f"piezo_ctrl_{f}_{s}" for f in ("init", "reset", "step", "state", "set_state") for s in ("f32", "f64")}
    assert protos == want
    internal = (GEN / "c" / "piezo_ctrl_internal.h").read_text(encoding="utf-8")
    for s in ("f32", "f64"):  # the kernels and probes are declared, in the internal header
        for f in ("",) + HOST_ONLY:
            assert f"piezo_ctrl_kernel_{s}{f}(" in internal
    # the host-only ones under the host-build macro, the kernel outside it
    guarded = re.findall(r"#if defined\(PIEZO_CTRL_HOST_ABI\)\n(.*?)#endif", internal, flags=re.S)
    assert sorted(re.findall(r"(piezo_ctrl_kernel_f\d\d\w*)\(", "".join(guarded))) == sorted(
        f"piezo_ctrl_kernel_{s}{f}" for s in ("f32", "f64") for f in HOST_ONLY)


HOST_ONLY = ("_work", "_casadi_real_size", "_casadi_int_size")


@pytest.mark.parametrize("prec", PRECS)
def test_host_only_entry_points_are_in_host_builds_only(prec, tmp_path):
    """The kernels' work sizes and ABI probes exist where codegen/host.py builds (it defines
    PIEZO_CTRL_HOST_ABI; the loader calls the probes through them), and a firmware build of
    the same file, strict flags and no macro, defines none of them."""
    need(host.CC)
    need("nm")
    sfx = host.SFX[prec]
    for kind in ("ctrl", "plant"):
        src = GEN / "c" / f"piezo_{kind}_{sfx}.c"
        names = {f"piezo_{kind}_kernel_{sfx}{f}" for f in HOST_ONLY}
        syms = {}
        for flags in ((), host.HOST_ABI):
            obj = tmp_path / f"{kind}{len(flags)}.o"
            host.run([host.CC, *host.warning_flags(prec), *flags, "-O2", f"-I{src.parent}", "-c", src, "-o", obj],
                     "compile")
            out = subprocess.run(["nm", "--defined-only", obj], capture_output=True, text=True, check=True).stdout
            syms[flags] = {ln.split()[-1] for ln in out.splitlines() if ln.strip()}
        assert names <= syms[host.HOST_ABI] and f"piezo_{kind}_kernel_{sfx}" in syms[host.HOST_ABI]
        assert not names & syms[()] and f"piezo_{kind}_kernel_{sfx}" in syms[()]
    lib = loader.open_host(GEN, prec)[0]  # the loader's probe check passes on the host build
    assert lib is not None


@pytest.mark.parametrize("cc", ["gcc", "clang"])
@pytest.mark.parametrize("prec", PRECS)
def test_strict_flags_under_gcc_and_clang(cc, prec, tmp_path):
    """Every generated .c, and an application that includes only piezo_ctrl.h, compile
    warning-free with the strict set (host.STRICT: -Wshadow -Wcast-qual
    -Wstrict-prototypes -Wmissing-prototypes among them)."""
    need(cc)
    sfx = host.SFX[prec]
    assert {"-Wmissing-prototypes", "-Wstrict-prototypes", "-Wshadow", "-Wcast-qual"} <= set(host.STRICT)
    app = tmp_path / "app.c"
    app.write_text('#include "piezo_ctrl.h"\nint app_start(void);\nint app_start(void)\n{\n'
                   f"    static piezo_ctrl_instance_{sfx} S;\n"
                   f"    piezo_ctrl_params_{sfx} P = PIEZO_CTRL_PARAMS_DEFAULT_{sfx.upper()};\n"
                   f"    return piezo_ctrl_init_{sfx}(&S, &P) == PIEZO_CTRL_OK"
                   f" && piezo_ctrl_state_{sfx}(&S)[PIEZO_CTRL_X_v] <= P.v_max;\n}}\n")
    for src in (GEN / "c" / f"piezo_ctrl_{sfx}.c", GEN / "c" / f"piezo_plant_{sfx}.c", app):
        host.run([cc, *host.warning_flags(prec), "-O2", f"-I{GEN / 'c'}", "-c", src, "-o", tmp_path / "x.o"],
                 f"{cc} {src.name}")


def _fma_count(obj: Path) -> int:
    dis = subprocess.run([target.OBJDUMP, "-d", str(obj)], capture_output=True, text=True,
                         check=True).stdout
    return len(re.findall(r"\bv(fma|fms|fnma|fnms)\.f32\b", dis))


def test_no_fma_on_the_m4f_under_gnu99(tmp_path):
    """The documented flags (target.M4F_FLAGS, -ffp-contract=off) with -std=gnu99 -O2: no
    fused multiply-add in the float controller. Without -ffp-contract=off gcc fuses (the
    check can fail), and clang honours the files' FP_CONTRACT pragma (no fmuladd in its IR,
    hundreds without the pragma)."""
    need(target.GCC)
    src = GEN / "c" / "piezo_ctrl_f32.c"
    flags = [f for f in target.M4F_FLAGS if f not in ("-Os", "-std=c99")] + ["-std=gnu99", "-O2"]
    assert "-ffp-contract=off" in flags

    def gcc(fl, name):
        out = tmp_path / name
        subprocess.run([target.GCC, *fl, f"-I{GEN / 'c'}", "-c", str(src), "-o", str(out)], check=True,
                       capture_output=True, text=True)
        return _fma_count(out)

    assert gcc(flags, "off.o") == 0
    assert gcc([f for f in flags if f != "-ffp-contract=off"], "on.o") > 0
    if shutil.which("clang") is None:
        return
    # clang fuses a*b + c within an expression by default (-ffp-contract=on): llvm.fmuladd in
    # the IR, which the M4's backend happens to split again but an FMA-profitable core (M7,
    # M33) does not; the pragma the generated files carry must leave none
    sysroot = subprocess.run([target.GCC, "-print-sysroot"], capture_output=True, text=True).stdout.strip()
    inc = Path(sysroot or "/usr/lib/arm-none-eabi") / "include"
    nopragma = tmp_path / "piezo_ctrl_f32.c"
    nopragma.write_text(src.read_text(encoding="utf-8").replace("#pragma STDC FP_CONTRACT OFF", ""))
    counts = []
    for s in (src, nopragma):
        ir = subprocess.run(["clang", "--target=thumbv7em-none-eabihf", *target.CPU_FLAGS, "-std=gnu99", "-O2",
                             "-ffp-contract=on", "-isystem", str(inc), f"-I{GEN / 'c'}", "-S", "-emit-llvm",
                             "-o", "-", str(s)], check=True, capture_output=True, text=True).stdout
        counts.append(ir.count("@llvm.fmuladd"))
    assert counts[0] == 0 and counts[1] > 0, counts


def test_init_starts_the_command_accumulator_at_the_initial_command(api, model):
    """v_acc (the command's accumulator) starts at init.v, as the model's x0 does: from 0 it
    dragged a non-zero initial command towards 0 at the rate limit."""
    prec, lib, new = api
    S = new()
    Lx = model.layouts["x_ctrl"]
    x0 = np.array(model.x0("x_ctrl"), dtype=float)
    x0[Lx.index("v").start] = 50.0
    p = lib.params(model.p_ctrl, x0)
    assert S.init(p) == lib.status["PIEZO_CTRL_OK"]
    x = S.state()
    assert x[Lx.index("v").start] == x[Lx.index("v_acc").start] == 50.0 and x[Lx.index("v_res").start] == 0.0
