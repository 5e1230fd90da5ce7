"""Running float32 error bound of a generated kernel against the double model.

How the float32 bound is derived (no tuned constant)
----------------------------------------------------
:func:`f32_bound` walks the very CasADi tape the C was generated from (the
CSE'd kernel function of codegen.generate) and does Wilkinson's running
error analysis, one instruction at a time, vectorised over the vectors:

* every arithmetic result is rounded once: ``|fl(r) - r| <= u|r|`` with
  u = 2^-24 (round to nearest), plus 2^-149 for a subnormal result, plus
  2^-53 |r| for the double model's own rounding;
* operand errors propagate with the operation's local Lipschitz factor
  (``e(a*b) = |b|e_a + |a|e_b + e_a e_b``, ``e(a/b) = (e_a + |a/b| e_b) /
  (|b| - e_b)``, fmin/fmax/fabs/neg are 1-Lipschitz and exact);
* libm (expf, expm1f) is within ``LIBM_ULP`` = 2 float32 ulp of the exact
  result (the figure used for newlib vs. numpy in tests/test_target.py); the
  controller's tanh is the generated ``piezo_ctrl_tanhf``, within
  ``TANH_F32_ULP`` = 1.07 ulp (measured over every float32, see below), passed
  as ``tanh_ulp`` by the callers that bound the controller kernel, and its expm1 the
  generated ``piezo_ctrl_expm1f``, within ``EXPM1_F32_ULP`` = 1.19 ulp, passed as
  ``expm1_ulp`` (the default, LIBM_ULP, bounds it too);
* a constant is rounded to float32 once (the C literal carries ``f``);
* a comparison is exact, but if its operands' difference lies within their
  error bound the float code may take the other branch: the vector is then
  flagged *near a switching surface*, and the tape is re-evaluated with those
  comparisons flipped to get the other branch.

This is a first-order bound (products of two errors are kept where they
arise, but the bound itself is evaluated at the double values); the C
compiles with -std=c99, so GCC does not contract a*b+c into an FMA and every
operation of the tape is one IEEE single operation, in tape order.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np


U32 = 2.0 ** -24          #: unit roundoff of float32, round to nearest
U64 = 2.0 ** -53          #: the double model's own unit roundoff
SUBNORMAL = 2.0 ** -149   #: absolute rounding floor (smallest subnormal)
#: newlib expf/expm1f/tanhf vs exact, in float32 ulp. Measured for expf and expm1f on the
#: Cortex-M4F (QEMU; Debian's newlib 3.3.0, the fdlibm float versions) against newlib's double
#: exp/expm1 there, at every argument the tapes of the MCU-rate configs evaluate along 10 000
#: loop steps (+-2 ulp) and 2^14 float32 per binade of that range: max 0.841 ulp (expf) and
#: 0.747 ulp (expm1f), a sample and not every float32 (bench/libm_target.py; tests/test_pil.py
#: repeats a small one and fails above this constant).
LIBM_ULP = 2.0
#: Error bound of the generated float32 tanh (codegen/cgen_f32.py TANHF_C, called by
#: the f32 controller kernel for every tape tanh) against the exact tanh, in float32
#: ulp of the result: |t(x) - tanh x| <= TANH_F32_ULP * ulp(fl32(tanh x)), with
#: ulp(y) = np.spacing(np.float32(|y|)) as in _libm_err. Derivation: measured, not
#: estimated -- every positive finite float32 x (2^31 - 2^23 values; t is odd by
#: construction, so negative x are the mirror image) evaluated with the host build
#: of TANHF_C (-std=c99, no contraction: the operation-for-operation rounding of the
#: Cortex-M4F build) against glibc's double tanh (error <= 1 double ulp, i.e.
#: 2^-29 of a float32 ulp): max 1.0661 ulp at x = 0x1.8678c6p-1 (the exp range,
#: 0.75 <= |x| < 16; the polynomial range 2^-12 < |x| < 0.75: 0.9046 ulp), rounded up here.
#: tests/test_codegen.py repeats the exhaustive measurement (slow profile) and a
#: sampled one (default profile) and fails if either exceeds this constant.
TANH_F32_ULP = 1.07
#: The same bound relative to the exact result, in u = 2^-24 (the unit of
#: tests/test_sil.py's per-operation rounding |d_k| <= c u):
#: |t(x) - tanh x| <= TANH_F32_U * u * |tanh x|. Measured in the same run: max
#: 1.6685 u at x = 0x1.8326dp-1 (2^-12 < |x| < 0.75: 1.4624 u; |x| <= 2^-12 returns x:
#: relative error x^2/3 < 0.34 u).
TANH_F32_U = 1.67
#: Error bound of the generated float32 expm1 (codegen/cgen_f32.py EXPM1F_C, called by the
#: f32 controller kernel for every tape expm1: the sampled formulation's phi_1, and its
#: parameter-only ones in init) against the exact expm1, in float32 ulp of the result, as
#: TANH_F32_ULP. Measured the same way: every float32 x with 2^-25 <= |x| < 88.7228394 and
#: x > -17.32868 (the rest returns x, -1 or +Inf, checked value by value), host build
#: (-std=c99, no contraction) against glibc's double expm1: max 1.1840 ulp at
#: x = 0x1.118b52p+4 (k = 25, where (p + 1) 2 2^24 rounds twice; x < 0: 0.8475 ulp),
#: rounded up here. Below LIBM_ULP, which the bound keeps for newlib's expm1f (the plant).
#: tests/test_expm1f.py repeats the exhaustive measurement (slow profile) and a dense one.
EXPM1_F32_ULP = 1.19
#: The same relative to the exact result, in u = 2^-24: max 1.6288 u at x = 0x1.19debcp+0
#: (x < 0: 1.3817 u).
EXPM1_F32_U = 1.63

_OP = {getattr(ca, n): n[3:] for n in dir(ca) if n.startswith("OP_")}


def f32(x) -> np.ndarray:
    """Round to float32 and back: what the firmware receives."""
    return np.asarray(x, dtype=np.float32).astype(np.float64)


# ---------------------------------------------------------------- float32 bound


@dataclass
class Bound:
    """Model values, float32 error bounds and the other branches, per output.

    ``values``/``errors`` have one (n_vectors, output size) array per function
    output; ``alt`` is a list of (values, errors) pairs like them, one per
    alternative branch (each near comparison flipped alone, then all
    together), each with its own bound; ``near`` is True for
    vectors within their bound of a switching surface.
    """

    values: list
    errors: list
    alt: list
    near: np.ndarray


def _round_err(r: np.ndarray) -> np.ndarray:
    """Bound of one IEEE float32 rounding of the exact result r."""
    return (U32 + U64) * np.abs(r) + SUBNORMAL


def _libm_err(r: np.ndarray, ulp: float = LIBM_ULP) -> np.ndarray:
    return ulp * np.spacing(np.abs(r).astype(np.float32)).astype(np.float64) + U64 * np.abs(r)


def _minmax(op, a, b, ea, eb):
    """fmin/fmax are exact and 1-Lipschitz; when the operands' error
    intervals do not overlap the selected one is certain and only its error
    counts (a clip far from its bound passes the bound's exact value)."""
    lo_a = a + ea <= b - eb          # a surely below b
    lo_b = b + eb <= a - ea
    if op == "FMIN":
        r, certain_a, certain_b = np.minimum(a, b), lo_a, lo_b
    else:
        r, certain_a, certain_b = np.maximum(a, b), lo_b, lo_a
    return r, np.where(certain_a, ea, np.where(certain_b, eb, np.maximum(ea, eb)))


def _arith(op, a, b, ea, eb, tanh_ulp=LIBM_ULP, expm1_ulp=LIBM_ULP):
    """(value, error) of one arithmetic instruction (tanh within tanh_ulp ulp, expm1
    within expm1_ulp)."""
    with np.errstate(all="ignore"):
        if op == "ADD":
            r = a + b
            return r, ea + eb + _round_err(r)
        if op == "SUB":
            r = a - b
            return r, ea + eb + _round_err(r)
        if op == "MUL":
            r = a * b
            return r, np.abs(b) * ea + np.abs(a) * eb + ea * eb + _round_err(r)
        if op == "DIV":
            r = a / b
            den = np.abs(b) - eb
            e = np.where(den > 0, (ea + np.abs(r) * eb) / np.where(den > 0, den, 1), np.inf)
            return r, e + _round_err(r)
        if op == "SQ":
            r = a * a
            return r, 2 * np.abs(a) * ea + ea * ea + _round_err(r)
        if op == "TWICE":
            return 2 * a, 2 * ea  # exact scaling
        if op == "NEG":
            return -a, ea
        if op == "FABS":
            return np.abs(a), ea
        if op == "SIGN":
            # exact where the error interval keeps a's sign; where it reaches 0 the float
            # result may be any of -1, 0, 1: |sign(a)| + 1 covers every one of them
            r = np.sign(a)
            return r, np.where(np.abs(a) > ea, 0.0, np.abs(r) + 1.0)
        if op in ("FMIN", "FMAX"):
            return _minmax(op, a, b, ea, eb)
        if op == "EXP":
            r = np.exp(a)
            return r, r * np.expm1(ea) + _libm_err(r)
        if op == "EXPM1":
            # d/da expm1(a) = exp(a): the propagated error is exp(a)*expm1(ea) at most
            r = np.expm1(a)
            return r, np.exp(a) * np.expm1(ea) + _libm_err(r, expm1_ulp)
        if op == "TANH":
            r = np.tanh(a)
            # tanh' = 1 - tanh^2 <= 1, and smaller away from 0
            slope = np.where(np.abs(a) > ea, 1 - np.tanh(np.abs(a) - ea) ** 2, 1.0)
            return r, slope * ea + _libm_err(r, tanh_ulp)
        if op == "SQRT":
            r = np.sqrt(a)
            return r, np.where(a > ea, ea / (np.sqrt(np.maximum(a - ea, 0)) + r), np.sqrt(ea)) + _round_err(r)
    raise NotImplementedError(f"f32_bound: CasADi operation OP_{op} has no error rule")


def _compare(op, a, b, ea, eb):
    """(result, near): exact comparison, and whether float may take the other side."""
    d, E = a - b, ea + eb
    if op == "LE":
        res = d <= 0
        near = np.where(res, d + E > 0, d - E <= 0)
    elif op == "LT":
        res = d < 0
        near = np.where(res, d + E >= 0, d - E < 0)
    elif op == "EQ":
        res = d == 0
        near = np.where(res, E > 0, np.abs(d) <= E)
    elif op == "NE":
        res = d != 0
        near = np.where(res, np.abs(d) <= E, E > 0)
    else:
        raise NotImplementedError(op)
    return res.astype(float), near


def _eval_tape(fn, inputs, n, flip=None, tanh_ulp=LIBM_ULP, expm1_ulp=LIBM_ULP):
    """Evaluate fn's tape on the numeric inputs; see f32_bound.

    ``flip`` maps instruction index -> boolean row mask of comparisons to
    invert (the other branch).  Returns (outputs, errors, near per instr).
    """
    val = [None] * fn.sz_w()
    err = [None] * fn.sz_w()
    outs = [np.zeros((n, fn.nnz_out(i))) for i in range(fn.n_out())]
    errs = [np.zeros((n, fn.nnz_out(i))) for i in range(fn.n_out())]
    near_at = {}
    zero = np.zeros(n)
    unit = [False] * fn.sz_w()  # value provably in [-1, 1] in float and in exact arithmetic
    for k in range(fn.n_instructions()):
        op = _OP[fn.instruction_id(k)]
        i, o = fn.instruction_input(k), fn.instruction_output(k)
        unit_out = _unit_bounded(op, i, unit)
        if op == "INPUT":
            val[o[0]], err[o[0]] = inputs[i[0]][:, i[1]], zero
        elif op == "OUTPUT":
            outs[o[0]][:, o[1]], errs[o[0]][:, o[1]] = val[i[0]], err[i[0]]
        elif op == "CONST":
            c = fn.instruction_constant(k)
            val[o[0]] = np.full(n, c)
            err[o[0]] = np.full(n, abs(float(np.float32(c)) - c))
        elif op in ("LE", "LT", "EQ", "NE"):
            res, near = _compare(op, val[i[0]], val[i[1]], err[i[0]], err[i[1]])
            if flip is not None and k in flip:
                res = np.where(flip[k], 1 - res, res)
            near_at[k] = near
            val[o[0]], err[o[0]] = res, zero
        elif op in ("NOT", "AND", "OR"):
            a = val[i[0]] != 0
            res = ~a if op == "NOT" else (a & (val[i[1]] != 0) if op == "AND" else a | (val[i[1]] != 0))
            val[o[0]], err[o[0]] = res.astype(float), zero
        elif op == "IF_ELSE_ZERO":
            c = val[i[0]] != 0
            val[o[0]], err[o[0]] = np.where(c, val[i[1]], 0.0), np.where(c, err[i[1]], 0.0)
        else:
            b = val[i[1]] if len(i) > 1 else None
            eb = err[i[1]] if len(i) > 1 else None
            val[o[0]], err[o[0]] = _arith(op, val[i[0]], b, err[i[0]], eb, tanh_ulp, expm1_ulp)
        if o and op != "OUTPUT":
            if unit_out:  # both the exact and the float value lie in [-1, 1]
                err[o[0]] = np.minimum(err[o[0]], 1 + np.abs(val[o[0]]))
            unit[o[0]] = unit_out
    return outs, errs, near_at


def _unit_bounded(op, i, unit) -> bool:
    """tanh, and products / selections of such values, never leave [-1, 1];
    a rounding of such a product cannot either (1 is a float).  Used to cap
    the Lipschitz propagation where the argument's error is large."""
    if op == "TANH":
        return True
    if op == "MUL" or op == "SQ":
        return all(unit[j] for j in i)
    if op in ("IF_ELSE_ZERO",):
        return unit[i[1]]
    return False


def f32_bound(fn: ca.Function, inputs, tanh_ulp: float = LIBM_ULP, expm1_ulp: float = LIBM_ULP) -> Bound:
    """Float32 error bound of every output of ``fn`` at each input row.

    ``inputs``: one (n, nnz_in(i)) array per input (already float32-rounded);
    ``tanh_ulp``: error of the C's tanh (TANH_F32_ULP for the controller kernel,
    which calls the generated piezo_ctrl_tanhf; libm's LIBM_ULP otherwise); ``expm1_ulp``
    likewise (EXPM1_F32_ULP for the controller kernel's piezo_ctrl_expm1f).
    """
    inputs = [np.atleast_2d(np.asarray(x, dtype=float)) for x in inputs]
    n = inputs[0].shape[0]
    outs, errs, near_at = _eval_tape(fn, inputs, n, tanh_ulp=tanh_ulp, expm1_ulp=expm1_ulp)
    near = np.zeros(n, dtype=bool)
    for mask in near_at.values():
        near |= mask
    alts = []
    if near.any():
        # each switching surface on its own, then all of them at once
        flips = [{k: m} for k, m in near_at.items() if m.any()]
        if len(flips) > 1:
            flips.append({k: m for k, m in near_at.items() if m.any()})
        alts = [_eval_tape(fn, inputs, n, flip=f, tanh_ulp=tanh_ulp, expm1_ulp=expm1_ulp)[:2] for f in flips]
    return Bound(outs, errs, alts, near)


def within(got: np.ndarray, bound_values: np.ndarray, bound_errors: np.ndarray) -> np.ndarray:
    """Row-wise: every element of got within its bound (NaN never is)."""
    ok = np.abs(got - bound_values) <= bound_errors
    return ok.all(axis=1)
