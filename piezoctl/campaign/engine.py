"""Plan, run and resume a campaign: the draws, the builds, the workers, the stream.

:func:`plan` validates everything and writes nothing (bad input: ConfigError, exit 2);
:func:`execute` runs the cases not yet in the out directory on a local process pool
(every core, the default) or on a dask.distributed cluster (``scheduler``), streaming
the rows to part files as they finish; :func:`run_campaign` does both and writes the
table and the summary. A SIGINT keeps what finished: the parts are complete files, the
table and the summary are rewritten from them, and the run returns 130.
"""
from __future__ import annotations

import math
import multiprocessing as mp
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from piezoctl.config import ConfigError, config_hash, dump_toml
from piezoctl.jsonio import write_text_atomic

from . import build, draws, native, table

EXIT_OK, EXIT_FAIL, EXIT_INTERRUPTED = 0, 1, 130
#: tasks per worker the todo list is split into (load balance against per-task overhead)
TASKS_PER_WORKER = 8
#: cases per task at most (a task's rows come back together; small, so the last tasks leave
#: no worker idle for long)
MAX_TASK_CASES = 4
#: how long --scheduler ADDRESS may take to answer
CONNECT_TIMEOUT = "10s"


@dataclass
class Plan:
    cfg: dict
    spec: draws.CampaignSpec
    n: int
    seed: int
    out: Path
    builds: dict                 # plant model -> (BuildSpec, params bytes)
    rows: list                   # prepared case rows, ids 0..n-1
    schema: object
    manifest: dict
    done: dict = field(default_factory=dict)   # id -> table row already in DIR
    rerun_dir: Path | None = None              # DIR as the re-run command names it

    @property
    def criteria(self):
        s = self.spec
        return dict(pass_rms_fraction=s.pass_rms_fraction, pass_max_fraction=s.pass_max_fraction)

    def todo(self):
        return [r for r in self.rows if r["id"] not in self.done]


def _plant_models(spec, cfg, M):
    """{plant hysteresis model: the symbolic model the plant step comes from}. The Duhem
    models share the config's (their shapes are run-time parameters of one plant step)."""
    import piezoctl

    out = {}
    for key, m in draws.SHARES:
        model = cfg["hysteresis"]["model"] if m == "duhem" else m
        if spec.shares[m] <= 0:
            continue
        if model in build.DUHEM_MODELS:
            out[model] = M
            continue
        try:
            out[model] = piezoctl.build_model(draws.case_config(cfg, {"model": model, **_nominal(cfg, model)}))
        except Exception as e:  # the config or the symbolic model has no plant step for it
            raise ConfigError(f"campaign.{key}", f"the plant hysteresis model {model!r} does not build "
                                                 f"({type(e).__name__}: {e}); set the share to 0") from None
    if not out:
        raise ConfigError("campaign.share_duhem", "the shares of the plant models must not all be 0")
    return out


def _nominal(cfg, model):
    """The config's own values of *model*'s drawn parameters (a row at the box centre)."""
    row = {p: cfg["plant"][p] for p in draws.PLANT}
    row.update({h: 1.0 if h == "pi_weights_scale" else cfg["hysteresis"][h] for h in draws.HYSTERESIS[model]})
    row.update(amplitude=cfg["reference"]["amplitude"], frequency_hz=cfg["reference"]["frequency_hz"])
    return row


def _manifest(cfg, spec, n, seed):
    return dict(format=table.FORMAT, config_hash=config_hash(cfg), seed=int(seed), sampler=spec.sampler,
                dimensions=list(draws.dimensions(spec, cfg)), n=int(n), runs=[])


def _check_resume(old, new, out):
    """A resume or an extension must be the same campaign; anything else is exit 2."""
    if old.get("format") != new["format"]:
        raise ConfigError("--out", f"{out} holds a campaign of format {old.get('format')}, this is {new['format']}")
    if old["seed"] != new["seed"]:
        raise ConfigError("--seed", f"{out} holds the campaign of seed {old['seed']}, not {new['seed']} "
                                    "(use another --out)")
    if old["config_hash"] != new["config_hash"]:
        raise ConfigError("--config", f"{out} holds a campaign of config {old['config_hash']}, this config is "
                                      f"{new['config_hash']} (use another --out)")
    if old["dimensions"] != new["dimensions"]:
        raise ConfigError("--config", f"{out}: the draw dimensions differ from the campaign there")
    if new["sampler"] == "lhs" and old["n"] != new["n"]:
        raise ConfigError("--samples", f"{out} holds an LHS campaign of {old['n']} cases; LHS draws depend on "
                                       f"N, so it cannot be resized to {new['n']} (campaign.sampler = \"sobol\" can)")


def prepare(row, cfg, M, seed):
    """A drawn row plus what the worker needs: the plant's parameter vector (the symbolic
    model's packing of the case's config), the initial plant state, the period grid."""
    from piezoctl.sim.common import DIVERGENCE_Y_FACTOR
    from piezoctl.symbolic.model import _plant_params

    Ts = float(cfg["target"]["sample_period"])
    case_cfg = draws.case_config(cfg, row)
    p = dict(row, seed=int(seed), Ts=Ts, y_limit=DIVERGENCE_Y_FACTOR * row["amplitude"],
             p_plant=[float(x) for x in M.layouts["p_plant"].pack(_plant_params(case_cfg))],
             x_plant0=[float(x) for x in M.x0("x_plant")],
             period_start=native.period_starts(row["frequency_hz"], Ts, int(cfg["campaign"]["periods"])))
    return p


def plan(cfg, n, seed=0, out="campaign-out", model=None, render=None) -> Plan:
    """Everything the run needs, checked; nothing written. *render*: the generator (a test
    passes a variant)."""
    import piezoctl

    if n < 1:
        raise ConfigError("--samples", f"must be >= 1, got {n}")
    if seed < 0:
        raise ConfigError("--seed", f"must be >= 0, got {seed}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError("--out", f"{out} exists and is not a directory")
    spec = draws.CampaignSpec.from_config(cfg)
    man = _manifest(cfg, spec, n, seed)
    old = table.read_manifest(out) if out.is_dir() else None
    if old is not None:
        _check_resume(old, man, out)
        man = dict(old, n=max(old["n"], int(n)))
    M = model if model is not None else piezoctl.build_model(cfg)
    plants = _plant_models(spec, cfg, M)
    drawn = draws.cases(spec, cfg, n, seed)
    rows = [prepare(r, cfg, plants[r["model"]], seed) for r in drawn]
    builds = {m: build.spec_for(cfg, M, m, plants[m], render) for m in sorted({r["model"] for r in rows})}
    sch = table.schema(draws.parameter_columns(spec, cfg))
    p = Plan(cfg, spec, int(n), int(seed), out, builds, rows, sch, man)
    if old is not None:
        p.done = {i: r for i, r in table.read_done(out, sch).items() if i < n}
    return p


# ----------------------------------------------------------------------------- workers
_WORKER: dict = {}


def _init_worker(builds, criteria):
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles ^C and stops the pool
    _WORKER.update(builds=builds, criteria=criteria)


def _pool_task(task):
    model, rows = task
    spec, params = _WORKER["builds"][model]
    return native.run_batch(spec, params, rows, _WORKER["criteria"])


def _dask_task(builds, criteria, task):
    model, rows = task
    spec, params = builds[model]
    return native.run_batch(spec, params, rows, criteria)


def tasks(rows, workers):
    """Rows grouped by plant model, in id order, cut into tasks of at most MAX_TASK_CASES."""
    size = max(1, min(MAX_TASK_CASES, math.ceil(len(rows) / max(1, workers * TASKS_PER_WORKER))))
    out = []
    for m in sorted({r["model"] for r in rows}):
        mine = [r for r in rows if r["model"] == m]
        out += [(m, mine[i:i + size]) for i in range(0, len(mine), size)]
    return out


class LocalPool:
    """Every core of this machine: a multiprocessing pool (fork where the OS has it)."""
    engine = "local"

    def __init__(self, workers, builds, criteria):
        self.workers = int(workers or os.cpu_count() or 1)
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        self.pool = ctx.Pool(self.workers, initializer=_init_worker, initargs=(builds, criteria))

    def results(self, tasks_):
        yield from self.pool.imap_unordered(_pool_task, tasks_)

    def close(self, interrupted=False):
        if interrupted:
            self.pool.terminate()
        else:
            self.pool.close()
        self.pool.join()


class DaskPool:
    """The same tasks on an existing dask.distributed cluster (optional extra ``cluster``)."""
    engine = "dask"

    def __init__(self, address, builds, criteria, client=None):
        try:
            from dask.distributed import Client
        except ImportError:
            raise ConfigError("--scheduler", "needs dask.distributed: pip install 'piezoctl[cluster]'") from None
        self.own = client is None
        try:
            self.client = client or Client(address, timeout=CONNECT_TIMEOUT)
        except (OSError, TimeoutError, ValueError) as e:
            raise ConfigError("--scheduler", f"cannot connect to {address}: {e}") from None
        info = self.client.scheduler_info()
        self.workers = max(1, sum(w.get("nthreads", 1) for w in info["workers"].values()))
        self.builds = self.client.scatter(builds, broadcast=True)
        self.criteria, self.futures = criteria, []

    def results(self, tasks_):
        from dask.distributed import as_completed

        self.futures = [self.client.submit(_dask_task, self.builds, self.criteria, t, pure=False) for t in tasks_]
        for f in as_completed(self.futures):
            yield f.result()

    def close(self, interrupted=False):
        if interrupted and self.futures:
            self.client.cancel(self.futures)
        if self.own:
            self.client.close()


# ----------------------------------------------------------------------------- run
@dataclass
class RunStats:
    cases: int = 0
    samples: int = 0
    wall_s: float = 0.0
    cpu_s: float = 0.0
    workers: int = 0
    engine: str = "local"
    interrupted: bool = False


def _progress_bar(total, initial, enabled):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="case", desc="campaign", file=sys.stderr,
                disable=not enabled, dynamic_ncols=True, smoothing=0.1)


def execute(p: Plan, workers=None, scheduler=None, progress=True, client=None) -> RunStats:
    """Run the cases not yet done; rows stream to DIR/parts. KeyboardInterrupt -> stats.interrupted."""
    todo = p.todo()
    st = RunStats()
    if not todo:
        return st
    for spec, _ in p.builds.values():  # here, once: the local workers find it in the cache
        build.library(spec)
    t0 = time.perf_counter()
    # connect first: a scheduler that cannot be reached is bad input, and nothing is written
    pool = (DaskPool(scheduler, p.builds, p.criteria, client) if (scheduler or client)
            else LocalPool(workers, p.builds, p.criteria))
    table.ensure_dir(p.out)
    write_text_atomic(p.out / table.CONFIG, dump_toml(p.cfg))
    run_id = len(p.manifest["runs"])
    table.write_manifest(p.out, p.manifest)
    writer = table.PartWriter(p.out, p.schema, run_id)
    st.workers, st.engine = pool.workers, pool.engine
    bar = _progress_bar(len(p.rows), len(p.done), progress)
    try:
        for rows, cpu in pool.results(tasks(todo, pool.workers)):
            writer.add(rows)
            for r in rows:
                p.done[r["id"]] = r
            st.cases += len(rows)
            st.samples += sum(int(r["steps"]) for r in rows)
            st.cpu_s += cpu
            bar.update(len(rows))
    except KeyboardInterrupt:
        st.interrupted = True
    finally:
        bar.close()
        pool.close(st.interrupted)
        writer.flush()
        st.wall_s = time.perf_counter() - t0
        if st.cases:
            p.manifest["runs"].append(dict(cases=st.cases, samples=st.samples, wall_s=st.wall_s, cpu_s=st.cpu_s,
                                           workers=st.workers, engine=st.engine, interrupted=st.interrupted))
        table.write_manifest(p.out, p.manifest)
    return st


class _sigint_deferred:
    """A SIGINT inside the block is held until its end (main thread only)."""

    def __enter__(self):
        import threading

        self.got, self.old = [], None
        if threading.current_thread() is threading.main_thread():
            self.old = signal.signal(signal.SIGINT, lambda *a: self.got.append(a))
        return self

    def __exit__(self, *exc):
        if self.old is not None:
            signal.signal(signal.SIGINT, self.old)
        return False


def run_campaign(cfg, n, seed=0, out="campaign-out", workers=None, scheduler=None, progress=True,
                 model=None, render=None, client=None, plots=True, rerun_dir=None):
    """Plan, execute, write DIR/cases.parquet and DIR/summary.json; returns (exit code, summary).
    *rerun_dir*: the directory the worst cases' re-run commands name (default DIR)."""
    from . import summary

    p = plan(cfg, n, seed, out, model, render)
    p.rerun_dir = Path(rerun_dir) if rerun_dir else p.out
    st = RunStats(interrupted=False)
    try:
        st = execute(p, workers, scheduler, progress, client)
    except KeyboardInterrupt:  # between the plan and the pool
        st.interrupted = True
    with _sigint_deferred():  # the table and the summary are written whole
        table.ensure_dir(p.out)
        if not (p.out / table.MANIFEST).exists():
            table.write_manifest(p.out, p.manifest)
            write_text_atomic(p.out / table.CONFIG, dump_toml(p.cfg))
        rows = [p.done[i] for i in sorted(p.done)]
        table.write_table(p.out, rows, p.schema)
        doc = summary.write(p, rows, st, plots=plots)
    if st.interrupted:
        return EXIT_INTERRUPTED, doc
    return (EXIT_OK if doc["pass_rate"] >= p.spec.min_pass_rate else EXIT_FAIL), doc
