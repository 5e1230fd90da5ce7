"""Cortex-M4F resource report: code size, libm, stack, symbols, cost per step.

``measure(cfg, work_dir)`` builds the generated float C for the target (the
same strict flags and firmware as ``piezoctl pil``) and measures sizes, stack,
symbols and the cost of one step against the goals in ``GOALS``; ``write_report``
renders target.md + target.json.

Cost per step: QEMU has no cycle model, so the exact number of executed
instructions of ``piezo_ctrl_step_f32`` (callees included) is counted with the
exec-trace method of ``target.count_instructions_qemu`` on vectors from the
default closed loop, and converted to an upper-estimate cycle count by
charging each traced instruction its Cortex-M4 TRM timing (``CYCLES``); the
derived CPI is stated in the report, beside a pipelined (lower) estimate and
the executed instruction mix it is weighted over. The traced states need not take
the slowest branches, so ``static_bounds`` also bounds the step over every path of
its call tree (longest path of the disassembly under the same cycle models); the
rate goal is decided by the more conservative of the two. The controller object is
measured at every level of ``OPT_LEVELS`` (-Os, the firmware default, and -O2):
size against instructions.
"""
from __future__ import annotations

import bisect
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import build as target, memory, pil

STEP = "piezo_ctrl_step_f32"
CLOCK_HZ = 168e6        #: STM32F4-class Cortex-M4F
CPU_SHARE = 0.5         #: share of the CPU given to the controller
#: Cycles per instruction class, Cortex-M4F with zero-wait-state memory, from
#: the Cortex-M4 TRM (r0p1, tables 3-1 and 7-1), each at the upper end of
#: its range, so the derived cycle count is an upper estimate: no pipelining
#: of back-to-back loads (2 each), taken branch 1 + P with P = 3 (pipeline
#: refill), untaken 1, LDM/STM/PUSH/POP/VPUSH/VPOP 1 + N registers (+P with
#: pc), VMLA/VFMA 3, VDIV/VSQRT 14, SDIV/UDIV 12, everything else 1.
BRANCH_REFILL = 3
CYCLES = {"load": 2, "store": 2, "multi": None, "fp_mac": 3, "fp_div": 14, "int_div": 12, "other": 1}
#: Fallback CPI if no instruction mix can be traced (stated in the report).
ASSUMED_CPI = 1.5
GOALS = {"flash_bytes": 8 * 1024, "stack_bytes": 512, "rate_hz": 20e3}
N_COUNT_VECTORS = 6     #: trace is ~70 B per instruction: a few vectors only


@dataclass
class TargetReport:
    controller_object: dict            # section -> bytes (piezo_ctrl_f32.o alone)
    firmware: dict                     # section -> bytes (linked PIL firmware)
    libm: dict                         # function -> bytes (pulled in by the controller)
    flash_bytes: int                   # controller .text+.rodata+.data + libm
    stack_bytes: int                   # worst case of piezo_ctrl_step_f32
    stack_path: list
    stack_unknown: list
    external_symbols: list             # nm -u of the controller object
    double_symbols_object: list        # must be empty
    double_symbols_firmware: list      # must be empty
    instructions: list                 # per traced call
    cycles: list                       # upper-estimate cycles per traced call (CYCLES table)
    cpi: float                         # derived: cycles / instructions of the worst call
    clock_hz: float
    cpu_share: float
    max_rate_hz: float                 # figure of record: min(traced_rate_hz, static_rate_hz)
    goals: dict = field(default_factory=dict)
    mix: dict = field(default_factory=dict)        # instruction class -> count (worst call)
    cycles_pipelined: list = field(default_factory=list)  # lower estimate per traced call
    variants: dict = field(default_factory=dict)   # optimisation level -> size/cost summary
    opt: str = "-Os"                   # optimisation level of the controller object
    static_cycles: float = 0.0         # static longest path, upper estimate (static_bounds)
    static_cycles_pipelined: float = 0.0  # static longest path, pipelined estimate
    traced_rate_hz: float = 0.0        # from the worst traced call (upper estimate)
    static_rate_hz: float = 0.0        # from the static longest path (upper estimate)
    rate_basis: str = ""               # which figure decides the rate goal
    static_note: str = ""              # why there is no static bound (empty if there is one)
    placements: dict = field(default_factory=dict)  # memory placement -> cycles (memory.PLACEMENTS)
    sram_build: str = ""               # build the SRAM goal is decided on
    sram_cycles: float = 0.0           # its cycles of record per step in SRAM, exception included

    @property
    def double_free(self) -> bool:
        return not self.double_symbols_object and not self.double_symbols_firmware


def library_closure(elf: Path, roots) -> dict[str, int]:
    """Code bytes of every library function reachable from ``roots`` (the
    controller's external calls), following calls in the disassembly."""
    _, calls = target.elf_stack_frames(elf)
    sizes = {name: size for _, size, kind, name in target._sized_symbols(elf) if kind in "Tt"}
    seen, todo = set(), [r for r in roots if r in sizes]
    while todo:
        fn = todo.pop()
        if fn in seen:
            continue
        seen.add(fn)
        todo += [c for c in calls.get(fn, ()) if c in sizes and c not in seen]
    return {fn: sizes[fn] for fn in sorted(seen)}


def double_symbols(obj: Path, elf: Path | None = None) -> tuple[list, list]:
    """The no-double check: double-precision symbols the controller object
    needs (nm -u) and those defined in the linked ELF. Both must be empty."""
    in_obj = target.double_precision_symbols(target.undefined_symbols(obj))
    in_elf = target.double_precision_symbols(target.defined_symbols(elf)) if elf is not None else []
    return in_obj, in_elf


def count_vectors(S: pil.Setup, n: int = N_COUNT_VECTORS) -> pil.Vectors:
    """Closed-loop states spread over the default scenario (typical steps)."""
    x, meas, ref = pil._trajectory_samples(S, 2000)
    idx = np.linspace(1, len(x) - 1, n).astype(int)
    return pil.Vectors(x[idx], meas[idx], ref[idx], ["closed-loop trajectory"] * n)


def _disassembly(elf: Path) -> dict[int, tuple[str, str, int]]:
    """address -> (mnemonic, operands, size in bytes) of every instruction."""
    out = target._run([target.OBJDUMP, "-d", "--no-show-raw-insn", str(elf)], "objdump").stdout
    rows = []
    for line in out.splitlines():
        parts = line.split("\t")
        # "    1a2:" or, for code linked at 0x2000xxxx (.ramfunc), "20001e4c:" with no indent
        if len(parts) >= 2 and re.fullmatch(r"\s*[0-9a-f]+:", parts[0]):
            addr = int(parts[0].strip()[:-1], 16)
            rows.append((addr, parts[1].strip(), parts[2].strip() if len(parts) > 2 else ""))
    table = {}
    for (a, m, o), nxt in zip(rows, rows[1:] + [(rows[-1][0] + 2, "", "")]):
        table[a] = (m, o, max(min(nxt[0] - a, 4), 2))
    return table


def _klass(mnemonic: str, operands: str) -> str:
    """Instruction class of the mix table (load, store, multi, fp_mac, fp_div, int_div,
    branch, fp (other VFP), alu)."""
    m = mnemonic.split(".")[0].lower()
    if m in ("push", "pop", "ldm", "ldmia", "stm", "stmia", "stmdb", "vpush", "vpop", "vldmia", "vstmia",
             "vldm", "vstm"):
        return "multi"
    if m.startswith("ldr") or m.startswith("vldr"):
        return "load"
    if m.startswith("str") or m.startswith("vstr"):
        return "store"
    if m in ("vmla", "vmls", "vfma", "vfms", "vnmla", "vnmls", "vfnma", "vfnms"):
        return "fp_mac"
    if m in ("vdiv", "vsqrt"):
        return "fp_div"
    if m in ("sdiv", "udiv"):
        return "int_div"
    if m in ("b", "bl", "bx", "blx", "cbz", "cbnz") or m.startswith("b") and len(m) <= 4 \
            and m not in ("bic", "bics", "bfi", "bfc"):
        return "branch"
    return "fp" if m.startswith("v") else "alu"


#: Lower (pipelined) estimate, Cortex-M4 TRM 3.3.1: a load or store that follows a
#: load or store pipelines its address phase (1 cycle); a taken branch refills with
#: P = 1 (the best case of 1..3: target in the same fetch line, no unaligned 32-bit
#: target). Everything else as the upper estimate.
BRANCH_REFILL_MIN = 1


def _cycles_pipelined(klass: str, upper: int, taken: bool, prev_klass: str) -> int:
    if klass in ("load", "store") and prev_klass in ("load", "store"):
        return upper - 1
    if klass == "branch" and taken:
        return 1 + BRANCH_REFILL_MIN
    return upper


_MULTI = ("push", "pop", "ldm", "ldmia", "stm", "stmia", "stmdb", "vpush", "vpop", "vldmia", "vstmia", "vldm",
          "vstm")


def transfer_words(operands: str) -> int:
    """32-bit words moved by a register-list transfer: a D register is two (TRM r0p1
    table 7-1: VPUSH/VPOP/VLDM/VSTM of N doubles take 1 + 2N cycles, of N singles 1 + N)."""
    regs = operands[operands.find("{") + 1:operands.find("}")]
    words = 0
    for r in (r.strip() for r in regs.split(",") if r.strip()):
        width = 2 if r.startswith("d") else 1
        words += width * ((int(r.split("-")[1].strip()[1:]) - int(r.split("-")[0][1:]) + 1) if "-" in r else 1)
    return words


def _double(operands: str) -> int:
    """VLDR/VSTR of a D register: 3 cycles instead of 2 (TRM r0p1 table 7-1)."""
    return 1 if operands.split(",")[0].strip().startswith("d") else 0


def _cycles(mnemonic: str, operands: str, taken: bool) -> int:
    """Upper-estimate cycles of one executed instruction (see CYCLES)."""
    m = mnemonic.split(".")[0].lower()
    base = m.rstrip("s") if m not in ("vabs", "vmrs", "ands", "bics", "orrs", "lsls") else m
    if m in _MULTI:
        regs = operands[operands.find("{") + 1:operands.find("}")]
        return 1 + transfer_words(operands) + (BRANCH_REFILL if "pc" in regs else 0)
    if m.startswith("ldr") or m.startswith("vldr"):
        return CYCLES["load"] + _double(operands) + (BRANCH_REFILL if operands.startswith("pc") else 0)
    if m.startswith("str") or m.startswith("vstr"):
        return CYCLES["store"] + _double(operands)
    if m in ("vmla", "vmls", "vfma", "vfms", "vnmla", "vnmls", "vfnma", "vfnms"):
        return CYCLES["fp_mac"]
    if m in ("vdiv", "vsqrt"):
        return CYCLES["fp_div"]
    if m in ("sdiv", "udiv"):
        return CYCLES["int_div"]
    if base in ("b", "bl", "bx", "blx", "cbz", "cbnz") or m.startswith("b") and len(m) <= 4 and m not in ("bic", "bics", "bfi", "bfc"):
        return 1 + (BRANCH_REFILL if taken else 0)
    return CYCLES["other"]


def _mem_cost(mem: memory.Memory, m: str, o: str, k: str, addr: int, size: int, taken: bool,
              nxt: int | None, nxt_size: int, by_branch: bool | None = None) -> int:
    """Placement stalls of one executed instruction (a register list: per word moved) and
    of fetching its successor nxt (None: outside the measured call), in sequence or
    branched to (by default: when nxt is not the next address)."""
    c = memory.stall(mem, m, o, k, taken)
    if k == "multi" and c:
        c += (transfer_words(o) - 1) * mem.data_stall
    if nxt is not None:
        c += memory.fetch_stall(mem, nxt, nxt_size, nxt != addr + size if by_branch is None else by_branch)
    return c


def traced_cycles(elf: Path, stdin: bytes, func: str = STEP) -> list[int]:
    """Upper-estimate cycles of each call of func, from the exec trace's PCs
    (same method and call delimitation as target.count_instructions_qemu); "mem" holds
    the upper estimate under each placement of memory.PLACEMENTS (entry fetch included)."""
    starts, funcs = target._function_table(elf)
    entry = next(a for a, _, name in funcs if name == func)
    dis = _disassembly(elf)

    def owner(pc):
        i = bisect.bisect_right(starts, pc) - 1
        return i if i >= 0 and pc < funcs[i][0] + max(funcs[i][1], 1) else -1

    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "exec.log"
        target.run_qemu(elf, stdin, timeout=120,
                        extra_args=[*target._one_insn_per_tb_args(), "-d", "exec,nochain", "-D", str(log)])
        pcs = [int(m.group(1), 16) for m in map(target._TRACE_PC.match, log.open()) if m]
    calls, cur, caller, prev = [], None, -1, None
    veneer = target.veneer_owner(funcs)
    for pc, nxt in zip(pcs, pcs[1:] + [None]):
        if cur is None and pc == entry and prev is not None:
            cur, caller, prev_k = {"upper": 0, "pipelined": 0, "mix": {}}, owner(prev), ""
            size0 = dis.get(pc, ("", "", 2))[2]
            cur["mem"] = {mem.name: memory.fetch_stall(mem, pc, size0, True) for mem in memory.PLACEMENTS}
            cur["visits"] = {}
        if cur is not None:
            if owner(pc) == caller:
                calls.append(cur)
                cur = None
            else:
                m, o, size = dis.get(pc, ("", "", 2))
                taken = nxt is not None and nxt != pc + size
                k, up = _klass(m, o), _cycles(m, o, taken)
                cur["upper"] += up
                cur["pipelined"] += _cycles_pipelined(k, up, taken, prev_k)
                back = nxt is None or owner(nxt) == caller  # the return: the caller fetches on
                nsize = dis.get(nxt, ("", "", 2))[2] if not back else 2
                for mem in memory.PLACEMENTS:
                    cur["mem"][mem.name] += up + _mem_cost(mem, m, o, k, pc, size, taken, None if back else nxt,
                                                           nsize)
                key = k + (" taken" if k == "branch" and taken else "")
                cur["mix"][key] = cur["mix"].get(key, 0) + 1
                cur["visits"][pc] = cur["visits"].get(pc, 0) + 1
                prev_k = k
        if not veneer(owner(pc)):  # a long-branch veneer (call into .ramfunc) belongs to its caller
            prev = pc
    return calls


# ---------------------------------------------------------------- static longest path

_COND = ("eq", "ne", "cs", "cc", "hs", "lo", "mi", "pl", "vs", "vc", "hi", "ls", "ge", "lt", "gt", "le", "al")
_MULTI_POP = ("pop", "ldm", "ldmia", "ldmfd")


class StaticBoundError(ValueError):
    """The call tree has no static bound: a loop, recursion, an indirect branch, or
    control leaving a function's code other than by a call, a return or a tail call."""


def _control(mnemonic: str, operands: str) -> tuple[str | None, bool, int | None]:
    """(kind, conditional, direct target) of one Thumb instruction; kind is None (falls
    through), "b" (jump), "call", "ret"; raises StaticBoundError on an indirect branch."""
    m = mnemonic.split(".")[0].lower()
    mt = re.match(r"([0-9a-f]+)\s*<", operands.split(",")[-1].strip())
    tgt = int(mt.group(1), 16) if mt else None
    regs = operands[operands.find("{") + 1:operands.find("}")] if "{" in operands else ""
    for base in ("cbz", "cbnz"):
        if m == base:
            return "b", True, tgt
    if m in ("tbb", "tbh") or m.startswith("blx"):
        raise StaticBoundError(f"indirect branch: {mnemonic} {operands}")
    for base, kind in (("bl", "call"), ("bx", "ret"), ("b", "b")):
        # "bls"/"blt"/"ble"/"blo" are b + condition (checked first), not bl + s/t/e/o
        if base == "bl" and m[1:] in _COND:
            continue
        if m.startswith(base) and (m == base or m[len(base):] in _COND):
            cond = m != base and m[len(base):] != "al"
            if kind == "ret" and operands.strip() != "lr":
                raise StaticBoundError(f"indirect branch: {mnemonic} {operands}")
            return kind, cond, tgt
    for base in _MULTI_POP:
        if m.startswith(base) and (m == base or m[len(base):] in _COND) and re.search(r"\bpc\b", regs):
            return "ret", m != base, None
    dest = operands.split(",")[0].strip()
    if dest == "pc" and not m.startswith(("cmp", "cmn", "tst", "teq", "str", "vstr", "push", "stm")):
        if m.startswith("ldr") and re.fullmatch(r"pc,\s*\[sp\],\s*#4", operands.strip()):
            return "ret", m[3:] in _COND, None  # ldr pc, [sp], #4: pop {pc}
        raise StaticBoundError(f"indirect branch: {mnemonic} {operands}")
    return None, False, None


def static_bounds(elf: Path, root: str = STEP, mem: memory.Memory = memory.ZERO_WAIT,
                  loop_bounds: dict | None = None, headers: dict | None = None) -> tuple[int, int]:
    """Longest path in cycles through ``root`` and its callees, from the disassembly of
    the linked ELF: (upper, pipelined), under the same per-instruction models as the
    trace (``_cycles``, ``_cycles_pipelined``). Every conditional branch contributes the
    worse of its two successors, every call the callee's own bound, so the figure covers
    all inputs at once (a sound bound under the cycle model, not a path any input need
    take). Conditional (IT-block) instructions are charged as executed. The pipelined
    variant is a DP on (address, previous instruction a load/store); after a call the
    previous instruction is taken as not a load/store (the callee returns by bx/pop),
    the costlier case. Raises StaticBoundError on a loop, recursion, an indirect branch,
    or control leaving a function other than by call, return or tail call. ``mem`` adds
    the stalls of a code placement (codegen.target.memory): each instruction's own, and
    the fetch of its successor, sequential or branched to (a call's callee entry and the
    instruction after a call count as branched to).

    ``loop_bounds`` {C function: [trip count of each of its loops, in source order]} (the
    generated kernel's constant-trip loops: codegen/tape_loops.py, ``kernel_loop_bounds``)
    admits loops in the ELF functions compiled from that C function (its name, or it with a
    gcc clone suffix: ".constprop.0"): see ``_loop_plan``; ``headers``, if given, receives
    {header address: executions per call} of every loop admitted."""
    elf = Path(elf)
    _, funcs = target._function_table(elf)
    by_name = {n: (a, s) for a, s, n in funcs}
    by_start = {a: n for a, s, n in funcs if s > 0}
    dis = _disassembly(elf)
    done: dict[str, tuple[int, int]] = {}
    active: list[str] = []

    def _veneer_bound(vname: str, v0: int) -> tuple[int, int]:
        m, o, sz = dis[v0]
        word = dis.get(v0 + sz, ("", "", 0))
        if not (m.startswith("ldr") and re.fullmatch(r"pc,\s*\[pc(,\s*#-?0)?\]", o.strip())
                and word[0] == ".word"):
            raise StaticBoundError(f"{vname}: not a long-branch veneer: {m} {o}")
        callee = by_start.get(int(word[1], 16) & ~1)
        if callee is None:
            raise StaticBoundError(f"{vname}: branches to {word[1]}, not a known function")
        c = _cycles(m, o, True) + _mem_cost(mem, m, o, _klass(m, o), v0, sz, True, None, 2)
        cu, cl = bound(callee)
        entry = memory.fetch_stall(mem, v0, sz, True)
        return c + cu + entry, c + cl + entry

    def bound(name: str) -> tuple[int, int]:
        if name in done:
            return done[name]
        if name in active:
            raise StaticBoundError(f"recursion: {' -> '.join(active + [name])}")
        if name not in by_name:
            raise StaticBoundError(f"no symbol for {name}")
        active.append(name)
        a0, size = by_name[name]
        if name.endswith("_veneer"):  # linker long branch (RAM <-> flash): ldr.w pc, [pc]; .word target
            done[name] = _veneer_bound(name, a0)
            active.pop()
            return done[name]

        def inside(a):
            return a0 <= a < a0 + size and a in dis and not dis[a][0].startswith(".")


        # edges[a] = [(taken, successor or None, callee or None)]
        bounds_here = (loop_bounds or {}).get(name.split(".")[0])
        back: list[tuple[int, int]] = []
        edges, order, state, stack = {}, [], {}, [(a0, 0)]
        while stack:  # iterative DFS: post-order for the DP, grey nodes detect loops
            a, i = stack.pop()
            if i == 0:
                if not inside(a):
                    raise StaticBoundError(f"{name}: control reaches {a:#x}, outside its code")
                state[a] = 1
                m, o, sz = dis[a]
                kind, cond, tgt = _control(m, o)
                nxt = a + sz
                if kind is None:
                    e = [(False, nxt, None)]
                elif kind == "ret":
                    e = [(True, None, None)] + ([(False, nxt, None)] if cond else [])
                elif kind == "call":
                    callee = by_start.get((tgt or -1) & ~1)
                    if callee is None:
                        raise StaticBoundError(f"{name}: call at {a:#x} to {tgt} is not a known function")
                    e = [(True, nxt, callee)] + ([(False, nxt, None)] if cond else [])
                else:  # jump: inside, or a tail call to another function's entry
                    if tgt is None:
                        raise StaticBoundError(f"{name}: branch without target at {a:#x}")
                    if inside(tgt):
                        e = [(True, tgt, None)]
                    elif tgt in by_start:
                        e = [(True, None, by_start[tgt])]
                    else:
                        raise StaticBoundError(f"{name}: branch at {a:#x} leaves the function to {tgt:#x}")
                    if cond:
                        e.append((False, nxt, None))
                edges[a] = e
            succs = [s for _, s, _ in edges[a] if s is not None]
            if i < len(succs):
                stack.append((a, i + 1))
                s = succs[i]
                if state.get(s) == 1:
                    if bounds_here is None:
                        raise StaticBoundError(f"{name}: loop at {s:#x}: no static bound without a loop bound")
                    back.append((a, s))
                    continue
                if s not in state:
                    stack.append((s, 0))
            else:
                state[a] = 2
                order.append(a)
        loops = _loop_plan(name, edges, back, bounds_here) if back else {}  # none left: nothing to bound
        if headers is not None:
            headers.update({h: n for h, (n, _) in loops.items()})
        back_set = set(back)
        up: dict[int, int] = {}
        lo: dict[tuple[int, bool], int] = {}
        # per loop, the longest way from a body node to its back edge, taken: one iteration
        it_up: dict[int, dict[int, int]] = {h: {} for h in loops}
        it_lo: dict[int, dict[int, int]] = {h: {} for h in loops}
        for a in order:  # successors first
            m, o, _ = dis[a]
            k = _klass(m, o)
            best_up, best_lo = 0, [0, 0]
            for taken, s, callee in edges[a]:
                c_up = _cycles(m, o, taken)
                c_mem = _mem_cost(mem, m, o, k, a, dis[a][2], taken, s, dis[s][2] if s in dis else 2,
                                  by_branch=taken or callee is not None)
                cu, cl = bound(callee) if callee else (0, 0)
                c_lo = max(_cycles_pipelined(k, c_up, taken, p) for p in ("", "load"))
                for h, (_, body) in loops.items():  # one iteration: to the back edge, inside the body
                    if a in body and ((a, s) in back_set and s == h or s in it_up[h]):
                        more_up = it_up[h][s] if (a, s) not in back_set else 0
                        more_lo = it_lo[h][s] if (a, s) not in back_set else 0
                        it_up[h][a] = max(it_up[h].get(a, 0), c_up + c_mem + cu + more_up)
                        it_lo[h][a] = max(it_lo[h].get(a, 0), c_lo + c_mem + cl + more_lo)
                if (a, s) in back_set:
                    continue  # the loop's repetitions are charged at its header
                after_ls = k in ("load", "store") and callee is None
                rest_up = up[s] if s is not None else 0
                rest_lo = lo[(s, after_ls)] if s is not None else 0
                best_up = max(best_up, c_up + c_mem + cu + rest_up)
                for prev_ls in (False, True):
                    c_lo = _cycles_pipelined(k, c_up, taken, "load" if prev_ls else "")
                    best_lo[prev_ls] = max(best_lo[prev_ls], c_lo + c_mem + cl + rest_lo)
            if a in loops:  # executions - 1 whole iterations, then the way out
                n = loops[a][0] - 1
                best_up += n * it_up[a][a]
                best_lo = [b + n * it_lo[a][a] for b in best_lo]
            up[a] = best_up
            lo[(a, False)], lo[(a, True)] = best_lo
        active.pop()
        entry = memory.fetch_stall(mem, a0, dis[a0][2], True)
        done[name] = (up[a0] + entry, lo[(a0, False)] + entry)
        return done[name]

    return bound(root)


def _loop_plan(name: str, edges: dict, back: list, trips: list | None) -> dict:
    """{header: (executions per entry, body)} of the natural loops of one function, each
    bounded by the trip count of the C loop it is compiled from, or StaticBoundError.

    The C loops have a constant trip count and no other exit (codegen/tape_loops.py), so a
    compiled loop repeats at most that often. Required of the disassembly: one loop per C
    loop (matched in address order, the order gcc lays out independent loops in), one back
    edge each, no loop inside another, entered only through its header, and left either
    only from the block of its back edge (the loop rotated to test at the bottom: the header
    runs once per iteration, ``trips`` times) or only from its header (test at the top: the
    header runs ``trips + 1`` times). The cycle count of every path through the body is
    bounded per iteration: a loop costs (executions - 1) x its longest iteration + its
    longest way out (static_bounds). The executions per call are checked on the trace too
    (_check_loop_headers)."""
    headers = sorted({h for _, h in back})
    if trips is None or len(headers) != len(trips) or len(back) != len(headers):
        raise StaticBoundError(f"{name}: {len(back)} loop back edge(s) at {[hex(h) for h in headers]} against "
                               f"{0 if trips is None else len(trips)} loop(s) of the C source")
    preds: dict[int, list[int]] = {}
    for a, es in edges.items():
        for _, s, _ in es:
            if s is not None:
                preds.setdefault(s, []).append(a)
    out = {}
    for (tail, h), n in zip(sorted(back, key=lambda e: e[1]), trips):
        body, todo = {h}, [tail]
        while todo:  # the natural loop: what reaches the back edge without passing the header
            a = todo.pop()
            if a not in body:
                body.add(a)
                todo += preds.get(a, [])
        if any(p not in body for a in body - {h} for p in preds.get(a, [])):
            raise StaticBoundError(f"{name}: loop at {h:#x} is entered other than through its header")
        exits = {a for a in body for _, s, c in edges[a] if s is None or s not in body}
        if exits == {tail}:
            out[h] = (n, body)
        elif len(exits) == 1 and _straight(edges, h, next(iter(exits))):
            out[h] = (n + 1, body)
        else:
            raise StaticBoundError(f"{name}: loop at {h:#x} is left from {[hex(a) for a in sorted(exits)]}")
    bodies = list(out.values())
    if any(b1 & b2 for i, (_, b1) in enumerate(bodies) for _, b2 in bodies[i + 1:]):
        raise StaticBoundError(f"{name}: nested or overlapping loops")
    return out


def _check_loop_headers(traced: list, headers: dict) -> None:
    """Every traced call runs each admitted loop's header as often as the bound says."""
    for t in traced:
        if "visits" not in t:
            continue
        for h, n in headers.items():
            if t["visits"].get(h, 0) != n:
                raise StaticBoundError(f"loop at {h:#x}: {t['visits'].get(h, 0)} executions traced, bound {n}")


def _straight(edges: dict, a: int, x: int, limit: int = 64) -> bool:
    """True if control flows from a to x through single successors (the header's block)."""
    for _ in range(limit):
        if a == x:
            return True
        es = edges.get(a, [])
        if len(es) != 1 or es[0][2] is not None or es[0][1] is None:
            return False
        a = es[0][1]
    return False


def kernel_loop_bounds(gen_c: Path) -> dict:
    """{the float kernel's C function: its loops' trip counts} as the generated C records them
    (codegen/tape_loops.py)."""
    from ..tape_loops import recorded_trips

    return {"piezo_ctrl_kernel_f32_f0": recorded_trips((Path(gen_c) / "piezo_ctrl_f32.c").read_text())}


def static_wcet(elf: Path, root: str = STEP, pipelined: bool = False, loop_bounds: dict | None = None) -> int:
    """Static longest path of ``root`` in cycles (see static_bounds): upper estimate,
    or the pipelined one."""
    return static_bounds(elf, root, loop_bounds=loop_bounds)[1 if pipelined else 0]


def _rate(cycles_per_step: float) -> float:
    return CPU_SHARE * CLOCK_HZ / cycles_per_step


def _record(traced_upper: float, static_upper: float) -> float:
    """Cycles of record for the rate goal: the more conservative (larger) of the two
    upper estimates; the traced one alone if there is no static bound (NaN)."""
    return traced_upper if not static_upper >= traced_upper else static_upper


def _rate_basis(traced_upper: float, static_upper: float) -> str:
    return "static longest path" if static_upper >= traced_upper else "worst traced call"


#: optimisation levels measured for the controller object; the firmware is built
#: with -Os, -O2 is reported beside it (size against instructions)
OPT_LEVELS = ("-Os", "-O2", "-Os -mslow-flash-data", "-O2 -mslow-flash-data")
#: The build the SRAM goal is decided on, documented for .ramfunc: -mslow-flash-data makes
#: gcc build constants with movw/movt instead of literal-pool loads, so the code reads no
#: data from its own memory (no D-Code/I-Code contention on SRAM1, no flash data reads).
SRAM_BUILD = "-Os -mslow-flash-data"
SRAM_GOAL_CYCLES = 4200   #: 20 kHz at <= 50 % of 168 MHz, exception entry and exit included


def _build(gen_c: Path, work: Path, opt: str) -> tuple[Path, Path]:
    """Controller object at ``opt`` and a PIL firmware linking that object (the plant
    and the harness always at the default -Os). M4F_FLAGS carry -Os; a later -O wins."""
    extra = tuple(f for f in opt.split() if f != "-Os")
    obj = target.compile_object(gen_c / "piezo_ctrl_f32.c", work / "ctrl_obj", [gen_c], extra)
    others = [target.compile_object(src, work / "obj", [gen_c]) for src in
              (gen_c / "piezo_plant_f32.c", pil.PIL_MAIN)]
    return obj, target.link_firmware([obj, *others], work / "pil.elf", [gen_c])


def _measure_variant(gen_c: Path, work: Path, opt: str, stdin: bytes) -> dict:
    obj, elf = _build(gen_c, work, opt)
    external = target.undefined_symbols(obj)
    libm = library_closure(elf, external)
    sizes = target.section_sizes(obj)
    counts = target.count_instructions_qemu(elf, STEP, stdin)
    traced = traced_cycles(elf, stdin)
    if len(traced) != len(counts):  # no usable trace: the stated fallback CPI
        traced = [{"upper": c * ASSUMED_CPI, "pipelined": c * ASSUMED_CPI, "mix": {}} for c in counts]
    worst = int(np.argmax(counts))
    placements = {}
    loops = kernel_loop_bounds(gen_c)
    try:
        headers: dict = {}
        static_up, static_lo, static_note = *static_bounds(elf, STEP, loop_bounds=loops, headers=headers), ""
        _check_loop_headers(traced, headers)
        for mem in memory.PLACEMENTS:
            up, lo = static_bounds(elf, STEP, mem, loops)
            placements[mem.name] = {
                "static_upper": up, "static_pipelined": lo,
                "traced_upper_max": max((t["mem"][mem.name] for t in traced if "mem" in t), default=float("nan")),
                "per_step": up + memory.EXCEPTION_CYCLES}
    except StaticBoundError as e:  # stated in the report; the traced figure decides alone
        static_up, static_lo, static_note = float("nan"), float("nan"), str(e)
    return dict(placements=placements, static=static_up, static_pipelined=static_lo, static_note=static_note, obj=obj, elf=elf, external=external, libm=libm, sizes=sizes, counts=counts,
                cycles=[t["upper"] for t in traced], pipelined=[t["pipelined"] for t in traced],
                mix=traced[worst]["mix"],
                flash=sizes[".text"] + sizes[".rodata"] + sizes[".data"] + sum(libm.values()),
                stack=target.stack_usage_report([obj.with_suffix(".su")], root=STEP, elf=elf))


def _summary(v: dict) -> dict:
    up, lo, n = max(v["cycles"]), max(v["pipelined"]), max(v["counts"])
    return {"static_upper": v["static"], "static_pipelined": v["static_pipelined"],
            "rate_static_hz": _rate(v["static"]), "rate_static_pipelined_hz": _rate(v["static_pipelined"]),
            "controller_text": v["sizes"][".text"], "libm_bytes": sum(v["libm"].values()),
            "flash_bytes": v["flash"], "stack_bytes": v["stack"].total, "instructions_max": n,
            "cycles_upper_max": up, "cycles_pipelined_max": lo, "cpi_upper": up / n, "cpi_pipelined": lo / n,
            "rate_upper_hz": _rate(up), "rate_pipelined_hz": _rate(lo), "rate_cpi1_hz": _rate(n),
            "placements": v["placements"]}


def _sram_record(v: dict) -> float:
    """Cycles of record of one step with the code in SRAM (.ramfunc, I-Code), exception
    entry and exit included: the static bound, or the worst traced call if larger or if
    there is no static bound."""
    p = v["placements"].get("sram")
    if p is None:
        return max(v["cycles"]) + memory.EXCEPTION_CYCLES
    return max(p["per_step"], p["traced_upper_max"] + memory.EXCEPTION_CYCLES)


def measure(cfg, work_dir: Path, opt: str = "-Os") -> TargetReport:
    """Build in work_dir and measure (see module docstring); ``opt`` is the level of the
    main report, every level of OPT_LEVELS is summarised in ``variants``."""
    work_dir = Path(work_dir)
    gen_c = pil.render_c(cfg, work_dir / "gen")
    S = pil.setup(cfg)
    stdin = pil.replay_input(S, count_vectors(S))
    meas = {o: _measure_variant(gen_c, work_dir / f"build{o.replace(' ', '_')}", o, stdin)
            for o in dict.fromkeys((opt, *OPT_LEVELS))}
    v = meas[opt]
    dbl_obj, dbl_elf = double_symbols(v["obj"], v["elf"])
    counts, cycles = v["counts"], v["cycles"]
    rep = TargetReport(
        controller_object=v["sizes"], firmware=target.section_sizes(v["elf"]), libm=v["libm"],
        flash_bytes=v["flash"], stack_bytes=v["stack"].total, stack_path=v["stack"].path,
        stack_unknown=v["stack"].unknown, external_symbols=v["external"],
        double_symbols_object=dbl_obj, double_symbols_firmware=dbl_elf,
        instructions=counts, cycles=cycles, cpi=max(cycles) / max(counts), clock_hz=CLOCK_HZ,
        cpu_share=CPU_SHARE, max_rate_hz=_rate(_sram_record(meas[SRAM_BUILD])), mix=v["mix"],
        cycles_pipelined=v["pipelined"], variants={o: _summary(m) for o, m in meas.items()}, opt=opt,
        static_cycles=v["static"], static_cycles_pipelined=v["static_pipelined"],
        traced_rate_hz=_rate(max(cycles)), static_rate_hz=_rate(v["static"]),
        rate_basis=_rate_basis(max(cycles), v["static"]), static_note=v["static_note"],
        placements=v["placements"], sram_build=SRAM_BUILD, sram_cycles=_sram_record(meas[SRAM_BUILD]))
    rep.goals = {
        "flash <= 8 KB (controller + libm)": rep.flash_bytes <= GOALS["flash_bytes"],
        "stack of one step <= 512 B": rep.stack_bytes <= GOALS["stack_bytes"],
        f"flash <= 8 KB at -O2 too (controller + libm: {rep.variants['-O2']['flash_bytes']} B)":
            rep.variants["-O2"]["flash_bytes"] <= GOALS["flash_bytes"],
        f"<= {SRAM_GOAL_CYCLES} cycles per step, code in SRAM (.ramfunc, I-Code), exception entry and "
        f"exit included, build {SRAM_BUILD} ({rep.sram_cycles:.0f}; >= 20 kHz at 168 MHz, 50 % CPU)":
            rep.sram_cycles <= SRAM_GOAL_CYCLES,
        "no double-precision symbol": rep.double_free,
    }
    return rep


# rendering (target.md, target.json): codegen/target/report_render.py
from .report_render import render_markdown, write_report  # noqa: E402,F401  (the public API stays here)
