"""Benchmark: the campaign's compiled case driver, the process pool, Dask, and a resume.

    python bench/campaign.py [--cases N] [--duration S] [--workers K] [--no-dask] [--fine]
                             [--callgrind] [--only-driver] [--json FILE]

On configs/mcu-20khz.toml (20 kHz) with the [campaign] box, every case --duration s long
(default 20 s: 4e5 samples; the reference frequency is not drawn here, so every case has
the same length). The baseline, in the same command, is the same driver with the plant
integrated at simulation.substeps (the simulator's count); the campaign runs at
campaign.substeps.

1. one Duhem-plant case in one process: samples per CPU second of the simulator's sampled
   loop (piezoctl.sim), of the driver at the baseline's substeps and at the campaign's;
   with --callgrind, instructions per sample of both drivers under valgrind's callgrind
   (the difference of a 6000- and a 2000-sample run of the worker process): the case
   library's C (all of it called through ctypes) with the libm it calls, split into the
   plant step, the firmware step, reference + sensor and the driver's own loop with its
   noise and jitter draws, and those draws alone beside it (campaign_draws: the same
   generator, the same draws per sample);
2. the plant's integration error at campaign.substeps against the fine reference
   (piezoctl.campaign.accuracy), and its tolerance;
3. the campaign on the local process pool: N cases at the baseline's substeps and at the
   campaign's (with --fine, also at accuracy.FINE_SUBSTEPS): wall time, samples per
   core-second (samples / (wall x workers), as summary.json), per CPU second of the
   tasks, and the table's change: verdicts, the largest change of a last-period fraction;
4. the same N cases on dask.distributed (a LocalCluster of K single-thread worker
   processes): wall time, and its overhead against the pool;
5. a resume of the complete campaign: its wall time as a fraction of the first run.

Prints the machine (CPU, cores, load average) first: the host is shared, so wall-time
figures move with the load; the CPU-second and instruction figures much less.
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import piezoctl
from piezoctl.campaign import draws, engine, native

ROOT = Path(__file__).resolve().parents[1]


def machine():
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return dict(cpu=cpu, cores=os.cpu_count(), load_average=list(os.getloadavg()), python=platform.python_version())


def bench_config(duration):
    cfg = piezoctl.load_config(ROOT / "configs" / "mcu-20khz.toml")
    cfg["reference"]["frequency_hz"] = cfg["campaign"]["periods"] / duration
    cfg["campaign"]["frequency"] = 0.0
    return piezoctl.config.validate(cfg)


def with_substeps(cfg, n):
    """*cfg* with the campaign's plant at *n* RK4 substeps per sample."""
    return piezoctl.config.validate(dict(cfg, campaign=dict(cfg["campaign"], substeps=int(n))))


def duhem_case(cfg, model):
    """(config with Duhem plants only, its first case row): the simulator's plant, like for like."""
    duhem = piezoctl.config.validate(dict(cfg, campaign=dict(cfg["campaign"], share_duhem=1.0, share_bouc_wen=0.0,
                                                               share_prandtl_ishlinskii=0.0)))
    p = engine.plan(duhem, 1, 0, tempfile.mkdtemp(prefix="bench-campaign-"), model=model)
    return duhem, p.rows[0]


def driver_rate(spec, params, row):
    native.load(spec)
    t0 = time.process_time()
    rec, _ = native.simulate_case(spec, params, row)
    return rec["steps"] / (time.process_time() - t0)


def substep_counts(cfg):
    """{kind: plant substeps}: the baseline (the simulator's count) and the campaign's."""
    return dict(baseline=int(cfg["simulation"]["substeps"]), campaign=int(cfg["campaign"]["substeps"]))


def baseline(cfg, model, duration):
    """(simulator samples/CPU-s, {kind: driver samples/CPU-s}) on the first Duhem case."""
    from piezoctl import sim
    from piezoctl.campaign import build

    t0 = time.process_time()
    r = sim.simulate(cfg, loop="sampled", duration=duration, model=model, progress=None, decimate=20)
    sim_rate = r.stats["samples"] / (time.process_time() - t0)
    duhem, row = duhem_case(cfg, model)
    return sim_rate, {k: driver_rate(*build.spec_for(duhem, model, row["model"], model, substeps=n), row)
                      for k, n in substep_counts(cfg).items()}


#: run under callgrind: one case row of n samples in the driver (numpy + ctypes, no CasADi)
_CALLGRIND_CHILD = """
import pickle, sys
from piezoctl.campaign import native
spec, params, row = pickle.load(open(sys.argv[1], "rb"))
native.simulate_case(spec, params, row)
"""
#: under callgrind: n samples' draws of a case's stream, as the driver's loop draws them
_CALLGRIND_DRAWS = """
import pickle, sys
from piezoctl.campaign import native
spec, key, jitter, n = pickle.load(open(sys.argv[1], "rb"))
native.draws(spec, key, jitter, n)
"""
#: the callees of campaign_advance the instruction count is split into (inclusive)
_PARTS = dict(plant="campaign_plant_step|piezo_plant_step_f64", firmware="piezo_ctrl_step_f(32|64)",
              io="campaign_io")


def _run_callgrind(child, job_args, tmp, tag):
    job, out = Path(tmp) / f"{tag}.pkl", Path(tmp) / f"{tag}.out"
    job.write_bytes(pickle.dumps(job_args))
    subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", sys.executable, "-c",
                    child, str(job)], check=True, capture_output=True)
    return out


def _inclusive(out):
    """{function: inclusive instructions} of callgrind output *out*."""
    text = subprocess.run(["callgrind_annotate", "--inclusive=yes", "--threshold=100", str(out)], check=True,
                          capture_output=True, text=True).stdout
    res = {}
    for line in text.splitlines():
        m = re.match(r"\s*([\d,]+)\s+\(\s*[\d.]+%\)\s+\S*:(\S+)", line)
        if m:
            res.setdefault(m.group(2), int(m.group(1).replace(",", "")))
    return res


def _callgrind(spec, params, row, n, tmp):
    row = dict(row, period_start=[0, n])
    inclusive = _inclusive(_run_callgrind(_CALLGRIND_CHILD, (spec, params, row), tmp, f"case{n}"))
    parts = {p: sum(v for k, v in inclusive.items() if re.fullmatch(pat, k)) for p, pat in _PARTS.items()}
    # the C of the case: everything called through ctypes (callgrind books the driver's
    # own loop to libffi's trampoline, which jumps into it)
    parts["c"] = inclusive["ffi_call"]
    # the draws, alone: the same stream drawn by campaign_draws (its loop stores them too),
    # the only C of that child called through ctypes besides a constant getter
    key = draws.noise_key(row["seed"], row["id"])
    parts["noise"] = _inclusive(_run_callgrind(_CALLGRIND_DRAWS, (spec, key, row["jitter"], n), tmp,
                                               f"draws{n}"))["ffi_call"]
    return parts


def instructions(cfg, model):
    """{kind: instructions per sample, total and by part} (callgrind, 6000 - 2000 samples)."""
    from piezoctl.campaign import build

    duhem, row = duhem_case(cfg, model)
    res = {}
    with tempfile.TemporaryDirectory(prefix="bench-callgrind-") as tmp:
        for k, n in substep_counts(cfg).items():
            spec, params = build.spec_for(duhem, model, row["model"], model, substeps=n)
            native.load(spec)  # built here, outside valgrind
            hi, lo = (_callgrind(spec, params, row, m, tmp) for m in (6000, 2000))
            per = {p: (hi[p] - lo[p]) / 4000 for p in hi}
            per["driver"] = per["c"] - per["plant"] - per["firmware"] - per["io"]  # its loop, bookkeeping, draws
            res[k] = per
    return res


def table_change(rows, ref, cfg):
    """Verdicts equal, and the largest change of a last-period fraction, of two tables of the same cases."""
    same = sum(a["passed"] == b["passed"] for a, b in zip(rows, ref))
    d = {f: max((abs(a[f] - b[f]) for a, b in zip(rows, ref) if a[f] is not None and b[f] is not None), default=0.0)
         for f in ("rms_fraction", "max_fraction")}
    # how near the reference's cases lie to a criterion: a change below this flips no verdict
    t = cfg["campaign"]
    margin = min((min(abs(b["rms_fraction"] - t["pass_rms_fraction"]), abs(b["max_fraction"] - t["pass_max_fraction"]))
                  for b in ref
                  if b["rms_fraction"] is not None), default=None)
    return dict(verdicts_equal=same, cases=len(ref), max_change_rms_fraction=d["rms_fraction"],
                max_change_max_fraction=d["max_fraction"], nearest_criterion=margin)


def campaign(cfg, model, n, workers, out, client=None):
    t0 = time.perf_counter()
    rc, doc = engine.run_campaign(cfg, n, 0, out, workers=workers, progress=sys.stderr.isatty(), model=model,
                                  client=client, plots=False)
    return time.perf_counter() - t0, doc


class _Done(Exception):
    """--only-driver: the campaign runs are skipped."""


def _pool_line(label, wall, doc):
    return (f"{label}: {wall:.1f} s wall (run incl. plan and table), {doc['samples_per_core_second']:.3g} samples "
            f"per core-second, {doc['samples_per_cpu_second']:.3g} per CPU second; pass rate {doc['pass_rate']:.3f}")


def main(argv=None):
    from piezoctl.campaign import accuracy

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=40)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--workers", type=int, default=os.cpu_count())
    ap.add_argument("--no-dask", action="store_true")
    ap.add_argument("--fine", action="store_true", help="the pool also at the fine reference's substeps")
    ap.add_argument("--json", default=None)
    ap.add_argument("--callgrind", action="store_true", help="instructions per sample (valgrind)")
    ap.add_argument("--only-driver", action="store_true", help="steps 1-2 (and --callgrind) only")
    a = ap.parse_args(argv)
    res = dict(machine=machine(), cases=a.cases, duration_s=a.duration, workers=a.workers)
    print(f"machine: {res['machine']}", flush=True)
    cfg = bench_config(a.duration)
    counts = res["substeps"] = substep_counts(cfg)
    model = piezoctl.build_model(cfg)
    sim_rate, rates = baseline(cfg, model, min(a.duration, 2.0))
    res.update(simulator_samples_per_cpu_s=sim_rate, driver_samples_per_cpu_s=rates)
    print(f"1. one Duhem case, one process, samples per CPU second: simulator sampled loop {sim_rate:.3g}; driver, "
          f"plant at {counts['baseline']} substeps (baseline) {rates['baseline']:.3g}, at {counts['campaign']} "
          f"(campaign.substeps) {rates['campaign']:.3g}: campaign / baseline {rates['campaign'] / rates['baseline']:.2f}, "
          f"campaign / simulator {rates['campaign'] / sim_rate:.1f}", flush=True)
    if a.callgrind:
        res["instructions_per_sample"] = ins = instructions(cfg, model)
        for k, d in ins.items():
            print(f"   instructions per sample, {k} ({counts[k]} substeps): C {d['c']:.0f} = plant {d['plant']:.0f} + "
                  f"firmware {d['firmware']:.0f} + reference/sensor {d['io']:.0f} + driver {d['driver']:.0f} (of which "
                  f"the noise and jitter draws {d['noise']:.0f})", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="bench-campaign-"))
    try:
        duhem, _ = duhem_case(cfg, model)
        acc = res["integration_error"] = accuracy.integration_error(
            duhem, model, engine.plan(duhem, 1, 0, tmp / "acc", model=model))
        print(f"2. plant integration error, {acc['substeps']} against {acc['fine_substeps']} substeps, the plant alone "
              f"at the box corner {acc['corner']} under a case's commands ({acc['samples']} samples): max |dy| / A = "
              f"{acc['error']:.3g}, tolerance {acc['tolerance']:.3g}; max |dy'| / (A 2 pi f) = {acc['error_y_dot']:.3g}",
              flush=True)
        if a.only_driver or a.cases == 0:
            raise _Done
        runs = {}
        kinds = [("baseline", counts["baseline"]), ("campaign", counts["campaign"])]
        if a.fine:
            kinds.append(("fine", accuracy.FINE_SUBSTEPS))
        for k, n in kinds:
            wall, doc = campaign(with_substeps(cfg, n), model, a.cases, a.workers, tmp / k)
            runs[k] = dict(substeps=n, wall_s=wall, samples=doc["samples"], samples_per_core_s=doc["samples_per_core_second"],
                           samples_per_cpu_s=doc["samples_per_cpu_second"], pass_rate=doc["pass_rate"])
            print("3. " + _pool_line(f"process pool, {a.cases} cases x {a.duration:g} s ({doc['samples']:.3g} samples), "
                                     f"{a.workers} workers, plant at {n} substeps", wall, doc),
                  flush=True)
        res["pool"] = runs
        rate = runs["campaign"]["samples_per_cpu_s"]
        res["extrapolated_4e8_on_2_cores_s"] = 4e8 / (2 * rate)
        print(f"   campaign / baseline, per CPU second: {rate / runs['baseline']['samples_per_cpu_s']:.2f}; "
              f"1000 cases x 20 s at 20 kHz (4e8 samples) on 2 cores at this rate: {4e8 / (2 * rate):.0f} s", flush=True)
        tables = {k: engine.table.read_table(tmp / k) for k in runs}
        ref = tables.get("fine", tables["baseline"])
        for k in [k for k in runs if tables[k] is not ref]:
            ch = res[f"table_change_{k}"] = table_change(tables[k], ref, cfg)
            print(f"   table at {runs[k]['substeps']} substeps against {'fine' if 'fine' in tables else 'baseline'}: "
                  f"verdicts equal {ch['verdicts_equal']}/{ch['cases']}, largest change of the last-period RMS / A "
                  f"{ch['max_change_rms_fraction']:.3g}, of max / A {ch['max_change_max_fraction']:.3g}; the "
                  f"reference's case nearest a criterion lies {ch['nearest_criterion']:.3g} from it", flush=True)
        ccfg, wall = with_substeps(cfg, counts["campaign"]), runs["campaign"]["wall_s"]
        t0 = time.perf_counter()
        engine.run_campaign(ccfg, a.cases, 0, tmp / "campaign", model=model, progress=False, plots=False)
        res["resume_wall_s"] = time.perf_counter() - t0
        print(f"5. resume of the complete campaign: {res['resume_wall_s']:.2f} s = "
              f"{res['resume_wall_s'] / wall:.3f} of the first run", flush=True)
        if not a.no_dask:
            from dask.distributed import Client, LocalCluster

            with LocalCluster(n_workers=a.workers, threads_per_worker=1, processes=True,
                              dashboard_address=None) as lc, Client(lc) as client:
                dwall, ddoc = campaign(ccfg, model, a.cases, a.workers, tmp / "dask", client=client)
            res.update(dask_wall_s=dwall, dask_samples_per_core_s=ddoc["samples_per_core_second"],
                       dask_over_pool=dwall / wall)
            same = engine.table.read_table(tmp / "dask") == tables["campaign"]
            res["dask_table_equal"] = same
            print(f"4. dask.distributed LocalCluster, {a.workers} worker processes, the same {a.cases} cases: "
                  f"{dwall:.1f} s wall, {ddoc['samples_per_core_second']:.3g} samples per core-second; dask / pool "
                  f"wall {dwall / wall:.3f}; same table: {same}", flush=True)
    except _Done:
        pass
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    res["machine_after"] = machine()["load_average"]
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
