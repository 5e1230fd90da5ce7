"""Load the generated artefacts into Python.

* :func:`load_model` -- the evaluated Python model (generated/python/piezo_model.json):
  the symbolic model's casadi.Functions, deserialized, without rebuilding symbolic/.
* :class:`HostLib` -- a host build of generated/c through ctypes. Before it
  trusts the library it reads ``piezo_ctrl_kernel_<sfx>_casadi_real_size()`` and
  ``..._casadi_int_size()`` and refuses a mismatch (``casadi.external`` would
  return garbage for a float library and crash with 32-bit ints).
"""
from __future__ import annotations

import ctypes
import json
from pathlib import Path
from types import SimpleNamespace

import casadi as ca
import numpy as np

DEFAULT_DIR = Path("generated")
_CT = {"float": (ctypes.c_float, np.float32, 4, "f32"), "double": (ctypes.c_double, np.float64, 8, "f64")}


class LoaderError(RuntimeError):
    """The artefact does not match what the loader expects (size, version, layout)."""


def load_model(gen_dir=DEFAULT_DIR):
    """The serialized model: functions, layouts (name -> [(field, n)]), p_ctrl, p_plant, x0."""
    path = Path(gen_dir) / "python" / "piezo_model.json"
    doc = json.loads(path.read_text(encoding="utf-8"))
    if doc["casadi_version"] != ca.__version__:
        raise LoaderError(f"{path}: serialized by CasADi {doc['casadi_version']}, running {ca.__version__}")
    funcs = {k: ca.Function.deserialize(s) for k, s in doc["functions"].items()}
    return SimpleNamespace(functions=funcs, layouts={k: [tuple(f) for f in v] for k, v in doc["layouts"].items()},
                           p_ctrl=np.array(doc["p_ctrl"]), p_plant=np.array(doc["p_plant"]),
                           x0={k: np.array(v) for k, v in doc["x0"].items()}, stamp=doc["stamp"],
                           sample_period=doc["sample_period"], reference=doc["reference"],
                           config_hash=doc["config_hash"])


def slices(fields):
    out, i = {}, 0
    for name, n in fields:
        out[name] = slice(i, i + n)
        i += n
    return out


def _struct(name, fields, ct, extra=()):
    members = [(f, ct if n == 1 else ct * n) for f, n in fields] + list(extra)
    return type(name, (ctypes.Structure,), {"_fields_": members})


class HostLib:
    """ctypes view of libpiezo_<sfx>.so (controller API + raw kernels + plant step)."""

    def __init__(self, lib_path, precision: str, gen_dir=DEFAULT_DIR):
        if precision not in _CT:
            raise LoaderError(f"precision must be float or double, got {precision!r}")
        self.ct, self.np, size, self.sfx = _CT[precision]
        self.precision = precision
        self.lib = ctypes.CDLL(str(lib_path))
        self._check_abi(size)
        abi = json.loads((Path(gen_dir) / "python" / "c_abi.json").read_text(encoding="utf-8"))
        self.status = abi["status"]
        self.nc = int(abi.get("n_precomputed", 0))  # the step's parameter-only values (arg[4])
        self.params_fields, self.init_fields, self.x_fields = abi["params"], abi["init"], abi["x_ctrl"]
        self.nx = sum(n for _, n in self.x_fields)
        self.np_ = sum(n for _, n in self.params_fields)
        Init = _struct("Init", self.init_fields, self.ct)
        self.Params = _struct("Params", self.params_fields, self.ct, [("init", Init)])
        self.Out = type("Out", (ctypes.Structure,), {"_fields_": [("v", self.ct), ("tau_pd", self.ct),
                                                                  ("saturated", ctypes.c_int)]})
        self._bind()

    # ---------------------------------------------------------------- ABI
    def _probe(self, name):
        try:
            fn = getattr(self.lib, name)
        except AttributeError:
            raise LoaderError(f"{name} not exported: not a piezoctl-generated library") from None
        fn.restype, fn.argtypes = ctypes.c_int, []
        return fn()

    def _check_abi(self, real_size):
        for k in ("piezo_ctrl_kernel", "piezo_plant_kernel"):
            r = self._probe(f"{k}_{self.sfx}_casadi_real_size")
            i = self._probe(f"{k}_{self.sfx}_casadi_int_size")
            if r != real_size:
                raise LoaderError(f"{k}_{self.sfx}: library casadi_real is {r} bytes, expected {real_size} "
                                  f"({self.precision}); refusing to load")
            if i != ctypes.sizeof(ctypes.c_int):
                raise LoaderError(f"{k}_{self.sfx}: library casadi_int is {i} bytes, expected "
                                  f"{ctypes.sizeof(ctypes.c_int)} (int); refusing to load")

    def _bind(self):
        P = ctypes.POINTER
        L, s = self.lib, self.sfx
        self.inst_size = 0
        vp = ctypes.c_void_p
        for name, args in (("init", [vp, P(self.Params)]), ("reset", [vp]),
                           ("step", [vp, P(self.ct), P(self.ct), P(self.Out)]),
                           ("set_state", [vp, P(self.ct)])):
            fn = getattr(L, f"piezo_ctrl_{name}_{s}")
            fn.restype, fn.argtypes = ctypes.c_int, args
            setattr(self, f"_{name}", fn)
        self._state = getattr(L, f"piezo_ctrl_state_{s}")
        self._state.restype, self._state.argtypes = P(self.ct), [vp]
        self._kernel = getattr(L, f"piezo_ctrl_kernel_{s}")
        self._kernel.restype = ctypes.c_int
        if self.nc:
            self._precompute = getattr(L, f"piezo_ctrl_precompute_{s}")
            self._precompute.restype, self._precompute.argtypes = None, [P(self.ct), P(self.ct)]
        self._plant = getattr(L, f"piezo_plant_step_{s}")
        self._plant.restype = ctypes.c_int
        self._plant.argtypes = [P(self.ct), self.ct, self.ct, self.ct, P(self.ct), P(self.ct)]

    # ---------------------------------------------------------------- helpers
    def arr(self, x):
        a = np.ascontiguousarray(np.asarray(x, dtype=self.np).ravel())
        return a, a.ctypes.data_as(ctypes.POINTER(self.ct))

    def params(self, p_ctrl, x0):
        """Params struct from the packed p_ctrl vector and an x_ctrl initial state."""
        P = self.Params()
        ps, xs = slices(self.params_fields), slices(self.x_fields)
        for f, n in self.params_fields:
            v = np.asarray(p_ctrl)[ps[f]]
            setattr(P, f, v[0] if n == 1 else (self.ct * n)(*v))
        for f, n in self.init_fields:
            v = np.asarray(x0)[xs[f]]
            setattr(P.init, f, v[0] if n == 1 else (self.ct * n)(*v))
        return P

    # ---------------------------------------------------------------- raw kernel
    def kernel(self, x, meas, ref, p):
        """Raw CasADi kernel: (x_next, v, tau_pd, saturated), in this precision (its
        parameter-only values computed from p first, as init does)."""
        ins = [self.arr(a) for a in (x, meas, ref, p)]
        if self.nc:
            c = np.zeros(self.nc, dtype=self.np)
            self._precompute(ins[3][1], c.ctypes.data_as(ctypes.POINTER(self.ct)))
            ins.append((c, c.ctypes.data_as(ctypes.POINTER(self.ct))))
        outs = [np.zeros(n, dtype=self.np) for n in (self.nx, 1, 1, 1)]
        argv = (ctypes.POINTER(self.ct) * len(ins))(*[c for _, c in ins])
        resv = (ctypes.POINTER(self.ct) * 4)(*[o.ctypes.data_as(ctypes.POINTER(self.ct)) for o in outs])
        w = (self.ct * 256)()
        iw = (ctypes.c_int * 256)()
        rc = self._kernel(argv, resv, iw, w, 0)
        if rc != 0:
            raise LoaderError(f"kernel returned {rc}")
        return outs[0], outs[1][0], outs[2][0], outs[3][0]

    def plant_step(self, x, v0, v1, Ts, p):
        (xa, xc), (pa, pc) = self.arr(x), self.arr(p)
        out = np.zeros(len(xa), dtype=self.np)
        self._plant(xc, self.ct(v0), self.ct(v1), self.ct(Ts), pc, out.ctypes.data_as(ctypes.POINTER(self.ct)))
        return out


class Instance:
    """One piezo_ctrl_instance_<sfx> in a Python-owned buffer (size from the header's struct)."""

    def __init__(self, host: HostLib, inst_size: int):
        self.h = host
        self.buf = ctypes.create_string_buffer(inst_size)
        self.ptr = ctypes.cast(self.buf, ctypes.c_void_p)

    def init(self, params) -> int:
        return self.h._init(self.ptr, ctypes.byref(params))

    def reset(self) -> int:
        return self.h._reset(self.ptr)

    def step(self, meas, ref):
        (ma, mc), (ra, rc_) = self.h.arr(meas), self.h.arr(ref)
        out = self.h.Out()
        rc = self.h._step(self.ptr, mc, rc_, ctypes.byref(out))
        return rc, out

    def state(self):
        p = self.h._state(self.ptr)
        return np.ctypeslib.as_array(p, shape=(self.h.nx,)).copy()

    def set_state(self, x) -> int:
        xa, xc = self.h.arr(x)
        return self.h._set_state(self.ptr, xc)

    def raw(self) -> bytes:
        return bytes(self.buf)


def instance_size(gen_dir, precision: str) -> int:
    """sizeof(piezo_ctrl_instance_<sfx>) from a tiny probe compiled against the header."""
    from . import host
    sfx = _CT[precision][3]
    src = host.cache_dir() / f"probe_size_{sfx}.c"
    inc = (Path(gen_dir) / "c").resolve()
    src.write_text(f'#include <stdio.h>\n#include "piezo_ctrl.h"\nint main(void) {{ printf("%u\\n", '
                   f'(unsigned)sizeof(piezo_ctrl_instance_{sfx})); return 0; }}\n')
    exe = host.build([src], f"probe_size_{sfx}", precision, shared=False, include=[inc])
    import subprocess
    return int(subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout)


def open_host(gen_dir=DEFAULT_DIR, precision="double", opt="-O2"):
    """Build (cached) and load the host library; returns (HostLib, instance factory)."""
    from . import host
    lib = HostLib(host.shared_lib(gen_dir, precision, opt), precision, gen_dir)
    size = instance_size(gen_dir, precision)
    return lib, (lambda: Instance(lib, size))
