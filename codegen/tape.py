"""The controller tape emitter: a CasADi SX tape printed as C, instruction for instruction.

Hand-written because CasADi's own C stores comparison results as reals and writes a select
as two multiplied halves (see the comment below); nothing else prints a CasADi tape this way.
"""
from __future__ import annotations

import re

import casadi as ca
import numpy as np

from . import cgen_f32, tape_loops


# ------------------------------------------------------------------ controller tape emitter
#
# CasADi's C for an SX tape stores every comparison result as a real (0./1.), and
# writes if_else(c, a, b) as (c?a:0) + (!c?b:0): a float add, a negation and two
# float truth tests (which -Wfloat-equal forces into two compares each) per
# select. The emitter below prints the same tape instruction for instruction,
# but with comparison/logic results as int locals and that add-of-two-halves
# pattern as one C select. It is a pure rewrite: every arithmetic operation of
# the tape is emitted once, with the same operands; the fused add was a + 0
# (exact), so the rounding -- and the error analysis of tests/test_sil.py and
# codegen/f32_bound.py on this very tape -- is unchanged. Further:
# * statement order: the tape's, with nodes pulled forward where that shortens
#   live ranges (_schedule; dataflow order, so the same values);
# * fmin/fmax as compare-and-select (_MINMAX), the negation of a comparison
#   inlined at its uses, tanh and expm1 as the generated float32 functions in the
#   float build (cgen_f32.TANHF_C, EXPM1F_C);
# * the non-finite check of the result (finite_check): z *= r for every stored
#   computed output r, from z = 0, and the kernel returns 1 if z is NaN;
# * parameter-only values (hoisted_nodes): the costly nodes whose operands depend on
#   the parameter input and constants only are computed by a second function
#   (precompute_c: init calls it once) from the same nodes, and the step reads them
#   as an input (arg[HOIST_ARG]); same operations on the same operands in the same
#   precision, so the same values (tests/test_codegen.py compares the two builds bit
#   for bit), and the tape the error analysis walks is the same tape;
# * repeated statements (codegen/tape_loops.py: the W_hat update (41) with its
#   accumulation, per element) as C loops of constant trip count, each element the
#   same operations on the same operands (tests/test_tape_loops.py: bit for bit
#   against the flat statements); the static cycle bound takes the recorded trips;
# * a running sum over equally shaped terms (tape_loops.reductions: the sigmoid units of
#   (26)-(27) and F_2_hat's sum over them) as a loop carrying the sum in one local, in the
#   tape's order (-0 + x = x starts it), bit for bit the flat statements' values too.
# Locals are reused once dead; the compiler allocates registers.

_BOOL_OPS = {ca.OP_LT: "<", ca.OP_LE: "<=", ca.OP_NOT: "!", ca.OP_AND: "&&", ca.OP_OR: "||",
             ca.OP_EQ: "==", ca.OP_NE: "!="}
_BIN = {ca.OP_ADD: "+", ca.OP_SUB: "-", ca.OP_MUL: "*", ca.OP_DIV: "/"}
_CALL1 = {ca.OP_SQ: "casadi_sq", ca.OP_FABS: "casadi_fabs", ca.OP_TANH: "tanh", ca.OP_EXP: "exp",
          ca.OP_EXPM1: "expm1", ca.OP_SQRT: "sqrt"}
#: fmin(a, b) -> (a<b?a:b), fmax(a, b) -> (a>b?a:b): equal to fminf/fmaxf (and to the
#: model) for all non-NaN operands, ties included (either operand, the same value;
#: only the sign of a zero tie may differ). A NaN a gives b, as fmin/fmax do; a NaN b
#: gives NaN where fmin/fmax would return a -- the result's non-finite check then
#: rejects the step. NaN cannot arise from finite inputs except through an overflow.
_MINMAX = {ca.OP_FMIN: "<", ca.OP_FMAX: ">"}
_SELECT = -1  # pseudo-op: (c ? a : b)
#: Operations worth computing once per parameter set rather than every step: libm calls
#: (tens to hundreds of cycles on the Cortex-M4F) and VDIV/VSQRT (14 cycles each).
_COSTLY = {ca.OP_EXP, ca.OP_EXPM1, ca.OP_DIV, ca.OP_SQRT, ca.OP_TANH}
PARAM_INPUT = 3  #: arg index of the packed parameters p (arg = {x, meas, ref, p})
HOIST_ARG = 4    #: arg index of the precomputed parameter-only values


def _const_lit(v: float) -> str:
    """A constant as CasADi prints it ("1.", "5.0000000000000000e-01")."""
    v = float(v)
    if not np.isfinite(v):
        raise ValueError("non-finite constant in generated C")
    return f"{int(v)}." if v == int(v) and abs(v) < 2.0 ** 53 else f"{v:.16e}"


def _tape_nodes(f: ca.Function):
    """SSA form of f's tape: [(op, args, extra)], outputs [(i, j, node)]."""
    nodes, work, outs = [], {}, []
    for k in range(f.n_instructions()):
        op, i, o = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_OUTPUT:
            outs.append((o[0], o[1], work[i[0]]))
            continue
        if op == ca.OP_INPUT:
            nodes.append((op, (), (i[0], i[1])))
        elif op == ca.OP_CONST:
            nodes.append((op, (), f.instruction_constant(k)))
        else:
            nodes.append((op, tuple(work[a] for a in i), None))
        work[o[0]] = len(nodes) - 1
    return nodes, outs


def _fuse_selects(nodes):
    """(c?a:0) + (!c?b:0) -> (c?a:b), in place; returns the number fused."""
    n = 0
    for k, (op, args, _) in enumerate(nodes):
        if op != ca.OP_ADD:
            continue
        x, y = (nodes[a] for a in args)
        if x[0] != ca.OP_IF_ELSE_ZERO or y[0] != ca.OP_IF_ELSE_ZERO:
            continue
        cx, cy = x[1][0], y[1][0]
        if nodes[cy][0] == ca.OP_NOT and nodes[cy][1][0] == cx:
            nodes[k] = (_SELECT, (cx, x[1][1], y[1][1]), None)
        elif nodes[cx][0] == ca.OP_NOT and nodes[cx][1][0] == cy:
            nodes[k] = (_SELECT, (cy, y[1][1], x[1][1]), None)
        else:
            continue
        n += 1
    return n


def _live(nodes, outs):
    """Nodes reachable from the outputs (fused halves and their negations drop out)."""
    live, todo = set(), [n for _, _, n in outs]
    while todo:
        k = todo.pop()
        if k not in live:
            live.add(k)
            todo += list(nodes[k][1])
    return live


def _live_from(nodes, roots, cut) -> set:
    """Nodes reachable from ``roots`` without entering ``cut``."""
    live, todo = set(), [k for k in roots if k not in cut]
    while todo:
        k = todo.pop()
        if k not in live:
            live.add(k)
            todo += [a for a in nodes[k][1] if a not in cut]
    return live


def _decl(kind: str, prefix: str, n: int) -> list[str]:
    names = [f"{prefix}{i}" for i in range(n)]
    return [f"  {kind} " + ", ".join(names[i:i + 12]) + ";" for i in range(0, n, 12)]


def _schedule(live, deps):
    """A topological order of the live, non-virtual nodes: the tape order, except that a
    node is pulled forward to right after its last operand as soon as doing so does not
    add a live value (it is the last reader of one of its operands, or it is only
    stored). CasADi orders the tape by output, so e.g. the residual of a compensated
    sum (an output near the end of x_next) was computed long after its operands; pulled
    forward, those operands die at once instead of occupying a register or a stack slot
    through the rest of the kernel. Values are unchanged: every node computes the same
    operation on the same operands, only the order of independent statements moves."""
    order_in = [k for k in sorted(live) if k in deps]
    consumers = {k: [] for k in order_in}
    for k in order_in:
        for d in deps[k]:
            consumers[d].append(k)
    remaining = {k: len(c) for k, c in consumers.items()}
    done, order = set(), []

    def emit(k):
        done.add(k)
        order.append(k)
        for d in deps[k]:
            remaining[d] -= 1

    def gain(c):
        kills = sum(1 for d in deps[c] if remaining[d] == 1)
        return kills >= 1 or not consumers[c]

    for k in order_in:
        if k in done:
            continue
        emit(k)
        todo = [k]
        while todo:
            x = todo.pop()
            for c in consumers[x]:
                if c not in done and all(d in done for d in deps[c]) and gain(c):
                    emit(c)
                    todo.append(c)
    return order


def _prepared(f: ca.Function):
    nodes, outs = _tape_nodes(f)
    _fuse_selects(nodes)
    return nodes, outs


def hoisted_nodes(nodes, outs, param_input: int = PARAM_INPUT) -> list[int]:
    """The parameter-only nodes the step reads precomputed, in tape order.

    A node is parameter-only if its operands are, down to the parameter input and
    constants. Hoisted: each real-valued parameter-only node that a node of the step
    (one depending on the state, the measurement or the reference) reads, and whose
    operand cone holds a costly operation (_COSTLY). A comparison read by the step, or a
    parameter-only output (its non-finite check stays in the step), is computed in the
    step as before, and the same rule applies to its operands. Parameter-only nodes
    without a costly operation stay in the step (a load costs as much as the multiply)."""
    live = _live(nodes, outs)
    param, costly = {}, {}
    for k in sorted(live):  # SSA: operands have smaller indices
        op, args, extra = nodes[k]
        if op == ca.OP_INPUT:
            param[k] = extra[0] == param_input
        else:
            param[k] = op == ca.OP_CONST or all(param[a] for a in args)
        costly[k] = param[k] and (op in _COSTLY or any(costly[a] for a in args))
    stored = {k for _, _, k in outs}
    todo = [a for k in live if not param[k] for a in nodes[k][1] if param[a]]
    todo += [k for k in stored if param[k]]
    hoisted, seen = set(), set()
    while todo:
        k = todo.pop()
        if k in seen or not costly[k]:
            continue
        seen.add(k)
        if nodes[k][0] in _BOOL_OPS or k in stored:
            todo += [a for a in nodes[k][1] if param[a]]
        else:
            hoisted.add(k)
    return sorted(hoisted)


def hoisted_count(f: ca.Function) -> int:
    """How many parameter-only values the step of f reads precomputed."""
    return len(hoisted_nodes(*_prepared(f)))


def tape_c_body(f: ca.Function, calls: dict | None = None, finite_check: bool = False,
                hoist: bool = False, loops: bool = False) -> str:
    """C statements evaluating f's tape (arg/res as in CasADi's calling convention).

    With ``hoist`` the nodes of :func:`hoisted_nodes` are read from
    ``arg[HOIST_ARG]`` (what :func:`precompute_c` writes, in that order) instead of
    being computed, and the nodes only they needed are not emitted.
    """
    nodes, outs = _prepared(f)
    if hoist:
        for i, k in enumerate(hoisted_nodes(nodes, outs)):
            nodes[k] = (ca.OP_INPUT, (), (HOIST_ARG, i))
    return _body(nodes, outs, calls or {}, finite_check, loops=loops)


def precompute_c(f: ca.Function, name: str, calls: dict | None = None) -> tuple[str, int]:
    """(C function ``void name(const casadi_real *p, casadi_real *c)``, number of values):
    c[i] = the i-th node of :func:`hoisted_nodes`, computed from the packed parameters p
    by the same tape statements the step would otherwise execute (empty text for none)."""
    nodes, outs = _prepared(f)
    hoisted = hoisted_nodes(nodes, outs)
    if not hoisted:
        return "", 0

    def inp(i, j):
        if i != PARAM_INPUT:
            raise ValueError("tape emitter: a hoisted node reads a non-parameter input")
        return f"p[{j}]"

    body = _body(nodes, [(0, i, k) for i, k in enumerate(hoisted)], calls or {}, False, inp,
                 lambda i, j: f"c[{j}]")
    doc = ("/* The step's parameter-only values (codegen/tape.py hoisted_nodes): the same tape\n"
           " * statements, computed once per parameter set (init) instead of every step. */\n")
    return (doc + f"CASADI_SYMBOL_EXPORT void {name}(const casadi_real* p, casadi_real* c) {{\n"
            + body + "\n}", len(hoisted))


def _body(nodes, outs, calls: dict, finite_check: bool, inp=None, out=None,
          loops: bool = False) -> str:
    """The statements of tape_c_body for prepared nodes/outputs; ``inp(i, j)`` and
    ``out(i, j)`` name an input and an output element (default arg[i][j], res[i][j]).

    ``calls`` maps a CasADi operation to the C function called for it instead of
    libm's (the float build: cgen_f32.GENERATED, the generated float32 tanh and
    expm1). With ``finite_check`` the
    body also multiplies ``z *= r`` right after each computed real output r is
    stored, from z = 0: z stays +-0 while every r is finite (+-0 times a finite r,
    which cannot overflow) and is NaN from the first r that is NaN or +-Inf on (0 times
    +-Inf is NaN, NaN propagates: IEEE, never -ffast-math); the caller returns on z
    (see emit_kernel). One multiply per output (a sum of r*0 would be a
    multiply-accumulate: VMLA, 3 cycles on the Cortex-M4F; VMUL 1). Outputs that are inputs or constants
    are not added: the API checks the measurement and the reference, and the state
    is finite because only finite results are committed. Comparison results stored
    as reals (0./1.) are finite and not added either.

    Inputs and constants are written at each use; so is the negation of a comparison
    (``(!b)``: no local of its own). The statements follow :func:`_schedule`. Locals
    are reused once their value is dead (linear scan, one pool for reals, one for
    ints), as CasADi does: a thousand single-use names cost the compiler nothing but
    make cppcheck's value-flow analysis about 8x slower.

    With ``loops`` the repeated statements of the tape's largest family (codegen/tape_loops.py
    plan: the W_hat update (41) with its accumulation, per element) are emitted as C loops
    of constant trip count, each element the same statements on the same operands, and so are
    the running sums of :func:`_sum_loops`; the rest of the tape as above.
    """
    inp = inp or (lambda i, j: f"arg[{i}][{j}]")
    out = out or (lambda i, j: f"res[{i}][{j}]")
    live = _live(nodes, outs)
    is_bool = [op in _BOOL_OPS for op, _, _ in nodes]
    not_of_bool = {k for k in live if nodes[k][0] == ca.OP_NOT and is_bool[nodes[k][1][0]]}
    virtual = {k for k in live if nodes[k][0] in (ca.OP_INPUT, ca.OP_CONST)} | not_of_bool

    def base(a):  # the local an operand reads (through inlined negations)
        while a in not_of_bool:
            a = nodes[a][1][0]
        return a

    lps = tape_loops.plan(nodes, outs, live, virtual, is_bool, not_of_bool) if loops else []
    stores = {}
    for i, j, k in outs:  # each output is stored right after it is computed (short live ranges)
        stores.setdefault(base(k), []).append((i, j, k))
    deps = {k: list(dict.fromkeys(base(a) for a in nodes[k][1] if base(a) not in virtual))
            for k in live if k not in virtual}
    loop_at, arr_names, arr_stores = {}, {}, {}
    if lps:  # each loop's statements become one pseudo-node, after every node it reads
        looped = set().union(*(lp.nodes() for lp in lps))
        reads = set()
        for n, lp in enumerate(lps):
            key = max(lp.nodes())
            loop_at[key] = lp
            r = {base(k) for k in lp.reads()} - virtual
            deps[key] = sorted(r)
            reads |= r
            arr_names[key] = [f"t{n}_{a}" for a in range(len(lp.arrays))]
            for a, ks in enumerate(lp.arrays):
                for e, k in enumerate(ks):
                    arr_stores.setdefault(k, []).append((arr_names[key][a], e))
        stores = {k: v for k, v in stores.items() if k not in looped}
        kept = [k for _, _, k in outs if base(k) not in looped]
        live = _live_from(nodes, kept + sorted(reads), looped) | set(loop_at)
        deps = {k: d for k, d in deps.items() if k in live}
    sum_at = _sum_loops(nodes, deps, live, virtual, is_bool, stores, arr_stores, loop_at) if loops else {}
    order = _schedule(live, deps)
    pos = {k: n for n, k in enumerate(order)}
    last = {}
    for k in order:
        for d in deps[k]:
            last[d] = pos[k]
    names, free, size = {}, {True: [], False: []}, {True: 0, False: 0}

    def name(k):
        return names[k]

    def truth(k):  # a C int expression that is the truth of node k (NaN is true, as in C)
        if k in not_of_bool:
            return f"(!{truth(nodes[k][1][0])})"
        return name(k) if is_bool[k] else f"!({name(k)}>=0 && {name(k)}<=0)"

    def real(k):
        if nodes[k][0] == ca.OP_INPUT:  # read at each use: a re-load is cheaper than a spill
            return inp(*nodes[k][2])
        if nodes[k][0] == ca.OP_CONST:
            return _const_lit(nodes[k][2])
        return f"({truth(k)}?1.:0.)" if is_bool[k] else name(k)

    def allocate(k):
        b = is_bool[k]
        if free[b]:
            names[k] = free[b].pop()
        else:
            names[k] = f"{'b' if b else 'r'}{size[b]}"
            size[b] += 1

    lines = []
    for i, j, k in outs:  # outputs that are inputs or constants: first, no local
        if base(k) in virtual:
            lines.append(f"  {out(i, j)}={real(k)};")
    for k in order:
        if k in sum_at:  # the sum's local first: the loop reads its invariants to the end
            allocate(k)
            lines += tape_loops.reduction_c(sum_at[k], name(k), real,
                                            lambda op, a, re, tr: _expr(op, a, re, tr, calls))
            for x in deps[k]:
                if last.get(x) == pos[k]:
                    free[is_bool[x]].append(names[x])
            continue
        if k in loop_at:
            lines += tape_loops.loop_c(loop_at[k], arr_names[k], real, truth,
                                       lambda op, a, re, tr: _expr(op, a, re, tr, calls), finite_check)
            for x in deps[k]:
                if last.get(x) == pos[k]:
                    free[is_bool[x]].append(names[x])
            continue
        op, a, extra = nodes[k]
        e = _expr(op, a, real, truth, calls)
        for x in deps[k]:  # operands dead after this node free their local first
            if last.get(x) == pos[k]:
                free[is_bool[x]].append(names[x])
        allocate(k)
        lines.append(f"  {name(k)}={e};")
        lines += [f"  {out(i, j)}={real(o)};" for i, j, o in stores.get(k, [])]
        lines += [f"  {a}[{e}]={name(k)};" for a, e in arr_stores.get(k, [])]
        if finite_check and k in stores and not is_bool[k]:
            lines.append(f"  z*={name(k)};")
        if k not in last:  # only stored: dead now
            free[is_bool[k]].append(names[k])
    head = _decl("casadi_real", "r", size[False]) + _decl("int", "b", size[True])
    if lps or sum_at:
        head.append(f"  int {tape_loops.LOOP_VAR};")
        head += [f"  casadi_real {n}[{len(loop_at[k].elements)}];" for k in loop_at for n in arr_names[k]]
    if finite_check:
        head.append("  casadi_real z=0.;")
    return "\n".join(head + lines)


def _sum_loops(nodes, deps, live, virtual, is_bool, stores, arr_stores, loop_at) -> dict:
    """{the node a running sum's loop leaves its value in: the loop} (codegen/tape_loops.py
    reductions: the sigmoid units of (26)-(27) and F_2_hat's sum over them), with ``live``,
    ``deps`` and ``arr_stores`` updated in place: the terms' nodes become the loop, which
    writes the local arrays the W_hat loops read, and those loops read it instead."""
    out = {}
    for red in tape_loops.reductions(nodes, deps, virtual, is_bool, set(stores), arr_stores, set(loop_at)):
        body = red.nodes() - {red.last}
        readers = {c for c, ds in deps.items() if c not in body and c != red.last and set(ds) & body}
        if any(c < red.last or c not in loop_at for c in readers):
            continue  # a reader the schedule would place before the sum (tape order) or a flat one
        for c in readers:
            deps[c] = sorted((set(deps[c]) - body) | {red.last})
        reads = set()
        for k in red.reads():
            while k in virtual and nodes[k][0] == ca.OP_NOT:  # a negation inlined: its operand
                k = nodes[k][1][0]
            reads.add(k)
        deps[red.last] = sorted(reads - virtual)
        for k in body:
            live.discard(k)
            deps.pop(k, None)
            arr_stores.pop(k, None)
        out[red.last] = red
    return out


def _expr(op, a, real, truth, calls: dict) -> str:
    """C expression of one tape operation on operands ``a`` (``real``/``truth`` print an
    operand as a real or as a C truth value)."""
    if op in _BIN:
        return f"({real(a[0])}{_BIN[op]}{real(a[1])})"
    if op == ca.OP_NEG:
        return f"(-{real(a[0])})"
    if op == ca.OP_TWICE:
        return f"(2.*{real(a[0])})"
    if op in calls:
        return f"{calls[op]}({real(a[0])})"
    if op in _CALL1:
        return f"{_CALL1[op]}({real(a[0])})"
    if op in _MINMAX:  # a compare and a select, no libm call (NaN: see _MINMAX)
        x, y = real(a[0]), real(a[1])
        return f"({x}{_MINMAX[op]}{y}?{x}:{y})"
    if op in (ca.OP_LT, ca.OP_LE):
        return f"({real(a[0])}{_BOOL_OPS[op]}{real(a[1])})"
    if op in (ca.OP_EQ, ca.OP_NE):  # -Wfloat-equal: x == y as x >= y && x <= y
        eq = f"({real(a[0])}>={real(a[1])} && {real(a[0])}<={real(a[1])})"
        return eq if op == ca.OP_EQ else f"(!{eq})"
    if op == ca.OP_NOT:  # of a real (a negated comparison is inlined, see truth())
        return f"({real(a[0])}>=0 && {real(a[0])}<=0)"
    if op in (ca.OP_AND, ca.OP_OR):
        return f"({truth(a[0])}{_BOOL_OPS[op]}{truth(a[1])})"
    if op == ca.OP_IF_ELSE_ZERO:
        return f"({truth(a[0])}?{real(a[1])}:0)"
    if op == _SELECT:
        return f"({truth(a[0])}?{real(a[1])}:{real(a[2])})"
    raise ValueError(f"tape emitter: unsupported CasADi operation {op}")


def emit_kernel(dump: str, f: ca.Function, real: str = "double", precompute: str | None = None,
                loops: bool = False) -> str:
    """CasADi's dump with the body of its tape function replaced by :func:`tape_c_body`.

    The kernel returns 0, or 1 if a computed output is not finite (CasADi's
    convention: non-zero is a failed evaluation); piezo_ctrl_step then does not
    commit the result. With ``precompute`` (a function name) the parameter-only
    values are hoisted: the kernel reads them from arg[HOIST_ARG] (its work sizes say
    so), and :func:`precompute_c`'s function of that name follows the kernel."""
    m = re.search(r"(static int casadi_f0\(const casadi_real\*\* arg, casadi_real\*\* res, "
                  r"casadi_int\* iw, casadi_real\* w, int mem\) \{\n)(.*?)(\n  return 0;\n\})", dump, flags=re.S)
    if not m or dump.count("static int casadi_f") != 1:
        raise ValueError("tape emitter: CasADi dump does not have the expected single casadi_f0")
    calls = cgen_f32.GENERATED if real == "float" else {}
    ret = "\n  return z<=0. ? 0 : 1;\n}"
    pre, n = precompute_c(f, precompute, calls) if precompute else ("", 0)
    text = dump[:m.start(2)] + tape_c_body(f, calls, True, hoist=n > 0, loops=loops) + ret + (
        "\n\n" + pre if pre else "") + dump[m.end(3):]
    if n:
        text, k = re.subn(r"(if ?\(sz_arg\) \*sz_arg = )(\d+);",
                          lambda w: f"{w.group(1)}{max(int(w.group(2)), HOIST_ARG + 1)};", text)
        if k != 1:
            raise ValueError("tape emitter: CasADi dump does not have the expected work sizes")
    return text
