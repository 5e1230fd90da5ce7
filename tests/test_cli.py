"""The piezoctl command line, run as a subprocess (`python -m piezoctl`)."""
import json
import subprocess
import sys

import pytest

import piezoctl
from piezoctl import cli
from piezoctl.config import dump_toml, load_config, loads_config

SUBCOMMANDS = ["config show", "run", "generate", "simulate", "check-gains", "tune",
               "stability", "build", "pil", "report"]


def piezoctl_cmd(*args, cwd):
    return subprocess.run([sys.executable, "-m", "piezoctl", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


@pytest.fixture
def bad_config(tmp_path):
    cfg = load_config()
    cfg["plant"]["m"] = -0.016
    p = tmp_path / "bad.toml"
    p.write_text(dump_toml(cfg))
    return p


def test_version(tmp_path):
    r = piezoctl_cmd("--version", cwd=tmp_path)
    assert r.returncode == 0
    assert r.stdout.strip() == f"piezoctl {piezoctl.__version__}" == "piezoctl 0.1.0"


def test_help_lists_every_subcommand(tmp_path):
    r = piezoctl_cmd("--help", cwd=tmp_path)
    assert r.returncode == 0
    for name in SUBCOMMANDS:
        assert name in r.stdout, name
    assert set(cli.HANDLERS) == set(SUBCOMMANDS)


@pytest.mark.parametrize("argv", [
    ["config", "show", "--help"], ["run", "--help"], ["generate", "--help"],
    ["simulate", "--help"], ["check-gains", "--help"], ["tune", "--help"],
    ["stability", "--help"], ["build", "--help"], ["pil", "--help"], ["report", "--help"],
])
def test_subcommand_help(argv, capsys):
    with pytest.raises(SystemExit) as ei:
        cli.main(argv)
    assert ei.value.code == 0
    assert "usage: piezoctl" in capsys.readouterr().out


def test_arguments_parse():
    p = cli.build_parser()
    a = p.parse_args(["generate"])
    assert (a.out, a.precision, a.check, a.config) == ("./generated", "both", False, None)
    a = p.parse_args(["run"])
    assert a.out == "./piezoctl-out"
    a = p.parse_args(["simulate", "--loop", "sampled", "--duration", "2"])
    assert (a.loop, a.duration) == ("sampled", 2.0)
    a = p.parse_args(["tune", "--sample-rate", "1e5", "--out", "t.toml"])
    assert (a.sample_rate, a.out) == (1e5, "t.toml")
    a = p.parse_args(["build", "--target", "cortex-m4f", "--precision", "double"])
    assert (a.target, a.precision) == ("cortex-m4f", "double")
    a = p.parse_args(["pil", "--vectors", "7"])
    assert a.vectors == 7
    a = p.parse_args(["report", "--target", "cortex-m4f", "--out", "r"])
    assert (a.target, a.out) == ("cortex-m4f", "r")
    assert p.parse_args(["check-gains", "--json"]).json
    assert p.parse_args(["stability", "--json"]).json


@pytest.mark.parametrize("argv", [["build"], ["build", "--target", "x86"], ["tune"],
                                  ["report"], ["generate", "--precision", "half"], [],
                                  ["config"], ["nosuch"]])
def test_bad_arguments_exit_2(argv):
    with pytest.raises(SystemExit) as ei:
        cli.main(argv)
    assert ei.value.code == 2


def test_config_show_round_trips(tmp_path):
    r = piezoctl_cmd("config", "show", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert loads_config(r.stdout) == load_config()


def test_config_show_user_file(tmp_path):
    cfg = load_config()
    cfg["plant"]["m"] = 0.02
    p = tmp_path / "c.toml"
    p.write_text(dump_toml(cfg))
    r = piezoctl_cmd("config", "show", "--config", str(p), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert loads_config(r.stdout) == cfg


@pytest.mark.parametrize("argv", [["config", "show"], ["run", "--out", "OUT"]])
def test_bad_config_exit_2(tmp_path, bad_config, argv):
    r = piezoctl_cmd(*argv, "--config", str(bad_config), cwd=tmp_path)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert lines == ["piezoctl: error: plant.m: must be > 0, got -0.016"]
    assert not (tmp_path / "OUT").exists()


@pytest.mark.parametrize("text,key", [
    ("[plant\n", "TOML syntax error"),
    (None, "cannot read config file"),
])
def test_unreadable_or_malformed_config_exit_2(tmp_path, text, key):
    p = tmp_path / "c.toml"
    if text is not None:
        p.write_text(text)
    r = piezoctl_cmd("run", "--config", str(p), "--out", "OUT", cwd=tmp_path)
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("piezoctl: error: ") and key in err[0], err
    assert not (tmp_path / "OUT").exists()


def test_not_built_handler(monkeypatch, capsys):
    monkeypatch.setitem(cli.HANDLERS, "generate", "piezoctl.no_such_module:cmd_generate")
    assert cli.main(["generate"]) == 1
    assert capsys.readouterr().err.strip() == "piezoctl generate: not built yet"
    monkeypatch.setitem(cli.HANDLERS, "generate", "piezoctl.cli:no_such_function")
    assert cli.main(["generate"]) == 1
    assert capsys.readouterr().err.strip() == "piezoctl generate: not built yet"


def test_import_error_inside_existing_module_propagates(monkeypatch, tmp_path):
    pkg = tmp_path / "pz_broken_mod.py"
    pkg.write_text("import pz_definitely_missing_dependency\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(cli.HANDLERS, "generate", "pz_broken_mod:cmd_generate")
    with pytest.raises(ModuleNotFoundError):
        cli.main(["generate"])


def test_handler_config_error_exit_2(monkeypatch, capsys):
    from piezoctl.config import ConfigError

    def handler(args):
        raise ConfigError("gains.k_b", "must be > 0, got 0")
    monkeypatch.setattr(cli, "resolve_handler", lambda cmd: handler)
    assert cli.main(["check-gains"]) == 2
    assert capsys.readouterr().err == "piezoctl: error: gains.k_b: must be > 0, got 0\n"


def test_handler_exit_code_passthrough(monkeypatch):
    monkeypatch.setattr(cli, "resolve_handler", lambda cmd: (lambda args: 1))
    assert cli.main(["stability"]) == 1
    monkeypatch.setattr(cli, "resolve_handler", lambda cmd: (lambda args: None))
    assert cli.main(["stability"]) == 0


def test_pipeline_stage_results(tmp_path, capsys):
    from piezoctl import pipeline
    from piezoctl.pipeline import Stage, run_pipeline

    stages = [pipeline.STAGES[0],
              Stage("ok", lambda ctx: (True, "42")),
              Stage("missing", "piezoctl.no_such_module:f"),
              Stage("bad", lambda ctx: (False, "3.5 > 1")),
              Stage("crash", lambda ctx: 1 / 0)]
    rc = run_pipeline(load_config(), tmp_path / "o", stages=stages)
    assert rc == 1
    out = capsys.readouterr().out
    assert "[2/5] ok ... pass: 42 (" in out
    assert "[3/5] missing ... not built yet (" in out
    assert "[4/5] bad ... FAIL: 3.5 > 1 (" in out
    assert "[5/5] crash ... FAIL: ZeroDivisionError" in out
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    assert [s["status"] for s in rep["stages"]] == ["pass", "pass", "not-built", "fail", "fail"]
    assert rep["stages"][1]["key"] == "42"
    rc = run_pipeline(load_config(), tmp_path / "o2", stages=stages[:3])
    assert rc == 0
