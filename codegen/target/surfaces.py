"""Switching surfaces of a kernel tape, each comparison named by what it tests.

The float32 bound (:mod:`piezoctl.codegen.f32_bound`) flags a vector *near a
switching surface* when a comparison of the tape lies within its rounding bound;
the PIL check then accepts the model's branch or the flipped one. A count of
"near" vectors says nothing until it says which comparison: an accumulator
transfer |res + inc| > 2^-12 |hi| is near on almost every vector at a fast
sample rate, but hi + res (the value compared) is the same on both sides, while
a flip of v = +-v_s or of the sign of v'_nn changes the command. This module
names every comparison of the tape by the inputs and constants it reads
(:func:`comparison_names`) and counts, per surface, the vectors near it, those
where its flip changes a compared output beyond the bound (consequential), and
those the firmware answered on the flipped branch (:func:`surface_table`).

Hand-written because the tape is CasADi's instruction list: nothing names its
comparisons; the names come from the config layouts of the kernel's inputs.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..f32_bound import _OP, _eval_tape, within

_COMPARE = ("LE", "LT", "EQ", "NE")
_PROJECTED = {"theta_p": "theta_p_hat", "mu": "mu_hat", "K_a_hat": "K_a_hat", "kappa_ff": "kappa_ff",
              "kappa_ffd": "kappa_ffd"}


def _symbols(fn: ca.Function, layouts: list) -> list[ca.SX]:
    """One SX column per kernel input, its elements named input.field[i]."""
    out = []
    for j, L in enumerate(layouts):
        names = []
        for field, size in (L.fields if L is not None else [(fn.name_in(j), fn.nnz_in(j))]):
            names += [field] if size == 1 else [f"{field}[{i}]" for i in range(size)]
        out.append(ca.vertcat(*[ca.SX.sym(f"{fn.name_in(j)}.{n}") for n in names]))
    return out


def _field(sym: str) -> str:
    """x.W_hat[3] -> W_hat; p.theta_p_max[0] -> theta_p_max."""
    return sym.split(".", 1)[1].split("[")[0]


def _walk(fn: ca.Function, syms):
    """SX value of every tape register, and for each comparison instruction its
    operand expressions and the instructions that read its result."""
    val = [None] * fn.sz_w()
    producer = [None] * fn.sz_w()
    comps, readers = {}, {}
    for k in range(fn.n_instructions()):
        op = _OP[fn.instruction_id(k)]
        i, o = fn.instruction_input(k), fn.instruction_output(k)
        for r in i if op not in ("INPUT", "CONST") else ():
            if producer[r] is not None:
                readers.setdefault(producer[r], []).append((k, op))
        if op == "OUTPUT":
            continue
        if op == "INPUT":
            v = syms[i[0]][i[1]]
        elif op == "CONST":
            v = ca.SX(fn.instruction_constant(k))
        else:
            a = val[i[0]]
            b = val[i[1]] if len(i) > 1 else None
            v = _SX_OPS[op](a, b)
            if op in _COMPARE:
                comps[k] = (a, b)
        val[o[0]], producer[o[0]] = v, k
    return comps, readers


_SX_OPS = {
    "ADD": lambda a, b: a + b, "SUB": lambda a, b: a - b, "MUL": lambda a, b: a * b,
    "DIV": lambda a, b: a / b, "SQ": lambda a, b: a * a, "TWICE": lambda a, b: 2 * a,
    "NEG": lambda a, b: -a, "FABS": lambda a, b: ca.fabs(a), "FMIN": ca.fmin, "FMAX": ca.fmax,
    "EXP": lambda a, b: ca.exp(a), "EXPM1": lambda a, b: ca.expm1(a), "TANH": lambda a, b: ca.tanh(a),
    "SQRT": lambda a, b: ca.sqrt(a), "LE": lambda a, b: a <= b, "LT": lambda a, b: a < b,
    "EQ": lambda a, b: a == b, "NE": lambda a, b: a != b, "NOT": lambda a, b: ca.logic_not(a),
    "AND": ca.logic_and, "OR": ca.logic_or, "IF_ELSE_ZERO": lambda a, b: ca.if_else(a, b, 0),
}


def _names_in(e: ca.SX) -> list[str]:
    return sorted({s.name() for s in ca.symvar(e)})


def _is_transfer_threshold(e: ca.SX, ratio: float) -> bool:
    """ratio * |hi| (symbolic.projection.accumulate's threshold)."""
    return (e.is_op(ca.OP_MUL) and any(e.dep(j).is_constant() and float(e.dep(j)) == ratio
                                       and e.dep(1 - j).is_op(ca.OP_FABS) for j in (0, 1)))


def _transfer_state(e: ca.SX) -> str:
    """Field of hi in ratio * |hi|: an input state, or for hi computed in the step the
    state fields it reads (the split value hi of v is v_acc)."""
    fab = e.dep(0) if e.dep(0).is_op(ca.OP_FABS) else e.dep(1)
    x = [_field(n) for n in _names_in(fab) if n.startswith("x.")]
    return x[0] if len(set(x)) == 1 else "/".join(sorted(set(x)))


def _shallow(e: ca.SX, depth: int = 2) -> set[str]:
    """Fields of the inputs an expression reads within ``depth`` operations: what a
    comparison tests directly (v - v_s), not what its operands were computed from."""
    if e.is_symbolic():
        return {_field(e.name())}
    if depth == 0 or e.is_constant():
        return set()
    return set().union(*(_shallow(e.dep(j), depth - 1) for j in range(e.n_dep())))


def _describe(a: ca.SX, b: ca.SX, ratio: float) -> str:
    for hi_side in (a, b):
        if _is_transfer_threshold(hi_side, ratio):
            return f"accumulator transfer |res+inc| > 2^-12|hi| ({_transfer_state(hi_side)})"
    direct = _shallow(a) | _shallow(b)
    consts = [float(e) for e in (a, b) if e.is_constant()]
    if direct == {"primed"}:
        return "primed flag (first sample)"
    if {"v", "v_s"} <= direct:
        return "hysteresis band v = +-v_s"
    for prefix, state in _PROJECTED.items():
        if {f"{prefix}_min", f"{prefix}_max", f"{state}_min", f"{state}_max"} & direct:
            return f"projection bound ({state})"
    if consts == [0.0]:
        return "sign test (other)"
    if {"v_min", "v_max", "dv_max"} & set(map(_field, _names_in(a - b))):
        return "amplifier limit (level v_min/v_max or rate dv_max*Ts)"
    if consts == [1e-12]:  # symbolic.sampled: (1 - e^-x)/x by its series below x = 1e-12
        return "series switch of (1 - e^-x)/x at x = 1e-12 (sampled discretisation)"
    if consts:
        return f"threshold {consts[0]:.3g}"
    return "comparison of " + ", ".join(sorted(direct))[:60]


def _refine_signs(names: dict, comps: dict, readers: dict) -> None:
    """A sign test whose result is AND-ed with a projection bound test is the sign of that
    state's adaptation rate (symbolic.projection.proj_rate); one that selects a constant
    unit into the network basis is the direction-reversal unit phi_0 (sign of v'_nn)."""
    for k, name in list(names.items()):
        if name != "sign test (other)":
            continue
        for r, op in readers.get(k, ()):
            if op == "AND":
                partners = [names.get(p) for p in names if p != k and (r, "AND") in readers.get(p, ())]
                proj = [p for p in partners if p and p.startswith("projection bound")]
                if proj:
                    names[k] = "sign of the adaptation rate at a " + proj[0]
                    break
            if op == "IF_ELSE_ZERO":
                names[k] = "sign of v'_nn (direction-reversal unit phi_0)"
                break


def comparison_names(fn: ca.Function, layouts: list, ratio: float) -> dict[int, str]:
    """Instruction index -> surface name, for every comparison of ``fn``'s tape.
    ``layouts`` holds one config layout (or None) per input; ``ratio`` is the
    accumulator transfer ratio (symbolic.projection.RES_TRANSFER)."""
    comps, readers = _walk(fn, _symbols(fn, layouts))
    names = {k: _describe(a, b, ratio) for k, (a, b) in comps.items()}
    _refine_signs(names, comps, readers)
    return names


@dataclass
class SurfaceRow:
    name: str
    comparisons: int       # comparison instructions of the tape on this surface
    near: int              # vectors within rounding of one of them
    consequential: int     # ... where its flip (alone, or in a joint flip) moves a compared output beyond the bound
    flipped: int           # ... that the firmware answered on a flipped branch
    joint: int = 0         # ... of those, answered only on a joint flip with other comparisons


# ---------------------------------------------------------------- joint flips
#
# f32_bound's alternatives flip each near comparison alone, then all of them at once.
# A vector may sit within rounding of several surfaces at once: two components of
# theta_p_hat on their box bounds whose adaptation rates share one factor within
# rounding of 0 (the rate's sign, the bound test hi + res <= lo and the clip tests of
# the next step each read it). The float code then takes the other side on a subset of
# those comparisons: neither one alone nor all of them (all of them also flips the
# comparisons of unrelated states). Comparisons that reach disjoint compared outputs
# are independent, so the subsets are searched per group of comparisons sharing an
# output, each over every subset of the group.

MAX_JOINT_GROUP = 12   #: largest group searched over every subset (2^12 rows in one tape pass)


def comparison_cones(fn: ca.Function, outputs=None) -> dict[int, np.ndarray]:
    """Comparison instruction -> mask over the compared output elements (the selected
    outputs side by side) that its result can reach through the tape."""
    outputs = tuple(range(fn.n_out())) if outputs is None else tuple(outputs)
    offset, col = {}, 0
    for j in outputs:
        offset[j], col = col, col + fn.nnz_out(j)
    taint = [0] * fn.sz_w()
    reach = [0] * col
    comps = []
    for k in range(fn.n_instructions()):
        op = _OP[fn.instruction_id(k)]
        i, o = fn.instruction_input(k), fn.instruction_output(k)
        if op == "OUTPUT":
            if o[0] in offset:
                reach[offset[o[0]] + o[1]] = taint[i[0]]
            continue
        t = 0 if op in ("INPUT", "CONST") else _or(taint[j] for j in i)
        if op in _COMPARE:
            t |= 1 << len(comps)
            comps.append(k)
        taint[o[0]] = t
    return {k: np.array([(r >> b) & 1 for r in reach], dtype=bool) for b, k in enumerate(comps)}


def _or(bits) -> int:
    out = 0
    for b in bits:
        out |= b
    return out


def _groups(ks: list, cones: dict) -> list[list]:
    """Near comparisons grouped by shared compared outputs (connected components)."""
    groups: list[tuple[list, np.ndarray]] = []
    for k in ks:
        members, cols = [k], cones[k].copy()
        keep = []
        for g, gc in groups:
            if np.any(gc & cols):
                members, cols = g + members, cols | gc
            else:
                keep.append((g, gc))
        groups = keep + [(members, cols)]
    return groups


def _subset_rows(group: list, limit: int) -> np.ndarray:
    """(n_subsets, len(group)) flip masks: every subset, or each alone and all when the
    group is larger than ``limit``."""
    m = len(group)
    if m <= limit:
        codes = np.arange(1, 2 ** m)
        return ((codes[:, None] >> np.arange(m)) & 1).astype(bool)
    return np.vstack([np.eye(m, dtype=bool), np.ones((1, m), bool)])


def joint_flips(fn, inputs, got, P, tanh_ulp: float, outputs=None, limit: int = MAX_JOINT_GROUP) -> dict:
    """Per row: the fewest near comparisons, per group sharing an output, whose joint
    flip puts every compared output (through P) within its bound; rows where no such
    set exists are left out. ``inputs`` and ``got`` hold only the rows to search."""
    n = len(got)
    sel = (lambda arrs: np.hstack(arrs if outputs is None else [arrs[i] for i in outputs]))
    outs, errs, near_at = _eval_tape(fn, inputs, n, tanh_ulp=tanh_ulp)
    main_ok = np.abs(got - sel(outs) @ P.T) <= sel(errs) @ np.abs(P).T
    cones = {k: (np.abs(P) @ c) > 0 for k, c in comparison_cones(fn, outputs).items()}
    found = {}
    for r in range(n):
        ks = [k for k, m in near_at.items() if m[r]]
        chosen, bad = [], ~main_ok[r]
        for group, cols in _groups(ks, cones):
            if not np.any(bad & cols):
                continue   # this group's outputs agree on the model's branch
            masks = _subset_rows(group, limit)
            rows_in = [np.repeat(x[r:r + 1], len(masks), axis=0) for x in inputs]
            ao, ae, _ = _eval_tape(fn, rows_in, len(masks), flip={k: masks[:, j] for j, k in enumerate(group)},
                                   tanh_ulp=tanh_ulp)
            ok = np.all((np.abs(got[r] - sel(ao) @ P.T) <= sel(ae) @ np.abs(P).T)[:, cols], axis=1)
            if not ok.any():
                break
            best = np.flatnonzero(ok)[np.argmin(masks[ok].sum(axis=1))]
            chosen += [k for j, k in enumerate(group) if masks[best, j]]
            bad = bad & ~cols
        if not bad.any():
            found[r] = sorted(chosen)
    return found


def surface_table(fn, inputs, names: dict, got, P, tanh_ulp: float,
                  outputs=None, joint=None) -> tuple[list[SurfaceRow], np.ndarray, dict]:
    """Per surface: vectors near it, consequential flips, firmware flips.

    ``got`` holds the firmware's outputs, compared through P (the effective-state map)
    as in pil.compare_replay; ``inputs`` are the kernel's inputs per vector. Each near
    comparison is flipped alone and re-evaluated with its own bound; ``outputs`` selects
    the kernel outputs compared (all by default). Returns the rows (most near first),
    per vector whether it is near a consequential surface, and for each vector the
    firmware answered on a flipped branch the surfaces whose flip it matches.
    ``joint`` maps a vector to the comparisons of its joint flip (:func:`joint_flips`):
    each of their surfaces counts it as near, consequential, flipped and joint."""
    n = len(got)
    sel = (lambda arrs: np.hstack(arrs if outputs is None else [arrs[i] for i in outputs]))
    outs, errs, near_at = _eval_tape(fn, inputs, n, tanh_ulp=tanh_ulp)
    main_v, main_e = sel(outs) @ P.T, sel(errs) @ np.abs(P).T
    on_main = within(got, main_v, main_e)
    count: dict[str, int] = {}
    masks: dict[str, list] = {}  # name -> [near, consequential, flipped, joint] vector masks
    for k, mask in near_at.items():
        count[names[k]] = count.get(names[k], 0) + 1
        m = masks.setdefault(names[k], [np.zeros(n, bool) for _ in range(4)])
        idx = np.flatnonzero(mask)
        if not len(idx):
            continue
        # the flipped branch, on the near vectors only
        ao, ae, _ = _eval_tape(fn, [x[idx] for x in inputs], len(idx), flip={k: np.ones(len(idx), bool)},
                               tanh_ulp=tanh_ulp)
        alt_v, alt_e = sel(ao) @ P.T, sel(ae) @ np.abs(P).T
        m[0][idx] = True
        m[1][idx] |= ~within(alt_v, main_v[idx], main_e[idx])
        m[2][idx] |= ~on_main[idx] & within(got[idx], alt_v, alt_e)
    for i, ks in (joint or {}).items():
        for k in ks:
            for j in range(4):
                masks[names[k]][j][i] = True
    rows = [SurfaceRow(name, count[name], *(int(x.sum()) for x in m)) for name, m in masks.items()]
    conseq = np.zeros(n, bool)
    for m in masks.values():
        conseq |= m[1]
    flipped_at = {int(i): sorted(name for name, m in masks.items() if m[2][i])
                  for i in np.flatnonzero(np.any([m[2] for m in masks.values()], axis=0))} if masks else {}
    return sorted(rows, key=lambda r: (-r.near, r.name)), conseq, flipped_at
