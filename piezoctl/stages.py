"""Stages 3-8 of ``piezoctl run``: thin adapters from the pipeline Context to the
library functions of codegen/, verify/ and the simulator.

Each returns ``(ok, key)`` and leaves its tables and figures in ``ctx.data`` for
the report (``sections[stage name]``, ``figures``, ``claims``). No stage restates
an equation: they call the generator, the checks and the simulator.
"""
from __future__ import annotations

import glob
import os
import shutil
from pathlib import Path

import numpy as np

from piezoctl.config import config_hash, load_config

#: stages a missing toolchain skips (loudly) instead of failing, outside CI
SKIP = "skip"


def _section(ctx, name, **kw):
    ctx.data.setdefault("sections", {}).setdefault(name, {}).update(kw)


def _claim(ctx, claim, measured, verdict):
    ctx.data.setdefault("claims", []).append((claim, measured, verdict))


def _summary(ctx, group, *rows):
    """Rows (label, value) of the report's summary group: tracking, margins or target."""
    ctx.data.setdefault("summary", {}).setdefault(group, []).extend(rows)


def _warn(ctx, stage, what, value, why):
    """A warning row of the report: the check passes, but a reader must know this."""
    ctx.data.setdefault("warnings", []).append({"stage": stage, "what": what, "value": value, "why": why})


def _is_default(ctx) -> bool:
    return config_hash(ctx.cfg) == config_hash(load_config(None))


# ---------------------------------------------------------------- 3. generate
def committed_generated() -> Path:
    """The committed generated/ tree, beside codegen/ wherever `run` is started: in a
    checkout the repository's, in an install the copy the package ships (pyproject)."""
    from piezoctl.codegen import generate
    return Path(generate.__file__).resolve().parents[1] / "generated"


def stage_generate(ctx):
    """Default config with the committed generated/ tree: prove it current; otherwise
    generate into DIR/generated (the SIL stage builds whichever was used)."""
    from piezoctl.codegen import generate

    repo_gen = committed_generated()
    files = generate.render(ctx.cfg)
    if _is_default(ctx) and (repo_gen / "c" / "piezo_ctrl.h").exists():
        stale = generate.stale_files(repo_gen, files)
        ctx.data["gen_dir"] = repo_gen
        _section(ctx, "generate", rows=[("directory", str(repo_gen.resolve())), ("stale files", len(stale))],
                 text="Default config: generated/ must be byte-identical to what the generator writes now.")
        return (not stale), ("generated/ current" if not stale else f"{len(stale)} stale: {', '.join(stale[:3])}")
    out = Path(ctx.out) / "generated"
    generate.write_tree(out, files)
    ctx.data["gen_dir"] = out
    # the run writes into a staging dir; the report names where the tree ends up
    dest = Path(getattr(ctx, "dest", None) or ctx.out) / "generated"
    _section(ctx, "generate", rows=[("directory", str(dest)), ("files", len(files))])
    return True, f"{len(files)} files in {out.name}/"


# ---------------------------------------------------------------- 4. SIL
def _sil_float(S, gen_dir, n):
    from piezoctl.codegen import loader
    from piezoctl.codegen.target import pil

    lib, _ = loader.open_host(gen_dir, "float")
    vec = pil.replay_vectors(S, n)
    rows = []
    for x, meas, ref in zip(vec.x, vec.meas, vec.ref):
        xn, v, tpd, sat = lib.kernel(x, meas, ref, S.p_ctrl)
        rows.append(np.concatenate([[0.0], xn, [v, tpd, sat]]))
    return pil.compare_replay(S, vec, np.array(rows, dtype=np.float64))


def _sil_double_lockstep(M, gen_dir, n_steps):
    """f64 C instance vs the model over a closed loop (model plant): max |dev|."""
    from piezoctl.codegen import loader

    lib, new = loader.open_host(gen_dir, "double")
    inst = new()
    xc0 = M.x0("x_ctrl")
    assert inst.init(lib.params(M.p_ctrl, xc0)) == 0
    F = M.functions
    Ts = float(M.layouts["p_ctrl"].unpack(M.p_ctrl)["Ts"])
    A, fr = M.cfg["reference"]["amplitude"], M.cfg["reference"]["frequency_hz"]
    xp, xc, dev = M.x0("x_plant"), xc0, 0.0
    for k in range(n_steps):
        ref = np.asarray(F["reference"](k * Ts, A, fr)).ravel()[:3]
        status, out = inst.step(xp[:2], ref)
        xp, xc, v = (np.asarray(o).ravel() for o in F["sampled_step"](xp, xc, xp[:2], ref, M.p_ctrl,
                                                                        M.p_plant)[:3])
        dev = max(dev, float(np.max(np.abs(inst.state() - xc))), abs(float(out.v) - float(v[0])))
    return dev


def stage_sil(ctx, n_vectors=300, n_steps=2000):
    from piezoctl.codegen import host
    from piezoctl.codegen.target import pil

    if not host.have("gcc"):
        return False, "gcc not found (Debian package gcc)"
    gen_dir = Path(ctx.data.get("gen_dir") or committed_generated())
    S = pil.setup(ctx.cfg)
    rep = _sil_float(S, gen_dir, n_vectors)
    dev64 = _sil_double_lockstep(S.M, gen_dir, n_steps)
    ok = rep.ok and dev64 <= 1e-12 * 1e3
    _section(ctx, "SIL", rows=[
        ("float32 vectors agreeing (tolerance + branch-flip rule)", f"{rep.passed}/{rep.n}"),
        ("  of which on the model's branch / on a flipped one", f"{rep.main_branch} / {rep.flipped}"),
        ("  near a switching surface / one whose flip moves an output", f"{rep.flips} / {rep.consequential}"),
        ("  strict max |dev|/tol", f"{rep.max_rel_of_tol:.3g}"),
        (f"float64 lockstep, {n_steps} closed-loop steps: max |C - model|", f"{dev64:.3g}")],
        text="Host build of the generated C against the Python model (tests/test_sil.py has the "
             "Hypothesis draws and the 1e5-step lockstep).")
    return ok, f"f32 {rep.passed}/{rep.n} vectors, f64 max dev {dev64:.2g}"


# ---------------------------------------------------------------- 5. PIL
def stage_pil(ctx, n_vectors=1000):
    from piezoctl.codegen.target import pil, build as target

    missing = target.missing_tools_message()
    if missing:
        msg = f"SKIPPED: {missing}"
        print(f"piezoctl run: PIL {msg}", flush=True)
        if os.environ.get("CI") == "true":
            return False, msg
        ctx.data["skipped"] = ctx.data.get("skipped", []) + ["PIL"]
        _summary(ctx, "target", ("Cortex-M4F cycles and flash", f"not measured: {missing}"))
        return SKIP, msg
    res = pil.run_pil(ctx.cfg, n_vectors)
    lp = res.loop
    _section(ctx, "PIL", rows=[
        ("replay vectors agreeing", f"{res.replay.passed}/{res.replay.n}"),
        ("  on the model's branch (strict) / on a flipped one", f"{res.replay.main_branch} / {res.replay.flipped}"),
        ("  near a switching surface / one whose flip moves an output",
         f"{res.replay.flips} / {res.replay.consequential}"),
        *[(f"  flipped: {name}", sum(name in v for v in res.replay.flipped_at.values()))
          for name in sorted({n for v in res.replay.flipped_at.values() for n in v})],
        ("closed loop on target: samples", lp.n),
        ("  steps matching the model's one-step map", f"{lp.shadow_passed}/{lp.n}"),
        *[(f"  answered on a flipped branch: {r.name}", f"{r.flipped} ({r.joint} on a joint flip)")
          for r in lp.shadow_surfaces if r.flipped],
        ("  max |dy| vs model sampled loop", f"{lp.max_dev_y:.3g} (bound {lp.max_bound_y:.3g})"),
        ("  max |dv| vs model sampled loop", f"{lp.max_dev_v:.3g} (bound {lp.max_bound_v:.3g})")],
        text="qemu-system-arm -M mps2-an386 (Cortex-M4F), generated controller and plant step on the target.")
    try:
        from piezoctl.codegen.target import report as target_report
        rep = target_report.measure(ctx.cfg, Path(ctx.out) / "target-build")
        shutil.rmtree(Path(ctx.out) / "target-build", ignore_errors=True)
        target_report.write_report(rep, Path(ctx.out))
        _section(ctx, "PIL", table=(("resource", "value"), [
            ("flash: controller + libm (B)", rep.flash_bytes), ("stack of one step (B)", rep.stack_bytes),
            ("instructions / step", max(rep.instructions)),
            *[(f"cycles / step, {rep.opt}, {name} (static upper + exception entry/exit)", f"{p['per_step']:.0f}")
              for name, p in rep.placements.items()],
            (f"max loop rate, 168 MHz, 50 %, code in SRAM, {rep.sram_build} (kHz)", f"{rep.max_rate_hz / 1e3:.1f}"),
            ("no double-precision symbols", rep.double_free)]))
        _summary(ctx, "target",
                 ("flash, controller + libm", f"{rep.flash_bytes} B"),
                 (f"cycles per step, code in SRAM ({rep.sram_build}) / flash ({rep.opt}), static upper "
                  "+ exception entry and exit",
                  f"{rep.sram_cycles:.0f} / {rep.placements.get('flash', {}).get('per_step', float('nan')):.0f}"),
                 ("max loop rate at 168 MHz, 50 % CPU (code in SRAM)", f"{rep.max_rate_hz / 1e3:.1f} kHz"),
                 ("stack of one step", f"{rep.stack_bytes} B"))
        missed = [g for g, ok in getattr(rep, "goals", {}).items() if not ok]
        if missed:
            _warn(ctx, "PIL", "Cortex-M4F resource goals missed", ", ".join(missed),
                  "the goals of codegen/target/report.py are reported, not checked: the PIL stage still passes")
        ok_res = rep.double_free
    except target.ToolchainError as e:
        _section(ctx, "PIL", text=f"target report failed: {e}")
        ok_res = False
    return (res.ok and ok_res), (f"replay {res.replay.passed}/{res.replay.n}, loop {lp.shadow_passed}/{lp.n}, "
                                 f"max|dv| {lp.max_dev_v:.2g}")


# ---------------------------------------------------------------- 6-7. verification
def stage_gain_conditions(ctx):
    from piezoctl.verify import gains

    rep = gains.check_gains(ctx.cfg, ctx.model)
    rows = [(c["name"], c["expression"], f"{c['value']:.5g}", f"{c['margin']:.3g}",
             "holds" if c["holds"] else "FAILS") for c in rep["conditions"]]
    failing = [c["name"] for c in rep["conditions"] if not c["holds"]]
    _section(ctx, "gain conditions", table=(("condition", "expression", "worst-case value", "margin", "result"), rows),
             text=gains.format_table(rep).split("\n\n", 1)[-1])
    from piezoctl.symbolic.model import formulation
    if formulation(ctx.cfg) == "sampled":
        return _gain_conditions_as_warnings(ctx, rep)
    _claim(ctx, "Theorem 1: the gains satisfy the four conditions after (47), so the errors are bounded",
           ("the four conditions hold for the configured gains and projection bounds (the bounds are not "
            "from the paper); the proof has the e2 gap (docs/verification.md)") if not failing
           else f"fails: {', '.join(failing)}",
           "conditions hold; proof incomplete" if not failing else "not for this config")
    return (not failing), ("all conditions hold" if not failing else "FAILS: " + ", ".join(failing))


def _gain_conditions_as_warnings(ctx, rep):
    """The sampled formulation: C1-C4 are evaluated and shown as warning rows (which
    condition, by how much); Theorem 1 is the paper's continuous loop's, so they do not
    decide the verdict (the sampled-data margins and the tracking check do)."""
    from piezoctl.verify import gains
    rows = gains.warning_rows(rep)
    for name, text in rows:
        if not text.startswith("holds"):
            ctx.data.setdefault("warnings", []).append(
                {"stage": "gain conditions", "what": f"{name} (Theorem 1, continuous loop)", "value": text,
                 "why": "formulation = sampled: the verdict rests on the sampled-data margins and the tracking check"})
    failing = [n for n, t in rows if not t.startswith("holds")]
    _claim(ctx, "Theorem 1: the gains satisfy the four conditions after (47)",
           "not the proof of this loop (sampled formulation); " + ("all hold" if not failing else
                                                                   "fail: " + ", ".join(failing)),
           "warning only")
    return True, ("warning only (sampled formulation): " + ("all hold" if not failing else
                                                             "fail " + ", ".join(failing)))


def _margin_key(verdict):
    f = verdict["failures"]
    if not f:
        return "margins met; "
    return "MARGINS: " + ", ".join(f"{w} {m if m is None else f'{m:.3g}'} (need {r:.3g})" if not isinstance(r, str)
                                   else f"{w}: {m}" for w, m, r in f) + "; "


def stage_stability(ctx):
    from piezoctl.verify import linear, sampled

    ct = linear.ct_analysis(ctx.cfg, model=ctx.model)
    sd = sampled.sampled_analysis(ctx.cfg, ctx.model, margins=True)
    Ts = ctx.cfg["target"]["sample_period"]
    rows = [("configured Ts (s)", f"{Ts:.3g}"), ("loop spectral radius at Ts", f"{sd['configured_rho']:.6g}"),
            ("largest stable Ts, worst over projection-box vertices (s)", f"{sd['max_stable_Ts']}"),
            ("largest stable Ts, nominal parameters (s)", f"{sd['max_stable_Ts_nominal']}")]
    m = sd.get("margins") or {}
    if m:
        rows += [("gain margin (loop broken at v)", m.get("gain_margin")),
                 ("phase margin (deg)", m.get("phase_margin_deg"))]
    rows += [("continuous: worst spectral abscissa over points, branches, vertices (1/s)",
              f"{ct['spectral_abscissa']:.4g}"),
             ("continuous: fastest pole (rad/s)", f"{ct['fastest_pole']:.4g}"),
             ("continuous: minimum damping", f"{ct['min_damping']:.3g}")]
    verdict = sampled.margin_verdict(ctx.cfg, sd)
    rows += verdict["rows"]
    ctx.data["sampled_margins"] = {k: sd.get(k) for k in ("margins", "margins_worst", "post_reversal")}
    figs = {}
    poles = np.asarray(ct.get("nominal_poles_t0", []), dtype=complex)
    if poles.size:
        figs["Pole map: continuous loop, nominal parameters, first operating point"] = \
            _pole_map(poles, Path(ctx.out) / "pole_map_ct.png")
    _section(ctx, "stability", rows=rows, text=linear.DISCLAIMER, figures=figs)
    mts = sd["max_stable_Ts"]
    _summary(ctx, "margins", ("sampled loop at Ts: spectral radius (worst vertex)", f"{sd['configured_rho']:.9g}"),
             ("largest stable Ts / configured Ts", f"{mts / Ts:.3g}" if mts else "no stable Ts"))
    if m:
        gm, pm = m.get("gain_margin"), m.get("phase_margin_deg")
        _summary(ctx, "margins", ("gain margin / phase margin (sampled, loop broken at v, nominal)",
                                  f"{gm:.3g} / {pm:.3g} deg" if gm is not None and pm is not None else f"{gm} / {pm}"))
    w = sd.get("margins_worst") or {}
    if w.get("gain_margin") is not None and w.get("phase_margin_deg") is not None:
        _summary(ctx, "margins", ("gain margin / phase margin, worst over the projection-box vertices",
                                  f"{w['gain_margin']:.3g} / {w['phase_margin_deg']:.3g} deg"))
    _warn_unstable_ct(ctx, ct)
    _claim(ctx, "The controller is a practical design (the paper gives no sample rate)",
           f"the configured gains are stable in sampled data only for Ts <= {sd['max_stable_Ts']:.3g} s"
           if sd["max_stable_Ts"] else "no stable Ts in [1e-8, 1e-2] s",
           "holds at that rate only")
    return (bool(sd["configured_stable"]) and not verdict["failures"]), (_margin_key(verdict) + f"rho {sd['configured_rho']:.9g} at Ts {Ts:.3g} s; largest stable Ts "
                                           + (f"{mts:.3g} s" if mts else "none in [1e-8, 1e-2] s"))


def _warn_unstable_ct(ctx, ct):
    """The frozen continuous-time linearization is evidence, not the verdict: say where it is unstable."""
    if ct["spectral_abscissa"] <= 0:
        return
    br = [b for b in ct["branches"].values() if b]
    w = max(br, key=lambda b: b["spectral_abscissa"])["worst_at"]
    where = "just after a direction reversal" if w["just_after_reversal"] else "on the hysteresis branch"
    _warn(ctx, "stability", f"frozen continuous-time linearization unstable {where}",
          f"spectral abscissa {ct['spectral_abscissa']:+.3g} 1/s (t = {w['t']:g} s, parameters {w['frozen']})",
          "the stage's verdict is the sampled loop's; after a reversal d tau/dv = b_bar - alpha |f - tau| < 0 "
          "until the Duhem state reaches the new branch, and the fast mode through the oracle tau_pd' "
          "changes sign (docs/verification.md)")


def _pole_map(poles, path):
    """Poles on symmetric-log axes (they span ~1e-1 to ~1e8 rad/s)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from piezoctl.jsonio import write_bytes_atomic
    import io
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.scatter(poles.real, poles.imag, marker="x", color="C3")
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_yscale("symlog", linthresh=1.0)
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xlabel("Re (1/s)")
    ax.set_ylabel("Im (rad/s)")
    ax.set_title("continuous-time loop poles (frozen parameters)")
    ax.grid(True, which="both", alpha=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    write_bytes_atomic(path, buf.getvalue())
    return str(path)


# ---------------------------------------------------------------- 8. simulate
def _simulate_sampled_formulation(ctx):
    """Stage 8 for formulation = "sampled": its loop is the firmware at Ts (the continuous
    loop exists for the paper formulation only), every sample kept for the maxima."""
    rows = []
    ok, key = _simulate_sampled_stage(ctx, rows, full=True)
    base_ok = _sampled_baseline(ctx, rows)
    if "sampled_metrics" in ctx.data:
        _observer_kind_claims(ctx, "sampled", ctx.data["sampled_metrics"], ctx.data["sampled_baseline_metrics"])
    _section(ctx, "simulate", rows=rows, text="Sampled formulation: the firmware loop at the configured Ts, "
             "with the config's [measurement] sensor; maxima over every sample. Baseline: the same (44)-(45) "
             "at Ts with the static inverse v = tau_pd/a (symbolic/baseline.py).")
    return ok, key + ("" if base_ok else "; comparison void (baseline unstable)")


def _sampled_baseline(ctx, rows):
    """The sampled baseline beside the firmware loop, with its frozen-loop margins; False when it
    is not a stable loop (every comparison against it is then void, and said so)."""
    from piezoctl import sim
    from piezoctl.verify import baseline_margins
    base = sim.simulate(ctx.cfg, loop="sampled", compensated=False, model=ctx.model, progress=None)
    mb = sim.metrics(base)
    ctx.data["sampled_baseline_metrics"] = mb
    for per in mb["periods"]:
        rows.append((f"sampled baseline v = tau_pd/a: RMS / max |e_p| over ({per['t0']:g}, {per['t1']:g}] s",
                     f"{per['rms_e']:.4g} / {per['max_abs_e']:.4g}" if per["rms_e"] is not None else "non-finite"))
    if base.diverged:
        rows.append(("sampled baseline", "diverged: comparisons void"))
        return False
    bm = baseline_margins.margins(ctx.model, base)
    ctx.data["sampled_baseline_margins"] = {k: v for k, v in bm.items() if k != "rows"}
    fmt = lambda x, f: "inf" if x is None else f.format(x)  # noqa: E731
    rows.append(("sampled baseline: frozen-loop spectral radius, gain margin, phase margin",
                 f"{bm['rho_max']:.6g}, {fmt(bm['gain_margin'], '{:.3g}')}, {fmt(bm['phase_margin_deg'], '{:.3g} deg')}"
                 + ("" if bm["stable"] else ": UNSTABLE, comparisons void")))
    return bm["stable"]


def stage_simulate(ctx):
    from piezoctl.sim import cli as sim_cli
    from piezoctl.symbolic.model import formulation

    if formulation(ctx.cfg) == "sampled":
        return _simulate_sampled_formulation(ctx)

    out = Path(ctx.out) / "simulation"
    rc, m = sim_cli.run(ctx.cfg, str(out), "continuous", None, progress=None)
    figs = sorted(glob.glob(str(out / "*.png")))
    ctx.data.setdefault("figures", {}).update({Path(f).stem: f for f in figs})
    comp, base = m["compensated"], m["baseline"]
    ratio = m.get("rms_ratio_per_period")
    rows = []
    for run, r in (("compensated", comp), ("baseline", base)):
        for per in r.get("periods", []):
            rows.append((f"{run}: RMS / max |e_p| over ({per['t0']:g}, {per['t1']:g}] s",
                         f"{per['rms_e']:.4g} / {per['max_abs_e']:.4g}"))
        rows += [(f"{run}: max |v|", f"{r.get('max_abs_v'):.4g}"), (f"{run}: max |tau_pr|", f"{r.get('max_abs_tau_pr'):.4g}"),
                 (f"{run}: wall time (s)", f"{r.get('wall_time_s'):.3g}")]
    rows += [("RMS observer error e2 = tau_pr - tau_hat_pr, over the last period", f"{comp.get('rms_e2'):.4g} (RMS tau_pr {comp.get('rms_tau_pr'):.4g})"),
             ("least-squares gain of tau_hat on tau, over the last period", f"{comp.get('tau_hat_over_tau_gain'):.3g}"),
             ("least-squares gain of tau_hat/theta_hat_3 on c*tau_pr, over the last period", f"{comp.get('tau_hat_scaled_gain'):.4g}"),
             ("RMS error ratio compensated / baseline, per period after the first", str(ratio))]
    _section(ctx, "simulate", rows=rows, text="Continuous loop, the paper's scenario y_d = 3 sin(0.2 pi t); "
             "baseline = the same (44)-(45) driving v = tau_pd (docs/equations.md).")
    _observer_kind_claims(ctx, "continuous", comp, base)
    diverged = comp.get("diverged") or base.get("diverged")
    ok_ct, worst_ct = _tracks(ctx.cfg, comp)
    _summary_tracking(ctx, "compensated, continuous loop", worst_ct)
    _summary_tracking(ctx, "baseline, continuous loop", _tracks(ctx.cfg, base)[1])
    rows.append((f"compensated (continuous) tracks: worst RMS e_p per period <= {TRACKING_RMS_FRACTION:g} x RMS y_d",
                 f"{worst_ct:.4g} <= {_tracking_limit(ctx.cfg):.4g}: {'yes' if ok_ct else 'NO'}"
                 if worst_ct is not None else "no full period after the first"))
    ok_sd, key_sd = _simulate_sampled_stage(ctx, rows)
    key = (f"RMS ratio {', '.join(f'{x:.3g}' for x in np.ravel(ratio) if x is not None)}"
           if ratio else ("diverged" if diverged else "done"))
    return (rc == 0 and ok_ct and ok_sd), key + (f"; {key_sd}" if key_sd else "")


#: the observer claim (Fig. 4) holds when, over periods[-1], the least-squares gain of tau_hat/theta_hat_3
#: on c*tau_pr is within this of 1 and RMS(tau_pr - tau_hat) is at most this fraction of RMS tau_pr
OBSERVER_TOLERANCE = 0.05


def _observer_kind_claims(ctx, loop, done, base):
    """The claims of Fig. 2 (tracking) and Fig. 4 (observer), one row per observer kind, like for
    like: the same loop, gains, Ts, sensor and baseline, over periods[-1] (metrics of the config's
    own kind in *done*; the other kind is simulated here)."""
    from piezoctl import sim
    from piezoctl.config import copy_config
    for kind in ("paper", "plant-model"):
        if kind == ctx.cfg["observer"]["kind"]:
            m = done
        else:
            cfg = copy_config(ctx.cfg)
            cfg["observer"]["kind"] = kind
            m = sim.metrics(sim.simulate(cfg, loop=loop, progress=None))
        tag = f"(observer.kind = {kind}, {loop} loop, over the last period)"
        pc, pb = (r["periods"][-1] if r.get("periods") and not r.get("diverged") else None for r in (m, base))
        if pc and pb and pc["rms_e"] is not None and pb["rms_e"]:
            ratio = pc["rms_e"] / pb["rms_e"]
            stable = loop != "sampled" or ctx.data.get("sampled_baseline_margins", {}).get("stable", False)
            _claim(ctx, f"Fig. 2 vs Fig. 1: tracking is much better with the compensator {tag}",
                   f"RMS / max |e_p| {pc['rms_e']:.3g} / {pc['max_abs_e']:.3g} against the baseline's "
                   f"{pb['rms_e']:.3g} / {pb['max_abs_e']:.3g} (RMS ratio {ratio:.3g})",
                   "void: the baseline is not a stable loop" if not stable else
                   "reproduced" if ratio < 1 and pc["max_abs_e"] <= pb["max_abs_e"] else "not reproduced")
        else:
            _claim(ctx, f"Fig. 2 vs Fig. 1: tracking is much better with the compensator {tag}",
                   "a run diverged or has no full period after the first", "not measured")
        sg, g = m.get("tau_hat_scaled_gain"), m.get("tau_hat_over_tau_gain")
        if sg is None or g is None:
            _claim(ctx, f"Fig. 4: the observed tau_hat_pr tracks tau_pr {tag}", "no estimate over the last period",
                   "not measured")
            continue
        rel = m["rms_e2"] / m["rms_tau_pr"] if m.get("rms_tau_pr") else float("inf")
        scaled = abs(sg - 1) <= OBSERVER_TOLERANCE
        _claim(ctx, f"Fig. 4: the observed tau_hat_pr tracks tau_pr {tag}",
               f"least-squares gain of tau_hat/theta_hat_3 on c*tau_pr {sg:.4g}, of tau_hat on tau_pr {g:.3g}; "
               f"RMS(tau_pr - tau_hat) {m['rms_e2']:.3g} = {100 * rel:.3g} % of RMS tau_pr "
               f"(the common scale theta_hat_3/theta_3 is not identifiable, docs/equations.md)",
               "reproduced" if scaled and rel <= OBSERVER_TOLERANCE
               else ("up to the unidentifiable scale" if scaled else "not reproduced"))


#: the simulation check's tracking criterion: RMS e_p over every period after the first at most
#: this fraction of RMS(y_d) = amplitude/sqrt(2). 1 would mean no better than y = 0; 0.1 is "the
#: loop tracks", not a performance spec (the numbers are reported beside it).
TRACKING_RMS_FRACTION = 0.1
#: the sampled firmware loop is simulated in `run` when the scenario needs at most this many
#: samples (20 s at 20 kHz is 4e5; the paper's Ts = 2e-8 s would be 1e9)
SAMPLED_MAX_STEPS = 2_000_000


def _summary_tracking(ctx, label, worst):
    A = ctx.cfg["reference"]["amplitude"]
    _summary(ctx, "tracking", (f"{label}: worst RMS e_p per period after the first",
                               f"{worst:.4g} µm = {100 * worst / A:.3g} % of the amplitude" if worst is not None
                               else "no full period, or diverged"))


def _tracking_limit(cfg):
    return TRACKING_RMS_FRACTION * cfg["reference"]["amplitude"] / np.sqrt(2.0)


def _tracks(cfg, m):
    """(ok, worst RMS e_p over the periods after the first) of one run's metrics."""
    rms = [p["rms_e"] for p in m.get("periods", [])]
    if not rms or m.get("diverged"):
        return (not m.get("diverged")), None
    worst = None if any(r is None for r in rms) else max(rms)
    return (worst is not None and worst <= _tracking_limit(cfg)), worst


def _simulate_sampled_stage(ctx, rows, full=False):
    """The firmware loop at target.sample_period (controller_step + plant_step of the model)."""
    from piezoctl import sim

    cfg = ctx.cfg
    Ts, T = cfg["target"]["sample_period"], cfg["simulation"]["duration"]
    n = int(round(T / Ts))
    if n > SAMPLED_MAX_STEPS:
        rows.append(("sampled firmware loop", f"not simulated: {n:.3g} samples at Ts = {Ts:.3g} s "
                     f"(> {SAMPLED_MAX_STEPS:.0e}); the continuous loop stands for it"))
        _summary(ctx, "tracking", (f"sampled firmware loop at Ts = {Ts:.3g} s", "not simulated"))
        _warn(ctx, "simulate", "the sampled firmware loop at the configured Ts is not simulated",
              f"{n:.3g} samples at Ts = {Ts:.3g} s (limit {SAMPLED_MAX_STEPS:.0e})",
              "the tracking figures are the continuous loop's (oracle tau_pd'), not the firmware's")
        return True, ""
    r = sim.simulate(cfg, loop="sampled", model=ctx.model, progress=None,
                     decimate=1 if full else max(1, n // 20000))
    m = sim.metrics(r)
    ctx.data["sampled_metrics"] = m
    ok, worst = _tracks(cfg, m)
    _summary_tracking(ctx, f"sampled firmware loop, Ts = {Ts:.3g} s", worst)
    within = all(d.get("within", True) for d in m["adaptive"].values())
    for per in m["periods"]:
        rows.append((f"sampled firmware loop (Ts = {Ts:.3g} s): RMS / max |e_p| over ({per['t0']:g}, {per['t1']:g}] s",
                     f"{per['rms_e']:.4g} / {per['max_abs_e']:.4g}" if per["rms_e"] is not None else "non-finite"))
    rows += [("sampled firmware loop: diverged", str(bool(m["diverged"]))),
             ("sampled firmware loop: adaptive parameters within their projection bounds", str(within)),
             ("sampled firmware loop: max |v|", f"{m['max_abs_v']:.4g}" if m["max_abs_v"] is not None else "-"),
             (f"sampled firmware loop tracks: worst RMS e_p per period <= {_tracking_limit(cfg):.4g}",
              "yes" if ok else "NO")]
    _claim(ctx, f"The firmware loop at the configured rate ({1 / Ts:.6g} Hz) tracks the paper's reference",
           f"worst RMS e_p per period {worst:.3g} (limit {_tracking_limit(cfg):.3g})" if worst is not None
           else "diverged or no full period", "holds" if ok else "does not hold")
    return (ok and within), (f"sampled RMS {worst:.3g}" if worst is not None else "sampled: diverged")
