"""The checks of piezo_ctrl_init and piezo_ctrl_set_state, emitted from the rule table.

piezo_ctrl_init enforces :func:`piezoctl.rules.init_checks` -- the same rows that
:mod:`piezoctl.config` validates a config with -- so the C and the config cannot
drift apart. The rows become index tables (a member of the params struct, seen as
the array of its reals, against a member or a constant, per element, one side per
entry), walked by one loop: a few hundred bytes of flash instead of a compare per rule.
A constant comparison that the others imply is left out of the tables (an upper bound
that an ordering and the other member's bound already give, a range inside a tighter
one): every row still holds, with the same first violated code.
piezo_ctrl_set_state enforces the rows that bound a state field by two members
(the projection boxes, the amplifier limits) on the state, and on a split field's
effective value (estimate + residual, as the kernel forms it).
"""
from __future__ import annotations

from piezoctl.rules import init_checks

#: error-code suffixes in the order of the rows (PIEZO_CTRL_ERR_PARAM_<group>)
GROUPS = ("GAIN", "BOUNDS", "LIMITS", "TS", "INIT")
#: state fields whose initial value is another's (the command accumulator starts at v)
MIRRORS = {"v_acc": "v"}
NONE = 255


def _c_lit(x: float, sfx: str) -> str:
    from .generate import _c_lit as lit  # the generator's literal (late: generate imports this module)
    return lit(x, sfx)


def param_offsets(M, init_fields) -> dict:
    """{member: (offset, length)} of the params struct as an array of reals."""
    out, off = {}, 0
    for f, n in M.layouts["p_ctrl"].fields:
        out[f] = (off, n)
        off += n
    for f, n in init_fields:
        out["init." + f] = (off, n)
        off += n
    return out


def field_rows(cfg, lay) -> list[tuple]:
    """(x, n, lo, hi, lo_strict, hi_strict, group) per rule row; x, n: the member's offset
    and length in the params struct as reals; lo/hi: ('m', offset, advances), ('c',
    values) or None -- a member array bound (or a per-element constant tuple) advances
    with the element, a scalar does not."""
    rows = []
    for chk in init_checks():
        if chk.field not in lay:  # a member of another formulation or observer (omega_v, K_o)
            continue
        off, n = lay[chk.field]
        ends = []
        for b in (chk.lo, chk.hi):
            if isinstance(b, str) and "." in b:  # a config key, baked in
                t, k = b.split(".")
                b = float(cfg[t][k])
            if b is None:
                ends.append(None)
            elif isinstance(b, str):
                boff, bn = lay[b]
                if bn not in (1, n):
                    raise ValueError(f"{chk.field}: bound {b} has {bn} elements, not 1 or {n}")
                ends.append(("m", boff, bn == n and n > 1))
            else:
                vals = tuple(float(v) for v in b) if isinstance(b, tuple) else (float(b),)
                if len(vals) not in (1, n):
                    raise ValueError(f"{chk.field}: {len(vals)} bounds for {n} elements")
                ends.append(("c", vals))
        rows.append((off, n, ends[0], ends[1], chk.kind[0] == "(", chk.kind[1] == ")", chk.group))
    return rows


def _atoms(rows) -> list[tuple]:
    """The rows as one-sided comparisons per element: (x, side, ref, strict, group, tuple)
    with side "lo" (x > ref, or >=) or "hi" (x < ref, or <=), ref ('m', member) or ('c',
    value), tuple the row's index where its constant bound is a per-element tuple."""
    out = []
    for r, (x, n, lo, hi, slo, shi, g) in enumerate(rows):
        for i in range(n):
            for side, e, strict in (("lo", lo, slo), ("hi", hi, shi)):
                if e is None:
                    continue
                if e[0] == "m":
                    ref, tup = ("m", e[1] + (i if e[2] else 0)), None
                else:
                    ref, tup = ("c", e[1][i if len(e[1]) > 1 else 0]), (r if len(e[1]) > 1 else None)
                out.append((x + i, side, ref, strict, GROUPS.index(g), tup))
    return out


def _implied(a, kept: list[tuple], dt) -> list[tuple] | None:
    """Atoms of *kept* that imply the constant comparison *a* (None if none do). Either a
    constant comparison of the same member at least as tight, or an ordering x <= y (x >= y
    for "lo") with y's constant comparison at least as tight. Every implying atom's group is
    a's or an earlier one, so whenever a fails, a comparison whose code comes no later fails
    too: the first violated code is unchanged."""
    x, side, (_, c), strict, g, _ = a
    c = dt(c)

    def tight(c2, s2):  # "x <=(s2) c2" implies "x <=(strict) c", mirrored for "lo"
        ok = c2 < c if side == "hi" else c2 > c
        return ok or (c2 == c and (s2 or not strict))

    cand = [q for q in kept if q[4] <= g and q is not a]
    for q in cand:
        if q[0] == x and q[1] == side and q[2][0] == "c" and tight(dt(q[2][1]), q[3]):
            return [q]
    for o in cand:  # x ⋖ y as an atom of x (hi) or of y (lo) -- and mirrored for side "lo"
        if o[2][0] != "m":
            continue
        if o[0] == x and o[1] == side:
            y = o[2][1]
        elif o[2][1] == x and o[1] != side:
            y = o[0]
        else:
            continue
        for q in cand:
            if q[0] == y and q[1] == side and q[2][0] == "c" and tight(dt(q[2][1]), q[3] or o[3]):
                return [o, q]
    return None


def _prune(atoms: list[tuple], dt) -> tuple[list[tuple], list[tuple]]:
    """(kept, implied): the constant comparisons that the kept ones imply (in the real
    type: the literals as the C rounds them) set apart. Checking the kept ones accepts the
    same parameters with the same first violated code, in fewer table entries."""
    kept, implied, pinned = list(atoms), [], set()
    for a in atoms:
        if a[2][0] != "c" or id(a) in pinned:
            continue
        by = _implied(a, [q for q in kept if q is not a], dt)
        if by is not None:
            kept = [q for q in kept if q is not a]
            implied.append(a)
            pinned.update(id(q) for q in by)
    return kept, implied


def _entries(kept: list[tuple], implied: list[tuple] = ()) -> list[tuple]:
    """Atoms packed into entries (x, n, ref, advances, side, strict, group, values): runs of
    consecutive members with the same side, strictness, group and kind of bound, whose
    bound is one member, one constant, or consecutive members (an array ordering) or the
    constants of one per-element tuple, advancing with the element. An implied atom is
    taken in only where it joins two runs (theta_p_min .. K_a_hat_max > 0: one entry): it
    is a rule row's comparison, checked in its own group. Entries come in group order, so
    the first violated entry carries the first violated code."""
    optional = {id(a) for a in implied}
    runs = []
    for a in sorted([*kept, *implied], key=lambda a: (a[4], a[1], a[3], a[2][0], a[0])):
        x, side, ref, strict, g, tup = a
        if runs:
            q = runs[-1]
            b = q[-1]
            same = b[1:2] + b[3:5] + (b[2][0],) == (side, strict, g, ref[0]) and x == b[0] + 1
            if same and ref[0] == "m" and ref[1] == b[2][1] + 1:
                q.append(a)
                continue
            if same and ref[0] == "c":
                steps = len(q) > 1 and q[1][2][1] != q[0][2][1]
                if (not steps and ref[1] == b[2][1]) or (
                        tup is not None and tup == b[5] and (steps or len(q) == 1)):
                    q.append(a)
                    continue
        runs.append([a])
    out = []
    for q in runs:
        while q and id(q[-1]) in optional:
            q.pop()
        while q and id(q[0]) in optional:
            q.pop(0)
        if not q:
            continue
        vals = tuple(a[2][1] for a in q)
        adv = q[0][2][0] == "m" or len(set(vals)) > 1
        x, side, ref, strict, g, _ = q[0]
        out.append((x, len(q), ref, adv and len(q) > 1, side, strict, g, vals))
    return out


def _table(ctype: str, name: str, vals) -> str:
    vals = list(vals)
    return f"    static const {ctype} {name}[{len(vals)}] = {{{', '.join(vals)}}};"


def _error_code(group: str) -> int:
    from .generate import STATUS  # late: generate imports this module
    code = -STATUS[f"PIEZO_CTRL_ERR_PARAM_{group}"]
    if not 0 < code < 16:
        raise ValueError(f"PIEZO_CTRL_ERR_PARAM_{group}: its magnitude does not fit 4 bits")
    return code


def init_check_function(M, cfg, init_fields, real: str, sfx: str, lit: str) -> str:
    """static int piezo_ctrl_check_params_<sfx>(P): OK or the first violated row's code."""
    import numpy as np
    lay = param_offsets(M, init_fields)
    npar = sum(n for _, n in lay.values())
    dt = np.float32 if real == "float" else np.float64
    ents = _entries(*_prune(_atoms(field_rows(cfg, lay)), dt))
    pool = []  # constants; a per-element tuple occupies consecutive entries

    def const_ref(vals):
        for j in range(len(pool) - len(vals) + 1):
            if tuple(pool[j:j + len(vals)]) == vals:
                return j
        pool.extend(vals)
        return len(pool) - len(vals)

    refs = [e[2][1] if e[2][0] == "m" else npar + const_ref(e[7] if e[3] else e[7][:1]) for e in ents]
    # the index tables' type: unsigned char where every index fits one (the default), else the
    # next width; the flags (< 256) fit either
    top = max(npar + len(pool), max(e[0] + e[1] for e in ents), max(e[1] for e in ents) + 1)
    idx_type = "unsigned char" if top <= 256 else "unsigned short"
    if top > 65536:
        raise ValueError("init check tables: a member or constant index does not fit an unsigned short")
    flags = [int(e[5]) | int(e[4] == "hi") << 1 | int(e[3]) << 2 | _error_code(GROUPS[e[6]]) << 4
             for e in ents]
    ptype = f"piezo_ctrl_params_{sfx}"
    c = ["/* The rules of piezoctl.rules.init_checks (the config's) as one-sided comparisons:",
         f" * entry k compares the ck[1][k] reals from ck[0][k] of *P (seen as its {npar} reals),",
         f" * each against ck[2][k]: a member (< {npar}) or the constant ck_c[j] ({npar} + j).",
         " * ck[3][k]: bit 0 strict, bit 1 an upper bound (else a lower one), bit 2 the bound",
         " * advances with the element (an array ordering, a per-element tuple), bits 4-7 the",
         " * error code negated. A constant comparison that the others imply (in this real type)",
         " * is left out (codegen/c_checks.py): the same parameters pass, with the same first",
         " * code. Every real is checked finite first. Reads *P only: nothing is written until",
         " * every rule holds. */",
         f"static int piezo_ctrl_check_params_{sfx}(const {ptype} *P)",
         "{",
         f"    static const {idx_type} ck[4][{len(ents)}] = {{",
         "        {" + ", ".join(str(e[0]) for e in ents) + "},",
         "        {" + ", ".join(str(e[1]) for e in ents) + "},",
         "        {" + ", ".join(map(str, refs)) + "},",
         "        {" + ", ".join(map(str, flags)) + "}};",
         _table(real, "ck_c", (_c_lit(v, lit) for v in pool)),
         "    int k;",
         "    unsigned f, i, j;",
         f"    {real} v, b, l, r;",
         f"    for (k = 0; k < {npar}; ++k)",
         f"        if (!isfinite(piezo_ctrl_param_{sfx}(P, k))) return PIEZO_CTRL_ERR_PARAM_NONFINITE;",
         f"    for (k = 0; k < {len(ents)}; ++k) {{",
         "        f = ck[3][k];",
         "        for (i = 0; i < ck[1][k]; ++i) {",
         f"            v = piezo_ctrl_param_{sfx}(P, (int)(ck[0][k] + i));",
         "            j = ck[2][k] + ((f & 4u) ? i : 0u);",
         f"            b = j < {npar}u ? piezo_ctrl_param_{sfx}(P, (int)j) : ck_c[j - {npar}u];",
         "            l = (f & 2u) ? b : v; /* an upper bound: b >= v (or >) */",
         "            r = (f & 2u) ? v : b;",
         "            if ((f & 1u) ? !(l > r) : !(l >= r)) return -(int)(f >> 4);",
         "        }",
         "    }",
         "    return PIEZO_CTRL_OK;",
         "}"]
    return "\n".join(c)


def state_rows(M, init_fields) -> list[tuple]:
    """(x, res or None, lo, hi, lo_strict, hi_strict): the init rows that bound a state
    field by two members, per element; x/res index the state, lo/hi the packed params."""
    from piezoctl.symbolic.closed_loop import SPLIT

    Lx, Lp = M.layouts["x_ctrl"], M.layouts["p_ctrl"]
    rows = []
    for chk in init_checks():
        if not chk.field.startswith("init.") or not all(isinstance(b, str) and "." not in b
                                                        for b in (chk.lo, chk.hi)):
            continue
        f = chk.field[len("init."):]
        if f not in Lx.slices():  # a state of another formulation (kappa_ff, kappa_ffd: the sampled one)
            continue
        sx = Lx.index(f)
        for i in range(sx.stop - sx.start):
            res = Lx.index(f + "_res").start + i if f in SPLIT else None
            lo, hi = (Lp.index(b).start + (i if Lp.index(b).stop - Lp.index(b).start > 1 else 0)
                      for b in (chk.lo, chk.hi))
            rows.append((sx.start + i, res, lo, hi, chk.kind[0] == "(", chk.kind[1] == ")"))
    return rows


def state_check_function(M, init_fields, real: str, sfx: str) -> str:
    """static int piezo_ctrl_check_state_<sfx>(p, x): OK or STATE_RANGE (x already finite)."""
    rows = state_rows(M, init_fields)
    if any(r[4] or r[5] for r in rows):
        raise ValueError("set_state rules: open intervals are not emitted (every state box is closed)")
    c = ["/* set_state's rules, on a finite x: each x[sx[k]] -- and, for a split field, its effective",
         " * value x[sx[k]] + x[sr[k]] as the kernel forms it -- in [p[slo[k]], p[shi[k]]]: the rows",
         " * of init's rules that bound a state field by two parameters (the projection boxes, the",
         " * amplifier limits), which every successful step keeps. */",
         f"static int piezo_ctrl_check_state_{sfx}(const {real} *p, const {real} *x)",
         "{",
         _table("unsigned char", "sx", (str(r[0]) for r in rows)),
         _table("unsigned char", "sr", (str(NONE if r[1] is None else r[1]) for r in rows)),
         _table("unsigned char", "slo", (str(r[2]) for r in rows)),
         _table("unsigned char", "shi", (str(r[3]) for r in rows)),
         "    int k;",
         f"    {real} v, e, lo, hi;",
         f"    for (k = 0; k < {len(rows)}; ++k) {{",
         "        lo = p[slo[k]];",
         "        hi = p[shi[k]];",
         "        v = x[sx[k]];",
         f"        e = sr[k] != {NONE}u ? v + x[sr[k]] : v;",
         "        if (!(v >= lo && v <= hi && e >= lo && e <= hi)) return PIEZO_CTRL_ERR_STATE_RANGE;",
         "    }",
         "    return PIEZO_CTRL_OK;",
         "}"]
    return "\n".join(c)


def start_state(M, init_fields, lit: str) -> str:
    """Statements setting x0 after the init fields are copied (the rest are 0): the
    mirrors and the fixed non-zero starting values (the model's x0; none by default)."""
    import numpy as np
    Lx = M.layouts["x_ctrl"]
    if [f for f, _ in Lx.fields[:len(init_fields)]] != [f for f, _ in init_fields]:
        raise ValueError("x_ctrl must start with the initial-state fields of the params' init struct")
    x0 = M.x0("x_ctrl")
    lines = []
    for f, n in Lx.fields[len(init_fields):]:
        vals = x0[Lx.index(f)]
        if f in MIRRORS:
            src = Lx.index(MIRRORS[f])
            if not np.array_equal(vals, x0[src]):
                raise ValueError(f"x_ctrl.{f}: the model does not start it at {MIRRORS[f]}")
            lines.append(f"    x0[PIEZO_CTRL_X_{f}] = x0[PIEZO_CTRL_X_{MIRRORS[f]}];")
            continue
        if np.any(vals != vals[0]):
            raise ValueError(f"x_ctrl.{f}: non-uniform fixed initial value")
        if vals[0] != 0:
            sl = Lx.index(f)
            lines.append(f"    for (i = {sl.start}; i < {sl.stop}; ++i) x0[i] = {_c_lit(vals[0], lit)};")
    return "\n".join(lines)
