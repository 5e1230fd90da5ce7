"""A real (non-editable) install into a fresh venv: console script, layout, package data.

Offline and fast: ``pip install --no-deps --no-build-isolation`` into a venv that sees
the running interpreter's packages (setuptools, pip) through ``--system-site-packages``
and, when the tests run inside a venv, a ``.pth`` file pointing at its site-packages.
"""
import os
import shutil
import site
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

import piezoctl

REPO = Path(__file__).resolve().parents[1]
EXCLUDE_DIRS = {".git", ".venv", "venv", "build", "dist", "__pycache__", ".pytest_cache",
                ".hypothesis", "piezoctl-out", ".mypy_cache", ".ruff_cache"}


def _ignore(dirpath, names):
    return [n for n in names
            if n in EXCLUDE_DIRS or n.endswith(".egg-info") or n.endswith((".pyc", ".o", ".so"))]


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    base = tmp_path_factory.mktemp("install")
    src = base / "src"
    shutil.copytree(REPO, src, ignore=_ignore, symlinks=True)
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip",
                    str(venv)], check=True, timeout=120)
    vpy = venv / "bin" / "python"
    purelib = Path(subprocess.run(
        [str(vpy), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True).stdout.strip())
    if sys.prefix != sys.base_prefix:  # running inside a venv: expose its packages too
        parent = [p for p in site.getsitepackages() + [sysconfig.get_paths()["purelib"]]
                  if os.path.isdir(p)]
        (purelib / "_parent_env.pth").write_text("\n".join(dict.fromkeys(parent)) + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PIP_REQUIRE_VIRTUALENV")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    r = subprocess.run([str(vpy), "-m", "pip", "install", "--no-deps", "--no-build-isolation",
                        "--no-index", "-q", str(src)],
                       cwd=base, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    run_dir = base / "elsewhere"
    run_dir.mkdir()
    return {"venv": venv, "python": vpy, "purelib": purelib, "cwd": run_dir, "env": env}


def test_console_script_version(installed):
    exe = installed["venv"] / "bin" / "piezoctl"
    assert exe.exists()
    r = subprocess.run([str(exe), "--version"], cwd=installed["cwd"], env=installed["env"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"piezoctl {piezoctl.__version__}"


def test_installed_copy_is_used_and_has_data(installed):
    code = ("import piezoctl, piezoctl.symbolic, piezoctl.codegen, piezoctl.verify, "
            "piezoctl.config as c; print(piezoctl.__file__); print(piezoctl.symbolic.__file__); "
            "print(c.config_hash(c.load_config()))")
    r = subprocess.run([str(installed["python"]), "-c", code], cwd=installed["cwd"],
                       env=installed["env"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    pkg_file, sym_file, h = r.stdout.split()
    purelib = installed["purelib"].resolve()
    assert Path(pkg_file).resolve().is_relative_to(purelib)
    assert Path(sym_file).resolve() == purelib / "piezoctl" / "symbolic" / "__init__.py"
    assert (purelib / "piezoctl" / "default.toml").is_file()
    from piezoctl.config import config_hash, load_config
    assert h == config_hash(load_config())


def test_only_piezoctl_is_a_top_level_name(installed):
    purelib = installed["purelib"]
    for name in ("symbolic", "codegen", "verify"):
        assert not (purelib / name).exists(), f"top-level {name}/ installed"
    dists = list(purelib.glob("piezoctl-*.dist-info"))
    assert len(dists) == 1, dists
    record = (dists[0] / "RECORD").read_text().splitlines()
    tops = set()
    for line in record:
        path = line.split(",")[0]
        first = path.split("/")[0]
        if first.endswith(".dist-info") or first.startswith(".."):  # metadata, bin/ scripts
            continue
        tops.add(first.removesuffix(".py"))
    assert tops == {"piezoctl"}, tops
    top_level = dists[0] / "top_level.txt"
    if top_level.exists():
        assert top_level.read_text().split() == ["piezoctl"]
