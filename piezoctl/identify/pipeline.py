"""Record -> identified model -> validation -> config: what ``identify fit`` computes.

Steps (docs/identification.md):

1. segment the record (``record.segment``); the step ring is left out for
   SETTLE_TAUS time constants 1/(zeta*omega_n) of the assumed mode;
2. fit the whole record (every kept sample), then the leave-one-loop-out refits;
3. validation: refit on the first loops only (``fit.split``), predict from rest over
   the whole record, score the last loops; the linear fit (gain + offset) on the same
   samples is the baseline;
4. the other plant models' fits to the same record (``other_fits``: Bouc-Wen and
   Prandtl-Ishlinskii, whichever ``--model`` is not), for their keys in the config: the
   campaign's plants of those models;
5. the config (``to_config``), with gains from the continuous-time tuner over the
   identified boxes.
"""
from __future__ import annotations

import math
import sys
import time

import numpy as np

from piezoctl.config import copy_config, validate

from . import fit, models, record, to_config

SETTLE_TAUS = 5.0


def settle_time(f_n, zeta):
    """How long after a step the fit ignores: SETTLE_TAUS/(zeta*omega_n)."""
    return SETTLE_TAUS / (zeta * 2 * math.pi * f_n)


def _per_loop(y_model, rec, seg):
    return [dict(t0=float(rec.t[a]), t1=float(rec.t[b - 1]),
                 **fit.errors(y_model, rec.y, _window(rec.n, a, b) & seg.keep)) for a, b in seg.loops]


def _window(n, a, b):
    w = np.zeros(n, bool)
    w[a:b] = True
    return w


def _spec(model, rec):
    spec = models.SPECS[model]()
    if getattr(spec, "linear", False):
        spec.r_max = models.pi_r_max(rec)
    return spec


def other_fits(rec, model, seg):
    """{plant model: its whole-record fit} for the plant-only models of the config
    (to_config.OTHER_PLANT_MODELS) other than *model*: each on the same record and samples
    as the main fit, so the config's keys of every model describe this actuator."""
    out = {}
    for m in to_config.OTHER_PLANT_MODELS:
        if m == model:
            continue
        spec = _spec(m, rec)
        f = fit.fit_model(spec, rec, seg.mask(spec.remanent))
        out[m] = dict(params=f.as_dict(), r_max=getattr(spec, "r_max", None), fit_rms_um=f.rms)
    return out


def identify(rec, model, f_n, zeta):
    """Everything ``identify fit`` reports, as a dict (arrays included for the plots)."""
    seg = record.segment(rec, settle_time(f_n, zeta))
    spec = _spec(model, rec)
    sim = models.simulator(spec, rec.n)
    t0 = time.perf_counter()
    keep = seg.mask(spec.remanent)
    whole = fit.fit_model(spec, rec, keep, sim=sim)
    fit_seconds = time.perf_counter() - t0
    sd, loo = fit.leave_one_loop_out(spec, rec, seg, whole, keep, sim=sim)
    fit_mask, val = fit.split(seg, keep)
    part = fit.fit_model(spec, rec, fit_mask, x0=whole.x, sim=sim)
    y_val, _ = sim(part.x, rec.v, jac=False)
    y_whole, _ = sim(whole.x, rec.v, jac=False)
    # the baseline has no remanent state: it fits the first loops without the rest period
    gain, offset = fit.linear_fit(rec, fit.split(seg, seg.keep)[0])
    y_lin = gain * rec.v + offset
    e_model, e_lin = fit.errors(y_val, rec.y, val), fit.errors(y_lin, rec.y, val)
    names = whole.names
    sd_d = dict(zip(names, map(float, sd)))
    if getattr(spec, "linear", False):  # the jackknife sd of the summed weights (to_config.band_gain)
        sums = loo[:, :-1].sum(axis=1)
        sd_d["sum_w"] = float(np.sqrt((len(sums) - 1) / len(sums) * np.sum((sums - sums.mean()) ** 2)))
    return dict(
        model=model, names=names, record=rec, segments=seg, resonance_hz=f_n, damping=zeta,
        params=whole.as_dict(), se=dict(zip(names, map(float, whole.se))),
        sd_loo=sd_d, loo=loo.tolist(), r_max=getattr(spec, "r_max", None), remanent=spec.remanent, fit_rms_um=whole.rms,
        nfev=whole.nfev, success=whole.success, fit_seconds=fit_seconds,
        validation=dict(model=e_model, linear=e_lin, ratio=e_lin["rms_um"] / e_model["rms_um"],
                        split_t=float(rec.t[np.argmax(val)]), params=part.as_dict(),
                        linear_gain=gain, linear_offset=offset),
        whole_record=fit.errors(y_whole, rec.y, seg.keep), per_loop=_per_loop(y_whole, rec, seg),
        not_identified=_not_identified(whole, rec), others=other_fits(rec, model, seg),
        y_val=y_val, y_whole=y_whole, y_lin=y_lin, val_mask=val)


def _not_identified(f, rec):
    """Parameters the record cannot determine (the fit leaves them at a bound's side)."""
    p = f.as_dict()
    vmax = float(np.max(np.abs(rec.v)))
    out = {}
    if "v_s" in p and p["v_s"] >= vmax:
        out["v_s"] = (f"the record never leaves |v| <= {vmax:g} V, so any v_s >= {vmax:g} fits the same; "
                      f"the config uses {models.V_S_MAX:g} x {vmax:g} = {models.V_S_MAX * vmax:g} V")
    return out


def build_config(result):
    """The complete config of an identified model, gains from the continuous tuner."""
    from piezoctl.verify import tune
    p = dict(result["params"])
    vmax = float(np.max(np.abs(result["record"].v)))
    if "v_s" in result["not_identified"]:
        p["v_s"] = models.V_S_MAX * vmax
    rec, seg = result["record"], result["segments"]
    period = float(np.mean([rec.t[b] - rec.t[a] for a, b in seg.loops]))
    cfg = to_config.config_for(result["model"], p, result["se"], result["sd_loo"], result["resonance_hz"],
                               result["damping"], vmax, float(np.ptp(rec.y[seg.keep])), period,
                               r_max=result["r_max"], others=result["others"])
    # the gain conditions see the controller side only, so a Prandtl-Ishlinskii plant is
    # tuned on its nominal Duhem keys (the keys the controller reads)
    nominal = copy_config(cfg)
    if cfg["hysteresis"]["model"] == "prandtl_ishlinskii":
        nominal["hysteresis"]["model"] = "piezo"
    tuned, rep = tune.tune(nominal)
    tuned["hysteresis"]["model"] = cfg["hysteresis"]["model"]
    result["tune_ok"] = bool(rep.get("ok", rep.get("solver_success", False)))
    return validate(tuned) if result["tune_ok"] else cfg


def _pm(result, k):
    return (f"{result['params'][k]:.6g} (se {result['se'][k]:.2g}, sd_LOO {result['sd_loo'][k]:.2g})")


def header(result, argv):
    """The config's comment header: what was identified, assumed, and measured."""
    v, m = result["validation"], result["model"]
    ident = ", ".join(f"{k} = {_pm(result, k)}" for k in result["names"] if k not in result["not_identified"])
    if result.get("r_max"):
        ident += f"; play thresholds r_i = {result['r_max']:.6g} V * i/{len(result['names']) - 1} (fixed)"
    lines = [
        f"piezoctl identify fit: model {m} identified from {result['record'].path}",
        "command: piezoctl " + " ".join(argv),
        "data: measured record, Appl. Phys. Lett. 2023, doi:10.1063/5.0146134 (data/README.md)",
        "units V, um; normalization c = 1 (tau_pr in um), k = 1000 by convention (only m/k, b/k enter (18)); "
        "the gain conditions hold pure constants, so their verdict depends on this c",
        f"IDENTIFIED: {ident}",
        "  tau0 (Duhem) or -h0 (Bouc-Wen) -> initial.tau_pr (the remanent state at rest), offset -> "
        "measurement.offset_y",
    ]
    lines += [f"NOT IDENTIFIABLE: {k}: {why}" for k, why in result["not_identified"].items()]
    lines += _other_lines(result)
    lines += [
        f"ASSUMED: resonance {result['resonance_hz']:.4g} Hz, damping ratio {result['damping']:.3g} "
        f"({result.get('dynamics_source', 'assumed')}): boxes "
        f"omega_n x/ {to_config.OMEGA_FACTOR:g}, zeta x/ {to_config.ZETA_FACTOR:g} (theta_p bounds [0..1])",
        f"  target.dv_max = {to_config.DV_MAX_ASSUMED:g} V/s: a typical 150 V piezo amplifier datasheet "
        "(about 200 mA peak into 1 uF), not measured; v_min/v_max = -150/150 V",
        f"BOXES: x +- max(3 sd_LOO, 3 se, {100 * to_config.REL_BOX:g} % of x) for identified x",
        f"VALIDATION (fit before t = {v['split_t']:.4g} s, scored after, predicted from rest): "
        f"RMS {v['model']['rms_um']:.4g} um = {v['model']['rms_pct']:.3g} % of span, "
        f"max {v['model']['max_um']:.4g} um = {v['model']['max_pct']:.3g} %; "
        f"linear RMS {v['linear']['rms_pct']:.3g} % ({v['ratio']:.3g}x the model's)",
        ("GAINS: piezoctl tune without a sample rate (C1-C4, 10 % margin over the boxes); not checked "
         "for sampled-data stability: run piezoctl tune --sample-rate HZ" if result.get("tune_ok") else
         "GAINS: the embedded default's: the continuous tuner found none over these boxes"),
    ]
    return "".join(f"# {ln}\n" for ln in lines)


def _other_lines(result):
    """The header's account of the other plant models' keys."""
    if not result.get("others"):
        return []
    keys = {"bouc_wen": "hysteresis.bw_*", "prandtl_ishlinskii": "hysteresis.pi_*"}
    fits = "; ".join(f"{keys[m]} from the {m} fit (whole-record RMS {o['fit_rms_um']:.4g} um)"
                     for m, o in result["others"].items())
    return [f"OTHER MODELS: {fits}: fits to the same record and samples, the plants of the campaign's cases "
            "of those models"]


def config_text(result, args):
    from piezoctl.config import dump_toml
    cfg = build_config(result)
    result["config"] = cfg
    return header(result, getattr(args, "argv", None) or sys.argv[1:]) + "\n" + dump_toml(cfg)


def predict(cfg, v):
    """The config's model displacement over a voltage record, from rest (quasi-static)."""
    spec, x = to_config.model_from_config(cfg)
    y, _ = models.simulator(spec, len(v))(x, np.asarray(v, float), jac=False)
    return y
