"""The piezoctl command line: in-process through ``cli.main`` (fast), and as a
subprocess (`python -m piezoctl`) only where a process is the point (the entry
point, a real Ctrl-C)."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import piezoctl
from piezoctl import cli, outdir
from piezoctl.codegen.generate import existing_tree
from piezoctl.config import dump_toml, load_config, loads_config

SUBCOMMANDS = ["config show", "run", "generate", "simulate", "check-gains", "tune",
               "stability", "build", "pil", "report", "campaign", "identify fit", "identify predict"]


def piezoctl_cmd(*args, cwd):
    return subprocess.run([sys.executable, "-m", "piezoctl", *args], cwd=cwd,
                          capture_output=True, text=True)


def main(argv, capsys):
    """(exit code, stdout, stderr) of cli.main(argv), argparse's exits included."""
    try:
        rc = cli.main([str(a) for a in argv])
    except SystemExit as e:
        rc = e.code
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_line_error(err, fragment=""):
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("piezoctl: error: "), err
    assert "usage:" not in err and "Traceback" not in err, err
    assert fragment in lines[0], err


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
    assert set(cli.HANDLERS) == set(SUBCOMMANDS) | {"simulate --campaign-case"}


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


@pytest.mark.parametrize("argv,fragment", [
    (["build"], "the following arguments are required: --target"),
    (["build", "--target", "x86"], "--target: invalid choice: 'x86'"),
    (["tune"], "the following arguments are required: --out"),
    (["report"], "required: --target"),
    (["generate", "--precision", "half"], "--precision: invalid choice"),
    ([], "the following arguments are required: COMMAND"),
    (["config"], "required: SUBCOMMAND"),
    (["nosuch"], "invalid choice: 'nosuch'"),
    (["simulate", "--duration", "inf"], "--duration: must be finite, got inf"),
    (["simulate", "--duration", "1e308"], "--duration: must be <= 10000, got 1e+308"),
    (["simulate", "--duration", "-2"], "--duration: must be > 0, got -2"),
    (["simulate", "--duration", "soon"], "--duration: not a number: 'soon'"),
    (["simulate", "--duration", "1e-300"], "--duration: must be >= target.sample_period (2e-08), got 1e-300"),
    (["tune", "--sample-rate", "inf", "--out", "t.toml"], "--sample-rate: must be in [1, 1e+09] Hz"),
    (["tune", "--sample-rate", "nan", "--out", "t.toml"], "--sample-rate: must be in [1, 1e+09] Hz"),
    (["tune", "--sample-rate", "0", "--out", "t.toml"], "--sample-rate: must be in [1, 1e+09] Hz"),
    (["pil", "--vectors", "0"], "--vectors: must be in [1, 1000000], got 0"),
    (["pil", "--vectors", "1.5"], "--vectors: not an integer"),
    (["run", "--bogus"], "unrecognized arguments: --bogus"),
], ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_bad_arguments_exit_2_with_one_line(argv, fragment, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, out, err = main(argv, capsys)
    assert rc == 2
    assert_one_line_error(err, fragment)
    assert list(tmp_path.iterdir()) == []


def test_config_show_round_trips(capsys):
    rc, out, err = main(["config", "show"], capsys)
    assert rc == 0, err
    assert loads_config(out) == load_config()


def test_config_show_user_file(tmp_path, capsys):
    cfg = load_config()
    cfg["plant"]["m"] = 0.02
    p = tmp_path / "c.toml"
    p.write_text(dump_toml(cfg))
    rc, out, err = main(["config", "show", "--config", p], capsys)
    assert rc == 0, err
    assert loads_config(out) == cfg


@pytest.mark.parametrize("argv", [["config", "show"], ["run", "--out", "OUT"]])
def test_bad_config_exit_2(tmp_path, monkeypatch, bad_config, argv, capsys):
    monkeypatch.chdir(tmp_path)
    rc, _, err = main([*argv, "--config", bad_config], capsys)
    assert rc == 2
    assert err.splitlines() == ["piezoctl: error: plant.m: must be >= 1e-06, got -0.016"]
    assert not (tmp_path / "OUT").exists()


@pytest.mark.parametrize("text,key", [
    ("[plant\n", "TOML syntax error"),
    (None, "cannot read config file"),
])
def test_unreadable_or_malformed_config_exit_2(tmp_path, text, key, capsys):
    p = tmp_path / "c.toml"
    if text is not None:
        p.write_text(text)
    rc, _, err = main(["run", "--config", p, "--out", tmp_path / "OUT"], capsys)
    assert rc == 2
    assert_one_line_error(err, key)
    assert not (tmp_path / "OUT").exists()


# Values that once gave a traceback, a flood of warnings, a crash after writing, or
# a run killed for memory: each is now one line, exit 2, and nothing written.
BAD_VALUES = [
    ("gains.L2", 1e308, "gains.L2: must be <= 1000000000, got 1e+308"),
    ("plant.k", 1e308, "plant.k: must be <= 1000000000, got 1e+308"),
    ("plant.m", 1e308, "plant.m: must be <= 1000, got 1e+308"),
    ("simulation.duration", 1e308, "simulation.duration: must be <= 10000, got 1e+308"),
    ("network.n_sigmoid", 100000000, "network.n_sigmoid: must be <= 24, got 100000000"),
]
COMMANDS_WITH_CONFIG = [["run", "--out", "OUT"], ["simulate", "--out", "OUT"], ["generate", "--out", "OUT"],
                        ["check-gains"], ["stability"], ["tune", "--out", "OUT"], ["pil"],
                        ["report", "--target", "cortex-m4f", "--out", "OUT"], ["config", "show"]]


@pytest.mark.parametrize("argv", COMMANDS_WITH_CONFIG, ids=lambda a: a[0])
@pytest.mark.parametrize("key,value,message", BAD_VALUES, ids=[k for k, _, _ in BAD_VALUES])
def test_bad_value_exit_2_one_line_nothing_written(tmp_path, monkeypatch, capsys, key, value, message, argv):
    cfg = load_config()
    table, name = key.split(".")
    cfg[table][name] = value
    (tmp_path / "bad.toml").write_text(dump_toml(cfg))
    monkeypatch.chdir(tmp_path)
    rc, out, err = main([*argv, "--config", "bad.toml"], capsys)
    assert rc == 2
    assert err.splitlines() == [f"piezoctl: error: {message}"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


@pytest.mark.parametrize("argv", [["run", "--out", "/proc/x"], ["simulate", "--out", "/proc/x"],
                                  ["generate", "--out", "/proc/x"], ["tune", "--out", "/proc/x"],
                                  ["report", "--target", "cortex-m4f", "--out", "/proc/x"]],
                         ids=lambda a: a[0])
def test_unwritable_out_exit_2(argv, capsys):
    rc, _, err = main(argv, capsys)
    assert rc == 2
    assert_one_line_error(err, "--out: cannot write in /proc")


def test_out_that_is_a_file_or_a_directory(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    rc, _, err = main(["run", "--out", f], capsys)
    assert rc == 2
    assert_one_line_error(err, f"--out: {f} exists and is not a directory")
    rc, _, err = main(["tune", "--out", tmp_path], capsys)
    assert rc == 2
    assert_one_line_error(err, f"--out: {tmp_path} is a directory")
    assert f.read_text() == "x"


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


# ---------------------------------------------------------------- interrupts and out dirs
def test_ctrl_c_in_a_handler_exits_130_with_one_line(monkeypatch, capsys):
    def handler(args):
        raise KeyboardInterrupt
    monkeypatch.setattr(cli, "resolve_handler", lambda cmd: handler)
    rc, _, err = main(["check-gains"], capsys)
    assert rc == 130 and err == "piezoctl: interrupted\n"


def _fast_stages(extra=()):
    from piezoctl import pipeline
    from piezoctl.pipeline import Stage
    return [pipeline.STAGES[0], Stage("ok", lambda ctx: (True, "1")), *extra]


def _interrupt(ctx):
    (ctx.out / "half-written.txt").write_text("partial")
    raise KeyboardInterrupt


def test_interrupted_run_keeps_the_previous_result(tmp_path):
    from piezoctl.pipeline import Stage, run_pipeline
    out = tmp_path / "OUT"
    assert run_pipeline(load_config(), out, stages=_fast_stages()) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert set(before) == {"config.toml", "report.json", outdir.MARKER}
    cfg = load_config()
    cfg["plant"]["m"] = 0.02
    with pytest.raises(KeyboardInterrupt):
        run_pipeline(cfg, out, stages=_fast_stages([Stage("slow", _interrupt)]))
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["OUT"]   # no staging dir left


def test_new_run_replaces_the_whole_out_dir(tmp_path):
    from piezoctl.pipeline import run_pipeline
    out = tmp_path / "OUT"
    out.mkdir()
    (out / "report.json").write_text('{"exit_code": 1, "old": true}')
    (out / "stale.txt").write_text("from an older run")
    cfg = load_config()
    cfg["plant"]["m"] = 0.02
    assert run_pipeline(cfg, out, stages=_fast_stages()) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(["config.toml", "report.json", outdir.MARKER])
    rep = json.loads((out / "report.json").read_text())
    assert "old" not in rep and rep["exit_code"] == 0
    assert loads_config((out / "config.toml").read_text()) == cfg
    assert sorted(p.name for p in tmp_path.iterdir()) == ["OUT"]


def test_second_writer_of_an_out_dir_fails_clearly(tmp_path, monkeypatch, capsys):
    from piezoctl import pipeline
    monkeypatch.setattr(pipeline, "STAGES", _fast_stages())
    out = tmp_path / "OUT"
    with outdir.staged_dir(out) as stage:
        (stage / "mine.txt").write_text("first writer")
        rc, _, err = main(["run", "--out", out], capsys)
        assert rc == 2
        assert_one_line_error(err, f"--out: {out} is being written by another piezoctl (pid {os.getpid()})")
    assert sorted(p.name for p in out.iterdir()) == sorted([outdir.MARKER, "mine.txt"])  # the first writer's
    rc, _, err = main(["run", "--out", out], capsys)
    assert rc == 0, err


def test_staging_dir_of_a_killed_writer_is_taken_over(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    out = tmp_path / "OUT"
    stale = tmp_path / ".OUT.partial"
    stale.mkdir()
    (stale / ".piezoctl-writer").write_text(dead + "\n")
    (stale / "junk").write_text("left by a killed run")
    with outdir.staged_dir(out) as stage:
        assert list(stage.iterdir()) == [stage / ".piezoctl-writer"]
        (stage / "new").write_text("n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["OUT"]
    assert sorted(p.name for p in out.iterdir()) == sorted([outdir.MARKER, "new"])


def test_real_sigint_exits_130_and_writes_nothing(tmp_path):
    """A Ctrl-C delivered to a real `piezoctl run`: exit 130, one line, and no OUT."""
    proc = subprocess.Popen([sys.executable, "-m", "piezoctl", "run", "--out", "OUT"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stage = tmp_path / ".OUT.partial"
    while not stage.exists() and proc.poll() is None:
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate()
    assert proc.returncode == 130, err
    assert err.splitlines()[-1:] == ["piezoctl: interrupted"] and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def _exits_130_with_one_line(code, cwd):
    """Run *code* in a fresh interpreter: exit 130 and the one interrupted line."""
    p = subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 130, p.stderr
    assert p.stderr.splitlines() == ["piezoctl: interrupted"]


def test_an_interrupt_pending_after_the_first_still_exits_130(tmp_path):
    """A second SIGINT raised after the first was handled (as a library restoring its own
    handler can) is ignored: the process exits 130 with one line, not by the signal."""
    code = ("import os, signal, sys\n"
            "from piezoctl import cli\n"
            "def interrupted(args):\n"
            "    raise KeyboardInterrupt\n"
            "cli.resolve_handler = lambda command: interrupted\n"
            "rc = cli.main(['config', 'show'])\n"
            "os.kill(os.getpid(), signal.SIGINT)\n"
            "sys.exit(rc)\n")
    _exits_130_with_one_line(code, tmp_path)


def test_an_interrupt_a_library_swallows_still_exits_130_and_writes_nothing(tmp_path):
    """A Ctrl-C whose KeyboardInterrupt a library catches (CasADi checks signals inside its
    evaluations) still ends the command: exit 130, one line, and the staged output is not
    swapped in."""
    code = ("import os, signal, sys, time\n"
            "from piezoctl import cli, outdir\n"
            "def swallowing(args):\n"
            "    with outdir.staged_dir('OUT') as stage:\n"
            "        (stage / 'x').write_text('x')\n"
            "        try:\n"
            "            os.kill(os.getpid(), signal.SIGINT)\n"
            "            time.sleep(5)\n"
            "        except KeyboardInterrupt:\n"
            "            pass\n"
            "cli.resolve_handler = lambda command: swallowing\n"
            "sys.exit(cli.main(['config', 'show']))\n")
    _exits_130_with_one_line(code, tmp_path)
    assert sorted(q.name for q in tmp_path.iterdir()) == []


def test_concurrent_generate_into_one_dir_fails_clearly(tmp_path, capsys):
    out = tmp_path / "gen"
    with outdir.staged_dir(out) as stage:
        (stage / "first.txt").write_text("first writer")
        rc, _, err = main(["generate", "--out", out, "--precision", "float"], capsys)
        assert rc == 2
        assert_one_line_error(err, f"--out: {out} is being written by another piezoctl (pid {os.getpid()})")
    assert sorted(p.name for p in out.iterdir()) == sorted([outdir.MARKER, "first.txt"])
    rc, _, err = main(["generate", "--out", out, "--precision", "float"], capsys)
    assert rc == 0, err
    assert (out / "c" / "piezo_ctrl.h").exists() and not (out / "first.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gen"]


def test_simulate_replaces_its_out_dir_whole(tmp_path, capsys):
    out = tmp_path / "sim"
    out.mkdir()
    (out / "metrics.json").write_text('{"old": true}')
    (out / "stale.png").write_bytes(b"from an older run")
    rc, _, err = main(["simulate", "--duration", "0.001", "--out", out], capsys)
    assert rc == 0, err
    names = sorted(p.name for p in out.iterdir())
    assert "stale.png" not in names and "metrics.json" in names
    assert "old" not in json.loads((out / "metrics.json").read_text())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sim"]


#: the repository's committed generated/ (the source checkout, or the copy an install ships)
COMMITTED = Path(__file__).resolve().parents[1] / "generated"


def test_run_finds_the_committed_generated_tree_from_any_cwd(tmp_path, monkeypatch):
    """From a directory without generated/, run finds the committed tree (beside codegen/ in a
    checkout, shipped with the package in an install): the same files, byte for byte."""
    from piezoctl import stages
    monkeypatch.chdir(tmp_path)
    found = stages.committed_generated()
    assert (found / "c" / "piezo_ctrl.h").exists()
    assert existing_tree(found) == existing_tree(COMMITTED)


def test_target_commands_find_the_committed_tree_from_any_cwd(tmp_path, monkeypatch):
    from piezoctl.codegen.target import cli as target_cli
    monkeypatch.chdir(tmp_path)
    found = target_cli.generated_c_dir()
    assert found.name == "c" and existing_tree(found) == existing_tree(COMMITTED / "c")


def test_tune_creates_the_parents_of_its_out_file(tmp_path, capsys):
    out = tmp_path / "new" / "dir" / "tuned.toml"
    rc, _, err = main(["tune", "--out", out], capsys)
    assert rc == 0, err
    assert loads_config(out.read_text())["gains"]


@pytest.mark.parametrize("argv", [["run"], ["simulate", "--duration", "0.001"], ["generate"]],
                         ids=lambda a: a[0])
def test_out_dot_never_replaces_a_users_directory(tmp_path, monkeypatch, capsys, argv):
    """`--out .` in a directory piezoctl did not write: exit 2, every file left as it was."""
    (tmp_path / "thesis.tex").write_text("years of work")
    monkeypatch.chdir(tmp_path)
    rc, _, err = main([*argv, "--out", "."], capsys)
    assert rc == 2
    assert_one_line_error(err, "is a non-empty directory that piezoctl did not write")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["thesis.tex"]
    assert (tmp_path / "thesis.tex").read_text() == "years of work"


@pytest.mark.parametrize("config", [None, "paper-20khz.toml"])
def test_the_largest_network_in_range_generates(tmp_path, capsys, config):
    """The network-size ranges are what the firmware's init tables hold, in both formulations
    (the sampled one has more parameters, and its tables index them with unsigned short): the
    corner n_sigmoid = N_SIGMOID_MAX, n_jump = N_JUMP_MAX generates (exit 0, not a traceback),
    and its init accepts the config's parameters and rejects the last member out of range."""
    from piezoctl import rules
    from piezoctl.codegen import loader
    cfg = load_config(None if config is None else Path(__file__).resolve().parents[1] / "configs" / config)
    cfg["network"].update(n_sigmoid=rules.N_SIGMOID_MAX, n_jump=rules.N_JUMP_MAX)
    (tmp_path / "big.toml").write_text(dump_toml(cfg))
    rc, _, err = main(["generate", "--config", tmp_path / "big.toml", "--out", tmp_path / "gen"], capsys)
    assert rc == 0, err
    assert all((tmp_path / "gen" / "c" / f"piezo_ctrl_{s}.c").exists() for s in ("f32", "f64"))
    if shutil.which("gcc") is None:
        pytest.skip("gcc not on PATH (Debian package: gcc): the init tables are not run")
    M = piezoctl.build_model(cfg)
    lib, new = loader.open_host(tmp_path / "gen", "float")
    p, x0 = np.array(M.p_ctrl, dtype=float), M.x0("x_ctrl")
    assert new().init(lib.params(p, x0)) == lib.status["PIEZO_CTRL_OK"]
    bad = p.copy()
    L = M.layouts["p_ctrl"]
    bad[L.index("v_min").start] = p[L.index("v_max").start]   # an empty amplifier range
    assert new().init(lib.params(bad, x0)) == lib.status["PIEZO_CTRL_ERR_PARAM_LIMITS"]


def test_simulation_that_fails_inside_casadi_exits_1_with_one_line(tmp_path, monkeypatch, capsys):
    """An in-range config whose integration fails (gains.lambda_p = 1e9 makes CasADi's
    evaluation fail): exit 1, one line, nothing written."""
    from piezoctl.sim import cli as sim_cli

    def failing(cfg, out_dir, *a, **k):
        (Path(out_dir) / "half.png").write_bytes(b"partial")
        raise RuntimeError("Error in Function::call for 'lie_step'\n.../function_internal.hpp:1766: Evaluation failed")
    monkeypatch.setattr(sim_cli, "run", failing)
    rc, _, err = main(["simulate", "--out", tmp_path / "sim"], capsys)
    assert rc == 1
    assert err.splitlines() == ["piezoctl simulate: the simulation failed, nothing written: "
                                ".../function_internal.hpp:1766: Evaluation failed"]
    assert list(tmp_path.iterdir()) == []
