"""target.md and target.json of the Cortex-M4F resource report (codegen.target.report).

Rendering only: every figure comes from the TargetReport that report.measure fills in.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

from . import build as target, memory
from . import report as R



def _sizes_row(name: str, s: dict) -> str:
    return f"| {name} | {s['.text']} | {s['.rodata']} | {s['.data']} | {s['.bss']} |"


def _cpi_lines(rep: R.TargetReport) -> list[str]:
    """Instruction mix of the worst traced call and the two CPI estimates it gives."""
    if not rep.mix:
        return [f"No instruction mix traced: fallback CPI {R.ASSUMED_CPI} (stated, not derived)."]
    n = sum(rep.mix.values())
    lo = max(rep.cycles_pipelined)
    rows = [f"| {k} | {c} | {c / n:.1%} |" for k, c in sorted(rep.mix.items(), key=lambda kv: -kv[1])]
    return [
        f"Executed instruction mix of the worst traced call ({n} instructions):",
        "",
        "| class | count | share |",
        "|---|---|---|",
        *rows,
        "",
        f"CPI, Cortex-M4F at zero-wait-state flash (TRM r0p1 3.3.1, FPU 7.2): single-precision ALU/FPU "
        f"ops 1 cycle, VMLA 3, VDIV/VSQRT 14, LDR/VLDR 2 (1 when pipelined behind another load/store), "
        f"LDM/STM/PUSH/POP 1+N, taken branch 1+P with P = 1..3. Weighted over the mix: upper estimate "
        f"(no load pipelining, P = {R.BRANCH_REFILL}) CPI **{rep.cpi:.2f}**; pipelined estimate (P = "
        f"{R.BRANCH_REFILL_MIN}) CPI **{lo / max(rep.instructions):.2f}**, i.e. "
        f"{rep.cpu_share * rep.clock_hz / lo / 1e3:.1f} kHz. The real core lies between the two.",
    ]


def _static_lines(rep: R.TargetReport) -> list[str]:
    """The static longest path at zero-wait memory (the placements follow in their table)."""
    rec = R._record(max(rep.cycles), rep.static_cycles)
    if rep.static_note:
        return [f"No static longest path: {rep.static_note}. The figures below rest on the worst traced "
                f"call alone."]
    return [
        f"Static longest path of `{R.STEP}` (`target_report.static_bounds`, over the disassembly of the "
        f"linked ELF, callees and linker veneers included): every branch and every tanh on its slowest "
        f"path at once -- a sound bound under the cycle model, for every input, not a path the controller "
        f"need take: **{rep.static_cycles:.0f} cycles** upper estimate at zero-wait memory "
        f"({rep.static_rate_hz / 1e3:.1f} kHz), {rep.static_cycles_pipelined:.0f} pipelined "
        f"({R._rate(rep.static_cycles_pipelined) / 1e3:.1f} kHz); the more conservative of the static and "
        f"the traced upper estimates is the {rep.rate_basis} ({rec:.0f}). Conditional (IT-block) "
        f"instructions are charged as executed. The kernel's loops (codegen/tape_loops.py: constant trip "
        f"counts, recorded in the C) are each charged (executions - 1) x their longest iteration + their "
        f"longest way out, the executions checked on every traced call; any other loop, recursion or an "
        f"indirect branch would make the analysis refuse.",
    ]


def _variant_lines(rep: R.TargetReport) -> list[str]:
    """-Os against -O2 for the controller object (size against instructions)."""
    lines = ["Controller object optimisation level (firmware default -Os; plant and harness always -Os):", "",
             "| level | .text | + libm = flash | stack | instructions/step | traced cycles (pipelined..upper) | "
             "CPI | traced kHz at 168 MHz / 50 % (upper..pipelined) | static cycles (pipelined..upper) | "
             "static kHz (upper..pipelined) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for o, v in rep.variants.items():
        lines.append(f"| {o} | {v['controller_text']} | {v['flash_bytes']} | {v['stack_bytes']} | "
                     f"{v['instructions_max']} | {v['cycles_pipelined_max']:.0f}..{v['cycles_upper_max']:.0f} | "
                     f"{v['cpi_pipelined']:.2f}..{v['cpi_upper']:.2f} | "
                     f"{v['rate_upper_hz'] / 1e3:.1f}..{v['rate_pipelined_hz'] / 1e3:.1f} | "
                     f"{v['static_pipelined']:.0f}..{v['static_upper']:.0f} | "
                     f"{v['rate_static_hz'] / 1e3:.1f}..{v['rate_static_pipelined_hz'] / 1e3:.1f} |")
    return lines


def _placement_lines(rep: R.TargetReport) -> list[str]:
    """Cycles per step on the STM32F407 for each build and code placement."""
    lines = [f"Cycles per step on the STM32F407 at {rep.clock_hz / 1e6:.0f} MHz by code placement "
             f"(`codegen/target/memory.py`: flash at {memory.FLASH_WAIT_STATES} wait states with every ART line "
             f"a miss, SRAM1 through I-Code, SRAM over the S-bus; exception entry and exit with lazy FP "
             f"stacking {memory.EXCEPTION_CYCLES} cycles). Static longest path, pipelined..upper; worst traced "
             f"call, upper; per step = static upper + exception:", "",
             "| build | placement | static (pipelined..upper) | traced upper | per step | kHz at 50 % |",
             "|---|---|---|---|---|---|"]
    for o, v in rep.variants.items():
        for name, p in v.get("placements", {}).items():
            lines.append(f"| {o} | {name} | {p['static_pipelined']:.0f}..{p['static_upper']:.0f} | "
                         f"{p['traced_upper_max']:.0f} | {p['per_step']:.0f} | {R._rate(p['per_step']) / 1e3:.1f} |")
    return lines + ["", f"Figure of record (goal <= {R.SRAM_GOAL_CYCLES}): build {rep.sram_build}, code in SRAM: "
                        f"**{rep.sram_cycles:.0f} cycles per step**, {rep.max_rate_hz / 1e3:.1f} kHz."]


def render_markdown(rep: R.TargetReport) -> str:
    ins = rep.instructions
    lines = [
        "# Target report: Cortex-M4F (QEMU mps2-an386)",
        "",
        "Built with `arm-none-eabi-gcc " + " ".join(target.M4F_FLAGS) + "` (warning-free: -Werror).",
        "",
        "## Sizes (bytes)",
        "",
        "| image | .text | .rodata | .data | .bss |",
        "|---|---|---|---|---|",
        _sizes_row("controller object `piezo_ctrl_f32.o` alone", rep.controller_object),
        _sizes_row("linked PIL firmware (controller + plant + harness + newlib-nano)", rep.firmware),
        "",
        "Library functions the controller pulls in (call closure from its external symbols):",
        "",
        "| function | bytes |",
        "|---|---|",
        *([f"| `{k}` | {v} |" for k, v in rep.libm.items()] or ["| (none) | 0 |"]),
        f"| **controller + libm (flash)** | **{rep.flash_bytes}** |",
        "",
        "## Stack",
        "",
        f"Worst case of `{R.STEP}` over its call tree (-fstack-usage, -fcallgraph-info=su; library "
        f"frames from the disassembly): **{rep.stack_bytes} B** along `{' -> '.join(rep.stack_path)}`"
        + (f"; no frame data for {rep.stack_unknown}" if rep.stack_unknown else "") + ".",
        "",
        "## External symbols",
        "",
        "Controller object needs: " + (", ".join(f"`{s}`" for s in rep.external_symbols)
                                       or "no external symbol (no libm, libgcc or string function)") + ".",
        "",
        f"Double-precision symbols (`__aeabi_d*`, `__aeabi_f2d`, double libm): object "
        f"{rep.double_symbols_object or 'none'}, linked firmware {rep.double_symbols_firmware or 'none'}"
        f" -> **{'PASS' if rep.double_free else 'FAIL'}**.",
        "",
        "## Cost of one step",
        "",
        f"Instructions executed per call of `{R.STEP}` (callees included), exact, by QEMU's exec trace "
        f"(`-singlestep -d exec,nochain`; Debian's QEMU 7.2 has no TCG plugins), on {len(ins)} states of "
        f"the default closed loop: min {min(ins)}, mean {np.mean(ins):.0f}, max {max(ins)}.",
        "",
        f"QEMU has no cycle model. Cycles are estimated per executed instruction from the traced PCs with "
        f"Cortex-M4 TRM timings at the upper end of each range, zero-wait-state flash (loads/stores 2, "
        f"taken branch 1+{R.BRANCH_REFILL}, LDM/STM/PUSH/POP 1+N, VMLA 3, VDIV/VSQRT 14, other 1): "
        f"max {max(rep.cycles):.0f} cycles per step, i.e. an assumed CPI of **{rep.cpi:.2f}**.",
        f"Loop rate of the worst traced call at {rep.clock_hz / 1e6:.0f} MHz with {rep.cpu_share:.0%} CPU for "
        f"the controller: {rep.cpu_share:.2f} x {rep.clock_hz:.3g} / {max(rep.cycles):.0f} = "
        f"{rep.traced_rate_hz / 1e3:.1f} kHz (at CPI 1.0: "
        f"{rep.cpu_share * rep.clock_hz / max(ins) / 1e3:.1f} kHz).",
        "",
        *_static_lines(rep),
        "",
        *_cpi_lines(rep),
        "",
        *_variant_lines(rep),
        "",
        *_placement_lines(rep),
        "",
        "## Goals",
        "",
        *[f"- {'met' if ok else '**MISSED**'}: {goal}" for goal, ok in rep.goals.items()],
        "",
    ]
    return "\n".join(lines)


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def write_report(rep: R.TargetReport, out_dir: Path) -> tuple[Path, Path]:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = asdict(rep)
    doc["double_free"] = rep.double_free
    md, js = out_dir / "target.md", out_dir / "target.json"
    _atomic_write(js, json.dumps(doc, indent=1, sort_keys=True) + "\n")
    _atomic_write(md, render_markdown(rep))
    return md, js
