"""Repeated groups of a controller tape emitted as one C loop with a constant trip count.

The CSE'd tape is flat: an elementwise law over a vector (the W_hat update (41) with its
compensated accumulation, 25 elements in the default) is the same statements once per
element. :func:`families` finds such groups on the tape itself: the nodes only one
element's outputs read (its *body*), whose statements match element for element, with
inputs and outputs at indices in arithmetic progression and every other operand either
the same node for all elements (loop-invariant) or one node per element (read from a
local array the straight-line code fills where it computes the node). :func:`plan`
picks the loops (rows of elements whose indices advance by one stride per row) and
:func:`loop_c` prints each as

    /* loop bound: T trips (...) */
    for (i=0; i<T; i++) { <the row's element bodies, indices j0 + stride*i> }

Each element body is the same operations on the same operands as the straight-line
statements it replaces (a cheap operand of inputs alone, e.g. hi + res of the element's
state, is recomputed in the body: the same operation on the same values), so every value
is the one the flat tape computes, bit for bit, and the error analysis of the tape
(codegen/f32_bound.py, tests/test_sil.py) is unchanged. The trip count is a constant
with no other exit, which is what lets the static cycle bound (codegen/target/report.py
static_bounds) take ``trips`` as the loop's bound. :func:`reductions` does the same for a
running sum over equally shaped terms (the sigmoid units of (26)-(27) summed into F_2_hat),
see "running sums" below. Hand-written: CasADi's own loops (``map``) call a function per
element through work arrays.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import casadi as ca

#: CasADi operations an operand of inputs and constants alone may be recomputed with in
#: a loop body instead of being stored to an array (one cycle against a store and a load)
_CHEAP = {ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_NEG}
#: at most this many outputs per element (a node read by more is shared, not an element's)
_MAX_OUTPUTS = 4
#: the C loop variable
LOOP_VAR = "i"
#: the comment before each loop: its trip count, which the static cycle bound reads
BOUND_NOTE = "loop bound: {} trips (codegen/tape_loops.py; codegen/target/report.py static_bounds)"
_RECORD = re.compile(r"/\* " + re.escape(BOUND_NOTE).replace(r"\{\}", r"(\d+)") + r" \*/\n\s*for ?\("
                     + LOOP_VAR + r"=0; " + LOOP_VAR + r"<(\d+); " + LOOP_VAR + r"\+\+\) \{")


@dataclass
class Family:
    """Elements of the same statements, in the order of their first output index.
    ``shape``: the statements as (op, operand refs, output input-indices), refs ("b", p)
    the body's p-th value, ("in", i) an input of arg[i], ("c", value), ("not", ref),
    ("dup", op, refs) a cheap operand recomputed, ("leaf",)/("leafb",) another node;
    ``bodies[e]`` element e's tape nodes, ``slots[e]`` the values of its varying slots
    (("in"|"out", j), ("leaf"|"invb"|"dup", node)) in the order the shape reads them."""
    shape: list
    bools: list
    bodies: list
    slots: list

    @property
    def size(self) -> int:
        return len(self.bodies)


@dataclass
class Loop:
    """The elements ``fam.bodies[e]`` for e in ``elements`` (trips x unroll of them, row by
    row) as one C loop; ``refs`` the shape's slots resolved for these elements: ("in", i,
    j0 per unroll copy, stride), ("out", ...) likewise, ("inv", node), ("arr", a), ("dup",)."""
    fam: Family
    elements: list
    unroll: int
    refs: list = field(default_factory=list)
    arrays: list = field(default_factory=list)   # arrays[a][e] = node of the loop's e-th element

    @property
    def trips(self) -> int:
        return len(self.elements) // self.unroll

    def reads(self) -> set:
        """Nodes computed outside the loop that it reads (invariants and array entries)."""
        return {r[1] for r in self.refs if r[0] == "inv"} | {k for a in self.arrays for k in a}

    def nodes(self) -> set:
        return {k for e in self.elements for k in self.fam.bodies[e]}


def _owners(nodes, live, virtual, stored):
    """Bit mask of the stored outputs that read each live node (directly or through others)."""
    own = {}
    for k in sorted(live, reverse=True):  # SSA: consumers have larger indices
        own.setdefault(k, 0)
        own[k] |= stored.get(k, 0)
        for a in nodes[k][1]:
            if a in live:
                own[a] = own.get(a, 0) | own[k]
    return own


def families(nodes, outs, live, virtual, is_bool, not_of_bool, min_size: int = 2) -> list[Family]:
    """The tape's families of at least ``min_size`` elements (see the module docstring)."""
    stored = {}
    for n, (i, j, k) in enumerate(outs):
        stored[k] = stored.get(k, 0) | 1 << n
    own = _owners(nodes, live, virtual, stored)
    # an element: the outputs that nodes read by few outputs tie together (union-find)
    parent = list(range(len(outs)))

    def find(n):
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    small = {m for k, m in own.items() if m and k not in virtual and bin(m).count("1") <= _MAX_OUTPUTS}
    for m in small:
        bits = [n for n in range(len(outs)) if m >> n & 1]
        for n in bits[1:]:
            parent[find(n)] = find(bits[0])
    element = {}
    for n in range(len(outs)):
        element[find(n)] = element.get(find(n), 0) | (1 << n)
    groups = {}
    for k, m in own.items():
        if m and k not in virtual:
            e = element[find((m & -m).bit_length() - 1)]
            if m & ~e == 0 and bin(e).count("1") <= _MAX_OUTPUTS:
                groups.setdefault(e, []).append(k)
    # an element whose output is an input, a constant or a negation is not looped: the loop
    # writes the outputs its statements compute
    groups = {e: ks for e, ks in groups.items()
              if all(outs[n][2] in ks for n in range(len(outs)) if e >> n & 1)}
    outs_of = {}
    for n, (i, j, k) in enumerate(outs):
        outs_of.setdefault(k, []).append((i, j))
    by_shape = {}
    for m, ks in groups.items():
        s = _signature(nodes, sorted(ks), outs_of, virtual, not_of_bool, is_bool)
        if s is not None:
            by_shape.setdefault(s[0], []).append(s[1:])
    fams = []
    for (shape, bools), elems in by_shape.items():
        if len(elems) >= min_size and all(len(e[2]) == len(elems[0][2]) for e in elems):
            elems.sort(key=lambda e: e[0][0])  # by the first output index
            fams.append(Family(list(shape), list(bools), [e[1] for e in elems], [e[2] for e in elems]))
    return sorted(fams, key=lambda f: -f.size * len(f.shape))


def _value_ref(nodes, a, varying):
    """An input ("in", i), its index j appended to ``varying`` as ("in", j), or a constant."""
    if nodes[a][0] == ca.OP_INPUT:
        varying.append(("in", nodes[a][2][1]))
        return ("in", nodes[a][2][0])
    return ("c", float(nodes[a][2]))


def _signature(nodes, ks, outs_of, virtual, not_of_bool, is_bool):
    """(shape, body, varying, bool flags) of one element; None if it cannot be looped."""
    body = list(ks)
    pos = {k: p for p, k in enumerate(body)}
    varying = []
    steps = []

    def ref(a):
        if a in pos:
            return ("b", pos[a])
        op = nodes[a][0]
        if op in (ca.OP_INPUT, ca.OP_CONST):
            return _value_ref(nodes, a, varying)
        if a in not_of_bool:
            return ("not", ref(nodes[a][1][0]))
        if op in _CHEAP and all(nodes[b][0] in (ca.OP_INPUT, ca.OP_CONST) for b in nodes[a][1]):
            varying.append(("dup", a))  # invariant if one node for all elements, else recomputed
            return ("dup", op, tuple(ref(b) for b in nodes[a][1]))
        if is_bool[a]:
            varying.append(("invb", a))
            return ("leafb",)
        varying.append(("leaf", a))
        return ("leaf",)

    for k in body:
        if k in not_of_bool:
            return None  # a negation is inlined at its uses, never a statement
        op, args, _ = nodes[k]
        refs = tuple(ref(a) for a in args)
        o = []
        for i, j in outs_of.get(k, []):
            varying.append(("out", j))
            o.append(i)
        steps.append((op, refs, tuple(o)))
    if not any(s[2] for s in steps):
        return None
    outj = [v[1] for v in varying if v[0] == "out"]
    return (tuple(steps), tuple(is_bool[k] for k in body)), outj, body, varying


def resolve(fam: Family, elements: list, unroll: int) -> Loop | None:
    """The loop of ``elements`` (row by row, ``unroll`` per row), or None if an index does not
    advance by one stride per row, a comparison differs between elements, or a node
    computed outside is one element's and another's."""
    if len(elements) % unroll or not elements:
        return None
    lp = Loop(fam, list(elements), unroll)
    T = lp.trips
    for s in range(len(fam.slots[elements[0]])):
        kind = fam.slots[elements[0]][s][0]
        vals = [fam.slots[e][s][1] for e in elements]
        grid = [vals[t * unroll:(t + 1) * unroll] for t in range(T)]
        if kind in ("in", "out"):
            stride = _stride(grid)
            if stride is None or kind == "out" and len(set(vals)) != len(vals):
                return None
            lp.refs.append((kind, grid[0], stride))
        elif len(set(vals)) == 1:
            lp.refs.append(("inv", vals[0]))
        elif kind == "invb":
            return None
        elif kind == "dup":
            lp.refs.append(("dup",))
        else:
            lp.refs.append(("arr", len(lp.arrays)))
            lp.arrays.append(vals)
    return lp


def _stride(grid) -> int | None:
    """The stride by which every column of ``grid`` (rows: iterations) advances per row, or
    None if one does not advance by one stride."""
    T, U = len(grid), len(grid[0])
    stride = grid[1][0] - grid[0][0] if T > 1 else 0
    if any(grid[t][u] != grid[0][u] + stride * t for t in range(T) for u in range(U)):
        return None
    return stride


def runs(fam: Family) -> list[list[int]]:
    """The family's elements split where the first output index stops advancing by one."""
    first = [sl[[k for k, _ in sl].index("out")][1] for sl in fam.slots]
    out, cur = [], [0]
    for e in range(1, fam.size):
        if first[e] == first[e - 1] + 1:
            cur.append(e)
        else:
            out.append(cur)
            cur = [e]
    return out + [cur]


def index(j0: int, stride: int) -> str:
    """C index j0 + stride*i."""
    if stride == 0:
        return str(j0)
    scaled = LOOP_VAR if stride == 1 else f"{stride}*{LOOP_VAR}"
    return f"{j0}+{scaled}" if j0 else scaled


def _loop_head(trips: int) -> list[str]:
    """The note the static bound reads (:func:`recorded_trips`) and the loop's header."""
    return [f"  /* {BOUND_NOTE.format(trips)} */", f"  for ({LOOP_VAR}=0; {LOOP_VAR}<{trips}; {LOOP_VAR}++) {{"]


def _operand(r, u, outer_real) -> str:
    """C of a loop statement's input (in copy ``u`` of the body), constant or invariant."""
    from .tape import _const_lit
    if r[0] == "in":
        return f"arg[{r[1]}][{index(r[2][u], r[3])}]"
    if r[0] == "c":
        return _const_lit(r[1])
    return outer_real(r[1])


def loop_c(lp: Loop, arrays: list[str], outer_real, outer_truth, expr, finite_check: bool) -> list[str]:
    """C lines of the loop ``lp``. ``arrays``: the C names of lp.arrays; ``outer_real`` /
    ``outer_truth``: the straight-line code's C for a loop-invariant node; ``expr(op,
    operands, real, truth)``: a statement's expression."""
    fam, U = lp.fam, lp.unroll
    lines = _loop_head(lp.trips)
    for u in range(U):
        names = [f"{'c' if b else 'q'}{p}" for p, b in enumerate(fam.bools)]
        slot = iter(lp.refs)

        def real(r, u=u, names=names):
            kind = r[0]
            if kind == "b":
                return f"({truth(r)}?1.:0.)" if fam.bools[r[1]] else names[r[1]]
            if kind in ("in", "c", "inv"):
                return _operand(r, u, outer_real)
            if kind == "arr":
                return f"{arrays[r[1]]}[{index(u, U)}]"
            if kind == "dup":
                return expr(r[1], r[2], real, truth)
            return f"({truth(r)}?1.:0.)"

        def truth(r, u=u, names=names):
            kind = r[0]
            if kind == "not":
                return f"(!{truth(r[1])})"
            if kind == "b":
                return names[r[1]] if fam.bools[r[1]] else f"!({names[r[1]]}>=0 && {names[r[1]]}<=0)"
            if kind == "inv":
                return outer_truth(r[1])
            x = real(r)
            return f"!({x}>=0 && {x}<=0)"

        def fill(r):  # a shape ref with this loop's slots
            kind = r[0]
            if kind == "in":
                _, j0, st = next(slot)
                return ("in", r[1], j0, st)
            if kind in ("leaf", "leafb"):
                return next(slot)
            if kind == "not":
                return ("not", fill(r[1]))
            if kind == "dup":
                v = next(slot)
                inner = tuple(fill(b) for b in r[2])
                return v if v[0] == "inv" else ("dup", r[1], inner)
            return r

        reals = [nm for nm, b in zip(names, fam.bools) if not b]
        ints = [nm for nm, b in zip(names, fam.bools) if b]
        lines.append("    {")
        if reals:
            lines.append("      casadi_real " + ", ".join(reals) + ";")
        if ints:
            lines.append("      int " + ", ".join(ints) + ";")
        for p, (op, refs, outs) in enumerate(fam.shape):
            refs = tuple(fill(r) for r in refs)
            lines.append(f"      {names[p]}={expr(op, refs, real, truth)};")
            for i in outs:
                _, j0, st = next(slot)
                lines.append(f"      res[{i}][{index(j0[u], st)}]={real(('b', p))};")
            if finite_check and outs and not fam.bools[p]:
                lines.append(f"      z*={names[p]};")
        lines.append("    }")
    lines.append("  }")
    return lines


def plan(nodes, outs, live, virtual, is_bool, not_of_bool) -> list[Loop]:
    """The loops the firmware kernel is emitted with, from the tape's largest family: runs
    of elements at consecutive output indices (:func:`runs`); consecutive runs of one length
    whose indices advance by one stride are one loop, a run per iteration (the jump units of
    W_hat: three points x the n_jump - 1 powers); a run alone of at least 4 elements is two
    iterations of half of it (the sigmoid units). So each iteration's body is several
    elements long and the loop's own cost (an increment, a compare, a taken branch per
    iteration) stays small against it."""
    fams = families(nodes, outs, live, virtual, is_bool, not_of_bool)
    if not fams:
        return []
    fam, rs, out, i = fams[0], runs(fams[0]), [], 0
    while i < len(rs):
        j = i + 1
        while j < len(rs) and len(rs[j]) == len(rs[i]) and \
                resolve(fam, [e for r in rs[i:j + 1] for e in r], len(rs[i])) is not None:
            j += 1
        if j - i >= 2:
            lp = resolve(fam, [e for r in rs[i:j] for e in r], len(rs[i]))
        else:
            half = len(rs[i]) // 2
            lp = resolve(fam, rs[i][:2 * half], half) if half >= 2 else None
        if lp is not None:
            out.append(lp)
        i = j
    return out


def recorded_trips(c_text: str) -> list[int]:
    """The trip counts of the loops the emitter wrote into a generated C file, in source
    order; each note must state the count its loop has (else ValueError)."""
    out = []
    for m in _RECORD.finditer(c_text):
        if m.group(1) != m.group(2):
            raise ValueError(f"loop note says {m.group(1)} trips, its loop has {m.group(2)}")
        out.append(int(m.group(2)))
    if len(out) != c_text.count(BOUND_NOTE.split("{")[0]):
        raise ValueError("a loop note without its loop")
    return out


# ------------------------------------------------------------ running sums over elements
#
# An elementwise law read through a sum (the sigmoid units of (26)-(27): Theta_j = sigma(V_2j^T
# [h; 1]) and F_2_hat's running sum s_j = s_{j-1} + W_j Theta_j) has no stored output per
# element, so :func:`families` does not see it. :func:`reductions` finds such a sum on the tape
# as a chain of adds, each adding a term that only it reads (its *cone*: the nodes only that
# term needs; a node the W_hat loops read from a local array is also written to it from the
# loop), and prints each run of equally shaped terms as a loop carrying the sum in a local, in
# the tape's order. A chain that starts at a term of the same shape (s_0 = term_0) begins the
# loop's sum at -0, and -0 + x = x exactly for every x (IEEE 754: -0 + +0 = +0, -0 + -0 = -0),
# so every partial sum is the flat tape's, bit for bit.

#: a run of fewer terms stays flat (the loop's increment, compare and branch against a body)
_MIN_TERMS = 4


@dataclass
class Reduction:
    """``steps``: one element's statements as (op, refs), the last the sum's add; refs ("b", p)
    the p-th statement's value, ("in", i, j0 per unroll copy, stride), ("c", value), ("inv",
    node), ("acc",) the running sum, ("exp", array, e0 per copy, stride) after a statement: its
    value written to that local array. ``bodies``: each element's tape nodes in chain order;
    ``start``: the node the sum starts from, None for -0; ``last``: the chain node the loop
    leaves the sum in."""
    steps: list
    exports: dict   # step p -> [(array, e0s, stride)]
    bodies: list
    start: int | None
    last: int
    unroll: int

    @property
    def trips(self) -> int:
        return len(self.bodies) // self.unroll

    def nodes(self) -> set:
        return {k for b in self.bodies for k in b}

    def reads(self) -> set:
        inv = {r[1] for _, refs in self.steps for r in refs if r[0] == "inv"}
        return inv | ({self.start} if self.start is not None else set())


def _consumers(deps) -> dict:
    cons = {}
    for k, ds in deps.items():
        for d in ds:
            cons.setdefault(d, []).append(k)
    return cons


def _cone(term, allowed, deps, cons, keep, arr_stores, loop_keys) -> list | None:
    """The nodes only ``term`` needs (``term`` included), or None if one of them is kept out
    (a stored output, a comparison, a loop). A node others read is in the cone only if those
    are loops reading it from a local array (it is then written to the array in the body)."""
    if term in keep or term not in deps:
        return None
    body = {term}
    cand = set(deps[term])
    while cand:
        a = max(cand)  # SSA: every consumer of a is decided before a
        cand.discard(a)
        outside = [c for c in cons.get(a, []) if c not in body and c not in allowed]
        if a in keep or (outside and not (a in arr_stores and all(c in loop_keys for c in outside))):
            continue
        body.add(a)
        cand |= set(deps[a]) - body
    return sorted(body)


def _chains(nodes, deps, cons, loop_keys) -> list:
    """Chains of adds s_m = s_{m-1} + t_m (s_{m-1} read by s_m only), as (start, links) with
    links [(s_m, q, t_m)] in order, q the position of s_{m-1} in s_m's operands."""
    def link(c, q=None):
        args = nodes[c][1]
        ok = [p for p in (0, 1) if args[p] != args[1 - p] and cons.get(args[p]) == [c]]
        if q is None:
            adds = [p for p in ok if nodes[args[p]][0] == ca.OP_ADD and args[p] not in loop_keys]
            ok = adds or ok
        elif q not in ok:
            return None
        return ok[0] if ok else None

    seen, out = set(), []
    adds = [k for k in deps if nodes[k][0] == ca.OP_ADD and k not in loop_keys]
    for top in sorted(adds, reverse=True):
        if top in seen:
            continue
        links, cur, q = [], top, None
        while cur in deps and nodes[cur][0] == ca.OP_ADD and cur not in loop_keys and cur not in seen:
            q = link(cur, q)
            if q is None:
                break
            seen.add(cur)
            links.append((cur, q, nodes[cur][1][1 - q]))
            cur = nodes[cur][1][q]
        if len(links) >= _MIN_TERMS - 1:
            out.append((cur, links[::-1]))
    return out


#: the operations a term's statement may be (arithmetic: no comparison, select or logic)
_ARITH = {ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_DIV, ca.OP_NEG, ca.OP_TWICE, ca.OP_SQ, ca.OP_FABS,
          ca.OP_TANH, ca.OP_EXP, ca.OP_EXPM1, ca.OP_SQRT, ca.OP_FMIN, ca.OP_FMAX}


def _term_shape(nodes, body, add_q, virtual, arr_stores):
    """(shape, varying slots) of one term's statements plus the add, or None."""
    if any(nodes[k][0] not in _ARITH for k in body):
        return None
    pos = {k: p for p, k in enumerate(body)}
    slots, steps = [], []

    def ref(a):
        if a in pos:
            return ("b", pos[a])
        if nodes[a][0] in (ca.OP_INPUT, ca.OP_CONST):
            return _value_ref(nodes, a, slots)
        if a in virtual:
            raise ValueError
        slots.append(("leaf", a))
        return ("leaf",)

    try:
        for k in body:
            steps.append((nodes[k][0], tuple(ref(a) for a in nodes[k][1])))
    except ValueError:
        return None
    exports = []
    for p, k in enumerate(body):
        for name, e in arr_stores.get(k, []):
            exports.append((p, name))
            slots.append(("exp", e))
    add = [("acc",), ("b", len(body) - 1)]
    steps.append((ca.OP_ADD, tuple(add if add_q == 0 else add[::-1])))
    return (tuple(steps), tuple(exports)), slots


def _resolve_sum(shape, elems, unroll):
    """The shape's refs with the slots of ``elems`` (row by row) resolved, or None."""
    T = len(elems) // unroll
    resolved = []
    for s in range(len(elems[0])):
        kind = elems[0][s][0]
        vals = [e[s][1] for e in elems]
        if kind == "leaf":
            if len(set(vals)) != 1:
                return None
            resolved.append(("inv", vals[0]))
            continue
        grid = [vals[t * unroll:(t + 1) * unroll] for t in range(T)]
        stride = _stride(grid)
        if stride is None:
            return None
        resolved.append((kind, grid[0], stride))
    slot = iter(resolved)
    steps = []
    for op, refs in shape[0]:
        out = []
        for r in refs:
            if r[0] == "in":
                _, j0, st = next(slot)
                out.append(("in", r[1], j0, st))
            elif r[0] == "leaf":
                out.append(next(slot))
            else:
                out.append(r)
        steps.append((op, tuple(out)))
    exports = {}
    for p, name in shape[1]:
        _, e0, st = next(slot)
        exports.setdefault(p, []).append((name, e0, st))
    return steps, exports


def _deepest_first(steps, exports):
    """The same statements in the order a post-order walk from the sum's add emits them,
    the operand with the longer chain of statements first: a short operand (W_j + W_j_res)
    is computed right before its use instead of living across the tanh call (a spill: 10
    cycles per term at -Os). Dataflow order, so the same values."""
    depth = []
    for op, refs in steps:
        depth.append(1 + max([depth[r[1]] for r in refs if r[0] == "b"], default=0))
    order, seen = [], set()

    def visit(p):
        if p in seen:
            return
        seen.add(p)
        for r in sorted((r for r in steps[p][1] if r[0] == "b"), key=lambda r: -depth[r[1]]):
            visit(r[1])
        order.append(p)

    visit(len(steps) - 1)
    if len(order) != len(steps):
        return steps, exports  # a statement the add does not read: keep the tape's order
    new = {p: n for n, p in enumerate(order)}
    moved = [(steps[p][0], tuple(("b", new[r[1]]) if r[0] == "b" else r for r in steps[p][1])) for p in order]
    return moved, {new[p]: v for p, v in exports.items()}


def reductions(nodes, deps, virtual, is_bool, keep, arr_stores, loop_keys) -> list[Reduction]:
    """The running sums the kernel is emitted with as loops (see above): on the dataflow
    ``deps`` (after the loops of :func:`plan`, whose pseudo-nodes are ``loop_keys``), each
    chain's longest run of at least _MIN_TERMS terms of one shape whose indices advance by
    one stride per iteration, as two iterations of half of it (an odd last term stays flat).
    Measured on the default (piezoctl report --target cortex-m4f, -Os -mslow-flash-data, code
    in SRAM): one term per iteration costs 10 cycles per term more than the flat statements
    (the loop's compare and taken branch, an index spilled around the tanh call), two of five
    terms 47 cycles in all. ``keep``: nodes that are not a term's (stored outputs, comparisons)."""
    cons = _consumers(deps)
    keep = set(keep) | {k for k in deps if is_bool[k]} | set(loop_keys)
    out, used = [], set()
    for start, links in _chains(nodes, deps, cons, loop_keys):
        q0 = links[0][1]
        elems = []  # (body, shape, slots, start-of-sum) per term, the chain's start first
        b0 = _cone(start, {links[0][0]}, deps, cons, keep, arr_stores, loop_keys) if start in deps else None
        s0 = _term_shape(nodes, b0, q0, virtual, arr_stores) if b0 else None
        elems.append((b0, s0[0] if s0 else None, s0[1] if s0 else None, None))
        prev = start
        for s, q, t in links:
            b = _cone(t, {s}, deps, cons, keep, arr_stores, loop_keys)
            sh = _term_shape(nodes, b, q, virtual, arr_stores) if b else None
            elems.append((b + [s] if b else None, sh[0] if sh else None, sh[1] if sh else None, prev))
            prev = s
        best = None
        i = 0
        while i < len(elems):
            j = i
            while j < len(elems) and elems[j][1] is not None and elems[j][1] == elems[i][1]:
                j += 1
            n = (j - i) // 2 * 2
            if n >= _MIN_TERMS and (best is None or n > best[1] - best[0]):
                best = (i, i + n)
            i = max(j, i + 1)
        if best is None:
            continue
        i, j = best
        unroll = (j - i) // 2
        r = _resolve_sum(elems[i][1], [e[2] for e in elems[i:j]], unroll)
        bodies = [e[0] for e in elems[i:j]]
        if r is None or used & {k for b in bodies for k in b}:
            continue
        last = bodies[-1][-1] if i or j > 1 else None
        red = Reduction(*_deepest_first(*r), bodies, elems[i][3], last, unroll)
        if last is None or nodes[last][0] != ca.OP_ADD:
            continue
        used |= red.nodes()
        out.append(red)
    return out


def reduction_c(red: Reduction, acc: str, outer_real, expr) -> list[str]:
    """C lines of the running sum ``red`` left in the local ``acc``: the sum's start, then the
    loop (the trip count noted as :func:`loop_c` notes it)."""
    start = "(-0.)" if red.start is None else outer_real(red.start)
    lines = [] if start == acc else [f"  {acc}={start};"]
    lines += _loop_head(red.trips)
    names = [f"q{p}" for p in range(len(red.steps) - 1)]
    for u in range(red.unroll):
        def real(r, u=u):
            kind = r[0]
            if kind == "b":
                return names[r[1]]
            return acc if kind == "acc" else _operand(r, u, outer_real)

        lines += ["    {", "      casadi_real " + ", ".join(names) + ";"]
        for p, (op, refs) in enumerate(red.steps):
            target = names[p] if p < len(names) else acc
            lines.append(f"      {target}={expr(op, refs, real, None)};")
            lines += [f"      {a}[{index(e0[u], st)}]={target};" for a, e0, st in red.exports.get(p, [])]
        lines.append("    }")
    lines.append("  }")
    return lines
