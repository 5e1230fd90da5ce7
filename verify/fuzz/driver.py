"""Fuzzing of the generated controller C with libFuzzer (clang, ASan, UBSan).

``harness.c`` (beside this file) drives init, reset, set_state, step and the
state accessor of one precision from a byte program and checks the properties
listed in its header comment. This module writes the harness's parameter rules
(the rows of :func:`piezoctl.rules.init_checks` as C data, indexed into the
params struct as an array of reals), builds one fuzzer per precision, writes a
deterministic seed corpus, runs libFuzzer and parses its summary. libFuzzer is
the engine; what is hand-written here is only what no library does: the rule
rows in C and the seed programs.

Command line (the documented long run is 1e7 executions per precision)::

    python -m piezoctl.verify.fuzz --runs 10000000
    python -m piezoctl.verify.fuzz --runs 200000 --precision float --work /tmp/fz

A violated property prints ``piezo fuzz <sfx>: property violated: <what>`` and
libFuzzer saves the input as ``crash-<sha1>`` in the work directory; re-run it
with ``<work>/fuzz_<sfx> <crash file>``.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import struct
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
HARNESS = HERE / "harness.c"
#: inputs a long run found a property violation on, kept as seeds (named <precision>_<what>)
REGRESSIONS = HERE / "regressions"
SFX = {"float": "f32", "double": "f64"}
CLANG = os.environ.get("PIEZOCTL_CLANG", "clang")
#: libFuzzer + ASan + UBSan, every UB report fatal; -ffp-contract=off as the documented
#: firmware flags (clang contracts a*b+c by default, which would change the kernel's values).
FLAGS = ("-std=c99", "-O1", "-g", "-fno-omit-frame-pointer", "-ffp-contract=off",
         "-fsanitize=fuzzer,address,undefined", "-fno-sanitize-recover=all",
         "-Wall", "-Wextra", "-Werror")
#: a quick build (checks the properties only: no sanitizer, no optimisation), for tests that
#: replay a corpus through a deliberately broken copy of the C
QUICK = ("-std=c99", "-O0", "-ffp-contract=off", "-fsanitize=fuzzer", "-Wall", "-Wextra", "-Werror")
KINDS = {"gt": 0, "ge": 1, "lt": 2, "le": 3, "lt_p": 4, "le_p": 5}


class FuzzError(RuntimeError):
    pass


def have_libfuzzer() -> bool:
    return shutil.which(CLANG) is not None


# ------------------------------------------------------------------ rule rows
def _layout(gen_dir: Path):
    """{member: (offset, length)} of the params struct as reals (init members as 'init.x')."""
    abi = json.loads((Path(gen_dir) / "python" / "c_abi.json").read_text(encoding="utf-8"))
    out, off = {}, 0
    for prefix, fields in (("", abi["params"]), ("init.", abi["init"])):
        for f, n in fields:
            out[prefix + f] = (off, n)
            off += n
    return out


def rule_rows(cfg: dict, gen_dir: Path) -> list[tuple[int, int, int, float]]:
    """(kind, a, b, c) rows of the harness: p[a] kind c, or p[a] kind p[b], per element."""
    from piezoctl.rules import init_checks

    lay = _layout(gen_dir)
    rows = []

    def elem(bound, i, n):
        if isinstance(bound, tuple):
            return bound[i]
        return bound

    for chk in init_checks():
        if chk.field not in lay:  # a member of another formulation or observer
            continue
        off, n = lay[chk.field]
        for i in range(n):
            for side, b in (("lo", chk.lo), ("hi", chk.hi)):
                b = elem(b, i, n)
                if b is None:
                    continue
                strict = chk.kind[0] == "(" if side == "lo" else chk.kind[1] == ")"
                if isinstance(b, str) and "." in b:  # a config key, baked in
                    t, k = b.split(".")
                    b = float(cfg[t][k])
                if isinstance(b, str):  # another member of the params struct
                    boff, bn = lay[b]
                    j = boff + (i if bn == n else 0)
                    if side == "lo":  # p[b] < p[a]
                        rows.append((KINDS["lt_p" if strict else "le_p"], j, off + i, 0.0))
                    else:
                        rows.append((KINDS["lt_p" if strict else "le_p"], off + i, j, 0.0))
                else:
                    kind = ("gt" if strict else "ge") if side == "lo" else ("lt" if strict else "le")
                    rows.append((KINDS[kind], off + i, 0, float(b)))
    return rows


def rules_header(cfg: dict, gen_dir: Path) -> str:
    rows = rule_rows(cfg, gen_dir)
    body = ",\n".join(f"    {{{k}, {a}, {b}, {c!r}}}" for k, a, b, c in rows)
    return ("/* Parameter rules of piezoctl.rules.init_checks as rows (verify/fuzz/driver.py). */\n"
            f"static const struct fz_rule fz_rules[{len(rows)}] = {{\n{body}\n}};\n")


# ------------------------------------------------------------------ build
def build(gen_dir: Path, precision: str, work: Path, cfg: dict | None = None,
          ctrl_c: Path | None = None, sanitize: bool = True) -> Path:
    """The fuzzer executable of *precision* (``ctrl_c``: another controller source;
    ``sanitize=False``: the QUICK flags)."""
    from piezoctl.config import default_config

    cfg = default_config() if cfg is None else cfg
    gen_dir, work = Path(gen_dir), Path(work)
    work.mkdir(parents=True, exist_ok=True)
    sfx = SFX[precision]
    rules = work / f"fz_rules_{sfx}.h"
    rules.write_text(rules_header(cfg, gen_dir), encoding="utf-8")
    src = ctrl_c or gen_dir / "c" / f"piezo_ctrl_{sfx}.c"
    exe = work / f"fuzz_{sfx}"
    cmd = [CLANG, *(FLAGS if sanitize else QUICK), *(["-DFZ_F64"] if precision == "double" else []),
           f'-DFZ_RULES_HEADER="{rules}"', f"-I{Path(src).parent}", f"-I{gen_dir / 'c'}",
           str(HARNESS), str(src), "-o", str(exe), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0 or proc.stderr.strip():
        raise FuzzError(f"fuzzer build failed: {' '.join(cmd)}\n{proc.stderr}")
    return exe


# ------------------------------------------------------------------ seeds
def _edit_raw(j: int, value: float, precision: str) -> bytes:
    """A parameter edit setting member j to exactly *value* (kind 10: the bits, big-endian)."""
    return bytes([j, 10, 0]) + struct.pack(">f" if precision == "float" else ">d", value)


def seed_inputs(gen_dir: Path, precision: str, cfg: dict | None = None) -> dict[str, bytes]:
    """Deterministic seed programs (see harness.c for the byte format): the default run;
    every rule row at its bound, one ulp beyond it and one ulp inside; every member
    non-finite, zero, negated, huge; state edits; steps with extreme inputs; a failed
    re-init of a running instance; the API on a never-initialised instance."""
    from piezoctl.config import default_config

    cfg = default_config() if cfg is None else cfg
    npar = sum(n for _, n in _layout(gen_dir).values())
    if npar > 256:
        raise FuzzError("more than 256 parameter reals: the seed programs address them with one byte")
    steps = bytes([4, 23, 0, 3, 128])           # 24 tracking steps
    seeds = {"default": bytes([0]) + steps * 4 + bytes([1]) + steps}
    one_ulp = {"down": 121, "up": 129}          # kind 11: s = byte - 128, |s| & 7 ulps, sign of s
    for r, (kind, a, b, c) in enumerate(rule_rows(cfg, gen_dir)):
        if kind >= KINDS["lt_p"]:               # p[a] < / <= p[b]: a copied onto b, then moved
            at = [bytes([a, 12, 0, b])]
        else:
            at = [_edit_raw(a, c, precision)]
        for name, move in (("at", None), *one_ulp.items()):
            edits = at + ([bytes([a, 11, move])] if move else [])
            seeds[f"rule{r:03d}_{name}"] = bytes([len(edits)]) + b"".join(edits) + steps
    for j in range(npar):
        for k in (2, 3, 5, 7, 8):
            seeds[f"p{j:03d}_{k:02d}"] = bytes([1, j, k, 128]) + steps
    for j in range(76):
        for k in (2, 5, 8, 11, 16):
            seeds[f"x{j:03d}_{k:02d}"] = bytes([0]) + steps + bytes([2, 1, j, k, 200]) + steps
    fmt = ">I" if precision == "float" else ">Q"
    for k in (5, 7, 8, 10):
        edit = bytes([k, 0]) + (struct.pack(fmt, 0x7F800001 if precision == "float" else 0x7FF0000000000001)
                                if k == 10 else b"")
        seeds[f"in_{k:02d}"] = bytes([0, 4, 7, 1, 3, 128, 1, 0]) + edit + steps
    seeds["fresh"] = bytes([0, 3, 0xAB, 2, 3, 0x00, 1, 3, 0x52, 4])
    seeds["reinit_bad"] = bytes([0]) + steps + bytes([0, 1, 1, 7, 0]) + steps + bytes([1])
    for f in sorted(REGRESSIONS.glob(f"{precision}_*")):   # inputs a long run once failed on
        seeds[f"regression_{f.name}"] = f.read_bytes()
    return seeds


def write_seeds(gen_dir: Path, precision: str, d: Path, cfg: dict | None = None) -> Path:
    d = Path(d)
    d.mkdir(parents=True, exist_ok=True)
    for name, data in seed_inputs(gen_dir, precision, cfg).items():
        (d / name).write_bytes(data)
    return d


# ------------------------------------------------------------------ run
@dataclass
class Result:
    precision: str
    runs: int
    seconds: int
    ok: bool
    violation: str | None
    crash: Path | None
    log: str


_DONE = re.compile(r"Done (\d+) runs in (\d+) second")


def run(exe: Path, runs: int, work: Path, precision: str, seed: int = 1, max_len: int = 512,
        seeds_dir: Path | None = None, timeout: float | None = None) -> Result:
    """libFuzzer for *runs* executions (0: the seed corpus only), corpus under *work*."""
    work = Path(work)
    corpus = work / f"corpus_{SFX[precision]}"
    corpus.mkdir(parents=True, exist_ok=True)
    dirs = [str(corpus)] + ([str(seeds_dir)] if seeds_dir else [])
    cmd = [str(exe), f"-runs={runs}", f"-seed={seed}", f"-max_len={max_len}", "-timeout=60",
           "-print_final_stats=1", f"-artifact_prefix={work}/", *dirs]
    env = dict(os.environ, ASAN_OPTIONS="detect_leaks=1:abort_on_error=1",
               UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
    log = proc.stderr
    m = _DONE.search(log)
    viol = re.search(r"property violated: (.*)", log)
    crash = re.search(r"Test unit written to (\S+)", log)
    sanitizer = re.search(r"(ERROR: AddressSanitizer.*|runtime error: .*)", log)
    ok = proc.returncode == 0 and m is not None and not sanitizer
    stats = re.search(r"stat::number_of_executed_units: (\d+)", log)
    n = int(stats.group(1)) if stats else (int(m.group(1)) if m else 0)
    what = viol.group(1) if viol else (sanitizer.group(1) if sanitizer else None)
    return Result(precision, n, int(m.group(2)) if m else -1, ok, what,
                  Path(crash.group(1)) if crash else None, log)


def masked_intermediates(gen_dir: Path, precision: str, work: Path, corpus_dirs, cfg: dict | None = None) -> str:
    """Replay corpus_dirs through a copy of the controller whose kernel flags every
    non-finite intermediate (a local r<k> assigned NaN or +-Inf): the stats line, with the
    OK steps that had one (the result check sees only outputs and the next state)."""
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    sfx = SFX[precision]
    src = (Path(gen_dir) / "c" / f"piezo_ctrl_{sfx}.c").read_text(encoding="utf-8")
    src = re.sub(r"^(  (r\d+)=.*;)$", r"\1 fz_masked |= !isfinite(\2);", src, flags=re.M)
    src = src.replace('#include "piezo_ctrl_internal.h"\n', '#include "piezo_ctrl_internal.h"\nint fz_masked;\n', 1)
    copy = work / f"piezo_ctrl_{sfx}.c"
    copy.write_text(src, encoding="utf-8")
    exe = build(gen_dir, precision, work, cfg, ctrl_c=copy, sanitize=False)  # writes the rules header
    exe2 = work / f"fuzz_masked_{sfx}"
    rules = work / f"fz_rules_{sfx}.h"
    cmd = [CLANG, *QUICK, "-O1", "-DFZ_MASKED", *(["-DFZ_F64"] if precision == "double" else []),
           f'-DFZ_RULES_HEADER="{rules}"', f"-I{work}", f"-I{Path(gen_dir) / 'c'}", str(HARNESS), str(copy),
           "-o", str(exe2), "-lm"]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    exe.unlink()
    proc = subprocess.run([str(exe2), "-runs=0", *map(str, corpus_dirs)], capture_output=True, text=True,
                          env=dict(os.environ, PIEZO_FUZZ_STATS="1"))
    m = re.search(r"piezo fuzz \w+ stats: .*", proc.stderr)
    return m.group(0) if m else proc.stderr[-2000:]


def fuzz(runs: int, precisions=("float", "double"), gen_dir: Path | None = None, work: Path | None = None,
         seed: int = 1, max_len: int = 512, cfg: dict | None = None) -> list[Result]:
    """Build, seed and run each precision (gen_dir generated from *cfg*, default the
    embedded default); returns the results."""
    gen_dir = Path(gen_dir) if gen_dir else Path("generated")  # as piezoctl generate's --out
    work = Path(work) if work else Path(tempfile.mkdtemp(prefix="piezo-fuzz-"))
    out = []
    for prec in precisions:
        exe = build(gen_dir, prec, work, cfg)
        seeds = write_seeds(gen_dir, prec, work / f"seeds_{SFX[prec]}", cfg)
        out.append(run(exe, runs, work, prec, seed, max_len, seeds))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m piezoctl.verify.fuzz",
                                 description="libFuzzer run of the generated controller C")
    ap.add_argument("--runs", type=int, default=200_000, help="executions per precision (default 2e5)")
    ap.add_argument("--precision", choices=("float", "double", "both"), default="both")
    ap.add_argument("--gen-dir", type=Path, default=None, help="generated tree (default: ./generated)")
    ap.add_argument("--config", type=Path, default=None,
                    help="the config the tree was generated from (default: the embedded default)")
    ap.add_argument("--work", type=Path, default=None, help="corpus and crash directory (default: a temp dir)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--max-len", type=int, default=512)
    ap.add_argument("--masked-intermediates", action="store_true",
                    help="replay the corpus of --work (and the seeds) and count the OK steps with a "
                         "non-finite intermediate, instead of fuzzing")
    a = ap.parse_args(argv)
    if a.runs < 0:
        print("piezoctl: error: --runs: must be >= 0", file=sys.stderr)
        return 2
    if not have_libfuzzer():
        print(f"piezoctl: error: {CLANG}: not found (clang with libFuzzer is needed)", file=sys.stderr)
        return 2
    precs = ("float", "double") if a.precision == "both" else (a.precision,)
    from piezoctl.config import ConfigError, load_config
    try:
        cfg = load_config(a.config)
    except ConfigError as e:
        print(f"piezoctl: error: {e}", file=sys.stderr)
        return 2
    if a.masked_intermediates:
        if a.work is None:
            print("piezoctl: error: --masked-intermediates: needs --work (the corpus to replay)", file=sys.stderr)
            return 2
        gen = a.gen_dir or Path("generated")
        for prec in precs:
            seeds = write_seeds(gen, prec, a.work / f"seeds_{SFX[prec]}", cfg)
            print(masked_intermediates(gen, prec, a.work / f"masked_{SFX[prec]}",
                                       [a.work / f"corpus_{SFX[prec]}", seeds], cfg))
        return 0
    rc = 0
    for r in fuzz(a.runs, precs, a.gen_dir, a.work, a.seed, a.max_len, cfg):
        state = "ok" if r.ok else f"FAILED: {r.violation or 'see log'}" + (f" (input {r.crash})" if r.crash else "")
        print(f"{SFX[r.precision]}: {r.runs} executions in {r.seconds} s: {state}")
        rc |= 0 if r.ok else 1
    return rc
