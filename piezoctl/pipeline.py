"""``piezoctl run``: the whole pipeline as a list of stages.

Each stage is a :class:`Stage` (name, target).  ``target`` is either a callable or a
lazy ``"module:function"`` string; the function takes the :class:`Context` and
returns ``(ok: bool, key: str)`` where *key* is the stage's key number as text
(e.g. ``"25 functions"``, ``"rms e_p 4.1e-3"``).  A target whose module or function
does not exist yet is reported as ``not built yet`` and does not fail the run.

To plug in a real stage, create the function named in :data:`STAGES` (or edit the
entry).  Stage 1 (validate config) always runs before ``--out`` is created; a bad
config gives exit code 2 and writes nothing.

Exit codes: 0 every built stage passed, 1 some stage failed, 2 bad config, 130
interrupted. ``DIR/report.json`` records every stage (name, status
pass/fail/not-built, key, seconds).

DIR is written whole (:func:`piezoctl.outdir.staged_dir`): the stages write into a
staging dir beside it, swapped in when the run ends, so DIR holds the previous
complete run or the new one, never a mix; an interrupted run leaves DIR as it was,
and a second run into the same DIR fails with one line while the first runs.
"""
from __future__ import annotations

import importlib
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Union

from piezoctl import __version__
from piezoctl.config import ConfigError, config_hash, dump_toml, load_config
from piezoctl.jsonio import write_json_atomic, write_text_atomic
from piezoctl.outdir import staged_dir

StageFn = Callable[["Context"], "tuple[bool, str]"]


class NotBuilt(Exception):
    """The stage's implementation does not exist yet."""


@dataclass
class Context:
    """What stages share: the validated config, the output dir (the staging dir while
    the run lasts; ``dest`` is where it ends up), and results so far."""
    cfg: dict
    out: Path
    dest: Path | None = None
    args: object = None
    config_path: str | None = None
    model: object = None                       # set by stage 2
    results: dict = field(default_factory=dict)  # stage name -> StageResult
    data: dict = field(default_factory=dict)     # free-form hand-over between stages


@dataclass
class StageResult:
    name: str
    status: str          # "pass" | "fail" | "not-built"
    key: str
    seconds: float

    def as_dict(self) -> dict:
        return {"name": self.name, "status": self.status, "key": self.key,
                "seconds": round(self.seconds, 6)}


@dataclass
class Stage:
    name: str
    target: Union[str, StageFn]

    def resolve(self) -> StageFn:
        if callable(self.target):
            return self.target
        modname, funcname = self.target.split(":")
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError as e:
            parts = modname.split(".")
            if e.name in {".".join(parts[:i]) for i in range(1, len(parts) + 1)}:
                raise NotBuilt(self.target) from None
            raise
        fn = getattr(mod, funcname, None)
        if fn is None:
            raise NotBuilt(self.target)
        return fn


# ------------------------------------------------------------------ built-in stages
def stage_build_model(ctx: Context):
    """Stage 2: build the symbolic model (piezoctl.symbolic.model.build_model)."""
    try:
        from piezoctl.symbolic.model import build_model
    except ModuleNotFoundError as e:
        if e.name in ("piezoctl.symbolic", "piezoctl.symbolic.model"):
            raise NotBuilt("piezoctl.symbolic.model:build_model") from None
        raise
    except ImportError as e:  # module exists but has no build_model yet
        if "build_model" in str(e):
            raise NotBuilt("piezoctl.symbolic.model:build_model") from None
        raise
    ctx.model = build_model(ctx.cfg)
    funcs = getattr(ctx.model, "functions", None)
    key = f"{len(funcs)} functions" if funcs is not None else "built"
    return True, key


#: The pipeline, in order.  Stage 1 (validate config) is handled by cmd_run itself,
#: before the output directory exists; its entry here is for numbering and the report.
STAGES: list[Stage] = [
    Stage("validate config", lambda ctx: (True, f"hash {config_hash(ctx.cfg)}")),
    Stage("build symbolic model", stage_build_model),
    Stage("generate", "piezoctl.stages:stage_generate"),
    Stage("SIL", "piezoctl.stages:stage_sil"),
    Stage("PIL", "piezoctl.stages:stage_pil"),
    Stage("gain conditions", "piezoctl.stages:stage_gain_conditions"),
    Stage("stability", "piezoctl.stages:stage_stability"),
    Stage("simulate", "piezoctl.stages:stage_simulate"),
    Stage("report", "piezoctl.pipeline:stage_report"),
]


def stage_report(ctx: Context):
    """Stage 9: report.html + report.json (piezoctl.report); its own row is included."""
    from piezoctl.report import write_report
    own = StageResult("report", "pass", "report.html", 0.0)
    rows = [r for name, r in ctx.results.items() if name != "report"] + [own]
    ctx.data["report_rows"] = rows
    html_path, _ = write_report(ctx, rows)
    return True, html_path.name


def _one_line(s: str) -> str:
    return " ".join(str(s).split())


def _progress(i: int, n: int, name: str, verdict: str, seconds: float) -> None:
    print(f"[{i}/{n}] {name} ... {verdict} ({seconds:.2f} s)", flush=True)


def _verdict(res: StageResult) -> str:
    if res.status == "not-built":
        return "not built yet"
    if res.status == "skip":
        return f"SKIPPED: {res.key}"
    word = "pass" if res.status == "pass" else "FAIL"
    return f"{word}: {res.key}" if res.key else word


def run_stage(stage: Stage, ctx: Context) -> StageResult:
    t0 = time.perf_counter()
    try:
        fn = stage.resolve()
        ok, key = fn(ctx)
        status = "skip" if ok == "skip" else ("pass" if ok else "fail")
        key = _one_line(key)
    except NotBuilt:
        status, key = "not-built", ""
    except ConfigError:
        raise
    except Exception as e:  # a bug or a crash in a stage fails that stage, not the run
        status, key = "fail", _one_line(f"{type(e).__name__}: {e}")
        traceback.print_exc(file=sys.stderr)
    res = StageResult(stage.name, status, key, time.perf_counter() - t0)
    ctx.results[stage.name] = res
    return res


def run_pipeline(cfg: dict, out: Path, stages: list[Stage] | None = None,
                 args=None, config_path: str | None = None,
                 validate_seconds: float = 0.0) -> int:
    """Run stages 2.. (stage 1, validation, is done by the caller); return exit code.
    Everything goes to a staging dir that replaces *out* at the end."""
    # an older run's DIR (before the marker) is recognised by its report or config
    with staged_dir(out, owned=lambda names: bool({"report.json", "config.toml"} & names)) as stage:
        rc, summary = _run_stages(cfg, stage, Path(out), stages, args, config_path, validate_seconds)
    print(f"piezoctl run: {summary}; report {Path(out) / 'report.json'}", flush=True)
    return rc


def _run_stages(cfg, out, dest, stages, args, config_path, validate_seconds):
    stages = STAGES if stages is None else stages
    n = len(stages)
    ctx = Context(cfg=cfg, out=out, dest=dest, args=args, config_path=config_path)
    results = [StageResult(stages[0].name, "pass", f"hash {config_hash(cfg)}", validate_seconds)]
    ctx.results[stages[0].name] = results[0]
    _progress(1, n, stages[0].name, _verdict(results[0]), validate_seconds)
    write_text_atomic(out / "config.toml", dump_toml(cfg))
    for i, stage in enumerate(stages[1:], start=2):
        res = run_stage(stage, ctx)
        results.append(res)
        _progress(i, n, stage.name, _verdict(res), res.seconds)
    failed = [r.name for r in results if r.status == "fail"]
    rc = 1 if failed else 0
    report_path = out / "report.json"
    report = {}
    if report_path.exists():  # written by stage 9 (verdict, sections, claims)
        import json
        report = json.loads(report_path.read_text())
    report.update({
        "piezoctl_version": __version__,
        "config": config_path or "<embedded default>",
        "config_hash": config_hash(cfg),
        "exit_code": rc,
        "stages": [r.as_dict() for r in results],
    })
    write_json_atomic(report_path, report)
    built = sum(r.status != "not-built" for r in results)
    summary = f"{built}/{n} stages built, " + (f"FAILED: {', '.join(failed)}" if failed else "all built stages passed")
    return rc, summary


def cmd_run(args) -> int:
    n = len(STAGES)
    config_path = getattr(args, "config", None)
    t0 = time.perf_counter()
    try:
        cfg = load_config(config_path)
    except ConfigError:
        _progress(1, n, STAGES[0].name, "FAIL", time.perf_counter() - t0)
        raise  # the CLI prints the one-line error and exits 2; nothing was written
    from piezoctl.verify import linear
    linear.require_frozen_loop_plant(cfg)  # the stability stage's; refused before any stage runs
    out = Path(getattr(args, "out", None) or "./piezoctl-out")
    stages = None
    n_campaign = getattr(args, "campaign", None)
    if n_campaign is not None and n_campaign < 1:
        raise ConfigError("--campaign", f"must be an integer >= 1, got {n_campaign}")
    if n_campaign:  # before the report, which shows it
        stages = STAGES[:-1] + [Stage("campaign", "piezoctl.campaign.stage:stage_campaign"), STAGES[-1]]
    return run_pipeline(cfg, out, stages, args=args, config_path=config_path,
                        validate_seconds=time.perf_counter() - t0)
