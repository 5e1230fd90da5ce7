"""Host builds of the generated C (gcc), for SIL tests, sanitizers and benchmarks.

The flags are the firmware's warning set: a host build that warns is a failed
build. Never -ffast-math: it lets gcc drop the non-finite fault checks.
Builds are cached by a hash of the sources and the command line.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

CC = os.environ.get("CC", "gcc")
#: the firmware's warning set (codegen/target/build.py M4F_FLAGS has the same), and no FP
#: contraction: gcc fuses a*b+c into an FMA under gnu modes, which changes the verified values
STRICT = ("-std=c99", "-pedantic", "-Wall", "-Wextra", "-Wconversion", "-Wfloat-equal", "-Wshadow",
          "-Wcast-qual", "-Wstrict-prototypes", "-Wmissing-prototypes", "-ffp-contract=off", "-Werror")
#: host builds get the host-only entry points the loader calls (the kernels' size probes and
#: work sizes: codegen/cgen_f32.py host_abi_only); a firmware build does not define it
HOST_ABI = ("-DPIEZO_CTRL_HOST_ABI",)
SFX = {"float": "f32", "double": "f64"}
SANITIZE = ("-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer", "-g")


class BuildError(RuntimeError):
    pass


def warning_flags(precision: str) -> tuple:
    """f32 adds -Wdouble-promotion: any float->double promotion is a bug there."""
    return STRICT + (("-Wdouble-promotion",) if precision == "float" else ())


def sources(gen_dir: Path, precision: str, plant: bool = True) -> list[Path]:
    c = Path(gen_dir) / "c"
    sfx = SFX[precision]
    out = [c / f"piezo_ctrl_{sfx}.c"]
    if plant:
        out.append(c / f"piezo_plant_{sfx}.c")
    return out


def cache_dir() -> Path:
    d = Path(os.environ.get("PIEZOCTL_BUILD_CACHE", Path(tempfile.gettempdir()) / "piezoctl-host-build"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def run(cmd, what):
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True)
    if proc.returncode != 0 or proc.stderr.strip():
        raise BuildError(f"{what} failed ({proc.returncode}): {' '.join(map(str, cmd))}\n{proc.stderr}")
    return proc


def _key(srcs, cmd) -> str:
    h = hashlib.sha256(" ".join(map(str, cmd)).encode())
    for s in srcs:
        h.update(Path(s).read_bytes())
    return h.hexdigest()[:16]


def build(srcs, out_name: str, precision: str, shared: bool, opt: str = "-O2",
          extra=(), include=()) -> Path:
    """Compile (and link) srcs with the strict flags; returns the cached artefact."""
    incs = [f"-I{Path(srcs[0]).parent}"] + [f"-I{i}" for i in include]
    kind = ("-shared", "-fPIC") if shared else ()
    base = [CC, *warning_flags(precision), *HOST_ABI, opt, *kind, *incs, *extra]
    key = _key(srcs, base)
    out = cache_dir() / f"{out_name}-{key}{'.so' if shared else ''}"
    if out.exists():
        return out
    tmp = out.with_name(out.name + f".tmp{os.getpid()}")
    run([*base, *map(str, srcs), "-o", tmp, "-lm"], f"build {out_name}")
    os.replace(tmp, out)
    return out


def shared_lib(gen_dir: Path, precision: str, opt: str = "-O2") -> Path:
    """libpiezo_<sfx>.so with the controller and the plant step."""
    return build(sources(gen_dir, precision), f"libpiezo_{SFX[precision]}", precision, True, opt)


def compile_object(src: Path, precision: str, opt: str = "-O2") -> Path:
    out = cache_dir() / f"{Path(src).stem}-{_key([src], [opt, precision])}.o"
    if not out.exists():
        run([CC, *warning_flags(precision), *HOST_ABI, opt, f"-I{Path(src).parent}", "-c", src, "-o", out],
            f"compile {Path(src).name}")
    return out


def have(tool: str) -> bool:
    return shutil.which(tool) is not None
