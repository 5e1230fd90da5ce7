"""Benchmark: the Prandtl-Ishlinskii plant step of the campaign's case driver.

    python bench/campaign_plays.py [--config F] [--cases N] [--repeats R]

On a config's [campaign] box (default configs/actuator-150V-20khz.toml, its
campaign.substeps), the first N cases of a campaign of Prandtl-Ishlinskii plants only, run
in this process through the driver (native.run_batch) with the plant step "switched" (the
plays' switch times in the RK4 grid only on a sample where a play switches inside the ramp,
piezoctl/campaign/build.py _play_plant_files) and "emitted" (the symbolic plant_step emitted
whole, the switch times in every sample's grid); the baseline in the same command is the
first N cases of Duhem plants only. Samples per CPU second of each, R times in turn, and
whether the two play-model runs give the same rows.
"""
from __future__ import annotations

import argparse
import copy
import json
import tempfile
from pathlib import Path

import piezoctl
from piezoctl.campaign import build, draws, engine, native

from campaign import machine  # bench/campaign.py

ROOT = Path(__file__).resolve().parents[1]


def one_model_plan(cfg, share, n):
    """(config, plan of its first *n* cases) with every case of the plant model of *share*."""
    c = copy.deepcopy(cfg)
    c["campaign"].update({k: float(k == share) for k, _ in draws.SHARES})
    c = piezoctl.config.validate(c)
    M = piezoctl.build_model(c)
    return c, M, engine.plan(c, n, 0, Path(tempfile.mkdtemp(prefix="bench-plays-")), model=M)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "actuator-150V-20khz.toml"))
    ap.add_argument("--cases", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args(argv)
    cfg = piezoctl.load_config(a.config)
    print(json.dumps(machine()))
    _, _, pd = one_model_plan(cfg, "share_duhem", a.cases)
    cp, M, pp = one_model_plan(cfg, "share_prandtl_ishlinskii", a.cases)
    Mp = engine._plant_models(pp.spec, cp, M)["prandtl_ishlinskii"]
    runs = {"duhem (baseline)": (pd.builds[pd.rows[0]["model"]], pd)}
    for k in build.PLAY_PLANTS:
        runs[f"prandtl_ishlinskii {k}"] = (build.spec_for(cp, M, "prandtl_ishlinskii", Mp, play_plant=k), pp)
    for (spec, _), _p in runs.values():
        native.load(spec)
    rows = {}
    print(f"{a.config}: {a.cases} cases per run, campaign.substeps = {cfg['campaign']['substeps']}")
    for r in range(a.repeats):
        for name, ((spec, params), p) in runs.items():
            res, cpu = native.run_batch(spec, params, p.rows, p.criteria)
            rows[name] = res
            print(f"  {r} {name:34s} {sum(x['samples'] for x in res) / cpu:.3g} samples per CPU second")
    same = rows["prandtl_ishlinskii switched"] == rows["prandtl_ishlinskii emitted"]
    print(f"  switched and emitted rows equal: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
