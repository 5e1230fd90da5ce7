"""Error of newlib's expf and expm1f on the Cortex-M4F, where the firmware calls them.

codegen/f32_bound.py takes every libm call of the float32 kernels as within LIBM_ULP
float32 ulp of the exact result. The plant step (and the controller's exponentials that the
generated code leaves to newlib) call newlib's expf/expm1f (the fdlibm float versions in
Debian's newlib 3.3.0 for thumb/v7e-m+fp). This bench measures their error on the target
(QEMU mps2-an386, bench/libm_target.c) against newlib's double exp/expm1 there, at

* every argument the tapes of a config evaluate along the model's closed loop (n steps),
  rounded to float32, and the 2 float32 neighbours on either side of each;
* a stratified sample of the argument range that occurs: 2^k evenly spaced float32 in every
  binade between the smallest and the largest |argument|.

Usage: python bench/libm_target.py [--config FILE] [--steps N] [--per-binade K]
Prints one line per function: the largest error in float32 ulp, its argument, the count.
Hand-written: no library measures a target libm under emulation.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def tape_arguments(fn, inputs, n) -> dict[str, np.ndarray]:
    """Arguments of the tape's EXP and EXPM1 instructions, evaluated in double."""
    from piezoctl.codegen import f32_bound as fb

    val, out = [None] * fn.sz_w(), {}
    cmp_ = {"LE": np.less_equal, "LT": np.less, "EQ": np.equal, "NE": np.not_equal}
    for k in range(fn.n_instructions()):
        op = fb._OP[fn.instruction_id(k)]
        i, o = fn.instruction_input(k), fn.instruction_output(k)
        if op == "OUTPUT":
            continue
        if op == "INPUT":
            val[o[0]] = inputs[i[0]][:, i[1]]
        elif op == "CONST":
            val[o[0]] = np.full(n, fn.instruction_constant(k))
        elif op in cmp_:
            val[o[0]] = cmp_[op](val[i[0]], val[i[1]]).astype(float)
        elif op in ("NOT", "AND", "OR"):
            a = val[i[0]] != 0
            r = ~a if op == "NOT" else (a & (val[i[1]] != 0) if op == "AND" else a | (val[i[1]] != 0))
            val[o[0]] = r.astype(float)
        elif op == "IF_ELSE_ZERO":
            val[o[0]] = np.where(val[i[0]] != 0, val[i[1]], 0.0)
        else:
            b = val[i[1]] if len(i) > 1 else None
            if op in ("EXP", "EXPM1"):
                out.setdefault(op, []).append(val[i[0]].copy())
            zero = np.zeros(n)
            val[o[0]] = fb._arith(op, val[i[0]], b, zero, None if b is None else zero)[0]
    return {k: np.concatenate(v) for k, v in out.items()}


def loop_arguments(cfg, steps: int) -> np.ndarray:
    """Every exp/expm1 argument of the controller and plant tapes along the model loop."""
    from piezoctl.codegen.target import pil

    S = pil.setup(cfg)
    refs = pil.references(S, steps)
    Z, V = pil.model_loop(S, refs)
    npl, n = S.M.layouts["x_plant"].size, steps
    xp, xc = Z[:-1, :npl], Z[:-1, npl:]
    args = [tape_arguments(S.ctrl, [xc, xp[:, :2], refs, np.tile(S.p_ctrl, (n, 1))], n),
            tape_arguments(S.plant, [xp, xc[:, S.v_index:S.v_index + 1], V[:, None], np.full((n, 1), S.Ts),
                                     np.tile(S.p_plant, (n, 1))], n)]
    return np.unique(np.concatenate([a for d in args for a in d.values()]).astype(np.float32))


def ranges(xs: np.ndarray, per_binade: int) -> tuple[list, list]:
    """(bits, count, stride) lines: each argument +-2 ulp (merged), and per_binade evenly
    spaced float32 in every binade of each sign the arguments span."""
    bits = np.sort(xs.view(np.uint32).astype(np.int64))
    lines, lo, hi = [], None, None
    for b in bits:                       # same sign: bit order is magnitude order
        if lo is not None and b - 2 <= hi + 1 and (b >> 31) == (lo >> 31):
            hi = b + 2
        else:
            if lo is not None:
                lines.append((lo, hi - lo + 1, 1))
            lo, hi = b - 2, b + 2
    lines.append((lo, hi - lo + 1, 1))
    binades = []
    for sign in (0, 1):
        mag = np.abs(xs[(xs < 0) == bool(sign)]).astype(np.float64)
        mag = mag[mag > 0]
        if not len(mag):
            continue
        for e in range(int(np.floor(np.log2(mag.min()))), int(np.floor(np.log2(mag.max()))) + 1):
            start = int(np.float32(2.0 ** e).view(np.uint32)) | (sign << 31)
            binades.append((start, per_binade, 2 ** 23 // per_binade))
    return [[(int(a) & 0xFFFFFFFF, int(c), int(s)) for a, c, s in ls] for ls in (lines, binades)]


def build(out: Path) -> Path:
    from piezoctl.codegen.target import build as target

    fw = target.FIRMWARE_DIR
    obj = target.compile_object(HERE / "libm_target.c", out / "obj", [fw],
                                ("-Wno-double-promotion", "-Wno-conversion"))
    return target.link_firmware([obj], out / "libm_target.elf", [fw])


def measure(cfg, steps: int, per_binade: int) -> dict:
    """{(function, "loop" | "binades"): (max ulp, argument)} on the target, and the argument set."""
    from piezoctl.codegen.target import build as target

    xs = loop_arguments(cfg, steps)
    near, binades = ranges(xs, per_binade)
    lines = near + binades
    with tempfile.TemporaryDirectory(prefix="piezoctl-libm-") as tmp:
        elf = build(Path(tmp))
        stdin = "".join(f"{b:08x} {c:08x} {s:08x}\n" for b, c, s in lines).encode()
        rc, out = target.run_qemu(elf, stdin, timeout=3600)
    rows = target.decode_f32_lines(out).astype(np.float64)
    if rc != 0 or len(rows) != len(lines):
        raise target.ToolchainError(f"libm_target: firmware exited {rc} after {len(rows)} of {len(lines)} lines")
    res = {"arguments": xs, "evaluated": sum(c for _, c, _ in lines)}
    for part, r in (("loop", rows[:len(near)]), ("binades", rows[len(near):])):
        for name, col in (("expf", 0), ("expm1f", 2)):
            j = int(np.argmax(r[:, col]))
            res[name, part] = (float(r[j, col]), float(r[j, col + 1]))
    return res


def main(argv=None) -> int:
    import piezoctl

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--per-binade", type=int, default=2 ** 14)
    a = ap.parse_args(argv)
    t0 = time.time()
    res = measure(piezoctl.load_config(a.config), a.steps, a.per_binade)
    xs = res["arguments"]
    print(f"libm_target: config {a.config or 'default'}, {len(xs)} distinct float32 arguments in "
          f"[{xs.min():.6g}, {xs.max():.6g}] over {a.steps} loop steps; {res['evaluated']} evaluated on "
          f"qemu-system-arm mps2-an386 in {time.time() - t0:.0f} s")
    for part, what in (("loop", "at the loop's arguments +-2 ulp"),
                       ("binades", f"{a.per_binade} per binade of |x| in [{np.abs(xs[xs != 0]).min():.3g}, "
                                   f"{np.abs(xs).max():.3g}]")):
        for name in ("expf", "expm1f"):
            ulp, x = res[name, part]
            print(f"  newlib {name}, {what}: max {ulp:.4f} float32 ulp at x = {x.hex()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
