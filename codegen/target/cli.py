"""`piezoctl build`, `piezoctl pil`, `piezoctl report --target cortex-m4f`.

Handlers for piezoctl/cli.py's table (exit codes 0 ok, 1 check failed,
2 bad input). Each loads and validates its input before anything is
written; outputs are built in a temporary folder and moved into place with
os.replace, so an interrupted run leaves no half-written file.
"""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

from piezoctl.config import ConfigError, load_config

from . import build as target, pil

EXIT_OK, EXIT_FAIL, EXIT_BAD_INPUT = 0, 1, 2
SFX = {"float": "f32", "double": "f64"}


def generated_c_dir() -> Path:
    """./generated/c if present, else the committed tree beside codegen/ (a checkout's, or the
    copy an installed package ships)."""
    for base in (Path.cwd(), Path(__file__).resolve().parents[2]):
        d = base / "generated" / "c"
        if (d / "piezo_ctrl.h").exists():
            return d
    raise ConfigError("generated", "no generated/c/piezo_ctrl.h: run `piezoctl generate` first")


def _out_dir(path: str) -> Path:
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ConfigError("--out", f"{os.fspath(out)} exists and is not a directory")
    return out


def _move_into(files, out: Path) -> list[Path]:
    """Copy each file (or (file, name)) next to out, then os.replace it in."""
    out.mkdir(parents=True, exist_ok=True)
    done = []
    for f in files:
        src, name = (f, f.name) if isinstance(f, Path) else f
        tmp = out / f".{name}.tmp-{os.getpid()}"
        shutil.copyfile(src, tmp)
        os.replace(tmp, out / name)
        done.append(out / name)
    return done


def _toolchain_missing() -> bool:
    msg = target.missing_tools_message()
    if msg:
        print(f"piezoctl: error: {msg}", file=sys.stderr)
    return bool(msg)


def _build_m4f(gen_c: Path, precision: str, tmp: Path) -> list[Path]:
    sfx = SFX[precision]
    extra = () if precision == "float" else ("-Wno-double-promotion",)
    obj = target.compile_object(gen_c / f"piezo_ctrl_{sfx}.c", tmp / "obj", [gen_c], extra)
    files = [obj, obj.with_suffix(".su")] + ([obj.with_suffix(".ci")] if obj.with_suffix(".ci").exists() else [])
    if precision == "float":  # the PIL test firmware is single precision by design
        elf = pil.build_pil_firmware(gen_c, tmp / "fw")
        files += [elf, elf.with_suffix(".map")]
    return files


def _build_host(gen_c: Path, precision: str) -> list[Path]:
    from .. import host

    sfx = SFX[precision]  # host.py caches under content-hashed names; give them stable ones
    return [(host.compile_object(gen_c / f"piezo_ctrl_{sfx}.c", precision), f"piezo_ctrl_{sfx}.o"),
            (host.shared_lib(gen_c.parent, precision), f"libpiezo_{sfx}.so")]


def cmd_build(args) -> int:
    """Compile the generated C for the host or the Cortex-M4F (+ PIL firmware)."""
    out = _out_dir(args.out)
    gen_c = generated_c_dir()
    precision = args.precision or "float"
    if args.target == "cortex-m4f" and _toolchain_missing():
        return EXIT_FAIL
    with tempfile.TemporaryDirectory(prefix="piezoctl-build-") as tmp:
        try:
            files = (_build_m4f(gen_c, precision, Path(tmp)) if args.target == "cortex-m4f"
                     else _build_host(gen_c, precision))
        except target.ToolchainError as e:
            print(f"piezoctl build: {e}", file=sys.stderr)
            return EXIT_FAIL
        written = _move_into(files, out)
    for f in written:
        print(f"piezoctl build: wrote {f}")
    return EXIT_OK


def _print_surfaces(what: str, rows) -> None:
    """One line per switching surface that some vector is near."""
    print(f"  {what}: near / flip moves an output / answered on a flipped branch / of which on a joint flip, "
          "per switching surface")
    for row in rows:
        if row.near:
            print(f"    {row.near:6d} {row.consequential:6d} {row.flipped:6d} {row.joint:6d}  {row.name} "
                  f"[{row.comparisons} comparisons]")


def _print_replay_detail(r: pil.ReplayResult) -> None:
    for kind, c in r.kinds.items():
        print(f"  replay {kind:24s} {c['passed']:5d}/{c['n']:<5d} ({c['main_branch']} on the model's branch, "
              f"{c['flips']} near a switching surface, {c['consequential']} near a consequential one)")
    op = r.operating
    if op.get("n"):
        print(f"  replay operating points (trajectory + random): {op['main_branch']}/{op['n']} on the model's "
              f"branch ({op['main_branch'] / op['n']:.1%})")
    _print_surfaces("replay", r.surfaces)
    for i, names in list(r.flipped_at.items())[:10]:
        print(f"  flipped vector {i}: {', '.join(names)}")
    for f in r.failures:
        i, kind, out, got, want, tol, st = f
        print(f"  MISMATCH vector {i} ({kind}) {out}: target {got!r} model {want!r} tol {tol:.3g} status {st}")


def _print_loop_detail(lp: pil.LoopResult) -> None:
    print(f"  loop: shadow steps {lp.shadow_passed}/{lp.n} ({lp.shadow_flips} near a switching surface, "
          f"max strict dev/tol {lp.shadow_max_ratio:.3f})")
    _print_surfaces("loop (controller steps)", lp.shadow_surfaces)
    print(f"  loop: vs model max |dy| {lp.max_dev_y:.3e} (propagated bound up to {lp.max_bound_y:.3e}, "
          f"worst dev/bound {lp.ratio_y:.3g}), max |dv| {lp.max_dev_v:.3e} (bound up to "
          f"{lp.max_bound_v:.3e}, worst dev/bound {lp.ratio_v:.3g}); {lp.loop_flips} model steps near a "
          f"switching surface")
    print(f"  loop: tests/test_sil.py lockstep criterion (n*64u*max|x|): y {lp.lockstep_y:.3e}, "
          f"v {lp.lockstep_v:.3e}; one-step spectral radius up to {lp.spectral_radius:.4g}; "
          f"RMS tracking error {lp.rms_tracking:.3e}")


def cmd_pil(args) -> int:
    """Replay + closed loop on QEMU; summary line; 1 on any mismatch."""
    cfg = load_config(args.config)
    n = int(args.vectors)
    if n < 1:
        raise ConfigError("--vectors", "must be >= 1")
    if _toolchain_missing():
        return EXIT_FAIL
    try:
        res = pil.run_pil(cfg, n)
    except target.ToolchainError as e:
        print(f"piezoctl pil: {e}", file=sys.stderr)
        return EXIT_FAIL
    _print_replay_detail(res.replay)
    _print_loop_detail(res.loop)
    print(res.summary())
    return EXIT_OK if res.ok else EXIT_FAIL


def cmd_report(args) -> int:
    """target.md + target.json for the Cortex-M4F; 1 if double code is found."""
    from . import report as target_report

    out = _out_dir(args.out)
    cfg = load_config(getattr(args, "config", None))  # ConfigError -> exit 2 before anything is written
    if _toolchain_missing():
        return EXIT_FAIL
    with tempfile.TemporaryDirectory(prefix="piezoctl-report-") as tmp:
        try:
            rep = target_report.measure(cfg, Path(tmp))
        except target.ToolchainError as e:
            print(f"piezoctl report: {e}", file=sys.stderr)
            return EXIT_FAIL
    md, js = target_report.write_report(rep, out)
    missed = [g for g, ok in rep.goals.items() if not ok]
    print(f"piezoctl report: wrote {md} and {js}; flash {rep.flash_bytes} B, stack {rep.stack_bytes} B, "
          f"{max(rep.instructions)} instructions/step, {rep.max_rate_hz / 1e3:.1f} kHz; "
          f"goals missed: {missed or 'none'}")
    if not rep.double_free:
        print("piezoctl report: FAIL: double-precision symbols: "
              f"{rep.double_symbols_object + rep.double_symbols_firmware}", file=sys.stderr)
        return EXIT_FAIL
    return EXIT_OK
