"""DIR/summary.json and the campaign's figures.

* pass rate against the criterion (last reference period: RMS and max |e_p| as fractions
  of the case's amplitude; no divergence, no rejected controller step);
* the worst cases with their drawn values and the command that re-runs each alone;
* the influence of each drawn parameter: |Spearman rank correlation| with the case's
  severity max(rms_fraction / pass_rms_fraction, max_fraction / pass_max_fraction)
  (a failed run without a last-period error ranks worst);
* throughput: samples_per_core_second = closed-loop samples computed / (wall time x
  workers), summed over the runs that computed cases (a resume that computes nothing
  keeps their figure), and the same per CPU second of the workers' tasks.
Figures: the error against each drawn parameter, and a pass/fail map over the two most
influential parameters.
"""
from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from piezoctl.jsonio import write_bytes_atomic, write_json_atomic

from . import draws

#: worst cases listed
WORST = 10
FIG_ERRORS, FIG_MAP = "campaign_errors.png", "campaign_pass_map.png"


def severity(row, criteria):
    """How far a case is from passing (> 1 fails on the error; inf: no error to score)."""
    if row["rms_fraction"] is None or row["max_fraction"] is None or row["diverged"] or row["rejections"]:
        return math.inf
    return max(row["rms_fraction"] / criteria["pass_rms_fraction"], row["max_fraction"] / criteria["pass_max_fraction"])


def influence(rows, columns, criteria):
    """[(parameter, |Spearman rho| with the severity)], most influential first."""
    from scipy.stats import spearmanr

    sev = np.array([severity(r, criteria) for r in rows])
    sev = np.where(np.isfinite(sev), sev, np.nanmax(np.where(np.isfinite(sev), sev, np.nan), initial=1.0) * 10 + 1)
    out = []
    for c in columns:
        x = np.array([np.nan if r.get(c) is None else r[c] for r in rows], dtype=float)
        ok = np.isfinite(x)
        if ok.sum() < 3 or np.ptp(x[ok]) == 0 or np.ptp(sev[ok]) == 0:
            continue
        rho = spearmanr(x[ok], sev[ok]).statistic
        if np.isfinite(rho):
            out.append((c, float(abs(rho))))
    return sorted(out, key=lambda t: -t[1])


def _throughput(runs):
    samples = sum(r["samples"] for r in runs)
    core_s = sum(r["wall_s"] * r["workers"] for r in runs)
    cpu_s = sum(r.get("cpu_s", 0.0) for r in runs)
    return (samples / core_s if core_s > 0 else None), (samples / cpu_s if cpu_s > 0 else None)


def _reason_kind(row):
    r = row["reason"] or ""
    for k in ("diverged", "rejected", "raised", "refused", "non-finite"):
        if k in r:
            return k
    kinds = [k for k, tag in (("rms", "RMS"), ("max", "max |e_p|")) if tag in r]
    return "+".join(kinds) if kinds else "other"


def _save(fig, path):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    write_bytes_atomic(path, buf.getvalue())


def plot_errors(rows, columns, criteria, path):
    """Last-period RMS |e_p| / A against each drawn parameter, pass and fail marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [c for c in columns if any(r.get(c) is not None for r in rows)]
    nc = 4
    nr = max(1, math.ceil(len(cols) / nc))
    fig, axes = plt.subplots(nr, nc, figsize=(3.2 * nc, 2.4 * nr), squeeze=False)
    y = np.array([r["rms_fraction"] if r["rms_fraction"] is not None else np.nan for r in rows], dtype=float)
    ok = np.array([bool(r["passed"]) for r in rows])
    top = np.nanmax(y) * 2 if np.isfinite(y).any() else 1.0
    y_plot = np.where(np.isfinite(y), y, top)  # a run without an error is drawn at the top
    for ax, c in zip(axes.ravel(), cols):
        x = np.array([np.nan if r.get(c) is None else r[c] for r in rows], dtype=float)
        ax.scatter(x[ok], y_plot[ok], s=6, c="tab:green", label="pass")
        ax.scatter(x[~ok], y_plot[~ok], s=6, c="tab:red", label="fail")
        ax.axhline(criteria["pass_rms_fraction"], color="k", lw=0.8, ls="--")
        ax.set_yscale("log")
        ax.set_xlabel(c, fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(cols):]:
        ax.set_visible(False)
    axes[0, 0].set_ylabel("RMS |e_p| / A, last period", fontsize=8)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def plot_map(rows, px, py, path):
    """Pass/fail over the two most influential parameters."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.array([np.nan if r.get(px) is None else r[px] for r in rows], dtype=float)
    y = np.array([np.nan if r.get(py) is None else r[py] for r in rows], dtype=float)
    ok = np.array([bool(r["passed"]) for r in rows])
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.scatter(x[ok], y[ok], s=10, c="tab:green", label=f"pass ({ok.sum()})")
    ax.scatter(x[~ok], y[~ok], s=10, c="tab:red", marker="x", label=f"fail ({(~ok).sum()})")
    ax.set_xlabel(px)
    ax.set_ylabel(py)
    ax.legend(fontsize=8)
    ax.set_title("campaign: pass/fail over the two most influential parameters", fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def worst_cases(rows, columns, criteria, out, k=WORST):
    ranked = sorted(rows, key=lambda r: (-severity(r, criteria), r["id"]))[:k]
    res = []
    for r in ranked:
        d = {"id": r["id"], "model": r["model"], "passed": r["passed"], "reason": r["reason"],
             "rms_fraction": r["rms_fraction"], "max_fraction": r["max_fraction"], "max_abs_v": r["max_abs_v"]}
        d.update({c: r.get(c) for c in columns if r.get(c) is not None})
        d["rerun"] = f"piezoctl simulate --campaign-case {out} {r['id']}"
        res.append(d)
    return res


def build(p, rows, stats):
    """The summary document of the cases in *rows* (ids < N)."""
    crit = p.criteria
    cols = draws.parameter_columns(p.spec, p.cfg)
    passed = sum(1 for r in rows if r["passed"])
    runs = p.manifest["runs"]
    spcs, cpu_rate = _throughput(runs)
    kinds = {}
    for r in rows:
        if not r["passed"]:
            kinds[_reason_kind(r)] = kinds.get(_reason_kind(r), 0) + 1
    infl = influence(rows, cols, crit) if rows else []
    last = runs[-1] if runs else None
    doc = dict(
        cases=len(rows), requested=p.n, complete=len(rows) == p.n and not stats.interrupted,
        interrupted=bool(stats.interrupted), passed=passed, failed=len(rows) - passed,
        pass_rate=(passed / len(rows)) if rows else 0.0, min_pass_rate=p.spec.min_pass_rate,
        criterion=dict(crit, window="last reference period", of="the case's amplitude A",
                       also="no divergence, no rejected controller step"),
        failures=kinds, workers=last["workers"] if last else 0, engine=last["engine"] if last else None,
        samples_per_core_second=spcs, samples_per_cpu_second=cpu_rate,
        samples=sum(int(r["steps"]) for r in rows), runs=runs, seed=p.seed,
        config_hash=p.manifest["config_hash"], sampler=p.spec.sampler, periods=p.spec.periods,
        plant_substeps=int(p.cfg["campaign"]["substeps"]),
        influence=[dict(parameter=c, spearman_abs=v) for c, v in infl],
        worst=worst_cases(rows, cols, crit, p.rerun_dir or p.out))
    doc["verdict"] = "pass" if doc["pass_rate"] >= p.spec.min_pass_rate else "fail"
    return doc, infl, cols


def write(p, rows, stats, plots=True):
    doc, infl, cols = build(p, rows, stats)
    figs = {}
    if plots and rows:
        plot_errors(rows, cols, p.criteria, Path(p.out) / FIG_ERRORS)
        figs["errors"] = FIG_ERRORS
        if len(infl) >= 2:
            plot_map(rows, infl[0][0], infl[1][0], Path(p.out) / FIG_MAP)
            figs["pass_map"] = FIG_MAP
    doc["figures"] = figs
    write_json_atomic(Path(p.out) / "summary.json", doc)
    return doc
