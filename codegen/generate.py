"""Render the generated/ tree from the symbolic model, deterministically.

``render(cfg, precisions)`` returns {relative path: bytes}; nothing here reads
the clock, the environment or the file system (apart from the templates), so
two runs give byte-identical output and ``--check`` is a plain comparison.
``write_tree`` builds the new tree beside the target and swaps it in.

What is generated (see generated/README.md, itself generated):

generated/c/piezo_ctrl.h          CMSIS-DSP-like API, sizes, layouts, block map
generated/c/piezo_ctrl_f32.c      float kernel (the CSE'd tape, emitted here) + float32 tanh + API
generated/c/piezo_ctrl_f64.c      double twin
generated/c/piezo_plant.h         plant + Duhem step (closed-loop tests, fast simulation)
generated/c/piezo_plant_f32.c, piezo_plant_f64.c
generated/c/README.md             integration example (ISR)
generated/python/piezo_model.json serialized casadi.Functions, layouts, parameters
generated/python/piezo_model.py   stand-alone loader (casadi + json only)
generated/python/c_abi.json       the C structs' member order (ctypes loader)

The controller kernel is the symbolic ``controller_step`` after common
subexpression elimination (``casadi.cse``): a pure rewrite of the same tape
(no equation is restated here), checked against the model by tests/test_sil.py.
"""
from __future__ import annotations

import json
import os
import re
import string
from pathlib import Path

import casadi as ca

import piezoctl
from piezoctl.config import config_hash

from . import c_checks, cgen_f32
from .tape import HOIST_ARG, emit_kernel, hoisted_count

TEMPLATES = Path(__file__).resolve().parent / "templates"
PRECISIONS = {"float": ("f32", "float", "f"), "double": ("f64", "double", "")}
CTRL_KERNEL, PLANT_KERNEL = "piezo_ctrl_kernel", "piezo_plant_kernel"
PRECOMPUTE = "piezo_ctrl_precompute"  #: the step's parameter-only values (codegen/tape.py precompute_c)

#: Traceability: paper equation -> symbolic function -> controller output it determines.
#: (Metadata only: the equations themselves live in symbolic/.)
BLOCKS = [
    ("(19)-(20)", "tracking.tracking_errors", "e_p, r_p (internal)", None),
    ("(22) corrected", "tracking.regressor", "Y (internal)", None),
    ("(44)", "controller.tau_pd", "out->tau_pd", "tau_pd"),
    ("(37)", "compensator.tau_pe_tilde", "tau_pe (internal)", None),
    ("(26)-(27), Sec. 4", "network.basis, network.F2_hat", "Theta, F2_hat (internal)", None),
    ("(39) as increment", "closed_loop.controller_step, compensator.v_dot_before_network", "x[v], out->v", "v"),
    ("amplifier limits", "projection.clip (closed_loop.controller_step)", "x[v], out->saturated", "saturated"),
    ("(33)-(35)", "observer.observer_rates", "x[y_hat], x[tau_hat]", "tau_hat"),
    ("(41) sign corrected", "adaptive_laws.W_hat_rate", "x[W_hat]", "W_hat"),
    ("(42) + projection", "adaptive_laws.mu_hat_raw_rate, projection.proj_step", "x[mu_hat]", "mu_hat"),
    ("(43) + projection", "adaptive_laws.K_a_hat_raw_rate, projection.proj_step", "x[K_a_hat]", "K_a_hat"),
    ("(45) + projection", "adaptive_laws.theta_p_hat_raw_rate, projection.proj_step", "x[theta_p_hat]",
     "theta_p_hat"),
    ("(18), (1) exact ramp", "closed_loop.plant_step, hysteresis.duhem_ramp", "piezo_plant_*.c", None),
]

# ------------------------------------------------------------------ helpers
def stamp(cfg) -> str:
    return (f"piezoctl {piezoctl.__version__} | CasADi {ca.__version__} | "
            f"config {config_hash(cfg)}")


def _c_lit(x: float, sfx: str) -> str:
    """Exact decimal literal (repr round-trips doubles); floats get 'f'."""
    r = repr(float(x))
    if "e" not in r and "." not in r:
        r += ".0"
    if r in ("inf", "-inf", "nan"):
        raise ValueError("non-finite constant in generated C")
    return r + sfx


def _tmpl(name: str) -> string.Template:
    return string.Template((TEMPLATES / name).read_text(encoding="utf-8"))


def kernel_function(M, key: str, name: str) -> ca.Function:
    """The model's function with CSE applied, renamed for its C symbol."""
    f = M.functions[key]
    xs = f.sx_in()
    outs = ca.cse(f.call(xs))
    return ca.Function(name, xs, outs, f.name_in(), f.name_out())


def casadi_dump(fun: ca.Function, real: str) -> str:
    opts = dict(with_header=False, with_mem=False, casadi_real=real, casadi_int="int", main=False,
                mex=False, verbose=False)
    g = ca.CodeGenerator(fun.name(), opts)
    g.add(fun)
    return g.dump()


# ------------------------------------------------------------------ header pieces
def _layout_defines(L, prefix: str) -> str:
    out = []
    for fname, s in L.slices().items():
        m = fname  # verbatim: gamma and Gamma are different parameters
        out.append(f"#define {prefix}_{m} {s.start}")
        out.append(f"#define {prefix}_N_{m} {s.stop - s.start}")
    return "\n".join(out)


def _struct_members(L, real: str, skip=()) -> str:
    lines = []
    for fname, n in L.fields:
        if fname in skip:
            continue
        lines.append(f"    {real} {fname};" if n == 1 else f"    {real} {fname}[{n}];")
    return "\n".join(lines)


def _init_fields(M):
    """x_ctrl fields set from the params' init sub-struct (the rest start at model x0)."""
    ini = M.cfg["initial"]
    return [(f, n) for f, n in M.layouts["x_ctrl"].fields if f in ini]


def _init_values(M):
    L = M.layouts["x_ctrl"]
    x0 = M.x0("x_ctrl")
    return {f: x0[L.index(f)] for f, _ in L.fields}


def _initializer(M, sfx: str) -> str:
    """{...} initializer of piezo_ctrl_params_<sfx> with the config's values."""
    Lp, p = M.layouts["p_ctrl"], M.p_ctrl
    parts = []
    for fname, n in Lp.fields:
        vals = p[Lp.index(fname)]
        parts.append(_c_lit(vals[0], sfx) if n == 1 else "{" + ", ".join(_c_lit(v, sfx) for v in vals) + "}")
    x0 = _init_values(M)
    init = []
    for fname, n in _init_fields(M):
        vals = x0[fname]
        init.append(_c_lit(vals[0], sfx) if n == 1 else "{" + ", ".join(_c_lit(v, sfx) for v in vals) + "}")
    body = ", \\\n    ".join(parts + ["{" + ", ".join(init) + "}"])
    return "{ \\\n    " + body + " }"


def _block_map(M, line_maps) -> str:
    L = M.layouts["x_ctrl"]
    rows = [" *   paper eq.            symbolic/ function(s)                              "
            "C (piezo_ctrl_kernel_<sfx>; lines where the result is stored)"]
    outputs = {"v": 1, "tau_pd": 2, "saturated": 3}
    for eq, fn, where, key in BLOCKS:
        loc = where
        if key is not None:
            if key in outputs:
                targets = [("res", outputs[key], 0)]
            else:
                s = L.index(key)
                targets = [("res", 0, i) for i in range(s.start, s.stop)]
            for sfx, lm in line_maps.items():
                lines = sorted({lm[t] for t in targets if t in lm})
                if lines:
                    span = f"{lines[0]}" if len(lines) == 1 else f"{lines[0]}-{lines[-1]}"
                    loc += f"; {sfx}.c:{span}"
        rows.append(f" *   {eq:<20} {fn:<50} {loc}")
    return "\n".join(rows)


def _store_lines(text: str) -> dict:
    """(res, i, j) -> line number where res[i][j] is written in a rendered .c file."""
    out = {}
    for n, ln in enumerate(text.splitlines(), start=1):
        m = re.match(r"\s*res\[(\d+)\]\[(\d+)\]=", ln)
        if m:
            out[("res", int(m.group(1)), int(m.group(2)))] = n
    return out


# ------------------------------------------------------------------ C files
COMMIT_LOOP = """\
    /* commit only a finite result: no NaN/Inf may enter the adaptive states */
    if (piezo_ctrl_kernel_$SFX(S->arg, S->res, S->iw, S->w, 0) != 0) return PIEZO_CTRL_ERR_NONFINITE_RESULT;"""


def _ctrl_c(M, cfg, prec: str, kernel_src: str, ws: dict) -> str:
    sfx, real, lit = PRECISIONS[prec]
    return _tmpl("piezo_ctrl.c.in").substitute(
        STAMP=stamp(cfg), SFX=sfx, SFXU=sfx.upper(), REAL=real, KERNEL=kernel_src,
        MATH=_math(kernel_src) if prec == "float" else "",
        KNAME=f"{CTRL_KERNEL}_{sfx}", ZERO=_c_lit(0.0, lit), KSZ_ARG=ws["sz_arg"], KSZ_RES=ws["sz_res"], KSZ_IW=ws["sz_iw"],
        KSZ_W=ws["sz_w"], NINIT=sum(n for _, n in _init_fields(M)), HALF=_c_lit(0.5, lit),
        CHECK_PARAMS=c_checks.init_check_function(M, cfg, _init_fields(M), real, sfx, lit),
        CHECK_STATE=c_checks.state_check_function(M, _init_fields(M), real, sfx),
        START=c_checks.start_state(M, _init_fields(M), lit),
        COMMIT=string.Template(COMMIT_LOOP).substitute(SFX=sfx, REAL=real, ZERO=_c_lit(0.0, lit)),
        KNX=M.layouts["x_ctrl"].size, KNP=M.layouts["p_ctrl"].size, **_precompute_parts(ws["nc"], sfx, real))


def _precompute_parts(nc: int, sfx: str, real: str) -> dict:
    """The template pieces that compute the step's parameter-only values in init and pass
    them to the kernel (empty when the step has none)."""
    if not nc:
        return dict(PRE_CHECK="", PRE_CALL="", PRE_ARG="")
    return dict(
        PRE_CHECK=(f"typedef char piezo_ctrl_chk_c_{sfx}[\n    (sizeof(((piezo_ctrl_instance_{sfx} *)0)->c) == "
                   f"PIEZO_CTRL_NC_{sfx.upper()} * sizeof({real})) ? 1 : -1];\n"),
        PRE_CALL=f"    {PRECOMPUTE}_{sfx}(S->p, S->c); /* the step's parameter-only values */\n",
        PRE_ARG=f"    S->arg[{HOIST_ARG}] = S->c;\n")


def _math(kernel_src: str) -> str:
    """The generated float32 functions the float kernel calls (codegen/cgen_f32.py)."""
    out = cgen_f32.TANHF_C + "\n"
    if f"{cgen_f32.EXPM1F_NAME}(" in kernel_src:
        out += cgen_f32.EXPM1F_C + "\n"
    return out


def _work_sizes(ws: dict) -> dict:
    return dict(SZ_ARG=max(ws["sz_arg"], 1), SZ_RES=max(ws["sz_res"], 1), SZ_IW=max(ws["sz_iw"], 1),
                SZ_W=max(ws["sz_w"], 1))


def _ctrl_h(M, cfg, precs, ws_all, line_maps) -> str:
    """piezo_ctrl.h: the API only (types, functions, sizes, state layout, status codes)."""
    api = []
    for prec in precs:
        sfx, real, lit = PRECISIONS[prec]
        api.append(_tmpl("piezo_ctrl_api.h.in").substitute(
            SFX=sfx, SFXU=sfx.upper(), REAL=real, NP=M.layouts["p_ctrl"].size,
            PARAM_MEMBERS=_struct_members(M.layouts["p_ctrl"], real),
            INIT_MEMBERS="\n".join(f"        {real} {f};" if n == 1 else f"        {real} {f}[{n}];"
                                   for f, n in _init_fields(M)),
            DEFAULT=_initializer(M, lit), **_work_sizes(ws_all[prec]),
            PRE_MEMBER=(f"    {real} c[{ws_all[prec]['nc']}];"
                        f"{' ' * max(1, 21 - len(real) - len(str(ws_all[prec]['nc'])))}"
                        "/* the step's parameter-only values (init computes them) */\n"
                        if ws_all[prec]["nc"] else "")))
    tgt = cfg["target"]
    return _tmpl("piezo_ctrl.h.in").substitute(
        STAMP=stamp(cfg), NX=M.layouts["x_ctrl"].size,
        X_DEFINES=_layout_defines(M.layouts["x_ctrl"], "PIEZO_CTRL_X"),
        TS_MIN=_c_lit(tgt["sample_period_min"], ""), TS_MAX=_c_lit(tgt["sample_period_max"], ""),
        TS_DEFAULT=_c_lit(tgt["sample_period"], ""),
        HAVE_F32=int("float" in precs), HAVE_F64=int("double" in precs),
        BLOCK_MAP=_block_map(M, line_maps), API="\n".join(api))


def _ctrl_internal_h(M, cfg, precs, ws_all) -> str:
    """piezo_ctrl_internal.h: the packed layout, the magic, the raw kernels and ABI probes."""
    parts = []
    for prec in precs:
        sfx, real, _ = PRECISIONS[prec]
        nc = ws_all[prec]["nc"]
        parts.append(_tmpl("piezo_ctrl_internal_api.h.in").substitute(
            SFX=sfx, SFXU=sfx.upper(), REAL=real, **_work_sizes(ws_all[prec]), PRE_DECL=(
                f"/* The step's {nc} parameter-only values (codegen/tape.py hoisted_nodes): init computes\n"
                f" * them into S->c; the raw kernel reads them as arg[{HOIST_ARG}] (compute them with this\n"
                f" * function from the packed parameters first). */\n#define PIEZO_CTRL_NC_{sfx.upper()} {nc}\n"
                f"void {PRECOMPUTE}_{sfx}(const {real} *p, {real} *c);\n" if nc else "")))
    return _tmpl("piezo_ctrl_internal.h.in").substitute(
        STAMP=stamp(cfg), NP=M.layouts["p_ctrl"].size,
        P_DEFINES=_layout_defines(M.layouts["p_ctrl"], "PIEZO_CTRL_P"), INTERNAL="".join(parts))


def _plant_c(cfg, prec, kernel_src, ws) -> str:
    sfx, real, _ = PRECISIONS[prec]
    return _tmpl("piezo_plant.c.in").substitute(
        STAMP=stamp(cfg), SFX=sfx, REAL=real, KERNEL=kernel_src, KNAME=f"{PLANT_KERNEL}_{sfx}",
        KSZ_ARG=ws["sz_arg"], KSZ_RES=ws["sz_res"], KSZ_IW=ws["sz_iw"], KSZ_W=ws["sz_w"],
        SZ_IW1=max(ws["sz_iw"], 1), SZ_W1=max(ws["sz_w"], 1))


def _plant_h(M, cfg, precs) -> str:
    protos = []
    for prec in precs:
        sfx, real, _ = PRECISIONS[prec]
        protos.append(
            f"int piezo_plant_step_{sfx}(const {real} x[PIEZO_PLANT_NX], {real} v0, {real} v1, {real} Ts,\n"
            f"                       const {real} p[PIEZO_PLANT_NP], {real} x_next[PIEZO_PLANT_NX]);")
    return _tmpl("piezo_plant.h.in").substitute(
        STAMP=stamp(cfg), NX=M.layouts["x_plant"].size, NP=M.layouts["p_plant"].size,
        X_DEFINES=_layout_defines(M.layouts["x_plant"], "PIEZO_PLANT_X"),
        P_DEFINES=_layout_defines(M.layouts["p_plant"], "PIEZO_PLANT_P"),
        SUBSTEPS=int(cfg["simulation"]["substeps"]), PROTOS="\n".join(protos))


def _plant_internal_h(cfg, precs) -> str:
    """piezo_plant_internal.h: the plant's raw kernels and ABI probes (not its API)."""
    protos = []
    for prec in precs:
        sfx, real, _ = PRECISIONS[prec]
        k = f"{PLANT_KERNEL}_{sfx}"
        protos.append(f"int {k}(const {real} **arg, {real} **res, int *iw, {real} *w, int mem);\n"
                      f"#if defined({cgen_f32.HOST_ABI}) /* host builds only (codegen/host.py) */\n"
                      f"int {k}_work(int *sz_arg, int *sz_res, int *sz_iw, int *sz_w);\n"
                      f"int {k}_casadi_real_size(void);\n"
                      f"int {k}_casadi_int_size(void);\n#endif")
    return ("/*\n * piezo_plant_internal.h -- the raw CasADi kernels of the plant step and the ABI probes\n"
            " * the host loader reads (piezo_plant.h is the API).\n *\n"
            f" * GENERATED by `piezoctl generate` from symbolic/ -- do not edit.\n * {stamp(cfg)}\n */\n"
            "#ifndef PIEZO_PLANT_INTERNAL_H\n#define PIEZO_PLANT_INTERNAL_H\n\n#include \"piezo_plant.h\"\n\n"
            "#ifdef __cplusplus\nextern \"C\" {\n#endif\n\n" + "\n".join(protos) +
            "\n\n#ifdef __cplusplus\n} /* extern \"C\" */\n#endif\n\n#endif /* PIEZO_PLANT_INTERNAL_H */\n")


# ------------------------------------------------------------------ Python model
def _python_model(M, cfg) -> str:
    doc = {
        "stamp": stamp(cfg),
        "piezoctl_version": piezoctl.__version__,
        "casadi_version": ca.__version__,
        "config_hash": config_hash(cfg),
        "layouts": {k: [[f, n] for f, n in L.fields] for k, L in sorted(M.layouts.items())},
        "p_ctrl": [float(v) for v in M.p_ctrl],
        "p_plant": [float(v) for v in M.p_plant],
        "x0": {k: [float(v) for v in M.x0(k)] for k in ("x_ctrl", "x_ctrl_ct", "x_plant", "x_base")},
        "sample_period": cfg["target"]["sample_period"],
        "reference": dict(cfg["reference"]),
        "functions": {k: f.serialize() for k, f in sorted(M.functions.items())},
    }
    return json.dumps(doc, indent=1, sort_keys=True) + "\n"


def _c_abi(M, cfg, precs, nc: int) -> str:
    doc = {
        "n_precomputed": nc,
        "stamp": stamp(cfg),
        "params": [[f, n] for f, n in M.layouts["p_ctrl"].fields],
        "init": [[f, n] for f, n in _init_fields(M)],
        "x_ctrl": [[f, n] for f, n in M.layouts["x_ctrl"].fields],
        "precisions": list(precs),
        "status": STATUS,
    }
    return json.dumps(doc, indent=1, sort_keys=True) + "\n"


#: status codes of piezo_ctrl_* (the header defines the same numbers)
STATUS = {"PIEZO_CTRL_OK": 0, "PIEZO_CTRL_ERR_NULL": -1, "PIEZO_CTRL_ERR_NOT_INITIALISED": -2,
          "PIEZO_CTRL_ERR_PARAM_NONFINITE": -3, "PIEZO_CTRL_ERR_PARAM_GAIN": -4,
          "PIEZO_CTRL_ERR_PARAM_BOUNDS": -5, "PIEZO_CTRL_ERR_PARAM_TS": -6,
          "PIEZO_CTRL_ERR_PARAM_LIMITS": -7, "PIEZO_CTRL_ERR_PARAM_INIT": -8,
          "PIEZO_CTRL_ERR_NONFINITE_INPUT": -9, "PIEZO_CTRL_ERR_NONFINITE_RESULT": -10,
          "PIEZO_CTRL_ERR_STATE_RANGE": -11}


def _status_defines() -> str:
    return "\n".join(f"#define {k} ({v})" for k, v in STATUS.items())


# ------------------------------------------------------------------ render / write / check
def render(cfg, precisions=("float", "double"), hoist: bool = True, loops: bool = True) -> dict:
    """{relative path: bytes} of the whole generated tree for *cfg*. ``hoist=False`` computes
    the parameter-only values in the step, ``loops=False`` emits the step's repeated
    statements flat (codegen/tape_loops.py): the references of the bit-for-bit tests."""
    precs = [p for p in ("float", "double") if p in precisions]
    M = piezoctl.build_model(cfg)
    kc = {}
    kp = {}
    for prec in precs:
        sfx, real, _ = PRECISIONS[prec]
        for key, base, store in (("controller_step", CTRL_KERNEL, kc), ("plant_step", PLANT_KERNEL, kp)):
            name = f"{base}_{sfx}"
            kf = kernel_function(M, key, name)
            dump = casadi_dump(kf, real)
            nc = 0
            if key == "controller_step":  # the firmware step: typed selects, hoisting, loops (emit_kernel)
                nc = hoisted_count(kf) if hoist else 0
                dump = emit_kernel(dump, kf, real, f"{PRECOMPUTE}_{sfx}" if nc else None, loops)
            store[prec] = (cgen_f32.host_abi_only(cgen_f32.postprocess(dump, name, real), name),
                           dict(cgen_f32.work_sizes(dump, name), nc=nc))
    files = {}
    line_maps = {}
    for prec in precs:
        sfx = PRECISIONS[prec][0]
        text = _ctrl_c(M, cfg, prec, *kc[prec])
        files[f"c/piezo_ctrl_{sfx}.c"] = text
        line_maps[f"piezo_ctrl_{sfx}"] = _store_lines(text)
        files[f"c/piezo_plant_{sfx}.c"] = _plant_c(cfg, prec, *kp[prec])
    files["c/piezo_ctrl.h"] = _ctrl_h(M, cfg, precs, {p: kc[p][1] for p in precs}, line_maps) \
        .replace("@STATUS_DEFINES@", _status_defines())
    files["c/piezo_ctrl_internal.h"] = _ctrl_internal_h(M, cfg, precs, {p: kc[p][1] for p in precs})
    files["c/piezo_plant.h"] = _plant_h(M, cfg, precs)
    files["c/piezo_plant_internal.h"] = _plant_internal_h(cfg, precs)
    files["c/README.md"] = _tmpl("c_README.md.in").substitute(STAMP=stamp(cfg))
    files["python/piezo_model.json"] = _python_model(M, cfg)
    files["python/c_abi.json"] = _c_abi(M, cfg, precs, kc[precs[0]][1]["nc"])
    files["python/piezo_model.py"] = _tmpl("piezo_model.py.in").substitute(STAMP=stamp(cfg))
    files["README.md"] = _tmpl("README.md.in").substitute(
        STAMP=stamp(cfg), PRECISIONS=", ".join(precs),
        FILES="\n".join(f"- `{k}`" for k in sorted(files) + ["README.md"]))
    return {k: v.encode("utf-8") for k, v in sorted(files.items())}


def existing_tree(out: Path) -> dict:
    """{relative path: bytes} of every file under *out* (empty if it does not exist), except
    Python's byte-code caches (``__pycache__``: an install compiles the shipped
    python/piezo_model.py; the cache is the interpreter's, never the generator's)."""
    out = Path(out)
    if not out.is_dir():
        return {}
    res = {}
    for p in sorted(out.rglob("*")):
        if p.is_file() and "__pycache__" not in p.relative_to(out).parts:
            res[p.relative_to(out).as_posix()] = p.read_bytes()
    return res


def stale_files(out: Path, files: dict) -> list[str]:
    """Paths that differ, are missing, or should not be there (each tagged)."""
    have = existing_tree(out)
    stale = []
    for k in sorted(set(files) | set(have)):
        if k not in have:
            stale.append(f"{k} (missing)")
        elif k not in files:
            stale.append(f"{k} (not generated)")
        elif have[k] != files[k]:
            stale.append(f"{k} (differs)")
    return stale


def write_tree(out: Path, files: dict) -> None:
    """Build the tree in a staging dir beside *out*, then swap it in
    (piezoctl.outdir.staged_dir: a second writer of the same *out* fails with one line)."""
    from piezoctl.outdir import staged_dir
    tops = {rel.split("/")[0] for rel in files}
    # a tree of these names only is a generated tree (compared file by file: no marker)
    with staged_dir(out, owned=lambda names: names <= tops, mark=False) as tmp:
        for rel, data in files.items():
            p = tmp / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            with open(p, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
