"""Closed-loop simulation of the evaluated symbolic model (never a re-typed copy).

Two loops, both assembled only from ``piezoctl.symbolic`` functions:

continuous (default)
    ``closed_loop_ct`` (compensated) or ``baseline_ct`` ("without compensator":
    the same adaptive controller (44)-(45) with v = tau_pd, no observer, no
    network), integrated by CVODES (BDF, Newton with the exact CasADi Jacobian)
    over output intervals; 1-ms intervals where CVODES stalls on the Filippov
    sliding surface v'_nn = 0 are redone by linearly implicit Euler (_CtStepper).  It is the paper's loop and does not depend on Ts,
    which is why it is the default: the paper's figures come from a
    continuous-time design.  The loop is stiff (eigenvalues to ~-1.7e6 rad/s
    next to ~0.1 rad/s), hence an implicit method with an exact Jacobian.

sampled
    ``controller_step`` (the firmware) at ``target.sample_period`` with
    ``plant_step`` (exact Duhem + RK4 under a ramp of v) between samples.  The
    step is compiled once to C (``Function.generate`` + gcc, double precision)
    and iterated by CasADi ``fold``/``mapaccum`` in large blocks.

Divergence: any non-finite state, or |y| > ``DIVERGENCE_Y_FACTOR`` x the
reference amplitude, stops the run at the first output sample where it happens
(``Result.diverged``, ``Result.t_diverged``).
"""
from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

import piezoctl

#: |y| beyond this many reference amplitudes is divergence (the stroke is ~A, so
#: 100 A is far outside anything a bounded loop produces, yet still finite).
DIVERGENCE_Y_FACTOR = 100.0
#: output sample spacing of the continuous loop (s); 1 ms resolves the 0.1 Hz
#: reference (and its error) at 10^4 points per period.
OUTPUT_DT = 1e-3
#: CVODES step budget per 1-ms output interval. A smooth interval needs < 100
#: steps (measured: <= 1231 per 0.1 s); a Filippov chatter stall near v'_nn = 0
#: takes ~1e9 steps/s (docs/reproduction.md), so the budget detects it cheaply.
STALL_STEPS = 1000
#: the baseline's per-interval budget (see _simulate_ct)
BASELINE_STALL_STEPS = 100_000
#: budget of the single-interval retries (a restarted smooth interval needs < 100)
RETRY_STEPS = 300
#: consecutive good single intervals after which whole chunks are tried again
FINE_OK = 100
#: longest run of LIE intervals between two CVODES retries inside a stall
MAX_BACKOFF = 32
#: step of the linearly implicit Euler fallback over a stalled interval (s)
SLIDE_H = 1e-5

CT_SIGNALS = ("tau_pd", "tau_pd_dot", "v_dot", "F2_hat", "e_p", "r_p", "tau_pe", "e_2", "e_1", "S")
BASE_SIGNALS = ("v", "v_dot", "e_p")


@dataclass
class Measurement:
    """Optional measurement model of the sampled loop (off when all zero / 'measured').

    noise_*: std of additive white Gaussian noise; quant_*: quantization step
    (0 = none); y_dot_source: "measured" (noisy y' sensor) or "differenced"
    ((y_k - y_{k-1})/Ts of the measured, quantized y).
    """
    noise_y: float = 0.0
    noise_y_dot: float = 0.0
    quant_y: float = 0.0
    quant_y_dot: float = 0.0
    y_dot_source: str = "measured"
    seed: int = 0

    @classmethod
    def from_config(cls, cfg):
        """The validated [measurement] table (piezoctl.config checks types and ranges)."""
        t = cfg.get("measurement", {})
        return cls(**{k: t[k] for k in cls.__dataclass_fields__ if k in t})

    def active(self):
        return (self.noise_y or self.noise_y_dot or self.quant_y or self.quant_y_dot
                or self.y_dot_source != "measured")


@dataclass
class Result:
    loop: str
    compensated: bool
    t: np.ndarray
    x: np.ndarray            # (N, n) states at t
    labels: list
    signals: dict            # name -> (N,)
    ref: np.ndarray          # (N, 4)
    diverged: bool = False
    t_diverged: float | None = None
    solver_failed: bool = False
    solver_message: str = ""
    wall_time: float = 0.0
    stats: dict = field(default_factory=dict)
    bounds: dict = field(default_factory=dict)   # adaptive state -> (lo, hi)
    cfg: dict | None = None

    def col(self, name):
        return self.x[:, self.labels.index(name)]


def _progress(msg, stream):
    if stream is not None:
        print(msg, file=stream, flush=True)


def _diverged_index(X, amplitude):
    """First row index of X (y in column 0) that is non-finite or too large, else None."""
    bad = ~np.all(np.isfinite(X), axis=1) | (np.abs(X[:, 0]) > DIVERGENCE_Y_FACTOR * max(amplitude, 1e-12))
    idx = np.flatnonzero(bad)
    return int(idx[0]) if idx.size else None


def _ref_fun(M):
    r = M.cfg["reference"]
    t = ca.SX.sym("t")
    return t, M.functions["reference"](t, r["amplitude"], r["frequency_hz"])


def _adaptive_bounds(M, labels):
    """Projection bounds of each adaptive state present in *labels* (W_hat has none)."""
    b = M.cfg["bounds"]
    out = {f"theta_p_hat[{i}]": (b["theta_p_min"][i], b["theta_p_max"][i]) for i in range(3)}
    if "mu_hat" in labels:
        out["mu_hat"] = (b["a_min"] / b["a_max"], 1.0)
        out["K_a_hat"] = (b["K_a_hat_min"], b["K_a_hat_max"])
    return out


# ----------------------------------------------------------------------------- continuous
def _ct_setup(M, compensated):
    """(x sym, t sym, ode expr, x0, labels, signal Function, signal names)."""
    F = M.functions
    t, ref = _ref_fun(M)
    if compensated:
        n = M.layouts["x_plant"].size + M.layouts["x_ctrl_ct"].size
        x = ca.SX.sym("x", n)
        ode = F["closed_loop_ct"](x, ref, M.p_ctrl, M.p_plant)
        sig = F["closed_loop_ct_signals"](x, ref, M.p_ctrl, M.p_plant)
        names = CT_SIGNALS
        x0 = np.concatenate([M.x0("x_plant"), M.x0("x_ctrl_ct")])
        labels = M.layouts["x_plant"].labels() + M.layouts["x_ctrl_ct"].labels()
    else:
        x = ca.SX.sym("x", M.layouts["x_base"].size)
        ode = F["baseline_ct"](x, ref, M.p_ctrl, M.p_plant)
        sig = F["baseline_ct_signals"](x, ref, M.p_ctrl, M.p_plant)
        names = BASE_SIGNALS
        x0 = M.x0("x_base")
        labels = M.layouts["x_base"].labels()
    sigf = ca.Function("sig", [t, x], [ca.vertcat(*sig), ref])
    return x, t, ode, x0, labels, sigf, names


def _eval_signals(sigf, names, t, X):
    sig, ref = sigf.map(len(t))(t[None, :], X.T)
    sig = np.array(sig)
    return {k: sig[i] for i, k in enumerate(names)}, np.array(ref).T


class _CtStepper:
    """CVODES over output intervals with a linearly implicit Euler fallback for stalls.

    The compensated loop is a Filippov system (the k = 0 jump unit is a step in
    v'_nn): near a direction reversal CVODES chatters across v'_nn = 0 with
    steps of ~1e-9 s and never reaches the next output. An interval whose
    CVODES call exhausts ``STALL_STEPS`` is redone by fixed-step linearly
    implicit Euler, x+ = x + (I - hJ)^-1 h f(x): A-stable on the 1e6 rad/s
    modes, always defined across the discontinuity (it chatters at the step
    scale, an O(h) time-stepping approximation of the Filippov solution).
    """

    def __init__(self, x, t, ode, rtol, atol, n_chunk, slide_h=SLIDE_H, stall_steps=STALL_STEPS):
        t_off = ca.SX.sym("t_off")  # one integrator per grid: time enters as t_off + t
        dae = dict(x=x, t=t, p=t_off, ode=ca.substitute(ode, t, t + t_off))
        # the stall is expected and reported in the stats: no SUNDIALS warning spam
        opts = dict(reltol=rtol, abstol=atol, max_num_steps=stall_steps, disable_internal_warnings=True)
        # (CasADi jit of the RHS was measured: 25.2 s vs 25.5 s end to end for the 20 s
        # run, compile time included, so the VM is used: no C files at all.)
        self.grid = OUTPUT_DT * np.arange(1, n_chunk + 1)
        self.wait, self.backoff, self.fine_ok = 0, 1, FINE_OK
        self.h, self.n_lie = slide_h, int(round(OUTPUT_DT / slide_h))
        self.chunk = ca.integrator("ct_chunk", "cvodes", dae, 0.0, self.grid, opts)
        self.one = ca.integrator("ct_one", "cvodes", dae, 0.0, [OUTPUT_DT],
                                 dict(opts, max_num_steps=min(RETRY_STEPS, stall_steps)))
        self.lie = _lie_block(x, t, ode, slide_h, self.n_lie)
        self.stats = dict(nsteps=0, nfevals=0, njacevals=0, netfails=0, nncfails=0, chunks=0,
                          failed_cvodes_calls=0, stalled_intervals=0, lie_steps=0, lie_step_s=slide_h,
                          stall_windows=[])

    def _count(self, I):
        st = I.stats()
        for a, b in (("nsteps", "nsteps"), ("nfevals", "nfevals"), ("njacevals", "n_call_jacF"),
                     ("netfails", "netfails"), ("nncfails", "nncfails")):
            self.stats[a] += int(st.get(b, 0))

    def run_chunk(self, xk, tk, m):
        """States at tk + grid[:r], 1 <= r <= m: one CVODES call over m intervals, or, in
        or after a stall, single intervals until FINE_OK consecutive CVODES successes."""
        if self.fine_ok >= FINE_OK:
            try:
                Xc = np.array(self.chunk(x0=xk, p=tk)["xf"]).T[:m]
                self._count(self.chunk)
                self.stats["chunks"] += 1
                return Xc
            except RuntimeError:  # a stall somewhere in the chunk: redo it finely
                self.stats["failed_cvodes_calls"] += 1
                self.fine_ok = 0
        rows = []
        for i in range(m):
            xk = self.interval(xk, tk + i * OUTPUT_DT)
            rows.append(xk)
            if self.fine_ok >= FINE_OK:
                break
        return np.array(rows)

    def interval(self, xk, tk):
        """One output interval: CVODES, unless inside a stall (then LIE with backoff).

        After a failed retry the next retry waits twice as many intervals (up to
        ``MAX_BACKOFF``): a failing CVODES call costs RETRY_STEPS chattering steps,
        more than the LIE interval itself.
        """
        if self.wait == 0:
            try:
                xn = np.array(self.one(x0=xk, p=tk)["xf"]).ravel()
                self._count(self.one)
                self.backoff = 1
                self.fine_ok += 1
                return xn
            except RuntimeError:
                self.stats["failed_cvodes_calls"] += 1
                self.wait, self.backoff = self.backoff, min(2 * self.backoff, MAX_BACKOFF)
        self.wait -= 1
        self.fine_ok = 0
        z = np.array(self.lie(np.r_[xk, tk]))[:, -1]
        self.stats["stalled_intervals"] += 1
        self.stats["lie_steps"] += self.n_lie
        w = self.stats["stall_windows"]
        if w and abs(w[-1][1] - tk) < 1e-9:
            w[-1][1] = round(tk + OUTPUT_DT, 9)
        else:
            w.append([round(tk, 9), round(tk + OUTPUT_DT, 9)])
        return z[:-1]


def _lie_block(x, t, ode, h, n):
    """n linearly implicit Euler steps of size h on z = [x; t] (dense solve)."""
    nx = x.numel()
    fJ = ca.Function("fJ", [x, t], [ode, ca.jacobian(ode, x)])
    z = ca.MX.sym("z", nx + 1)
    f, J = fJ(z[:nx], z[nx])
    dx = ca.solve(ca.MX.eye(nx) - h * J, h * f)
    step = ca.Function("lie_step", [z], [ca.vertcat(z[:nx] + dx, z[nx] + h)])
    return step.mapaccum("lie_block", n)


def _simulate_ct(M, duration, compensated, rtol, atol, progress, chunk, slide_h=SLIDE_H):
    x, t, ode, x0, labels, sigf, names = _ct_setup(M, compensated)
    n_chunk = max(1, int(round(chunk / OUTPUT_DT)))
    # baseline: its stalls are projection chatter of theta_p_hat on a bound, where the
    # LIE fallback overshoots the box (measured 3.8e-5 vs 1e-5) and changes the RMS
    # error 2x: CVODES gets a budget that resolves them (LIE only as a last resort)
    S = _CtStepper(x, t, ode, rtol, atol, n_chunk, slide_h,
                   STALL_STEPS if compensated else BASELINE_STALL_STEPS)
    amp = M.cfg["reference"]["amplitude"]
    n_total = int(round(duration / OUTPUT_DT))
    T, Xs = [0.0], [x0]
    res = dict(diverged=False, t_diverged=None, solver_failed=False, solver_message="")
    xk, k = x0.copy(), 0
    w0 = time.perf_counter()
    while k < n_total:
        m = min(n_chunk, n_total - k)
        tk = k * OUTPUT_DT
        Xc = S.run_chunk(xk, tk, m)
        m = Xc.shape[0]
        tc = tk + S.grid[:m]
        bad = _diverged_index(Xc, amp)
        if bad is not None:
            T += list(tc[:bad]); Xs += list(Xc[:bad])
            res.update(diverged=True, t_diverged=float(tc[bad]))
            break
        T += list(tc); Xs += list(Xc)
        xk, k = Xc[-1], k + m
        _progress(f"simulate[{'compensated' if compensated else 'baseline'}] t={k * OUTPUT_DT:.3f}/"
                  f"{duration:g} s  cvodes steps={S.stats['nsteps']}  stalled 1-ms intervals="
                  f"{S.stats['stalled_intervals']}  wall={time.perf_counter() - w0:.1f} s", progress)
    wall = time.perf_counter() - w0
    T, X = np.array(T), np.array(Xs)
    sig, ref = _eval_signals(sigf, names, T, X)
    stats = S.stats
    stats["stall_time_s"] = stats["stalled_intervals"] * OUTPUT_DT
    if compensated:
        sig["v_dot_nn"] = _v_dot_nn(M, X, sig, labels)
        stats["v_dot_nn_sign_changes"] = int(np.count_nonzero(np.diff(np.signbit(sig["v_dot_nn"]))))
    return Result("continuous", compensated, T, X, labels, sig, ref, wall_time=wall, stats=stats,
                  bounds=_adaptive_bounds(M, labels), cfg=M.cfg, **res)


def _v_dot_nn(M, X, sig, labels):
    """v'_nn (the jump unit's switching variable) at the outputs: the compensator block
    with F_2_hat = 0 (compensator.v_dot_before_network), evaluated, not restated."""
    C = M.layouts["p_ctrl"].unpack(M.p_ctrl)
    comp = M.functions["compensator"].map(X.shape[0])
    vd, _ = comp(X[:, labels.index("mu_hat")][None, :], float(C["k_b"]), sig["tau_pd"][None, :],
                 X[:, labels.index("tau_hat")][None, :], sig["tau_pd_dot"][None, :], 0.0, sig["r_p"][None, :])
    return np.array(vd).ravel()


# ----------------------------------------------------------------------------- sampled
def _sampled_step(M, meas_model):
    """z = [k, x_plant, x_ctrl, y_prev] -> z_next, with per-step noise input w[2].

    y_prev (the previous measured y) only matters for a differenced y'.
    """
    F, Ts = M.functions, M.cfg["target"]["sample_period"]
    nxp, nxc = M.layouts["x_plant"].size, M.layouts["x_ctrl"].size
    z, w = ca.SX.sym("z", 2 + nxp + nxc), ca.SX.sym("w", 2)
    k, xp, xc, y_prev = z[0], z[1:1 + nxp], z[1 + nxp:1 + nxp + nxc], z[1 + nxp + nxc]
    r = M.cfg["reference"]
    ref = F["reference"](k * Ts, r["amplitude"], r["frequency_hz"])
    meas, y_m = _measure(xp, w, y_prev, Ts, meas_model, k)
    xpn, xcn = F["sampled_step"](xp, xc, meas, ref[0:3], M.p_ctrl, M.p_plant)[:2]
    return ca.Function("sampled_step", [z, w], [ca.vertcat(k + 1, xpn, xcn, y_m)])


def _quantize(x, q):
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


def _simulate_sampled(M, duration, progress, decimate, block, measurement, compile_c):
    Ts = M.cfg["target"]["sample_period"]
    mm = measurement if (measurement is not None and measurement.active()) else None
    step = _sampled_step(M, mm)
    workdir = tempfile.mkdtemp(prefix="piezoctl-sim-")
    try:
        if compile_c and shutil.which("gcc"):
            step = _compile(step, workdir)
        return _run_sampled(M, step, Ts, duration, progress, decimate, block, mm)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


def _run_sampled(M, step, Ts, duration, progress, decimate, block, mm):
    n_steps = int(round(duration / Ts))
    dec = max(1, min(decimate or max(1, int(round(OUTPUT_DT / Ts))), n_steps))
    inner = step.fold(dec)          # dec steps, keep the last state
    outers = {}  # block outputs per call; the last, shorter call gets its own mapaccum
    nxp = M.layouts["x_plant"].size
    labels = M.layouts["x_plant"].labels() + M.layouts["x_ctrl"].labels()
    z = np.r_[0.0, M.x0("x_plant"), M.x0("x_ctrl"), M.x0("x_plant")[0]]
    rng = np.random.default_rng(mm.seed if mm else 0)
    amp = M.cfg["reference"]["amplitude"]
    T, Z = [0.0], [z[1:-1]]
    res = dict(diverged=False, t_diverged=None)
    n_out = n_steps // dec
    done, w0 = 0, time.perf_counter()
    while done < n_out:
        m = min(block, n_out - done)
        if m not in outers:
            outers[m] = inner.mapaccum("outer", m)
        W = rng.standard_normal((2, dec * m)) if mm else np.zeros((2, dec * m))
        Zc = np.array(outers[m](z, W)).T
        Xc = Zc[:, 1:-1]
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
    sig, ref = _sampled_signals(M, T, X, nxp)
    stats = dict(samples=int(round(T[-1] / Ts)), sample_period=Ts, decimate=dec,
                 us_per_step=1e6 * wall / max(1, round(T[-1] / Ts)), measurement=mm.__dict__ if mm else None)
    return Result("sampled", True, T, X, labels, sig, ref, wall_time=wall, stats=stats,
                  bounds=_adaptive_bounds(M, labels), cfg=M.cfg, **res)


def _sampled_signals(M, T, X, nxp):
    """tau_pd, e_p, e_2 at the output samples (from the controller step's own outputs)."""
    F = M.functions
    r = M.cfg["reference"]
    ref = np.array(F["reference"].map(len(T))(T[None, :], r["amplitude"], r["frequency_hz"])).T
    xc = X[:, nxp:].T
    _, _, tau_pd, _ = F["controller_step"].map(len(T))(xc, X[:, 0:2].T, ref[:, 0:3].T, M.p_ctrl)
    Lc = M.layouts["x_ctrl"]
    tau_hat = X[:, nxp + Lc.index("tau_hat").start]
    sig = dict(tau_pd=np.array(tau_pd).ravel(), e_p=ref[:, 0] - X[:, 0], e_2=X[:, 2] - tau_hat)
    return sig, ref


# ----------------------------------------------------------------------------- public API
def simulate(cfg=None, loop="continuous", duration=None, compensated=True, *, progress=sys.stderr,
             rtol=None, atol=None, chunk=1.0, model=None, measurement=None, decimate=None,
             block=200, compile_c=True, slide_h=SLIDE_H):
    """Simulate the closed loop; returns a :class:`Result` (metrics: :func:`metrics`).

    loop="continuous": CVODES on closed_loop_ct / baseline_ct (compensated=False),
    tolerances simulation.rtol/atol unless given. loop="sampled": the firmware step
    (compensated only); *measurement* (default: the config's [measurement] table)
    applies here only. *progress*: stream for
    progress lines (None = quiet).
    """
    cfg = cfg if cfg is not None else piezoctl.load_config()
    M = model if model is not None else piezoctl.build_model(cfg)
    duration = float(cfg["simulation"]["duration"] if duration is None else duration)
    if loop == "continuous":
        if measurement is not None and measurement.active():
            raise ValueError("measurement model: sampled loop only (noise has no ODE meaning)")
        return _simulate_ct(M, duration, compensated,
                            cfg["simulation"]["rtol"] if rtol is None else rtol,
                            cfg["simulation"]["atol"] if atol is None else atol, progress, chunk, slide_h)
    if loop == "sampled":
        if not compensated:
            raise ValueError("sampled loop: the firmware step is the compensated controller only")
        measurement = Measurement.from_config(cfg) if measurement is None else measurement
        return _simulate_sampled(M, duration, progress, decimate, block, measurement, compile_c)
    raise ValueError(f"loop: must be 'continuous' or 'sampled', got {loop!r}")


# ----------------------------------------------------------------------------- metrics
def _finite(x):
    x = float(x)
    return x if math.isfinite(x) else None


def period_errors(res):
    """[(t0, t1, rms, max|e|)] of e_p over each full reference period after the first."""
    P = 1.0 / res.cfg["reference"]["frequency_hz"]
    e, t = res.signals["e_p"], res.t
    out, j = [], 1
    while (j + 1) * P <= t[-1] + 1e-9:
        sel = (t > j * P + 1e-12) & (t <= (j + 1) * P + 1e-9)
        out.append((j * P, (j + 1) * P, float(np.sqrt(np.mean(e[sel] ** 2))), float(np.max(np.abs(e[sel])))))
        j += 1
    return out


def _v(res):
    return res.signals["v"] if "v" in res.signals else res.col("v")


def _e2(res):
    return res.signals.get("e_2")


def tau_hat_gain(res, t_from=None):
    """Least-squares gain |tau_hat/tau| = <tau_hat, tau>/<tau, tau> after *t_from*."""
    if "tau_hat" not in res.labels:
        return None
    P = 1.0 / res.cfg["reference"]["frequency_hz"]
    sel = res.t >= (P if t_from is None else t_from)
    if not sel.any():
        sel = res.t >= 0
    tau, th = res.col("tau_pr")[sel], res.col("tau_hat")[sel]
    return _finite(np.dot(th, tau) / max(np.dot(tau, tau), 1e-300))


def metrics(res):
    """The metrics.json record of one run (non-finite -> None)."""
    m = dict(loop=res.loop, compensated=res.compensated, diverged=res.diverged, t_diverged=res.t_diverged,
             solver_failed=res.solver_failed, solver_message=res.solver_message,
             t_end=_finite(res.t[-1]), wall_time_s=_finite(res.wall_time), solver_stats=res.stats)
    m["periods"] = [dict(t0=a, t1=b, rms_e=_finite(r), max_abs_e=_finite(x)) for a, b, r, x in period_errors(res)]
    m["max_abs_v"] = _finite(np.max(np.abs(_v(res))))
    if "v_dot_nn" in res.signals:
        m["sliding"] = dict(
            note="Filippov chatter on v'_nn = 0 (k = 0 jump unit): 1-ms intervals CVODES could not "
                 "finish in its step budget were integrated by linearly implicit Euler",
            stall_time_s=res.stats.get("stall_time_s"), stall_windows=res.stats.get("stall_windows"),
            v_dot_nn_sign_changes_on_output_grid=res.stats.get("v_dot_nn_sign_changes"))
    m["max_abs_tau_pr"] = _finite(np.max(np.abs(res.col("tau_pr"))))
    e2 = _e2(res)
    if e2 is not None and res.compensated:
        m["rms_e2"] = _finite(np.sqrt(np.mean(e2 ** 2)))
        m["rms_tau_pr"] = _finite(np.sqrt(np.mean(res.col("tau_pr") ** 2)))
        m["tau_hat_over_tau_gain"] = tau_hat_gain(res)
    adapt = {}
    for name in res.labels:
        # the firmware's accumulator residuals / increments (_res, _inc) are not parameters
        if name.startswith(("theta_p_hat", "W_hat", "mu_hat", "K_a_hat")) and "_res" not in name \
                and "_inc" not in name:
            x = res.col(name)
            d = dict(final=_finite(x[-1]), min=_finite(np.min(x)), max=_finite(np.max(x)))
            if name in res.bounds:
                lo, hi = res.bounds[name]
                d.update(lo=lo, hi=hi, within=bool(np.all((x >= lo - 1e-12 * max(1, abs(lo)))
                                                          & (x <= hi + 1e-12 * max(1, abs(hi))))))
            adapt[name] = d
    m["adaptive"] = adapt
    return m


def rms_ratio(comp, base):
    """Per-period RMS(e) compensated / baseline (the paper's claim is < 1)."""
    pc, pb = period_errors(comp), period_errors(base)
    return [_finite(a[2] / b[2]) if b[2] > 0 else None for a, b in zip(pc, pb)]
