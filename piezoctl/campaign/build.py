"""The campaign's native build: firmware step + plant step + I/O glue + driver.c, one
shared library per (config structure, plant model), cached by a hash of its sources.

* The firmware step is the generated tree of the config (``codegen.generate.render``,
  the tree ``piezoctl run`` generates and SIL checks), compiled with the same strict
  flags as the SIL host build (``codegen.host``).
* The plant step of the Duhem models (``piezo``, ``piecewise_linear``: the config's own
  plant, in double precision, which stands for the real actuator) is the symbolic
  ``closed_loop.plant_step`` emitted per direction of travel, and per direction over the
  band alone, and a C branch picks one kernel per sample (``_directional_plant_files``).
  The generated ``piezo_plant_f64.c`` evaluates both sweeps over all three regions at
  every RK4 stage and then selects; the chosen kernel gives the same values (the
  docstring says why) with one sweep instead of two.
  Another hysteresis model is emitted here from its symbolic plant step the same way the
  generator emits the Duhem one; the Prandtl-Ishlinskii step twice, with and without the
  plays' switch times in its RK4 grid, and a C branch on the count of plays switching inside
  the sample picks one (``_play_plant_files``: the same values). Both integrate y, y' by RK4 at ``campaign.substeps``
  per sample (the simulator: ``simulation.substeps``); the integration error of that
  count against a fine reference is bounded in piezoctl/campaign/accuracy.py.
* ``campaign_io`` is the symbolic reference block and the simulator's sensor model
  (``piezoctl.sim.sampled._measure``) with the sensor's noise and quantization as
  run-time inputs, emitted the same way.

A :class:`BuildSpec` carries the source texts, so a worker on another machine (Dask)
compiles the same library from the same bytes; the key is a hash of the texts and the
command line.
"""
from __future__ import annotations

import ctypes
import hashlib
import json
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from types import SimpleNamespace

import numpy as np

#: sensor parameters of campaign_io, in order (the simulator's Measurement fields)
SENSOR_FIELDS = ("noise_y", "noise_y_dot", "quant_y", "quant_y_dot")
#: the Duhem models the generated plant step implements (hysteresis.shape_params)
DUHEM_MODELS = ("piezo", "piecewise_linear")
OPT = "-O2"  # the SIL host build's level (codegen.host.shared_lib)


@dataclass(frozen=True)
class BuildSpec:
    """Everything a worker needs to compile the case library: {file name: text}."""
    files: tuple            # ((name, text), ...)
    sources: tuple          # names of the .c files to compile
    precision: str          # controller precision (target.precision)
    defines: tuple

    @property
    def key(self) -> str:
        h = hashlib.sha256(repr((self.sources, self.precision, self.defines, OPT)).encode())
        for name, text in self.files:
            h.update(name.encode() + b"\0" + text.encode())
        return h.hexdigest()[:16]


def _emit(fun, real="double"):
    """(C text, work sizes) of a CasADi function, emitted as the generator emits the plant."""
    from piezoctl.codegen import cgen_f32
    from piezoctl.codegen.generate import casadi_dump

    dump = casadi_dump(fun, real)
    return cgen_f32.postprocess(dump, fun.name(), real), cgen_f32.work_sizes(dump, fun.name())


def io_function(M, y_dot_source):
    """campaign_io(k, x_plant, w, y_prev, sensor, ref_params) -> (meas, y_m, ref[3]).

    The reference is the symbolic block at the firmware's time k*Ts; the sensor is the
    simulator's model with its four parameters as inputs."""
    import casadi as ca
    from piezoctl.sim.sampled import _measure

    nxp = M.layouts["x_plant"].size
    k, xp, w, y_prev = ca.SX.sym("k"), ca.SX.sym("x_plant", nxp), ca.SX.sym("w", 2), ca.SX.sym("y_prev")
    s, rp = ca.SX.sym("sensor", len(SENSOR_FIELDS)), ca.SX.sym("ref_params", 3)
    mm = SimpleNamespace(y_dot_source=y_dot_source, **{f: s[i] for i, f in enumerate(SENSOR_FIELDS)})
    ref = M.functions["reference"](k * rp[2], rp[0], rp[1])
    meas, y_m = _measure(xp, w, y_prev, rp[2], mm, k)
    outs = ca.cse([meas, y_m, ref[0:3]])
    return ca.Function("campaign_io", [k, xp, w, y_prev, s, rp], outs,
                       ["k", "x_plant", "w", "y_prev", "sensor", "ref_params"], ["meas", "y_m", "ref"])


def _io_files(M, y_dot_source):
    fun = io_function(M, y_dot_source)
    body, ws = _emit(fun)
    nw = 1 if y_dot_source == "differenced" else 2  # a differenced y' takes no noise of its own
    c = ('#include <math.h>\n\n#include "campaign_io.h"\n\n#define casadi_real double\n'
         '#define CASADI_SYMBOL_EXPORT\n\n' + body)
    h = ("#ifndef CAMPAIGN_IO_H\n#define CAMPAIGN_IO_H\n#define casadi_int int\n"
         f"#define CAMPAIGN_IO_SZ_IW {ws['sz_iw']}\n#define CAMPAIGN_IO_SZ_W {ws['sz_w']}\n"
         f"#define CAMPAIGN_IO_NW {nw}\n"
         "int campaign_io(const double **arg, double **res, casadi_int *iw, double *w, int mem);\n"
         "int campaign_io_work(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, casadi_int *sz_w);\n"
         "int campaign_io_casadi_int_size(void);\nint campaign_io_casadi_real_size(void);\n"
         "#endif\n")
    return {"campaign_io.c": c, "campaign_io.h": h}


def _duhem_plant_header():
    return ('#ifndef CAMPAIGN_PLANT_H\n#define CAMPAIGN_PLANT_H\n#include "piezo_plant.h"\n'
            "#define CAMPAIGN_PLANT_NX PIEZO_PLANT_NX\n#define campaign_plant_step piezo_plant_step_f64\n"
            "#endif\n")


def _driver_files():
    pkg = resources.files("piezoctl.campaign")
    return {n: pkg.joinpath(n).read_text(encoding="utf-8") for n in ("driver.c", "campaign_driver.h",
                                                                      "campaign_noise.h")}


def generated_tree(cfg, render=None):
    """({name: text} of the generated C for *cfg*, the C ABI description c_abi.json)."""
    from piezoctl.codegen import generate

    files = (render or generate.render)(cfg)
    c = {k[2:]: v.decode("utf-8") for k, v in files.items() if k.startswith("c/") and k.endswith((".c", ".h"))}
    return c, json.loads(files["python/c_abi.json"])


def params_bytes(abi, M, precision) -> bytes:
    """piezo_ctrl_params_<sfx> of the config (its gains, bounds, Ts, initial estimates), as
    the SIL host loader fills it (codegen.loader), packed into bytes for the workers."""
    from piezoctl.codegen import loader

    ct = ctypes.c_float if precision == "float" else ctypes.c_double
    Init = loader._struct("Init", abi["init"], ct)
    Params = loader._struct("Params", abi["params"], ct, [("init", Init)])
    P, ps, xs = Params(), loader.slices(abi["params"]), loader.slices(abi["x_ctrl"])
    p_ctrl, x0 = np.asarray(M.p_ctrl, dtype=float).ravel(), M.x0("x_ctrl")
    for f, n in abi["params"]:
        v = p_ctrl[ps[f]]
        setattr(P, f, v[0] if n == 1 else (ct * n)(*v))
    for f, n in abi["init"]:
        v = x0[xs[f]]
        setattr(P.init, f, v[0] if n == 1 else (ct * n)(*v))
    return bytes(P)


def _emitted_plant_files(Mp, substeps):
    """campaign_plant.c/.h: the plant step of model *Mp* (its plant_step at *substeps*, CSE'd),
    emitted as the generator emits the Duhem one, for a plant hysteresis that has no
    generated file."""
    body, ws = _emit(plant_function(Mp, "campaign_plant_kernel", substeps))
    nx = Mp.layouts["x_plant"].size
    h = ("#ifndef CAMPAIGN_PLANT_H\n#define CAMPAIGN_PLANT_H\n#define casadi_int int\n"
         f"#define CAMPAIGN_PLANT_NX {nx}\n"
         "int campaign_plant_step(const double *x, double v0, double v1, double Ts, const double *p, "
         "double *x_next);\n"
         "int campaign_plant_kernel(const double **arg, double **res, casadi_int *iw, double *w, int mem);\n"
         "int campaign_plant_kernel_work(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, "
         "casadi_int *sz_w);\n"
         "int campaign_plant_kernel_casadi_int_size(void);\nint campaign_plant_kernel_casadi_real_size(void);\n"
         "#endif\n")
    c = ('#include <math.h>\n\n#include "campaign_plant.h"\n\n#define casadi_real double\n'
         '#define CASADI_SYMBOL_EXPORT\n\n' + body +
         "\nint campaign_plant_step(const double *x, double v0, double v1, double Ts, const double *p, "
         "double *x_next)\n{\n"
         f"    const double *arg[{ws['sz_arg']}];\n    double *res[{max(ws['sz_res'], 1)}];\n"
         f"    casadi_int iw[{max(ws['sz_iw'], 1)}];\n    double w[{max(ws['sz_w'], 1)}];\n"
         "    arg[0] = x;\n    arg[1] = &v0;\n    arg[2] = &v1;\n    arg[3] = &Ts;\n    arg[4] = p;\n"
         "    res[0] = x_next;\n    return campaign_plant_kernel(arg, res, iw, w, 0);\n}\n")
    return {"campaign_plant.c": c, "campaign_plant.h": h}


def plant_function(M, name, substeps, direction=None, regions=None, switches=True):
    """The symbolic plant step of model *M* (closed_loop.plant_step, RK4 at *substeps* per
    sample), CSE'd; *direction* +1 / -1 builds the sweep of that direction of travel only,
    *regions* the Duhem regions of hysteresis.REGIONS the ramp lies in, *switches* False a
    Prandtl-Ishlinskii step without the plays' switch times in its grid."""
    import casadi as ca
    from piezoctl.symbolic import closed_loop, hysteresis
    from piezoctl.symbolic.model import _dict_vec

    LXP, LP = M.layouts["x_plant"], M.layouts["p_plant"]
    (xp, XP), (pp, P) = LXP.sym(), LP.sym()
    v0, v1, Ts = ca.SX.sym("v0"), ca.SX.sym("v1"), ca.SX.sym("Ts")
    XPn = closed_loop.plant_step(P, XP, v0, v1, Ts, int(substeps), direction=direction,
                                 regions=regions or hysteresis.REGIONS, switches=switches)
    return ca.Function(name, [xp, v0, v1, Ts, pp], ca.cse([_dict_vec(LXP, XPn)]),
                       ["x", "v0", "v1", "Ts", "p_plant"], ["x_next"])


def switches_function(M, name):
    """The number of plays of a Prandtl-Ishlinskii plant that switch strictly inside the
    sample's ramp (prandtl_ishlinskii.interior_switches of switch_fractions), CSE'd."""
    import casadi as ca
    from piezoctl.symbolic import prandtl_ishlinskii

    LXP, LP = M.layouts["x_plant"], M.layouts["p_plant"]
    (xp, XP), (pp, P) = LXP.sym(), LP.sym()
    v0, v1, Ts = ca.SX.sym("v0"), ca.SX.sym("v1"), ca.SX.sym("Ts")
    n = prandtl_ishlinskii.interior_switches(prandtl_ishlinskii.switch_fractions(XP["pi_z"], v0, v1, P["pi_r_max"]))
    return ca.Function(name, [xp, v0, v1, Ts, pp], ca.cse([ca.SX(n)]), ["x", "v0", "v1", "Ts", "p_plant"], ["n"])


def _dispatched_plant_files(M, funs, comment, decls, body):
    """campaign_plant_<kernel>.c, one per CasADi function of *funs* ({symbol: function};
    separate files: each emitted kernel defines its own symbol prefix), campaign_plant.h, and
    campaign_plant.c: campaign_plant_step under the C comment *comment*, with work arrays for
    every kernel, the declarations *decls*, arg = (x, v0, v1, Ts, p), then the C lines *body*
    that call the kernels."""
    out, sz, protos = {}, dict(sz_arg=1, sz_res=1, sz_iw=1, sz_w=1), ""
    for name, fun in funs.items():
        body_c, ws = _emit(fun)
        sz = {k: max(v, ws[k]) for k, v in sz.items()}
        out[f"{name}.c"] = ('#include <math.h>\n\n#include "campaign_plant.h"\n\n#define casadi_real double\n'
                            '#define CASADI_SYMBOL_EXPORT\n\n' + body_c)
        protos += (f"int {name}(const double **arg, double **res, casadi_int *iw, double *w, int mem);\n"
                   f"int {name}_work(casadi_int *sz_arg, casadi_int *sz_res, casadi_int *sz_iw, casadi_int *sz_w);\n"
                   f"int {name}_casadi_int_size(void);\nint {name}_casadi_real_size(void);\n")
    out["campaign_plant.h"] = (
        "#ifndef CAMPAIGN_PLANT_H\n#define CAMPAIGN_PLANT_H\n#define casadi_int int\n"
        f"#define CAMPAIGN_PLANT_NX {M.layouts['x_plant'].size}\n"
        "int campaign_plant_step(const double *x, double v0, double v1, double Ts, const double *p, "
        "double *x_next);\n" + protos + "#endif\n")
    out["campaign_plant.c"] = (
        '#include <math.h>\n\n#include "campaign_plant.h"\n\n' + comment +
        "int campaign_plant_step(const double *x, double v0, double v1, double Ts, const double *p, "
        "double *x_next)\n{\n"
        f"    const double *arg[{sz['sz_arg']}];\n    double *res[{sz['sz_res']}];\n"
        f"    casadi_int iw[{sz['sz_iw']}];\n    double w[{sz['sz_w']}];\n" + decls +
        "    arg[0] = x;\n    arg[1] = &v0;\n    arg[2] = &v1;\n    arg[3] = &Ts;\n    arg[4] = p;\n" + body + "}\n")
    return out


#: the kernels of the Prandtl-Ishlinskii plant step: name -> switches in the grid
PLAY_KERNELS = {"split": True, "smooth": False}


def _play_plant_files(M, substeps):
    """campaign_plant_<kernel>.c: the Prandtl-Ishlinskii plant step with the plays' switch
    times in its RK4 grid ("split") and without ("smooth"), and the count of plays switching
    inside the sample; campaign_plant.c: campaign_plant_step running "smooth" when that count
    is 0, "split" otherwise.

    Exactness: with no f_i inside (0, 1), the split grid is the substeps' grid with pieces of
    zero length at 0 and Ts (fmin / fmax return one of their operands, so its other points are
    the substeps' own values); an RK4 step of length 0 adds h/6*(...) = 0, so both kernels give
    the same values. A sample switches a play once per play and half period of the reference,
    so the smooth kernel (substeps pieces, not substeps + N - 1) runs on almost every sample."""
    funs = {f"campaign_plant_{d}": plant_function(M, f"campaign_plant_{d}", substeps, switches=sw)
            for d, sw in PLAY_KERNELS.items()}
    funs["campaign_plant_switches"] = switches_function(M, "campaign_plant_switches")
    return _dispatched_plant_files(
        M, funs,
        "/* The plays' switch times in the RK4 grid only on a sample where a play switches inside\n"
        " * the ramp (piezoctl/campaign/build.py, _play_plant_files, says why the values are the same). */\n",
        "    double n_inside = 0.0;\n",
        "    res[0] = &n_inside;\n"
        "    if (campaign_plant_switches(arg, res, iw, w, 0)) return 1;\n"
        "    res[0] = x_next;\n"
        "    return n_inside > 0.5 ? campaign_plant_split(arg, res, iw, w, 0) : campaign_plant_smooth(arg, res, iw, w, 0);\n")


#: the kernels of the directional Duhem plant step: name -> (direction, regions)
DIRECTIONAL_KERNELS = {"up": (1, None), "down": (-1, None), "band_up": (1, ("band",)),
                       "band_down": (-1, ("band",))}
#: |v0|, |v1| <= v_s*(1 - 2^-30) puts every RK4 stage's point of the ramp inside the band:
#: a stage point is v0 + (v1 - v0)*(t/Ts), within a few ulps of [v0, v1]
BAND_INNER = "(1.0 - 0x1p-30)"


def _directional_plant_files(M, substeps):
    """campaign_plant_<kernel>.c: the Duhem plant step, one kernel per direction of travel,
    and per direction for a ramp inside the band; campaign_plant.c: campaign_plant_step
    choosing one.

    Exactness: every stage's ramp runs from v0 toward v1, so the sweep in the direction of
    v1 - v0 is the branch the symbolic if_else(v1 >= v0, up, down) selects; a Duhem region
    the ramp does not enter has a zero-length part (both ends clip to its edge), whose
    relax_segment is the identity exactly (exp(-0) = 1, p*0, expm1(-0)*x = -0), so leaving
    the below and above regions out of a ramp inside the band changes no value."""
    funs = {f"campaign_plant_{d}": plant_function(M, f"campaign_plant_{d}", substeps, s, regions)
            for d, (s, regions) in DIRECTIONAL_KERNELS.items()}
    v_s = M.layouts["p_plant"].index("v_s").start
    return _dispatched_plant_files(
        M, funs,
        "/* One sweep of the exact ramp per RK4 stage, the one the symbolic select takes: in the\n"
        " * direction of v1 - v0, and over the band alone when the whole ramp lies in it\n"
        " * (piezoctl/campaign/build.py, _directional_plant_files, says why the values are the same). */\n",
        f"    const double inner = p[{v_s}] * {BAND_INNER};\n",
        "    res[0] = x_next;\n"
        "    if (fabs(v0) <= inner && fabs(v1) <= inner)\n"
        "        return v1 >= v0 ? campaign_plant_band_up(arg, res, iw, w, 0) : campaign_plant_band_down(arg, res, iw, w, 0);\n"
        "    return v1 >= v0 ? campaign_plant_up(arg, res, iw, w, 0) : campaign_plant_down(arg, res, iw, w, 0);\n")


#: the plant step a Duhem case runs: "directional" (the default), "generated"
#: (generated/c/piezo_plant_f64.c, both sweeps and a select) or "emitted" (the symbolic
#: plant_step emitted whole, the path of the other hysteresis models)
DUHEM_PLANTS = ("directional", "generated", "emitted")


#: the plant step a Prandtl-Ishlinskii case runs: "switched" (the default: the grid with the
#: plays' switch times only on a sample with a switch inside, _play_plant_files) or "emitted"
#: (the symbolic plant_step emitted whole)
PLAY_PLANTS = ("switched", "emitted")


def spec_for(cfg, M, model, plant_model=None, render=None, duhem_plant="directional", substeps=None,
             play_plant="switched"):
    """(BuildSpec, params bytes) of the case library for plant hysteresis *model*.

    The plant step integrates y, y' by RK4 at *substeps* per sample (default
    ``campaign.substeps``; docs/campaign.md gives its integration error). The Duhem models
    run the plant step *duhem_plant* (DUHEM_PLANTS; "generated" is the generated file, at
    ``simulation.substeps``); another model's plant step is emitted from *plant_model*
    (the symbolic model built with it); a Prandtl-Ishlinskii plant's, *play_plant* (PLAY_PLANTS)."""
    if duhem_plant not in DUHEM_PLANTS:
        raise ValueError(f"duhem_plant: one of {DUHEM_PLANTS}, got {duhem_plant!r}")
    if play_plant not in PLAY_PLANTS:
        raise ValueError(f"play_plant: one of {PLAY_PLANTS}, got {play_plant!r}")
    n = int(cfg["campaign"]["substeps"] if substeps is None else substeps)
    prec = cfg["target"]["precision"]
    sfx = {"float": "f32", "double": "f64"}[prec]
    files, abi = generated_tree(cfg, render)
    files.update(_io_files(M, cfg["measurement"]["y_dot_source"]))
    plant_srcs = ("campaign_plant.c",)
    pm = plant_model if plant_model is not None else M
    if model in DUHEM_MODELS and duhem_plant == "generated":
        if n != int(cfg["simulation"]["substeps"]):
            raise ValueError(f"duhem_plant 'generated' integrates at simulation.substeps, not {n}")
        files["campaign_plant.h"] = _duhem_plant_header()
        plant_srcs = ("piezo_plant_f64.c",)
    elif model in DUHEM_MODELS and duhem_plant == "directional":
        files.update(_directional_plant_files(pm, n))
        plant_srcs = ("campaign_plant.c", *(f"campaign_plant_{d}.c" for d in DIRECTIONAL_KERNELS))
    elif model == "prandtl_ishlinskii" and play_plant == "switched":
        files.update(_play_plant_files(pm, n))
        plant_srcs = ("campaign_plant.c", *(f"campaign_plant_{d}.c" for d in (*PLAY_KERNELS, "switches")))
    else:
        files.update(_emitted_plant_files(pm, n))
    files.update(_driver_files())
    srcs = ("driver.c", "campaign_io.c", f"piezo_ctrl_{sfx}.c", *plant_srcs)
    defines = ("-DCAMPAIGN_CTRL_F64",) if prec == "double" else ()
    return BuildSpec(tuple(sorted(files.items())), srcs, prec, defines), params_bytes(abi, M, prec)


def library(spec: BuildSpec) -> Path:
    """Compile (once per key, on this machine) and return the shared library's path."""
    from piezoctl.codegen import host

    out = host.cache_dir() / f"campaign-{spec.key}.so"
    if out.exists():
        return out
    src_dir = host.cache_dir() / f"campaign-{spec.key}-src"
    src_dir.mkdir(parents=True, exist_ok=True)
    for name, text in spec.files:
        p = src_dir / name
        tmp = p.with_name(p.name + f".tmp{os.getpid()}")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, p)
    tmp = out.with_name(out.name + f".tmp{os.getpid()}")
    cmd = [host.CC, *host.warning_flags(spec.precision), OPT, "-shared", "-fPIC", f"-I{src_dir}",
           *spec.defines, *[src_dir / s for s in spec.sources], "-o", tmp, "-lm"]
    host.run(cmd, "build campaign driver")
    os.replace(tmp, out)
    return out
