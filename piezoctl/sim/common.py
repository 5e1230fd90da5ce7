"""Constants, result types, the sensor model's parameters and the parameter symbols shared by
both loops."""
from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

#: |y| beyond this many reference amplitudes is divergence (the stroke is ~A, so
#: 100 A is far outside anything a bounded loop produces, yet still finite).
DIVERGENCE_Y_FACTOR = 100.0
#: output sample spacing of the continuous loop (s); 1 ms resolves the 0.1 Hz
#: reference (and its error) at 10^4 points per period.
OUTPUT_DT = 1e-3
#: per-loop integrator tolerances (rtol, atol): the loosest at which 10x and 100x tighter
#: tolerances change y(t) by < 1e-6 in max norm over the 20 s scenario with the same
#: sequence of mode changes, measured (docs/reproduction.md, "Convergence");
#: test_simulate checks the factor-10 step
CT_TOLERANCES = {"compensated": (1e-11, 1e-13), "baseline": (1e-11, 1e-13)}
#: CVODES step budget per output of a segment (one output interval or less). Measured at
#: CT_TOLERANCES, each 1-ms interval integrated alone from a restart: at most 1605 steps
#: (compensated, t = 2.498 s, a fast transient where v moves by ~0.6) and 1864 (baseline,
#: t = 7.499 s); the budget is 5x that. A segment that exhausts it is halved.
CT_MAX_STEPS = 10_000
#: the budget per output of a multi-interval call: a call that runs past an event
#: integrates the one-sided extension, which can be stiff far beyond the surface; it
#: gives up early and the interval with the event is redone alone (2x the measured max)
CHUNK_MAX_STEPS = 4_000
#: the Newton test's tolerance of both compiled cores, in the error test's norm (CVODE's
#: nonlin_conv_coeff, default 0.1): the Newton iteration stops when its
#: correction is below this fraction of the local error test. At 0.1 the unconverged
#: Newton error dominates here: 1e-3 is ~10x more accurate at the same rtol and cost
#: (compensated [0, 5] s, rtol 1e-10: 3.2e-8 against 7.3e-7; docs/performance.md)
NEWTON_COEFF = 1e-3
#: further settings of the compiled cores (sim.native.NativeCt): maxord and maxcor
#: (the Newton iteration limit) for both, dgmax and msbp for CVODE only; maxcor 5 (CVODE's
#: default 3): with the tighter Newton test, fewer convergence failures (142 vs 187)
NATIVE_OPTS = dict(maxord=5, dgmax=0.3, msbp=20, maxcor=5)
#: the engine names in the stats of the two compiled cores (sim.native.CORES)
NATIVE_ENGINES = {"bdf": "native-bdf", "cvode": "sundials-cvode"}
#: output intervals of the first CVODES call after an event; each clean call doubles
#: the length up to the chunk (an event discards the rest of a call)
SHORT_CHUNK = 8
#: margin of the one-sided fields on s = v'_nn (V/s): s is evaluated with a rounding
#: error ~ 1e-16 x |k_b*tau_pe| ~ 1e-13 at the paper's numbers, so a state shifted onto
#: sigma*s = JUMP_EPS is on side sigma with four orders to spare; the shift in tau_hat
#: is JUMP_EPS/(mu_hat*k_b) <= 5e-11 and its first-order effect is corrected.
JUMP_EPS = 1e-9
#: rate (1/s) at which the sliding field pulls s back to 0 (Baumgarte stabilization of
#: the constraint s = 0; on the surface the term vanishes): e^-10 per output interval
SLIDE_KAPPA = 10.0 / OUTPUT_DT
#: switching events are located to this bracket width in time (s)
EVENT_T_TOL = 1e-12
#: output points per CVODES call while detecting and refining an event bracket
LOC_GRID = 32
MAX_EVENTS_PER_INTERVAL = 50
#: halvings of an output interval where CVODES fails (1 ms / 2^24 = 6e-11 s)
MAX_SPLIT_DEPTH = 24
#: step of the projected linearly implicit Euler fallback (s)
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


class _Params:
    """The model's numbers as symbols: p_ctrl, p_plant and the reference's amplitude and
    frequency. The continuous loop is built once in them; the CasADi engine substitutes the
    values (numeric), the compiled core takes them at run time, so one build serves every
    config of the same structure."""

    def __init__(self, M):
        r = M.cfg["reference"]
        self.layout = M.layouts["p_ctrl"]
        self.pc = ca.SX.sym("p_ctrl", np.size(M.p_ctrl))
        self.pp = ca.SX.sym("p_plant", np.size(M.p_plant))
        self.ref = ca.SX.sym("p_ref", 2)
        self.sym = ca.vertcat(self.pc, self.pp, self.ref)
        self.val = np.concatenate([np.ravel(M.p_ctrl), np.ravel(M.p_plant),
                                   [float(r["amplitude"]), float(r["frequency_hz"])]])

    def ctrl(self, name):
        return self.pc[self.layout.index(name)]

    def numeric(self, e):
        """e (SX or list of SX) with the values in place of the symbols."""
        return ca.substitute(e, self.sym, ca.DM(self.val)) if isinstance(e, ca.SX) else \
            ca.substitute(list(e), [self.sym], [ca.DM(self.val)])


def _ref_fun(M, P=None):
    t = ca.SX.sym("t")
    if P is None:
        r = M.cfg["reference"]
        return t, M.functions["reference"](t, r["amplitude"], r["frequency_hz"])
    return t, M.functions["reference"](t, P.ref[0], P.ref[1])


def _bounds(C, labels):
    """{state: (lo, hi)} of each adaptive state present in *labels* (W_hat has no box),
    from C[name] (numbers or symbols of p_ctrl)."""
    lo, hi = C("theta_p_min"), C("theta_p_max")
    out = {f"theta_p_hat[{i}]": (lo[i], hi[i]) for i in range(lo.shape[0])}
    if "mu_hat" in labels:
        out["mu_hat"] = (C("mu_min"), C("mu_max"))
        out["K_a_hat"] = (C("K_a_hat_min"), C("K_a_hat_max"))
    for k in ("kappa_ff", "kappa_ffd"):  # the sampled formulation's reference feedforward gains (FF)
        if k in labels:
            out[k] = (C(k + "_min"), C(k + "_max"))
    return out


def _adaptive_bounds(M, labels):
    """Projection bounds of each adaptive state present in *labels*, read from the model's
    p_ctrl (what the controller projects onto)."""
    C = M.layouts["p_ctrl"].unpack(M.p_ctrl)
    b = _bounds(lambda k: np.atleast_1d(C[k]), labels)
    return {k: (float(np.ravel(lo)[0]), float(np.ravel(hi)[0])) for k, (lo, hi) in b.items()}
