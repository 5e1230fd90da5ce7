"""Host harnesses that measure a generated float32 function (tanh, expm1) against glibc's
double one: built like the firmware rounds (-std=c99, no contraction), run in parallel
processes over bit ranges, each printing "maxulp x_at maxu x_at counters..."."""
from __future__ import annotations

import subprocess
from pathlib import Path

from piezoctl.codegen import host


def build(src_text: str, d: Path, name: str) -> Path:
    """Compile the harness source; -std=c99: one IEEE single operation per C operation, as on
    the M4F."""
    (d / f"{name}.c").write_text(src_text)
    exe = d / name
    host.run([host.CC, "-std=c99", "-O2", "-ffp-contract=off", "-Wall", "-Wextra", "-Werror",
              d / f"{name}.c", "-o", exe, "-lm"], f"{name} harness")
    return exe


def runs(exe: Path, argsets, timeout: float = 900) -> list[tuple]:
    """One process per argument set; rows (max ulp, at x, max u, at x, *counters)."""
    procs = [subprocess.Popen([str(exe), *a], stdout=subprocess.PIPE, text=True) for a in argsets]
    rows = []
    for p in procs:
        out, _ = p.communicate(timeout=timeout)
        assert p.returncode == 0
        f = out.split()
        rows.append((float(f[0]), float.fromhex(f[1]), float(f[2]), float.fromhex(f[3]), *map(int, f[4:])))
    return rows
