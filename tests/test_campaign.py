"""The robustness campaign (piezoctl.campaign): draws, the compiled case driver, the table,
resume / extend / mismatch, determinism, failed cases, a planted defect, the CLI.

Campaigns here are small and short: configs/mcu-20khz.toml (Ts = 50 us) with the
reference at 1 Hz, so a case is 2 periods = 4e4 samples.
"""
from __future__ import annotations

import copy
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import piezoctl
from piezoctl.campaign import draws, engine, native, table
from piezoctl.cli import main
from piezoctl.codegen import host

ROOT = Path(__file__).resolve().parents[1]
MCU = ROOT / "configs" / "mcu-20khz.toml"
pytestmark = pytest.mark.skipif(not host.have("gcc"), reason="the campaign compiles its driver with gcc")

#: the sampled-loop tracking check of `piezoctl run` (stages.TRACKING_RMS_FRACTION): RMS e_p
#: <= 10 % of RMS(y_d) = A/sqrt(2); the test campaigns judge by it (no max criterion: 1 A)
RUN_TRACKING = 0.1 / math.sqrt(2.0)


def short_config(**campaign):
    """mcu-20khz at 1 Hz, with small ranges (+-5 %) and the run's tracking criterion."""
    cfg = piezoctl.load_config(MCU)
    cfg["reference"]["frequency_hz"] = 1.0
    t = cfg["campaign"]
    t.update(m=0.05, b=0.05, k=0.05, c=0.05, hysteresis=0.05, amplitude=0.05, frequency=0.05,
             pass_rms_fraction=RUN_TRACKING, pass_max_fraction=1.0, min_pass_rate=0.5,
             share_duhem=1.0, share_bouc_wen=0.0)
    t.update(campaign)
    return piezoctl.config.validate(cfg)


@pytest.fixture(scope="module")
def cfg():
    return short_config()


@pytest.fixture(scope="module")
def model(cfg):
    return piezoctl.build_model(cfg)


@pytest.fixture(scope="module")
def first(cfg, model, tmp_path_factory):
    """A 6-case campaign, run once for the module."""
    out = tmp_path_factory.mktemp("campaign") / "c"
    rc, doc = engine.run_campaign(cfg, 6, 3, out, workers=2, progress=False, model=model)
    return out, rc, doc


def _rows(out):
    return pq.read_table(Path(out) / table.TABLE).to_pylist()


# ----------------------------------------------------------------------------- draws
def test_sobol_draws_extend_and_lhs_draws_do_not(cfg):
    spec = draws.CampaignSpec.from_config(cfg)
    a, b = draws.cases(spec, cfg, 5, 7), draws.cases(spec, cfg, 12, 7)
    assert a == b[:5]
    assert draws.cases(spec, cfg, 5, 8) != a
    lhs = dataclass_replace(spec, sampler="lhs")
    assert draws.cases(lhs, cfg, 5, 7)[0] != draws.cases(lhs, cfg, 12, 7)[0]


def dataclass_replace(spec, **kw):
    import dataclasses
    return dataclasses.replace(spec, **kw)


def test_draws_stay_in_their_ranges():
    cfg = piezoctl.load_config(MCU)
    spec = draws.CampaignSpec.from_config(cfg)
    rows = draws.cases(spec, cfg, 256, 0)
    A, f = cfg["reference"]["amplitude"], cfg["reference"]["frequency_hz"]
    shares = {m: sum(r["model"] == m for r in rows) / len(rows) for m in ("piezo", "bouc_wen")}
    assert shares == pytest.approx({"piezo": spec.shares["duhem"], "bouc_wen": spec.shares["bouc_wen"]}, abs=0.02)
    for name, x0, r in [(p, cfg["plant"][p], spec.plant[p]) for p in draws.PLANT] + \
            [(h, cfg["hysteresis"][h], spec.hysteresis) for m in ("piezo", "bouc_wen") for h in draws.HYSTERESIS[m]
             if cfg["hysteresis"][h] != 0] + \
            [("amplitude", A, spec.amplitude), ("frequency_hz", f, spec.frequency)]:
        x = np.array([row[name] for row in rows if name in row])
        assert np.all(np.abs(x / x0 - 1) <= r * (1 + 1e-12)), name
        assert np.ptp(x) > 1.5 * r * x0, name  # the box is covered, not a corner of it
    for s in draws.SENSOR:
        scale = np.array([row["amplitude"] * (2 * np.pi * row["frequency_hz"] if s.endswith("y_dot") else 1)
                          for row in rows])
        x = np.array([row[s] for row in rows]) / scale
        assert np.all((0 <= x) & (x <= spec.sensor[s])), s
    assert all(0 <= row["jitter"] <= spec.jitter for row in rows)


# ----------------------------------------------------------------------------- the engine
def test_campaign_table_and_summary(first):
    out, rc, doc = first
    rows = _rows(out)
    assert [r["id"] for r in rows] == list(range(6))
    s = json.loads((out / "summary.json").read_text())
    for k in ("cases", "passed", "failed", "workers", "samples_per_core_second"):
        assert k in s, k
    assert s["cases"] == 6 and s["passed"] + s["failed"] == 6 and s["workers"] == 2
    assert s["plant_substeps"] == 1  # configs/mcu-20khz.toml's campaign.substeps
    assert s["passed"] == sum(r["passed"] for r in rows)
    assert s["samples_per_core_second"] > 0
    assert s["samples"] == sum(r["steps"] for r in rows)
    assert rc == (0 if s["pass_rate"] >= s["min_pass_rate"] else 1)
    for r in rows:  # every sample of 2 periods, one error figure per period
        assert r["steps"] == r["samples"] and len(r["rms_e"]) == len(r["max_abs_e"]) == 2
        assert r["rms_fraction"] == pytest.approx(r["rms_e"][-1] / r["amplitude"], rel=1e-15)
        assert r["passed"] == (r["rms_fraction"] <= RUN_TRACKING and not r["diverged"] and not r["rejections"])
        assert 0 < r["rms_e"][1] <= r["max_abs_e"][1]
    assert (out / "campaign_errors.png").exists()
    assert len(s["worst"]) == 6 and s["worst"][0]["rerun"].endswith(f"{out} {s['worst'][0]['id']}")


def test_fixed_seed_reproduces_the_table_value_for_value(first, cfg, model, tmp_path):
    out, _, _ = first
    engine.run_campaign(cfg, 6, 3, tmp_path / "again", workers=1, progress=False, model=model, plots=False)
    assert _rows(tmp_path / "again") == _rows(out)


def test_resume_skips_done_cases_and_extension_keeps_the_draws(first, cfg, model, tmp_path):
    import shutil
    out, _, doc = first
    d = tmp_path / "c"
    shutil.copytree(out, d)
    runs = table.read_manifest(d)["runs"]
    rc, again = engine.run_campaign(cfg, 6, 3, d, progress=False, model=model, plots=False)
    assert table.read_manifest(d)["runs"] == runs  # nothing computed
    assert again["samples_per_core_second"] == doc["samples_per_core_second"]
    assert _rows(d) == _rows(out)
    engine.run_campaign(cfg, 8, 3, d, workers=1, progress=False, model=model, plots=False)
    rows = _rows(d)
    assert [r["id"] for r in rows] == list(range(8))
    assert rows[:6] == _rows(out)
    man = table.read_manifest(d)
    assert len(man["runs"]) == len(runs) + 1 and man["runs"][-1]["cases"] == 2 and man["n"] == 8
    # the resumed and extended table is a fresh run's, value for value
    engine.run_campaign(cfg, 8, 3, tmp_path / "fresh", workers=2, progress=False, model=model, plots=False)
    assert rows == _rows(tmp_path / "fresh")


def test_a_campaign_of_another_format_is_a_mismatch(first, cfg, model, tmp_path):
    """A directory whose manifest has another format (another table layout or another
    random stream per case) is not resumed: its rows would not be this run's."""
    import shutil
    d = tmp_path / "c"
    shutil.copytree(first[0], d)
    man = table.read_manifest(d)
    table.write_manifest(d, dict(man, format=table.FORMAT - 1))
    with pytest.raises(piezoctl.config.ConfigError, match="format"):
        engine.plan(cfg, 6, 3, d, model=model)


@pytest.mark.parametrize("flag, change", [("--seed", dict(seed=4)), ("--config", dict(ref=2.0))])
def test_a_different_seed_or_config_is_a_mismatch(first, cfg, flag, change, tmp_path, capsys):
    import shutil
    out, _, _ = first
    d = tmp_path / "c"
    shutil.copytree(out, d)
    before = sorted(p.name for p in d.rglob("*"))
    c = copy.deepcopy(cfg)
    if "ref" in change:
        c["reference"]["frequency_hz"] = change["ref"]
    path = tmp_path / "cfg.toml"
    path.write_text(piezoctl.config.dump_toml(c))
    rc = main(["campaign", "--config", str(path), "--samples", "6", "--seed", str(change.get("seed", 3)),
               "--out", str(d)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith(f"piezoctl: error: {flag}:"), err
    assert sorted(p.name for p in d.rglob("*")) == before


def test_an_lhs_campaign_cannot_be_resized(cfg, model, tmp_path):
    c = copy.deepcopy(cfg)
    c["campaign"]["sampler"] = "lhs"
    engine.run_campaign(c, 2, 0, tmp_path, workers=1, progress=False, model=model, plots=False)
    with pytest.raises(piezoctl.config.ConfigError, match="--samples"):
        engine.plan(c, 3, 0, tmp_path, model=model)


def test_rerun_of_one_case_matches_the_table(first, tmp_path, capsys):
    out, _, _ = first
    rc = main(["simulate", "--campaign-case", str(out), "4", "--out", str(tmp_path)])
    line = capsys.readouterr().out.strip().splitlines()[-1]
    doc = json.loads((tmp_path / "campaign-case-4" / "case.json").read_text())
    assert doc["table_row_matches"] is True and "matches the table" in line
    assert rc == (0 if doc["row"]["passed"] else 1)
    assert (tmp_path / "campaign-case-4" / "trace.png").exists()


# ----------------------------------------------------------------------------- failures
def test_rerun_of_a_case_of_a_mixed_campaign_matches_the_table(model, tmp_path, capsys):
    """A campaign of Duhem and Bouc-Wen plants: the table has the columns of both models'
    parameters, and a re-run case of either model matches its row."""
    c = short_config(share_duhem=0.5, share_bouc_wen=0.5)
    engine.run_campaign(c, 4, 3, tmp_path / "mix", workers=2, progress=False, plots=False)
    rows = _rows(tmp_path / "mix")
    assert {r["model"] for r in rows} == {"piezo", "bouc_wen"}
    for m in ("piezo", "bouc_wen"):
        i = next(r["id"] for r in rows if r["model"] == m)
        main(["simulate", "--campaign-case", str(tmp_path / "mix"), str(i), "--out", str(tmp_path / "re")])
        assert "matches the table" in capsys.readouterr().out, (m, i)


def test_a_diverging_or_raising_case_is_a_failed_case_with_its_reason(first, cfg, model):
    p = engine.plan(cfg, 3, 3, first[0], model=model)
    spec, params = p.builds["piezo"]
    bad = copy.deepcopy(p.rows[0])
    bad["p_plant"][model.layouts["p_plant"].index("c").start] *= -50.0  # the piezo gain's sign flipped
    rows, _ = native.run_batch(spec, params, [bad, p.rows[1]], p.criteria)
    assert not rows[0]["passed"] and rows[0]["diverged"] and rows[0]["reason"].startswith("diverged at t =")
    assert rows[0]["steps"] < rows[0]["samples"] and rows[0]["rms_fraction"] is None
    assert rows[1] == p.done[1]  # the next case of the task is unaffected
    rows, _ = native.run_batch(spec, params[:-8], [p.rows[2]], p.criteria)
    assert not rows[0]["passed"] and rows[0]["reason"].startswith("raised RuntimeError")


def test_a_planted_compensator_defect_makes_the_pass_rate_drop(first, cfg, model, tmp_path, monkeypatch):
    """The same campaign against a firmware built with the sign of tau_pe (37) flipped."""
    from piezoctl.symbolic import compensator

    _, _, healthy = first
    assert healthy["pass_rate"] >= 0.5
    monkeypatch.setattr(compensator, "tau_pe_tilde", lambda tau_pd, tau_hat: tau_hat - tau_pd)
    rc, doc = engine.run_campaign(cfg, 6, 3, tmp_path, workers=2, progress=False, model=model, plots=False)
    assert doc["pass_rate"] < healthy["pass_rate"] and rc == 1


# ----------------------------------------------------------------------------- Dask
def test_dask_runs_the_same_cases(first, cfg, model, tmp_path):
    distributed = pytest.importorskip("dask.distributed", reason="the cluster extra (dask.distributed)")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as lc, distributed.Client(lc) as client:
        rc, doc = engine.run_campaign(cfg, 6, 3, tmp_path, progress=False, model=model, client=client,
                                      plots=False)
    assert doc["engine"] == "dask" and doc["workers"] == 1
    assert _rows(tmp_path) == _rows(first[0])


# ----------------------------------------------------------------------------- CLI
@pytest.mark.parametrize("argv, flag", [(["--samples", "0"], "--samples"), (["--samples", "2", "--workers", "0"],
                                                                             "--workers")])
def test_bad_arguments_exit_2_with_one_line(argv, flag, tmp_path, capsys):
    try:
        rc = main(["campaign", "--config", str(MCU), "--out", str(tmp_path / "x"), *argv])
    except SystemExit as e:  # argparse's own rejection
        rc = e.code
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and flag in err[0]
    assert not (tmp_path / "x").exists()


def test_an_unreachable_scheduler_exits_2_and_writes_nothing(tmp_path, capsys, monkeypatch):
    pytest.importorskip("dask.distributed", reason="the cluster extra (dask.distributed)")
    monkeypatch.setattr(engine, "CONNECT_TIMEOUT", "1s")
    cfg = short_config()
    path = tmp_path / "cfg.toml"
    path.write_text(piezoctl.config.dump_toml(cfg))
    rc = main(["campaign", "--config", str(path), "--samples", "2", "--out", str(tmp_path / "x"),
               "--scheduler", "tcp://127.0.0.1:9"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("piezoctl: error: --scheduler: cannot connect"), err
    assert not (tmp_path / "x").exists()


@pytest.mark.slow  # two CLI processes, each building the model and the driver
def test_sigint_leaves_a_valid_partial_table_and_resume_completes(cfg, tmp_path):
    path = tmp_path / "cfg.toml"
    path.write_text(piezoctl.config.dump_toml(cfg))
    out = tmp_path / "c"
    cmd = [sys.executable, "-m", "piezoctl", "campaign", "--config", str(path), "--samples", "48", "--seed", "1",
           "--workers", "1", "--out", str(out)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path, env=env)
    deadline = time.monotonic() + 120
    while not (out / table.MANIFEST).exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)  # the pool starts after the manifest is written
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    lines = err.strip().splitlines()
    assert proc.returncode == 130, err
    assert len(lines) == 1 and lines[0].startswith("piezoctl: interrupted:"), lines
    partial = _rows(out)
    assert len(partial) < 48 and [r["id"] for r in partial] == sorted(r["id"] for r in partial)
    assert json.loads((out / "summary.json").read_text())["interrupted"] is True
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=300, env=env)
    assert done.returncode in (0, 1), done.stderr
    rows = _rows(out)
    assert [r["id"] for r in rows] == list(range(48))
    assert [r for r in rows if r["id"] in {p["id"] for p in partial}] == partial


def test_run_stage_puts_the_campaign_in_the_report(cfg, model, tmp_path):
    from types import SimpleNamespace

    from piezoctl.campaign.stage import stage_campaign
    from piezoctl.pipeline import Context, StageResult
    from piezoctl.report import render_html

    ctx = Context(cfg=cfg, out=tmp_path / "stage", dest=tmp_path / "final", args=SimpleNamespace(campaign=3),
                  model=model)
    ok, key = stage_campaign(ctx)
    doc = json.loads((tmp_path / "stage" / "campaign" / "summary.json").read_text())
    assert ok == (doc["verdict"] == "pass") and key.startswith(f"{doc['passed']}/3 cases pass")
    sec = ctx.data["sections"]["campaign"]
    assert sec["table"][1][0][-1].startswith(f"piezoctl simulate --campaign-case {tmp_path / 'final' / 'campaign'} ")
    html = render_html(cfg, [StageResult("campaign", "pass" if ok else "fail", key, 0.0)], ctx.data)
    assert "Robustness campaign" in html and html.count("data:image/png;base64") == len(sec["figures"]) >= 1


@pytest.mark.parametrize("plant", ["generated", "emitted"])
def test_the_directional_plant_step_runs_the_select_value_for_value(first, cfg, model, plant):
    """A Duhem case's plant step evaluates one sweep, chosen by a C branch on v1 >= v0
    (build._directional_plant_files); the generated piezo_plant_f64.c and the symbolic
    plant_step emitted whole (the path of the other hysteresis models) compute both
    sweeps and select. Every sample moves v one way or the other: the table rows agree
    value for value (the generated file at simulation.substeps, the emitted step at the
    campaign's, the table's)."""
    from piezoctl.campaign import build

    p = engine.plan(cfg, 2, 3, first[0], model=model)
    assert "campaign_plant_up.c" in p.builds["piezo"][0].sources
    n = cfg["simulation"]["substeps"] if plant == "generated" else cfg["campaign"]["substeps"]
    spec, params = build.spec_for(cfg, model, "piezo", model, duhem_plant=plant, substeps=n)
    assert spec.key != p.builds["piezo"][0].key and "campaign_plant_up.c" not in spec.sources
    ref = build.spec_for(cfg, model, "piezo", model, substeps=n) if plant == "generated" else p.builds["piezo"]
    for i in (0, 1):
        want = native.run_case(*ref, p.rows[i], p.criteria) if plant == "generated" else p.done[i]
        assert native.run_case(spec, params, p.rows[i], p.criteria) == want


def test_the_table_at_campaign_substeps_keeps_the_verdicts_of_the_simulators_count(first, cfg, model):
    """The module's cases with the plant at simulation.substeps: the same verdicts, and the
    table's integration count (campaign.substeps) is the one the library was built with."""
    from piezoctl.campaign import build

    n, n_sim = cfg["campaign"]["substeps"], cfg["simulation"]["substeps"]
    assert n < n_sim  # configs/mcu-20khz.toml integrates the campaign's plant more coarsely
    p = engine.plan(cfg, 6, 3, first[0], model=model)
    assert p.builds["piezo"][0].key == build.spec_for(cfg, model, "piezo", model, substeps=n)[0].key
    fine = build.spec_for(cfg, model, "piezo", model, substeps=n_sim)
    for r in p.rows:
        other = native.run_case(*fine, r, p.criteria)
        assert other["passed"] == p.done[r["id"]]["passed"] and other["steps"] == p.done[r["id"]]["steps"]


def _plant_step_of(spec, symbol="campaign_plant_step"):
    import ctypes

    from piezoctl.campaign import build

    native.load(spec)
    f = getattr(ctypes.CDLL(str(build.library(spec))), symbol)
    D = ctypes.POINTER(ctypes.c_double)
    f.restype, f.argtypes = ctypes.c_int, [D, ctypes.c_double, ctypes.c_double, ctypes.c_double, D, D]

    def step(x, v0, v1, Ts, p):
        out = np.zeros(3)
        f(x.ctypes.data_as(D), v0, v1, Ts, p.ctypes.data_as(D), out.ctypes.data_as(D))
        return out
    return step


def test_the_directional_plant_step_is_the_select_bit_for_bit(cfg, model):
    """campaign_plant_step of the directional build against the generated piezo_plant_f64.c
    and the emitted select on random states and commands (up, down, no movement, a move
    of one ulp and one below v0's resolution, ramps inside the band, across its edges and
    from or to the edge of the band kernel's range): every output equal, and against
    CasADi's evaluation of the symbolic select within a few ulps."""
    from piezoctl.campaign import build

    n = cfg["simulation"]["substeps"]  # the generated file's, and the model's plant_step's
    steps = {k: _plant_step_of(build.spec_for(cfg, model, "piezo", model, duhem_plant=k, substeps=n)[0],
                               "piezo_plant_step_f64" if k == "generated" else "campaign_plant_step")
             for k in build.DUHEM_PLANTS}
    ref = model.functions["plant_step"]
    pp = np.asarray(model.p_plant, dtype=float).ravel()
    Ts, vs = cfg["target"]["sample_period"], cfg["hysteresis"]["v_s"]
    rng = np.random.default_rng(5)
    inner = vs * (1 - 2.0 ** -30)  # build.BAND_INNER
    edges = (vs, -vs, inner, -inner, np.nextafter(inner, np.inf), np.nextafter(vs, 0.0))
    for j in range(600):
        x = rng.normal(size=3) * [1e-6, 1e-3, 1e-6]
        v0 = rng.uniform(-1.5, 1.5) * vs if j % 3 else rng.choice(edges)
        v1 = (v0 + rng.uniform(-1, 1) * 0.3 * vs, v0, np.nextafter(v0, -np.inf), v0 - 1e-20,
              rng.choice(edges), rng.uniform(-1, 1) * vs)[j % 6]
        out = {k: s(x, v0, v1, Ts, pp) for k, s in steps.items()}
        for k in ("generated", "emitted"):
            assert np.array_equal(out["directional"], out[k]), (k, x, v0, v1, out)
        want = np.asarray(ref(x, v0, v1, Ts, pp)).ravel()
        np.testing.assert_allclose(out["directional"], want, rtol=1e-13, atol=0)


@pytest.mark.parametrize("plant", ["piezo", "prandtl_ishlinskii"])
def test_the_driver_runs_the_simulators_sampled_loop(tmp_path, plant):
    """Firmware step in double precision, no sensor model, no jitter, the box's centre: the
    driver's y at every sample is the simulator's sampled loop (piezoctl.sim, the symbolic
    controller_step and plant_step, at the campaign's plant substeps) within the SIL stage's
    float64 lockstep bound 1e-9; for the config's Duhem plant (the directional plant step)
    and a Prandtl-Ishlinskii plant (its emitted plant step)."""
    from piezoctl import sim

    if plant != "piezo" and not _builds_with(plant):
        pytest.skip(f"the symbolic model does not build a {plant} plant")
    cfg = piezoctl.load_config(MCU)
    cfg["hysteresis"]["model"] = plant
    cfg["target"]["precision"] = "double"
    cfg["reference"]["frequency_hz"] = 4.0
    for k in ("m", "b", "k", "c", "hysteresis", *draws.SENSOR, "jitter", "amplitude", "frequency"):
        cfg["campaign"][k] = 0.0
    cfg["campaign"].update(share_duhem=1.0, share_bouc_wen=0.0)
    cfg["simulation"]["substeps"] = cfg["campaign"]["substeps"]
    cfg = piezoctl.config.validate(cfg)
    M = piezoctl.build_model(cfg)
    p = engine.plan(cfg, 1, 0, tmp_path, model=M)
    spec, params = p.builds[plant]
    row, tr = native.run_case(spec, params, p.rows[0], p.criteria, trace=True)
    assert row["steps"] == row["samples"] == len(tr) == 10_000
    r = sim.simulate(cfg, loop="sampled", duration=len(tr) * cfg["target"]["sample_period"], model=M,
                     progress=None, decimate=1, compile_c=False)
    y = r.x[: len(tr), 0]
    assert np.max(np.abs(tr[:, 1] - y)) <= 1e-9
    assert np.max(np.abs(y)) > 0.5 * cfg["reference"]["amplitude"]  # the loop moved


def _coarse_configs():
    """The shipped configs whose campaign integrates the plant with another substep count than
    the simulator, or draws Prandtl-Ishlinskii plants, whose step (RK4 split at the plays'
    switches) no simulator count was chosen for (mcu-20khz in the default suite, the others
    slow)."""
    out = []
    for path in sorted((ROOT / "configs").glob("*.toml")):
        c = piezoctl.load_config(path)
        if c["campaign"]["substeps"] != c["simulation"]["substeps"] or c["campaign"]["share_prandtl_ishlinskii"] > 0:
            out.append(pytest.param(path.name, marks=() if path == MCU else pytest.mark.slow))
    return out


@pytest.mark.parametrize("name", _coarse_configs())
def test_the_campaign_plant_substeps_meet_the_integration_tolerance(name, tmp_path):
    """Each plant model the config's campaign draws, alone at the box's fastest, least damped
    corner, under a case's commands, at campaign.substeps against the fine reference
    (accuracy.FINE_SUBSTEPS): max |dy| / A within the tolerance (1e-3 of the tightest pass
    criterion); and the error falls as RK4's n^-4 (doubling n divides it by 16 within a
    factor 2), so the reference has converged."""
    from piezoctl.campaign import accuracy

    shipped = piezoctl.load_config(ROOT / "configs" / name)
    n = shipped["campaign"]["substeps"]
    models = [m for key, m in draws.SHARES if shipped["campaign"][key] > 0]
    assert models
    for m in models:
        cfg = copy.deepcopy(shipped)
        cfg["campaign"].update({key: float(k == m) for key, k in draws.SHARES})
        cfg = piezoctl.config.validate(cfg)
        M = piezoctl.build_model(cfg)
        p = engine.plan(cfg, 1, 0, tmp_path / m, model=M)
        model = p.rows[0]["model"]
        e = accuracy.integration_error(cfg, M, p, samples=10_000, model=model)
        assert e["substeps"] == n and e["corner"]["k"] > cfg["plant"]["k"] and e["corner"]["m"] < cfg["plant"]["m"]
        assert e["error"] <= e["tolerance"] == 1e-3 * min(cfg["campaign"]["pass_rms_fraction"],
                                                          cfg["campaign"]["pass_max_fraction"]), (model, e)
        lo = n if 2 * n < accuracy.FINE_SUBSTEPS else n // 2  # a pair of counts below the reference's
        e1, e2 = (accuracy.integration_error(cfg, M, p, samples=10_000, substeps=s, model=model) for s in (lo, 2 * lo))
        assert 8 <= e1["error"] / e2["error"] <= 32, (model, e1, e2)


def _builds_with(model):
    cfg = piezoctl.load_config(MCU)
    cfg["hysteresis"]["model"] = model
    try:
        piezoctl.build_model(piezoctl.config.validate(cfg))
    except (piezoctl.config.ConfigError, KeyError, ValueError):
        return False
    return True


@pytest.mark.parametrize("plant, share, column", [("bouc_wen", "share_bouc_wen", "bw_d"),
                                                   ("prandtl_ishlinskii", "share_prandtl_ishlinskii", "pi_r_max")])
def test_other_hysteresis_plants_run_their_emitted_plant_step(tmp_path, plant, share, column):
    if not _builds_with(plant):
        pytest.skip(f"the symbolic model does not build a {plant} plant (hysteresis.model = {plant})")
    cfg = short_config(**{share: 1.0})
    cfg["reference"]["frequency_hz"] = 4.0
    rc, doc = engine.run_campaign(cfg, 8, 0, tmp_path, workers=1, progress=False, plots=False)
    rows = _rows(tmp_path)
    other = [r for r in rows if r["model"] == plant]
    duhem = [r for r in rows if r["model"] == cfg["hysteresis"]["model"]]
    assert other and duhem and len(other) + len(duhem) == 8
    for r in other:
        assert r[column] is not None and r["a"] is None and r["steps"] == r["samples"]
        assert math.isfinite(r["rms_fraction"]) and r["rms_fraction"] > 0
    for r in duhem:
        assert r[column] is None and r["a"] is not None


def test_a_plant_model_that_does_not_build_exits_2_naming_its_share(cfg, model, tmp_path, monkeypatch):
    """Every model builds today, so the symbolic build is made to refuse the Prandtl-Ishlinskii
    plant (as it did before the plays were plant states)."""
    c = copy.deepcopy(cfg)
    c["campaign"]["share_prandtl_ishlinskii"] = 0.5
    build_model = piezoctl.build_model

    def refusing(cfg_, *a, **k):
        if cfg_["hysteresis"]["model"] == "prandtl_ishlinskii":
            raise piezoctl.config.ConfigError("hysteresis.model", "prandtl_ishlinskii is not available")
        return build_model(cfg_, *a, **k)

    monkeypatch.setattr(piezoctl, "build_model", refusing)
    with pytest.raises(piezoctl.config.ConfigError, match="campaign.share_prandtl_ishlinskii"):
        engine.plan(c, 2, 0, tmp_path / "x", model=model)
    assert not (tmp_path / "x").exists()


def test_the_switched_play_plant_step_is_the_emitted_one_bit_for_bit(tmp_path):
    """campaign_plant_step of a Prandtl-Ishlinskii build (the plays' switch times in the RK4
    grid only on a sample where a play switches inside the ramp, build._play_plant_files)
    against the symbolic plant_step emitted whole, on play states reached by random input
    histories and ramps with and without switches inside (no move, one ulp, short and long
    moves): every output equal, and against CasADi's evaluation within a few ulps."""
    import ctypes

    from piezoctl.campaign import build

    if not _builds_with("prandtl_ishlinskii"):
        pytest.skip("the symbolic model does not build a prandtl_ishlinskii plant")
    cfg = piezoctl.load_config(MCU)
    cfg["hysteresis"]["model"] = "prandtl_ishlinskii"
    cfg = piezoctl.config.validate(cfg)
    M = piezoctl.build_model(cfg)
    n = cfg["campaign"]["substeps"]
    specs = {k: build.spec_for(cfg, M, "prandtl_ishlinskii", M, substeps=n, play_plant=k)[0] for k in build.PLAY_PLANTS}
    assert "campaign_plant_split.c" in specs["switched"].sources
    assert "campaign_plant_split.c" not in specs["emitted"].sources
    nx, D = M.layouts["x_plant"].size, ctypes.POINTER(ctypes.c_double)
    steps = {}
    for k, spec in specs.items():
        native.load(spec)
        f = ctypes.CDLL(str(build.library(spec))).campaign_plant_step
        f.restype, f.argtypes = ctypes.c_int, [D, ctypes.c_double, ctypes.c_double, ctypes.c_double, D, D]
        steps[k] = f
    pp = np.asarray(M.p_plant, dtype=float).ravel()
    ref = build.plant_function(M, "ref", n)
    count = build.switches_function(M, "count")
    LXP, LP = M.layouts["x_plant"], M.layouts["p_plant"]
    zs, rmax = LXP.index("pi_z"), float(pp[LP.index("pi_r_max")][0])
    nz = zs.stop - zs.start
    r = rmax * np.arange(nz) / nz
    Ts, rng, kinds = cfg["target"]["sample_period"], np.random.default_rng(6), set()
    for j in range(400):
        z, v = np.zeros(nz), 0.0
        for _ in range(int(rng.integers(1, 30))):
            v = float(rng.uniform(-1.2, 1.2) * rmax)
            z = np.maximum(v - r, np.minimum(v + r, z))
        x = np.zeros(nx)
        x[:2] = rng.normal(size=2) * [1e-6, 1e-3]
        x[zs] = z
        v1 = (v + rng.uniform(-1, 1) * 0.3 * rmax, v, np.nextafter(v, np.inf), v + rng.uniform(-1, 1) * 1e-3 * rmax,
              rng.uniform(-1, 1) * rmax)[j % 5]
        out = {}
        for k, f in steps.items():
            o = np.zeros(nx)
            assert f(x.ctypes.data_as(D), v, v1, Ts, pp.ctypes.data_as(D), o.ctypes.data_as(D)) == 0
            out[k] = o
        kinds.add(float(count(x, v, v1, Ts, pp)) > 0)
        assert np.array_equal(out["switched"], out["emitted"]), (x, v, v1, out)
        np.testing.assert_allclose(out["switched"], np.asarray(ref(x, v, v1, Ts, pp)).ravel(), rtol=1e-13, atol=0)
    assert kinds == {True, False}  # both kernels ran
