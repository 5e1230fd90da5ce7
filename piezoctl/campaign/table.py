"""The campaign's out directory: the streamed case table, the manifest, the consolidated
table.

    DIR/campaign.json   manifest: config hash, seed, sampler, draw dimensions, the runs
                        that computed cases (samples, wall time, workers)
    DIR/config.toml     the campaign's config (a case re-run reads it)
    DIR/parts/*.parquet the results as they finish, one file per flush, each written
                        atomically (a file is complete or absent, whatever stops the run)
    DIR/cases.parquet   the table sorted by case id, rewritten at the end of every run

Parquet through pyarrow: a typed, columnar table that pandas, polars and DuckDB read;
the per-period error lists are list<double> columns.
"""
from __future__ import annotations

import io
import json
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from piezoctl.jsonio import write_bytes_atomic, write_json_atomic

MANIFEST, PARTS, TABLE, CONFIG = "campaign.json", "parts", "cases.parquet", "config.toml"
#: the manifest's layout version, and of the cases' random streams (a different one is a
#: mismatch, not a resume: 2 draws the noise and jitter in the driver, campaign_noise.h)
FORMAT = 2


def schema(param_columns) -> pa.Schema:
    """The table's columns: id, model, the drawn values, the results."""
    f64, i64 = pa.float64(), pa.int64()
    fields = [("id", i64), ("model", pa.string())] + [(c, f64) for c in param_columns]
    fields += [("passed", pa.bool_()), ("reason", pa.string()), ("rms_fraction", f64), ("max_fraction", f64),
               ("rms_e", pa.list_(f64)), ("max_abs_e", pa.list_(f64)), ("max_abs_v", f64), ("steps", i64),
               ("samples", i64), ("projection_samples", i64), ("saturated_samples", i64), ("rejections", i64),
               ("diverged", pa.bool_()), ("t_diverged", f64)]
    return pa.schema(fields)


def read_manifest(out: Path):
    p = Path(out) / MANIFEST
    return json.loads(p.read_text(encoding="utf-8")) if p.exists() else None


def write_manifest(out: Path, doc) -> None:
    write_json_atomic(Path(out) / MANIFEST, doc)


def read_done(out: Path, sch: pa.Schema) -> dict:
    """{case id: row} of every part already written (first occurrence of an id wins)."""
    d = Path(out) / PARTS
    rows = {}
    if not d.is_dir():
        return rows
    for p in sorted(d.glob("part-*.parquet")):
        for r in pq.read_table(p, schema=sch).to_pylist():
            rows.setdefault(r["id"], r)
    return rows


def as_stored(row, sch: pa.Schema) -> dict:
    """*row* as the table stores it: every column of *sch* (None where the case has no such
    parameter: another plant model's), each in the column's type."""
    return pa.Table.from_pylist([row], schema=sch).to_pylist()[0]


class PartWriter:
    """Buffers finished rows and writes them as part files: every *rows* rows or *seconds*
    seconds, and on close (a normal end or an interrupt)."""

    def __init__(self, out: Path, sch: pa.Schema, run: int, rows=64, seconds=5.0):
        self.dir = Path(out) / PARTS
        self.dir.mkdir(parents=True, exist_ok=True)
        self.sch, self.run, self.max_rows, self.max_s = sch, run, rows, seconds
        self.buf, self.seq, self.t = [], 0, time.monotonic()

    def add(self, rows) -> None:
        self.buf += rows
        if len(self.buf) >= self.max_rows or time.monotonic() - self.t >= self.max_s:
            self.flush()

    def flush(self) -> None:
        if self.buf:
            write_bytes_atomic(self.dir / f"part-{self.run:04d}-{self.seq:06d}.parquet",
                               _parquet_bytes(pa.Table.from_pylist(self.buf, schema=self.sch)))
            self.seq += 1
        self.buf, self.t = [], time.monotonic()


def _parquet_bytes(table) -> bytes:
    sink = io.BytesIO()
    pq.write_table(table, sink)
    return sink.getvalue()


def write_table(out: Path, rows, sch: pa.Schema) -> Path:
    """DIR/cases.parquet: *rows* sorted by id, atomically."""
    rows = sorted(rows, key=lambda r: r["id"])
    return write_bytes_atomic(Path(out) / TABLE, _parquet_bytes(pa.Table.from_pylist(rows, schema=sch)))


def read_table(out: Path):
    """The consolidated table as a list of row dicts."""
    return pq.read_table(Path(out) / TABLE).to_pylist()


def fresh(out: Path) -> bool:
    """True if DIR has no campaign yet (a new one may be started there)."""
    out = Path(out)
    return not (out / MANIFEST).exists() and not (out / PARTS).exists()


def ensure_dir(out: Path) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return out

