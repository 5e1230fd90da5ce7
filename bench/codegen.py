"""Benchmark of the generated controller step (not a test): python bench/codegen.py [--gen DIR]

* instructions per step of piezo_ctrl_step_<sfx> with valgrind callgrind
  (--toggle-collect on the step function: inclusive count, repeatable);
* host ns per step (best of 5 runs of N steps, -O2);
* the floating-point operation count of the expression graph (lower bound).

The hand-written reference step (bench/ref_step.c) is not written yet: the
comparison column is reported as missing, not faked.
"""
from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import casadi as ca

from piezoctl.codegen import host, loader

HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "piezo_ctrl.h"
int main(int argc, char **argv) {
    piezo_ctrl_instance_SFX S;
    piezo_ctrl_params_SFX P = PIEZO_CTRL_PARAMS_DEFAULT_SFXU;
    piezo_ctrl_out_SFX o;
    REAL meas[2] = {0, 0}, ref[3] = {0, 0, 0};
    long i, n = argc > 1 ? atol(argv[1]) : 1000;
    struct timespec t0, t1;
    volatile REAL sink = 0;
    if (piezo_ctrl_init_SFX(&S, &P) != 0) return 1;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (i = 0; i < n; ++i) {
        ref[0] = (REAL)(1e-3 * (double)(i % 1000)); ref[1] = (REAL)0.5;
        meas[0] = (REAL)0.9 * ref[0]; meas[1] = (REAL)0.4;
        if (piezo_ctrl_step_SFX(&S, meas, ref, &o) != 0) return 2;
        sink += o.v;
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    printf("%.3f\n", ((double)(t1.tv_sec - t0.tv_sec) * 1e9 + (double)(t1.tv_nsec - t0.tv_nsec)) / (double)n);
    return 0;
}
"""

FLOPS = {ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_DIV, ca.OP_SQ, ca.OP_NEG, ca.OP_TWICE, ca.OP_TANH, ca.OP_EXP,
         ca.OP_FABS, ca.OP_FMIN, ca.OP_FMAX, ca.OP_LT, ca.OP_LE, ca.OP_IF_ELSE_ZERO, ca.OP_SQRT}


def flop_count(f: ca.Function) -> dict:
    ops = [f.instruction_id(k) for k in range(f.n_instructions())]
    names = {getattr(ca, n): n[3:].lower() for n in dir(ca) if n.startswith("OP_")}
    counts = {}
    for o in ops:
        if o in FLOPS:
            counts[names[o]] = counts.get(names[o], 0) + 1
    counts["total"] = sum(counts.values())
    return counts


def build_harness(gen: Path, prec: str, tmp: Path) -> Path:
    sfx = host.SFX[prec]
    real = "float" if prec == "float" else "double"
    src = tmp / f"bench_{sfx}.c"
    src.write_text(HARNESS.replace("SFXU", sfx.upper()).replace("SFX", sfx).replace("REAL", real))
    exe = tmp / f"bench_{sfx}"
    host.run([host.CC, "-std=c99", "-O2", "-g", f"-I{gen / 'c'}", src, gen / "c" / f"piezo_ctrl_{sfx}.c",
              "-o", exe, "-lm"], f"bench {sfx}")
    return exe


def callgrind_per_step(exe: Path, prec: str, tmp: Path, n=2000) -> float:
    sfx = host.SFX[prec]
    out = tmp / f"cg.{sfx}.out"
    subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}",
                    f"--toggle-collect=piezo_ctrl_step_{sfx}", str(exe), str(n)],
                   capture_output=True, text=True, check=True)
    m = re.search(r"^(?:summary|totals): (\d+)", out.read_text(), flags=re.M)
    return int(m.group(1)) / n


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--gen", default="generated")
    a = ap.parse_args(argv)
    gen = Path(a.gen)
    m = loader.load_model(gen)
    fl = flop_count(m.functions["controller_step"])
    import piezoctl
    from piezoctl.codegen.generate import kernel_function
    M = piezoctl.build_model(piezoctl.load_config())
    fl_cse = flop_count(kernel_function(M, "controller_step", "k"))
    print(f"expression graph: {fl['total']} flops ({fl}); after CSE (what the C runs): {fl_cse['total']} "
          f"({fl_cse})")
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for prec in ("float", "double"):
            exe = build_harness(gen, prec, tmp)
            ns = min(float(subprocess.run([str(exe), "200000"], capture_output=True, text=True,
                                          check=True).stdout) for _ in range(5))
            ir = callgrind_per_step(exe, prec, tmp) if host.have("valgrind") else float("nan")
            print(f"{prec:6s}: {ir:8.0f} instructions/step (callgrind), {ns:7.1f} ns/step (host -O2); "
                  f"hand-written reference: not available (bench/ref_step.c missing)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
