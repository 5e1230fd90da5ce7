"""The compensated sampled loop against its sampled baseline, on each fitted hysteresis plant.

    python bench/other_plants.py [--config F ...] [--out DIR]

For every config (default: the four shipped sampled configs) and every plant model
(the config's own, "bouc_wen", "prandtl_ishlinskii"), the config is run unchanged except for
``hysteresis.model``: the controller, its gains, rate, sensor and window stay those of the
config, and the plant's bw_*/pi_* keys are the fits of those models to the same loop (the
paper's Duhem loop for the paper configs, the measured record for the actuator's; written
by ``piezoctl identify fit``). Each row is ``piezoctl simulate --loop sampled`` in-process
(``piezoctl.sim.cli.run``): the compensated loop and the sampled baseline v = tau_pd/a, the
same window ``periods[-1]``, every sample, and the baseline's own frozen-loop margins, which
decide whether the comparison is valid.

Prints one row per (config, model) and writes ``other_plants.json`` into --out (atomically).
Not a timing bench: the figures are errors, exact for the given seeds.
"""
import argparse
import json
import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
CONFIGS = [os.path.join(HERE, "..", "configs", f) for f in
           ("paper-10khz.toml", "paper-20khz.toml", "actuator-150V-10khz.toml", "actuator-150V-20khz.toml")]
MODELS = ("piezo", "bouc_wen", "prandtl_ishlinskii")
#: the goal on a plant of another model: compensated RMS at most this fraction of the baseline's
GOAL_RATIO = 0.5


def row(cfg_path, model):
    """One (config, plant model) run: the figures of metrics.json that the comparison needs."""
    from piezoctl.config import copy_config, load_config, validate
    from piezoctl.sim import cli
    cfg = copy_config(load_config(cfg_path))
    cfg["hysteresis"]["model"] = model
    validate(cfg)
    with tempfile.TemporaryDirectory() as out:
        rc, m = cli.run(cfg, out, loop="sampled", progress=None)
    comp, base = m["compensated"]["periods"][-1], m["baseline"]["periods"][-1]
    bm = m.get("baseline_margins") or {}
    return dict(config=os.path.basename(cfg_path), model=model, rc=rc, window=[comp["t0"], comp["t1"]],
                amplitude=cfg["reference"]["amplitude"],
                rms=comp["rms_e"], max=comp["max_abs_e"], base_rms=base["rms_e"], base_max=base["max_abs_e"],
                ratio=comp["rms_e"] / base["rms_e"], max_ratio=comp["max_abs_e"] / base["max_abs_e"],
                baseline_rho=bm.get("rho_max"), comparison=m.get("comparison", "void"),
                scaled_gain=m["compensated"].get("tau_hat_scaled_gain"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", action="append", help="config TOML (repeatable; default: the shipped sampled configs)")
    ap.add_argument("--model", action="append", choices=MODELS, help="plant model (repeatable; default: all)")
    ap.add_argument("--out", default="bench-out", help="directory for other_plants.json")
    args = ap.parse_args(argv)
    rows = []
    print(f"{'config':28s} {'plant':18s} {'RMS e_p %A':>10s} {'max %A':>8s} {'base RMS %A':>11s} "
          f"{'ratio':>7s} {'max ratio':>9s} {'base rho':>9s}  comparison")
    for path in args.config or CONFIGS:
        for model in args.model or MODELS:
            r = row(path, model)
            rows.append(r)
            A = r["amplitude"] / 100
            rho = "-" if r["baseline_rho"] is None else f"{r['baseline_rho']:.5f}"
            print(f"{r['config']:28s} {model:18s} {r['rms'] / A:10.3f} {r['max'] / A:8.3f} {r['base_rms'] / A:11.3f} "
                  f"{r['ratio']:7.3f} {r['max_ratio']:9.3f} {rho:>9s}  {r['comparison']}"
                  + ("" if model == "piezo" or r["ratio"] <= GOAL_RATIO else f"  (ratio > {GOAL_RATIO})"),
                  flush=True)
    os.makedirs(args.out, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=args.out, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(rows, f, indent=1)
    os.replace(tmp, os.path.join(args.out, "other_plants.json"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
