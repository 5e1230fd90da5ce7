"""Handlers of `piezoctl check-gains`, `piezoctl stability`, `piezoctl tune`.

Each loads and validates the config first (a ConfigError propagates to
piezoctl.cli: one line, exit 2, nothing written).
"""
from __future__ import annotations

import json
import sys

from piezoctl.config import ConfigError, copy_config, dump_toml, load_config, loads_config, validate
from piezoctl.jsonio import to_jsonable, write_text_atomic

from . import gains, linear, sampled, tune

EXIT_OK, EXIT_FAIL = 0, 1


def _json(obj):
    def fix(o):
        if isinstance(o, complex):
            return [o.real, o.imag]
        if isinstance(o, dict):
            return {k: fix(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [fix(v) for v in o]
        return o
    return json.dumps(to_jsonable(fix(obj)), indent=2, allow_nan=False)


def cmd_check_gains(args):
    cfg = load_config(args.config)
    rep = gains.check_gains(cfg)
    if args.json:
        keys = ("name", "expression", "value", "margin", "holds", "kind")
        print(_json(dict(feasible=rep["feasible"], conditions=[{k: c[k] for k in keys} for c in rep["conditions"]],
                         bounds=rep["bounds"], box=rep["box"])))
    else:
        print(gains.format_table(rep))
    return EXIT_OK if rep["feasible"] else EXIT_FAIL


def stability_report(cfg):
    ct = linear.ct_analysis(cfg)
    sd = sampled.sampled_analysis(cfg)
    return dict(note=linear.DISCLAIMER, continuous=ct, sampled=sd, max_stable_Ts=sd["max_stable_Ts"],
                configured_Ts=sd["configured_Ts"], configured_stable=sd["configured_stable"])


def _fmt(x, f="%.4g"):
    return "none" if x is None else f % x


def format_stability(r):
    ct, sd = r["continuous"], r["sampled"]
    L = ["NOTE: " + r["note"] + ".", "", "continuous time (oracle tau_pd', frozen adaptive parameters):"]
    for br, b in ct["branches"].items():
        if b:
            L.append(f"  branch v' {'>' if br == 'up' else '<'} 0: spectral abscissa {b['spectral_abscissa']:.4g} 1/s "
                     f"(worst at t={b['worst_at']['t']:.3g}, {b['worst_at']['frozen']}, "
                     f"just after reversal: {b['worst_at']['just_after_reversal']}), min damping {b['min_damping']:.3g}, "
                     f"fastest pole {b['fastest_pole']:.4g} rad/s")
    m = ct["margins_nominal"]
    L.append(f"  margins at the actuator input (nominal, on-branch): gain {_fmt(m['gain_margin'])} "
             f"(none = infinite), phase {_fmt(m['phase_margin_deg'])} deg at {_fmt(m['w_phase_crossover'])} rad/s")
    L += ["", f"sampled data (discrete controller_step + plant under ZOH ramp), Ts search "
              f"[{sd['search_interval'][0]:g}, {sd['search_interval'][1]:g}] s:"]
    L.append("  Ts [s]        rho (worst)   rho (nominal)")
    for s in sd["scan"]:
        L.append(f"  {s['Ts']:<12.4g}  {s['rho']:<12.6g}  {s['rho_nominal']:.6g}")
    L.append(f"  largest stable Ts (worst over vertices): {_fmt(sd['max_stable_Ts'])} s; "
             f"nominal parameters: {_fmt(sd['max_stable_Ts_nominal'])} s")
    L.append(f"  configured Ts = {sd['configured_Ts']:g} s: spectral radius {sd['configured_rho']:.6g} -> "
             f"{'stable' if sd['configured_stable'] else 'UNSTABLE'}")
    for key, what in (("margins", "nominal frozen set"), ("margins_worst", "worst over every frozen set, on the branch"),
                      ("post_reversal", "just after a reversal (not in the worst case)")):
        m = sd.get(key)
        if m:
            L.append(f"  margins at the actuator input, {what}: gain up {_fmt(m['gain_margin'])} (none = infinite), "
                     f"gain down {_fmt(m['gain_margin_lower'])} (none = no lower limit), "
                     f"phase {_fmt(m['phase_margin_deg'])} deg" + ("" if m["stable"] else
                                                                 f"; {len(m['unstable'])}+ frozen loops UNSTABLE"))
    return "\n".join(L)


def cmd_stability(args):
    cfg = load_config(args.config)
    gains.uncertainty_box(cfg)  # undefined bounds -> ConfigError before any work
    linear.require_frozen_loop_plant(cfg)
    r = stability_report(cfg)
    print(_json(r) if args.json else format_stability(r))
    if r["max_stable_Ts"] is None:
        return EXIT_FAIL
    return EXIT_OK if r["configured_stable"] else EXIT_FAIL


def cmd_tune(args):
    cfg = load_config(args.config)
    gains.uncertainty_box(cfg)
    rate = args.sample_rate
    if rate is not None:  # the rate must give a sample period this config accepts
        linear.require_frozen_loop_plant(cfg)  # the sampled-data margins are its objectives
        at_rate = copy_config(cfg)
        at_rate["target"]["sample_period"] = 1.0 / rate
        try:
            validate(at_rate)
        except ConfigError as e:
            raise ConfigError("--sample-rate", f"1/{rate:g} Hz as {e}") from None
    new, rep = tune.tune(cfg, rate)
    if not rep["ok"]:
        print("piezoctl tune: no gains found; conflicting constraints: " + "; ".join(rep["conflict"]), file=sys.stderr)
        return EXIT_FAIL
    text = dump_toml(new)
    try:  # the written file must load: validate through the same path
        loads_config(text)
    except ConfigError as e:
        print(f"piezoctl tune: no gains found within the config's ranges: {e}", file=sys.stderr)
        return EXIT_FAIL
    write_text_atomic(args.out, text)
    print(f"wrote {args.out}: " + ", ".join(f"{k} = {v:.6g}" for k, v in rep["gains"].items()))
    return EXIT_OK
