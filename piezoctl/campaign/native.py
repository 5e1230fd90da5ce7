"""Run campaign cases in the compiled driver (driver.c) through ctypes.

This is the worker side: it imports numpy and ctypes only (no CasADi), compiles the
library from its :class:`~piezoctl.campaign.build.BuildSpec` once per machine and
process, and turns a case row into a result row. The per-sample loop is C, the noise
and jitter draws included (campaign_noise.h, from the case's key: draws.noise_key);
Python runs once per case (the metrics of the periods) and once per chunk of a trace.
"""
from __future__ import annotations

import ctypes
import math
import time

import numpy as np

from .draws import SENSOR, noise_key

_P = ctypes.POINTER
_D = _P(ctypes.c_double)


class Case(ctypes.Structure):
    _fields_ = [("n_steps", ctypes.c_long), ("Ts", ctypes.c_double), ("amplitude", ctypes.c_double),
                ("frequency_hz", ctypes.c_double), ("y_limit", ctypes.c_double), ("sensor", _D),
                ("p_plant", _D), ("x_plant0", _D), ("noise_key", _P(ctypes.c_uint64)), ("jitter", ctypes.c_double),
                ("n_periods", ctypes.c_long),
                ("period_start", _P(ctypes.c_long)), ("trace", _D)]


class CaseResult(ctypes.Structure):
    _fields_ = [("steps", ctypes.c_long), ("rejections", ctypes.c_long), ("first_rejection", ctypes.c_long),
                ("projection_samples", ctypes.c_long), ("saturated_samples", ctypes.c_long),
                ("diverged", ctypes.c_long), ("t_diverged", ctypes.c_double), ("max_abs_v", ctypes.c_double),
                ("sum_sq", _D), ("max_abs_e", _D)]


_LIBS: dict = {}
#: samples per call into the driver: bounds a case's trace array to a few MB whatever its
#: length; one Python call per chunk, none per sample
CHUNK = 1 << 18
#: the trace's columns, per sample
TRACE = ("t", "y", "e_p", "v", "y_m")


def load(spec):
    """The driver's (begin, advance) for *spec* (built here if this machine has no build)."""
    fns = _LIBS.get(spec.key)
    if fns is None:
        from .build import library

        lib = ctypes.CDLL(str(library(spec)))
        sizes = {}
        for name in ("campaign_case_size", "campaign_result_size", "campaign_params_size", "campaign_state_size"):
            f = getattr(lib, name)
            f.restype, f.argtypes = ctypes.c_int, []
            sizes[name] = f()
        for name, want in (("campaign_case_size", ctypes.sizeof(Case)),
                           ("campaign_result_size", ctypes.sizeof(CaseResult))):
            if sizes[name] != want:
                raise RuntimeError(f"{name}: {sizes[name]} bytes in C, {want} in the ctypes mirror")
        begin, advance = lib.campaign_begin, lib.campaign_advance
        begin.restype = ctypes.c_int
        begin.argtypes = [ctypes.c_void_p, _P(Case), ctypes.c_void_p, _P(CaseResult)]
        advance.restype = ctypes.c_long
        advance.argtypes = [ctypes.c_void_p, _P(Case), ctypes.c_void_p, _P(CaseResult), ctypes.c_long]
        fns = _LIBS[spec.key] = (begin, advance, sizes["campaign_params_size"], sizes["campaign_state_size"])
    return fns


def draws(spec, key, jitter, n):
    """(w, u): the first *n* samples' draws of the stream of *key*, as the driver's loop draws
    them: w (n, CAMPAIGN_IO_NW) the sensor's standard normals, u (n,) the jitter uniforms
    in [0, 1) (zeros when *jitter* is 0: none are drawn)."""
    from .build import library

    lib = ctypes.CDLL(str(library(spec)))
    f, nw = lib.campaign_draws, lib.campaign_noise_channels()
    f.restype = None
    f.argtypes = [_P(ctypes.c_uint64), ctypes.c_double, ctypes.c_long, _D, _D]
    key, w, u = np.ascontiguousarray(key, dtype=np.uint64), np.zeros(nw * n), np.zeros(n)
    f(_arr(key, ctypes.c_uint64), float(jitter), int(n), _arr(w), _arr(u))
    return w.reshape(n, nw), u


def noise_internals(spec, key, n):
    """(the generator's first *n* words from *key*, the ziggurat's table (k, w, f)), for the
    tests of campaign_noise.h against the published algorithms."""
    from .build import library

    lib = ctypes.CDLL(str(library(spec)))
    U = _P(ctypes.c_uint64)
    lib.campaign_noise_words.restype = lib.campaign_noise_table.restype = None
    lib.campaign_noise_words.argtypes = [U, ctypes.c_long, U]
    lib.campaign_noise_table.argtypes = [U, _D, _D]
    key, words = np.ascontiguousarray(key, dtype=np.uint64), np.zeros(n, dtype=np.uint64)
    lib.campaign_noise_words(_arr(key, ctypes.c_uint64), int(n), _arr(words, ctypes.c_uint64))
    k, w, f = np.zeros(256, dtype=np.uint64), np.zeros(256), np.zeros(256)
    lib.campaign_noise_table(_arr(k, ctypes.c_uint64), _arr(w), _arr(f))
    return words, (k, w, f)


def period_starts(frequency_hz, Ts, periods):
    """First sample of each reference period (k Ts >= j / f), and the end of the last."""
    return [int(math.ceil(j / (frequency_hz * Ts) - 1e-9)) for j in range(periods + 1)]


def _arr(a, ct=ctypes.c_double):
    return a.ctypes.data_as(_P(ct))


def simulate_case(spec, params, row, trace=False):
    """Run one case row; returns (driver record dict, trace (TRACE: t, y, e_p, v, y_m) per
    sample or None).

    The noise and jitter come from the case's own stream (draws.noise_key), drawn by the
    driver in sample order, so they do not depend on CHUNK."""
    begin, advance, params_size, state_size = load(spec)
    if len(params) != params_size:
        raise RuntimeError(f"params: {len(params)} bytes, the library's struct has {params_size}")
    starts = np.asarray(row["period_start"], dtype=np.int_)
    n, n_per = int(starts[-1]), len(starts) - 1
    keep = [np.asarray(row[k], dtype=float) for k in ("p_plant", "x_plant0")] + \
        [np.array([row[s] for s in SENSOR], dtype=float), noise_key(row["seed"], row["id"])]
    sum_sq, max_e = np.zeros(n_per), np.zeros(n_per)
    c = Case(n, row["Ts"], row["amplitude"], row["frequency_hz"], row["y_limit"], _arr(keep[2]), _arr(keep[0]),
             _arr(keep[1]), _arr(keep[3], ctypes.c_uint64), float(row["jitter"]), n_per,
             _arr(starts, ctypes.c_long), None)
    r = CaseResult()
    r.sum_sq, r.max_abs_e = _arr(sum_sq), _arr(max_e)
    pbuf = ctypes.create_string_buffer(bytes(params), len(params))
    state = ctypes.create_string_buffer(state_size)
    st = begin(state, ctypes.byref(c), pbuf, ctypes.byref(r))
    traces, done = [], 0
    nt = len(TRACE)
    while st == 0 and done < n:
        m = min(CHUNK, n - done) if trace else n - done
        tr = np.zeros(nt * m) if trace else None
        c.trace = _arr(tr) if tr is not None else None
        k = advance(state, ctypes.byref(c), pbuf, ctypes.byref(r), m)
        if trace:
            traces.append(tr[:nt * k])
        done += k
        if k < m:
            break
    counts = np.diff(starts)
    rec = dict(status=int(st), steps=int(r.steps), rejections=int(r.rejections),
               first_rejection=int(r.first_rejection), projection_samples=int(r.projection_samples),
               saturated_samples=int(r.saturated_samples), diverged=bool(r.diverged),
               t_diverged=float(r.t_diverged) if r.diverged else None, max_abs_v=float(r.max_abs_v),
               rms_e=[float(x) for x in np.sqrt(sum_sq / counts)], max_abs_e=[float(x) for x in max_e])
    return rec, (np.concatenate(traces).reshape(-1, nt) if trace and traces else None)


def verdict(row, rec, criteria):
    """(passed, reason) of a case against the campaign's criteria (fractions of A)."""
    A = row["amplitude"]
    if rec["status"] != 0:
        return False, f"controller init refused the parameters (status {rec['status']})"
    if rec["diverged"]:
        return False, f"diverged at t = {rec['t_diverged']:.6g} s"
    if rec["rejections"]:
        return False, f"{rec['rejections']} controller steps rejected (first status {rec['first_rejection']})"
    rms, mx = rec["rms_e"][-1] / A, rec["max_abs_e"][-1] / A
    if not (math.isfinite(rms) and math.isfinite(mx)):
        return False, "non-finite error"
    bad = []
    if rms > criteria["pass_rms_fraction"]:
        bad.append(f"last-period RMS |e_p| = {rms:.4g} A > {criteria['pass_rms_fraction']:g} A")
    if mx > criteria["pass_max_fraction"]:
        bad.append(f"last-period max |e_p| = {mx:.4g} A > {criteria['pass_max_fraction']:g} A")
    return (not bad), "; ".join(bad)


def table_row(row, rec, criteria):
    """The table row of a case: its drawn values and the driver's record, judged."""
    out = {k: v for k, v in row.items() if k not in _PREPARED}
    ok, why = verdict(row, rec, criteria)
    A = row["amplitude"]
    complete = rec["status"] == 0 and rec["steps"] == row["period_start"][-1] and rec["rms_e"]
    last = (rec["rms_e"][-1] / A, rec["max_abs_e"][-1] / A) if complete else (None, None)
    out.update(passed=ok, reason=why, rms_fraction=last[0], max_fraction=last[1], rms_e=rec["rms_e"],
               max_abs_e=rec["max_abs_e"], max_abs_v=rec["max_abs_v"], steps=rec["steps"],
               samples=int(row["period_start"][-1]), projection_samples=rec["projection_samples"],
               saturated_samples=rec["saturated_samples"], rejections=rec["rejections"],
               diverged=rec["diverged"], t_diverged=rec["t_diverged"])
    return out


#: keys of a prepared row that are inputs of the run, not columns of the table
_PREPARED = ("p_plant", "x_plant0", "period_start", "seed", "Ts", "y_limit")


def run_case(spec, params, row, criteria, trace=False):
    """One table row (and the trace if asked); a raising case is a failed case, never the
    end of the campaign."""
    try:
        rec, tr = simulate_case(spec, params, row, trace)
        out = table_row(row, rec, criteria)
    except Exception as e:
        out, tr = {k: v for k, v in row.items() if k not in _PREPARED}, None
        out.update(passed=False, reason=f"raised {type(e).__name__}: {e}", rms_fraction=None, max_fraction=None,
                   rms_e=[], max_abs_e=[], max_abs_v=None, steps=0, samples=int(row["period_start"][-1]),
                   projection_samples=0, saturated_samples=0, rejections=0, diverged=False, t_diverged=None)
    return (out, tr) if trace else out


def run_batch(spec, params, rows, criteria):
    """Rows of a task, and the task's CPU seconds (the per-core throughput of the bench)."""
    t0 = time.process_time()
    res = [run_case(spec, params, r, criteria) for r in rows]
    return res, time.process_time() - t0
