"""The sampled firmware loop: controller_step at Ts with the exact plant step between samples,
the sensor model, compiled once to C and iterated in blocks."""
from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import time

import casadi as ca
import numpy as np

from piezoctl.symbolic import baseline

from . import window
from .common import OUTPUT_DT, Result, _adaptive_bounds, _diverged_index, _progress


def _controller_layout(M, compensated):
    """x_ctrl (the firmware) or x_base_d (the sampled baseline, symbolic.baseline)."""
    return M.layouts["x_ctrl" if compensated else "x_base_d"]


def _sampled_step(M, meas_model, compensated=True, wins=()):
    """z = [k, x_plant, x_ctrl, y_prev, acc] -> z_next, with per-step noise input w[2].

    y_prev (the previous measured y) only matters for a differenced y'. compensated=False:
    the sampled baseline (baseline_sampled_step, v = tau_pd/a) on the same sensor. acc: the
    every-sample statistics of the periods *wins* (piezoctl.sim.window).
    """
    F, Ts = M.functions, M.cfg["target"]["sample_period"]
    LX = _controller_layout(M, compensated)
    nxp, nxc = M.layouts["x_plant"].size, LX.size
    z, w = ca.SX.sym("z", 2 + nxp + nxc + window.size(wins)), ca.SX.sym("w", 2)
    k, xp, xc, y_prev = z[0], z[1:1 + nxp], z[1 + nxp:1 + nxp + nxc], z[1 + nxp + nxc]
    acc = z[2 + nxp + nxc:]
    r = M.cfg["reference"]
    ref = F["reference"](k * Ts, r["amplitude"], r["frequency_hz"])
    meas, y_m = _measure(xp, w, y_prev, Ts, meas_model, k)
    if compensated:
        xpn, xcn = F["sampled_step"](xp, xc, meas, ref[0:3], M.p_ctrl, M.p_plant)[:2]
        X = LX.split(xcn)
        obs = (xpn[2], X["tau_hat"] + X["tau_hat_res"], X["theta_p_hat"][2] + X["theta_p_hat_res"][2],
               M.cfg["plant"]["c"])
    else:
        xpn, xcn = F["baseline_sampled_step"](xp, xc, meas, ref[0:3], M.p_ctrl, M.p_plant,
                                              baseline.nominal_slope(M.cfg))[:2]
        obs = None
    ref1 = F["reference"]((k + 1) * Ts, r["amplitude"], r["frequency_hz"])
    accn = window.update(acc, wins, (k + 1) * Ts, ref1[0] - xpn[0], obs)
    return ca.Function("sampled_step", [z, w], [ca.vertcat(k + 1, xpn, xcn, y_m, accn)])


def _quantize(x, q):
    """x rounded to the nearest multiple of the step q; q = 0 is no quantization. q may be
    a symbol (a run-time step: piezoctl.campaign draws it per case)."""
    if isinstance(q, (ca.SX, ca.MX)):
        return ca.if_else(q > 0, q * ca.floor(x / q + 0.5), x)
    return x if not q else q * ca.floor(x / q + 0.5)


def _measure(xp, w, y_prev, Ts, mm, k):
    """Sensor model: (meas[2], measured y). Identity when mm is None."""
    if mm is None:
        return xp[0:2], xp[0]
    y_m = _quantize(xp[0] + mm.noise_y * w[0], mm.quant_y)
    if mm.y_dot_source == "differenced":
        # first sample has no previous y: use 0 rate rather than a 1/Ts kick
        yd_m = ca.if_else(k > 0.5, (y_m - y_prev) / Ts, 0)
    else:
        yd_m = _quantize(xp[1] + mm.noise_y_dot * w[1], mm.quant_y_dot)
    return ca.vertcat(y_m, yd_m), y_m


def _compile(fun, workdir):
    """fun -> C (double) -> shared library -> casadi.external. Falls back to the VM."""
    c = os.path.join(workdir, fun.name() + ".c")
    cg = ca.CodeGenerator(fun.name() + ".c", dict(with_header=False))
    cg.add(fun)
    cg.generate(workdir + os.sep)
    so = os.path.join(workdir, fun.name() + ".so")
    # -O1: -O2 on this expression costs minutes of gcc for a few % speed
    subprocess.run(["gcc", "-O1", "-fPIC", "-shared", c, "-o", so, "-lm"], check=True,
                   capture_output=True)
    return ca.external(fun.name(), so)


def _simulate_sampled(M, duration, progress, decimate, block, measurement, compile_c, compensated=True):
    Ts = M.cfg["target"]["sample_period"]
    mm = measurement if (measurement is not None and measurement.active()) else None
    wins = window.windows(M.cfg, int(round(duration / Ts)))
    step = _sampled_step(M, mm, compensated, wins)
    workdir = tempfile.mkdtemp(prefix="piezoctl-sim-")
    try:
        if compile_c and shutil.which("gcc"):
            step = _compile(step, workdir)
        return _run_sampled(M, step, Ts, duration, progress, decimate, block, mm, compensated, wins)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


def _run_sampled(M, step, Ts, duration, progress, decimate, block, mm, compensated=True, wins=()):
    n_steps = int(round(duration / Ts))
    dec = max(1, min(decimate or max(1, int(round(OUTPUT_DT / Ts))), n_steps))
    inner = step.fold(dec)          # dec steps, keep the last state
    outers = {}  # block outputs per call; the last, shorter call gets its own mapaccum
    nxp, LX = M.layouts["x_plant"].size, _controller_layout(M, compensated)
    labels = M.layouts["x_plant"].labels() + LX.labels()
    nx = nxp + LX.size
    z = np.r_[0.0, M.x0("x_plant"), M.x0(LX.name), M.x0("x_plant")[0], np.zeros(window.size(wins))]
    rng = np.random.default_rng(mm.seed if mm else 0)
    amp = M.cfg["reference"]["amplitude"]
    T, Z = [0.0], [z[1:1 + nx]]
    res = dict(diverged=False, t_diverged=None)
    n_out = n_steps // dec
    done, w0 = 0, time.perf_counter()
    while done < n_out:
        m = min(block, n_out - done)
        if m not in outers:
            outers[m] = inner.mapaccum("outer", m)
        # drawn sample-major, so sample k's noise is the same for every decimate and block size
        W = rng.standard_normal((dec * m, 2)).T if mm else np.zeros((2, dec * m))
        Zc = np.array(outers[m](z, W)).T
        Xc = Zc[:, 1:1 + nx]
        tc = Zc[:, 0] * Ts
        bad = _diverged_index(Xc, amp)
        if bad is not None:
            T += list(tc[:bad]); Z += list(Xc[:bad])
            res.update(diverged=True, t_diverged=float(tc[bad]))
            break
        T += list(tc); Z += list(Xc)
        z, done = Zc[-1], done + m
        _progress(f"simulate[sampled] t={tc[-1]:.3f}/{duration:g} s  wall={time.perf_counter() - w0:.1f} s",
                  progress)
    wall = time.perf_counter() - w0
    T, X = np.array(T), np.array(Z)
    sig, ref = _sampled_signals(M, T, X, nxp, compensated)
    stats = dict(samples=int(round(T[-1] / Ts)), sample_period=Ts, decimate=dec,
                 us_per_step=1e6 * wall / max(1, round(T[-1] / Ts)), measurement=mm.__dict__ if mm else None)
    if not res["diverged"]:  # the accumulators of a completed run: every sample of each period
        acc = z[2 + nx:]
        stats["every_sample"] = dict(periods=window.periods(acc, wins),
                                     observer=window.observer(acc, wins) if compensated else None)
    return Result("sampled", compensated, T, X, labels, sig, ref, wall_time=wall, stats=stats,
                  bounds=_adaptive_bounds(M, labels), cfg=M.cfg, **res)


def _sampled_signals(M, T, X, nxp, compensated=True):
    """tau_pd, e_p, e_2 at the output samples (from the controller step's own outputs)."""
    F = M.functions
    r = M.cfg["reference"]
    ref = np.array(F["reference"].map(len(T))(T[None, :], r["amplitude"], r["frequency_hz"])).T
    xc = X[:, nxp:].T
    if not compensated:
        _, v, tau_pd = F["baseline_step"].map(len(T))(xc, X[:, 0:2].T, ref[:, 0:3].T, M.p_ctrl,
                                                      baseline.nominal_slope(M.cfg))
        return dict(tau_pd=np.array(tau_pd).ravel(), e_p=ref[:, 0] - X[:, 0]), ref
    _, _, tau_pd, _ = F["controller_step"].map(len(T))(xc, X[:, 0:2].T, ref[:, 0:3].T, M.p_ctrl)
    Lc = M.layouts["x_ctrl"]
    tau_hat = X[:, nxp + Lc.index("tau_hat").start]
    sig = dict(tau_pd=np.array(tau_pd).ravel(), e_p=ref[:, 0] - X[:, 0], e_2=X[:, 2] - tau_hat)
    return sig, ref
