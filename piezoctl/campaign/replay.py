"""One campaign case, re-run alone (``piezoctl simulate --campaign-case DIR ID``).

The case is drawn again from the campaign's config and seed (DIR/config.toml,
DIR/campaign.json) and run by the same compiled driver, this time with its trace
(t, y, e_p, the applied v and the measured y at every sample: native.TRACE). The row it computes is compared with
the table's value for value; OUT/campaign-case-ID/ gets case.json (the row, the
comparison) and trace.png.
"""
from __future__ import annotations

import io
import math
from pathlib import Path

from piezoctl.config import ConfigError, load_config
from piezoctl.jsonio import write_bytes_atomic, write_json_atomic

from . import engine, native, table


def _same(a, b):
    """Value-for-value equality of two table rows (NaN equals NaN)."""
    if set(a) != set(b):
        return False
    for k in a:
        x, y = a[k], b[k]
        if isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y):
            continue
        if x != y:
            return False
    return True


def _plot(tr, row, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    a1.plot(tr[:, 0], tr[:, 2], lw=0.6)
    a1.set_ylabel("e_p = y_d - y (µm)")
    a1.set_title(f"campaign case {row['id']} ({row['model']}): "
                 f"{'pass' if row['passed'] else 'fail'}", fontsize=9)
    a2.plot(tr[:, 0], tr[:, 3], lw=0.6)
    a2.set_ylabel("applied v (V)")
    a2.set_xlabel("t (s)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    write_bytes_atomic(path, buf.getvalue())


def rerun(d: Path, case_id: int, out: Path) -> int:
    man = table.read_manifest(d) if Path(d).is_dir() else None
    if man is None or not (Path(d) / table.CONFIG).exists():
        raise ConfigError("--campaign-case", f"{d}: no campaign there ({table.MANIFEST} and {table.CONFIG} missing)")
    if not 0 <= case_id < man["n"]:
        raise ConfigError("--campaign-case", f"ID must be in [0, {man['n'] - 1}], got {case_id}")
    cfg = load_config(Path(d) / table.CONFIG)
    p = engine.plan(cfg, man["n"], man["seed"], d)
    row = p.rows[case_id]
    spec, params = p.builds[row["model"]]
    got, tr = native.run_case(spec, params, row, p.criteria, trace=True)
    got = table.as_stored(got, p.schema)  # the columns of the other plant models' parameters too
    stored = p.done.get(case_id)
    match = None if stored is None else _same(got, stored)
    dest = Path(out) / f"campaign-case-{case_id}"
    dest.mkdir(parents=True, exist_ok=True)
    write_json_atomic(dest / "case.json", dict(row=got, table_row_matches=match, campaign=str(d)))
    if tr is not None and len(tr):
        _plot(tr, got, dest / "trace.png")
    where = "not in the table yet" if match is None else ("matches the table" if match else "DIFFERS from the table")
    print(f"piezoctl simulate: campaign case {case_id}: {'pass' if got['passed'] else 'FAIL'}"
          f"{': ' + got['reason'] if got['reason'] else ''}; {where}; {dest}", flush=True)
    return 0 if got["passed"] and match is not False else 1
