"""Processor-in-the-loop: the generated float32 C on an emulated Cortex-M4F
against the Python model (the symbolic ``controller_step``/``plant_step``).

Two checks, both run by :func:`run_pil`:

replay
    N one-step vectors (controller state, measurement, reference) covering a
    closed-loop trajectory, the hysteresis switching points (v = +-v_s, the
    sign reversal of v'), the projection boundaries and the command limits.
    The firmware loads each state, steps once and returns the next state and
    outputs; every output must be within its float32 bound of the model
    evaluated on the float32-rounded inputs, or the vector must lie within
    that bound of a switching surface (branch flip: either branch accepted,
    counted and reported). Near several surfaces at once, the firmware may take
    the other side on a subset of them: each one alone and all at once are tried
    first, then every subset of each group of near comparisons that reach a
    common output (surfaces.joint_flips).

closed loop
    The generated controller *and* plant step run in closed loop on the
    target for >= 1e4 samples of the default scenario; y and v are compared
    with the model's sampled closed loop at every sample against a first-order
    propagated float32 bound (see :func:`loop_bound`).

The float32 bounds come from :mod:`piezoctl.codegen.f32_bound`.
"""
from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from . import build as target, surfaces
from ..f32_bound import (LIBM_ULP, TANH_F32_U, TANH_F32_ULP, U32, U64, Bound,  # noqa: F401
                         _eval_tape, f32, f32_bound, within)

PIL_MAIN = target.FIRMWARE_DIR / "pil_main.c"
MODE_REPLAY, MODE_LOOP = 1, 2
MIN_LOOP_SAMPLES = 10_000



# ---------------------------------------------------------------- the model side


@dataclass
class Setup:
    """Model, its kernels and the float32-rounded numbers the firmware uses."""

    cfg: dict
    M: object
    ctrl: ca.Function
    plant: ca.Function
    p_ctrl: np.ndarray
    p_plant: np.ndarray
    Ts: float
    v_index: int


def kernel(M, key: str, name: str) -> ca.Function:
    """The tape the C was generated from (codegen.generate's CSE'd function)."""
    from ..generate import kernel_function

    return kernel_function(M, key, name)


def setup(cfg) -> Setup:
    import piezoctl

    M = piezoctl.build_model(cfg)
    Ts = float(f32(M.p_ctrl[M.layouts["p_ctrl"].index("Ts")])[0])
    return Setup(cfg, M, kernel(M, "controller_step", "piezo_ctrl_kernel_f32"),
                 kernel(M, "plant_step", "piezo_plant_kernel_f32"),
                 f32(M.p_ctrl), f32(M.p_plant), Ts, M.layouts["x_ctrl"].index("v").start)


def references(S: Setup, n: int, t0: float = 0.0) -> np.ndarray:
    """(n, 3) float32-rounded (y_d, y_d', y_d'') at t0 + k*Ts."""
    ref = S.M.cfg["reference"]
    t = t0 + S.Ts * np.arange(n)
    R = S.M.functions["reference"].map(n)(t[None, :], ref["amplitude"], ref["frequency_hz"])
    return f32(np.asarray(R)[:3, :].T)


def _loop_step_function(S: Setup) -> ca.Function:
    """z = [x_plant; x_ctrl] -> z_next, v: one sampled closed-loop step."""
    npl = S.M.layouts["x_plant"].size
    z = ca.SX.sym("z", npl + S.M.layouts["x_ctrl"].size)
    r = ca.SX.sym("ref", 3)
    xp, xc = z[:npl], z[npl:]
    xc_n, v, _, _ = S.ctrl(xc, xp[0:2], r, S.p_ctrl)
    xp_n = S.plant(xp, xc[S.v_index], v, S.Ts, S.p_plant)
    return ca.Function("loop_step", [z, r], [ca.vertcat(xp_n, xc_n), v])


def model_loop(S: Setup, refs: np.ndarray, xp0=None, xc0=None):
    """The model's sampled closed loop: (z (n+1, nz), v (n,)) in double."""
    xp0 = f32(S.M.x0("x_plant") if xp0 is None else xp0)
    xc0 = f32(S.M.x0("x_ctrl") if xc0 is None else xc0)
    n = refs.shape[0]
    F = _loop_step_function(S)
    acc = ca.Function("acc", [F.sx_in(0), F.sx_in(1)], F.call([F.sx_in(0), F.sx_in(1)])).mapaccum(n)
    Z, V = acc(np.concatenate([xp0, xc0]), refs.T)
    Z = np.asarray(Z).T
    return np.vstack([np.concatenate([xp0, xc0]), Z]), np.asarray(V).ravel()


# ---------------------------------------------------------------- replay vectors


@dataclass
class Vectors:
    x: np.ndarray       # (n, NX) controller states
    meas: np.ndarray    # (n, 2)
    ref: np.ndarray     # (n, 3)
    kind: list          # label per vector (coverage report)


def _bounds(S: Setup):
    L, p = S.M.layouts["p_ctrl"], S.p_ctrl
    return {"theta_p_hat": (p[L.index("theta_p_min")], p[L.index("theta_p_max")]),
            "mu_hat": (p[L.index("mu_min")], p[L.index("mu_max")]),
            "K_a_hat": (p[L.index("K_a_hat_min")], p[L.index("K_a_hat_max")]),
            **{k: (p[L.index(k + "_min")], p[L.index(k + "_max")])  # the sampled formulation's (FF)
               for k in ("kappa_ff", "kappa_ffd") if k + "_min" in L.slices()}}


def _trajectory_samples(S: Setup, n_steps: int):
    """States, measurements and references along the model's closed loop."""
    refs = references(S, n_steps)
    Z, _ = model_loop(S, refs)
    npl = S.M.layouts["x_plant"].size
    return f32(Z[:-1, npl:]), f32(Z[:-1, :2]), refs


def _switching_v(S: Setup, x, meas, ref):
    """v exactly at +-v_s and one float32 ulp either side (jump basis at +-v_s), where that
    lies within the amplifier limits (set_state rejects any other v); the command's
    accumulator v_acc + v_res holds the same v."""
    L = S.M.layouts["p_ctrl"]
    v_s = S.p_ctrl[L.index("v_s")][0]
    vmin, vmax = S.p_ctrl[L.index("v_min")][0], S.p_ctrl[L.index("v_max")][0]
    LX = S.M.layouts["x_ctrl"]
    rows, kinds = [], []
    for j, val in enumerate((v_s, -v_s)):
        for bump in (-1, 0, 1):
            v = float(np.nextafter(np.float32(val), np.float32(np.inf * bump))) if bump else val
            if not vmin <= v <= vmax:
                continue
            xv = x[j % len(x)].copy()
            xv[S.v_index] = v
            xv[LX.index("v_acc")], xv[LX.index("v_res")] = v, 0.0
            rows.append((xv, meas[j % len(x)], ref[j % len(x)]))
            kinds.append("v=+-v_s")
    return rows, kinds


def _projection_edges(S: Setup, x, meas, ref, rng):
    """Each projected estimate exactly at its lower/upper bound (and 1 ulp inside)."""
    L = S.M.layouts["x_ctrl"]
    rows, kinds = [], []
    for name, (lo, hi) in _bounds(S).items():
        s = L.index(name)
        for i in range(s.stop - s.start):
            for edge, inward in ((lo[i], np.inf), (hi[i], -np.inf)):
                for inside in (False, True):
                    j = rng.integers(len(x))
                    xv = x[j].copy()
                    e = np.float32(edge)
                    xv[s.start + i] = float(np.nextafter(e, np.float32(inward)) if inside else e)
                    if name + "_res" in L.slices():  # hi + res on the edge, not beyond it
                        xv[L.index(name + "_res").start + i] = 0.0
                    rows.append((xv, meas[j], ref[j]))
                    kinds.append(f"projection {name}")
    return rows, kinds


def _limits(S: Setup, x, meas, ref, rng, count):
    """Command limits: v at v_min/v_max, and measurement jumps that hit dv_max*Ts."""
    L = S.M.layouts["p_ctrl"]
    vmin, vmax = S.p_ctrl[L.index("v_min")][0], S.p_ctrl[L.index("v_max")][0]
    rows, kinds = [], []
    for k in range(count):
        j = rng.integers(len(x))
        xv, mv = x[j].copy(), meas[j].copy()
        if k % 3 == 0:
            xv[S.v_index] = vmax if k % 2 else vmin
        else:
            mv = f32(mv + rng.normal(0.0, 0.5, 2))  # tau_pd jumps by ~k_pd * 0.5 >> dv_max*Ts
        rows.append((xv, mv, ref[j]))
        kinds.append("command limits")
    return rows, kinds


def _direction_reversal(S: Setup, x, meas, ref, rng, count):
    """States straddling v'_nn = 0 (jump of the k = 0 unit on v').

    With W_hat = 0 the network adds nothing, so the command increment
    v_next - v has the sign of v'_nn (the clip to the amplifier limits keeps the
    sign); y_dot_prev, which sets v'_nn through the tau_pd increment, is
    bisected on that sign (in a window as wide as the loop's range of y', at
    least 10) to the float32 neighbours around the switch. At
    those neighbours the k = 0 unit is on on one side and off on the other.
    """
    LX = S.M.layouts["x_ctrl"]
    W = LX.index("W_hat")
    tp = LX.index("y_dot_prev").start
    iv = LX.index("v").start
    rows, kinds = [], []

    def up(xv, m, r, t):
        xt = xv.copy()
        xt[tp] = t
        xn, v, _, sat = S.ctrl(xt, m, r, S.p_ctrl)
        return float(v) > xt[iv], float(sat) > 0.5, xt

    window = max(10.0, float(np.ptp(x[:, tp])))  # the search window: the loop's own range of y'
    for _ in range(40 * count):
        if len(rows) >= 2 * count:
            break
        j = rng.integers(len(x))
        xv = x[j].copy()
        xv[W] = 0.0
        xv[LX.index("primed").start] = 1.0
        lo, hi = np.float32(xv[tp] - window), np.float32(xv[tp] + window)
        s_lo, s_hi = up(xv, meas[j], ref[j], float(lo))[0], up(xv, meas[j], ref[j], float(hi))[0]
        if s_lo == s_hi:
            continue
        while np.nextafter(lo, hi) != hi:
            mid = np.float32((float(lo) + float(hi)) / 2)
            if mid in (lo, hi):
                break
            if up(xv, meas[j], ref[j], float(mid))[0] == s_lo:
                lo = mid
            else:
                hi = mid
        pair = [up(xv, meas[j], ref[j], float(t)) for t in (lo, hi)]
        if any(sat for _, sat, _ in pair):
            continue
        for _, _, xt in pair:
            rows.append((xt, meas[j], ref[j]))
            kinds.append("v'_nn reversal")
    return rows, kinds


def _random_near(S: Setup, x, meas, ref, rng, count):
    """Random draws around trajectory points, within physical ranges.

    A drawn estimate has no carry: its compensated-sum residual is set to 0, so estimate +
    residual stays in its projection box (a kept residual could take a draw near a bound out
    of it, a state set_state rightly rejects)."""
    L = S.M.layouts["x_ctrl"]
    rows, kinds = [], []
    W = L.index("W_hat")
    for _ in range(count):
        j = rng.integers(len(x))
        xv = x[j].copy()
        xv[W] = rng.uniform(-2.0, 2.0, W.stop - W.start)
        xv[L.index("W_hat_res")] = 0.0
        for name, (lo, hi) in _bounds(S).items():
            xv[L.index(name)] = rng.uniform(lo, hi)
            if name + "_res" in L.slices():
                xv[L.index(name + "_res")] = 0.0
        xv[L.index("y_hat")] = xv[L.index("y_hat")] + rng.normal(0, 1e-3)
        xv[L.index("tau_hat")] = xv[L.index("tau_hat")] + rng.normal(0, 1.0)
        mv = meas[j] + rng.normal(0, 1e-3, 2)
        rows.append((f32(xv), f32(mv), ref[j]))
        kinds.append("random")
    return rows, kinds


def replay_vectors(S: Setup, n: int, seed: int = 0) -> Vectors:
    """n vectors: about half along a closed loop, the rest at the edges."""
    rng = np.random.default_rng(seed)
    n_traj_steps = max(4 * n, 2000)
    x, meas, ref = _trajectory_samples(S, n_traj_steps)
    rows, kinds = [], []
    for r, k in (_switching_v(S, x, meas, ref), _projection_edges(S, x, meas, ref, rng),
                 _direction_reversal(S, x, meas, ref, rng, max(2, n // 40)),
                 _limits(S, x, meas, ref, rng, max(3, n // 20))):
        rows += r
        kinds += k
    n_rest = max(n - len(rows), 0)
    n_rand = n_rest // 4
    r, k = _random_near(S, x, meas, ref, rng, n_rand)
    rows += r
    kinds += k
    pick = np.unique(np.linspace(0, len(x) - 1, max(n_rest - n_rand, 1)).astype(int))
    pick = np.concatenate([[0], pick])[: max(n_rest - n_rand, 1)]  # sample 0: primed = 0
    for j in pick:
        rows.append((x[j], meas[j], ref[j]))
        kinds.append("closed-loop trajectory")
    rows, kinds = rows[:n] if len(rows) > n else rows, kinds[:n]
    X, Mv, R = (np.array([f32(r[i]) for r in rows]) for i in range(3))
    return Vectors(X, Mv, R, kinds)


# ---------------------------------------------------------------- firmware


def build_pil_firmware(gen_c_dir: Path, out_dir: Path) -> Path:
    """Cross-compile controller + plant + harness (strict flags) and link."""
    gen_c_dir, out_dir = Path(gen_c_dir), Path(out_dir)
    obj = out_dir / "obj"
    sources = [gen_c_dir / "piezo_ctrl_f32.c", gen_c_dir / "piezo_plant_f32.c", PIL_MAIN]
    objects = [target.compile_object(s, obj, [gen_c_dir]) for s in sources]
    return target.link_firmware(objects, out_dir / "pil.elf", [gen_c_dir])


def render_c(cfg, out_dir: Path) -> Path:
    """Generate the float C for cfg into out_dir/c (same generator as `generate`)."""
    from ..generate import render

    out_dir = Path(out_dir)
    for rel, data in render(cfg, ("float",)).items():
        if rel.startswith("c/"):
            p = out_dir / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(data)
    return out_dir / "c"


def replay_input(S: Setup, vec: Vectors) -> bytes:
    header = f"{MODE_REPLAY:x} {len(vec.x):x} {S.v_index:x}\n".encode()
    return header + target.encode_f32_lines(np.hstack([vec.x, vec.meas, vec.ref]))


def loop_input(S: Setup, refs: np.ndarray, xp0: np.ndarray) -> bytes:
    header = f"{MODE_LOOP:x} {len(refs):x} {S.v_index:x}\n".encode()
    return (header + target.encode_f32_lines(S.p_plant[None, :])
            + target.encode_f32_lines(np.concatenate([xp0, [S.Ts]])[None, :])
            + target.encode_f32_lines(refs))


def _qemu_rows(elf: Path, stdin: bytes, n_rows: int, timeout: float) -> np.ndarray:
    rc, out = target.run_qemu(elf, stdin, timeout=timeout)
    if rc != 0:
        raise target.ToolchainError(f"PIL firmware exited with {rc}", out[-400:].decode(errors="replace"))
    rows = target.decode_f32_lines(out).astype(np.float64)
    if rows.shape[0] != n_rows:
        raise target.ToolchainError(f"PIL firmware answered {rows.shape[0]} of {n_rows} vectors")
    return rows


# ---------------------------------------------------------------- replay check


@dataclass
class ReplayResult:
    n: int
    passed: int
    strict: int                                    # far from every switching surface
    flips: int                                     # near one (either branch accepted there)
    main_branch: int = 0                           # agree on the model's own branch (no flip used)
    failures: list = field(default_factory=list)   # (index, kind, output, got, want, tol)
    max_rel_of_tol: float = 0.0                    # max |dev|/tol over strict outputs
    kinds: dict = field(default_factory=dict)
    surfaces: list = field(default_factory=list)   # surfaces.SurfaceRow per switching surface
    consequential: int = 0                         # near a surface whose flip moves an output
    operating: dict = field(default_factory=dict)  # the same figures over the operating points
    flipped_at: dict = field(default_factory=dict)  # vector -> surfaces whose flip it was answered on

    @property
    def ok(self) -> bool:
        return self.passed == self.n

    @property
    def flipped(self) -> int:
        """Vectors accepted only on a flipped branch (the others agree on the model's)."""
        return self.passed - self.main_branch


def _replay_outputs(rows: np.ndarray, nx: int):
    """Split firmware rows into (status, x_next, v, tau_pd, saturated)."""
    return rows[:, 0], rows[:, 1:1 + nx], rows[:, 1 + nx], rows[:, 2 + nx], rows[:, 3 + nx]


def effective_map(M, n_extra: int):
    """(P, labels): rows of P map [x_ctrl, extra outputs] to the effective state.

    A compensated accumulator hi + res (symbolic.projection.accumulate) moves res
    into hi on a threshold test; float and exact arithmetic may take the test
    differently while hi + res is the same to rounding. The value the firmware
    means is hi + res, so the comparison is made there (errors add: |P| @ tol).
    """
    L = M.layouts["x_ctrl"]
    sl, n = L.slices(), L.size
    rows, labels = [], []
    for name, size in L.fields:
        if name.endswith("_res") or name == "v_res":
            continue
        partner = {"v_acc": "v_res"}.get(name, name + "_res")
        for i in range(size):
            r = np.zeros(n + n_extra)
            r[sl[name].start + i] = 1.0
            if partner in sl:
                r[sl[partner].start + i] = 1.0
            rows.append(r)
            labels.append(name if size == 1 else f"{name}[{i}]")
    for j in range(n_extra):
        r = np.zeros(n + n_extra)
        r[n + j] = 1.0
        rows.append(r)
    return np.array(rows), labels


def _eff(P, a, err=False):
    return a @ (np.abs(P) if err else P).T


#: Replay vectors that are operating points of the loop (the others are probes placed
#: on a switching surface by construction: v = +-v_s, projection edges, limits, v' reversal).
OPERATING_KINDS = ("closed-loop trajectory", "random")


def surface_names(S: Setup) -> dict:
    """Comparison instruction -> switching surface name, of the controller tape."""
    from ...symbolic import projection

    L = S.M.layouts
    return surfaces.comparison_names(S.ctrl, [L["x_ctrl"], None, None, L["p_ctrl"]], projection.RES_TRANSFER)


def compare_replay(S: Setup, vec: Vectors, rows: np.ndarray) -> ReplayResult:
    nx = S.M.layouts["x_ctrl"].size
    status, xn, v, tpd, sat = _replay_outputs(rows, nx)
    P, xlabels = effective_map(S.M, 3)
    got = _eff(P, np.hstack([xn, v[:, None], tpd[:, None], sat[:, None]]))
    n = len(vec.x)
    B = f32_bound(S.ctrl, [vec.x, vec.meas, vec.ref, np.tile(S.p_ctrl, (n, 1))], TANH_F32_ULP)
    want, tol = _eff(P, np.hstack(B.values)), _eff(P, np.hstack(B.errors), err=True)
    ok_alt = np.zeros(n, dtype=bool)
    for alt_val, alt_err in B.alt:
        ok_alt |= within(got, _eff(P, np.hstack(alt_val)), _eff(P, np.hstack(alt_err), err=True))
    main = (status == 0) & within(got, want, tol)
    ok = main | ((status == 0) & B.near & ok_alt)
    inputs = [vec.x, vec.meas, vec.ref, np.tile(S.p_ctrl, (n, 1))]
    joint = _joint_flips(S.ctrl, inputs, got, P, np.flatnonzero(~ok & (status == 0) & B.near), TANH_F32_ULP)
    ok[list(joint)] = True
    labels = xlabels + ["v", "tau_pd", "saturated"]
    res = ReplayResult(n=n, passed=int(ok.sum()), strict=int((~B.near).sum()), flips=int(B.near.sum()),
                       main_branch=int(main.sum()))
    strict = ~B.near & (status == 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(tol > 0, np.abs(got - want) / tol, np.where(got == want, 0.0, np.inf))
    res.max_rel_of_tol = float(np.max(ratio[strict])) if strict.any() else 0.0
    res.surfaces, conseq, res.flipped_at = surfaces.surface_table(S.ctrl, inputs, surface_names(S), got, P,
                                                                  TANH_F32_ULP, joint=joint)
    res.consequential = int(conseq.sum())
    for kind in sorted(set(vec.kind)):
        idx = np.array([k == kind for k in vec.kind])
        res.kinds[kind] = {"n": int(idx.sum()), "passed": int(ok[idx].sum()), "flips": int(B.near[idx].sum()),
                           "main_branch": int(main[idx].sum()), "consequential": int(conseq[idx].sum())}
    op = np.array([k in OPERATING_KINDS for k in vec.kind])
    res.operating = {"n": int(op.sum()), "main_branch": int(main[op].sum()), "passed": int(ok[op].sum()),
                     "near": int(B.near[op].sum()), "consequential": int(conseq[op].sum())}
    for i in np.flatnonzero(~ok)[:10]:
        col = int(np.argmax(np.abs(got[i] - want[i]) - tol[i]))
        res.failures.append((int(i), vec.kind[i], labels[col], float(got[i, col]), float(want[i, col]),
                             float(tol[i, col]), int(status[i])))
    return res


# ---------------------------------------------------------------- closed-loop check
#
# Two checks of the on-target loop:
#  1. shadowing (strict): every step of the target's own trajectory is the
#     model's one-step map of the target's state, within the float32 bound
#     of f32_bound (branch-flip rule as in replay);
#  2. trajectory: y and v against the model's sampled loop, within the
#     first-order propagated float32 bound of loop_bound (every
#     CHECK_EVERY-th sample).  The lockstep criterion of tests/test_sil.py
#     (n * 64 u * max|value|) is reported next to it for comparison.

LOCKSTEP_OPS_PER_STEP = 64   #: tests/test_sil.py's per-step rounding budget (in u)
CHECK_EVERY = 50             #: trajectory checkpoints (cost of the backward sweep)


def _joint_flips(fn, inputs, got, P, rows, tanh_ulp=None, outputs=None) -> dict:
    """surfaces.joint_flips on the given rows (vectors no single flip explains), keyed by row."""
    if not len(rows):
        return {}
    found = surfaces.joint_flips(fn, [x[rows] for x in inputs], got[rows], P,
                                 TANH_F32_ULP if tanh_ulp is None else tanh_ulp, outputs)
    return {int(rows[r]): ks for r, ks in found.items()}


def _accept(got, B: Bound, outputs, P=None) -> tuple[np.ndarray, np.ndarray]:
    """Row-wise: got matches the model or (near a surface) another branch
    (compared through P, the effective-state map, when given)."""
    P = np.eye(got.shape[1]) if P is None else P
    got = _eff(P, got)
    want = _eff(P, np.hstack([B.values[i] for i in outputs]))
    tol = _eff(P, np.hstack([B.errors[i] for i in outputs]), err=True)
    ok = within(got, want, tol)
    for alt_val, alt_err in B.alt:
        ok |= B.near & within(got, _eff(P, np.hstack([alt_val[i] for i in outputs])),
                              _eff(P, np.hstack([alt_err[i] for i in outputs]), err=True))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(tol > 0, np.abs(got - want) / tol, np.where(got == want, 0.0, np.inf))
    strict_ratio = np.where(B.near, 0.0, ratio.max(axis=1))
    return ok, strict_ratio


def shadow_check(S: Setup, xp0, xc0, rows, refs):
    """Each target step against the model's map of the target's own state.

    Returns (ok per sample, branch flips, max strict |dev|/tol, controller surface rows)."""
    npl, nxc = S.M.layouts["x_plant"].size, S.M.layouts["x_ctrl"].size
    n = len(refs)
    xp = np.vstack([xp0, rows[:, :npl]])
    xc = np.vstack([xc0, rows[:, npl:npl + nxc]])
    v = rows[:, npl + nxc]
    inputs = [xc[:-1], xp[:-1, :2], refs, np.tile(S.p_ctrl, (n, 1))]
    Bc = f32_bound(S.ctrl, inputs, TANH_F32_ULP)
    got, P = np.hstack([xc[1:], v[:, None]]), effective_map(S.M, 1)[0]
    ok_c, r_c = _accept(got, Bc, (0, 1), P)
    joint = _joint_flips(S.ctrl, inputs, _eff(P, got), P, np.flatnonzero(~ok_c & Bc.near), TANH_F32_ULP, (0, 1))
    ok_c[list(joint)] = True
    p_in = [xp[:-1], xc[:-1, S.v_index:S.v_index + 1], v[:, None], np.full((n, 1), S.Ts), np.tile(S.p_plant, (n, 1))]
    Bp = f32_bound(S.plant, p_in)
    ok_p, r_p = _accept(xp[1:], Bp, (0,))
    joint_p = _joint_flips(S.plant, p_in, xp[1:], np.eye(xp.shape[1]), np.flatnonzero(~ok_p & Bp.near),
                           LIBM_ULP, (0,))
    ok_p[list(joint_p)] = True
    rows, _, _ = surfaces.surface_table(S.ctrl, inputs, surface_names(S), _eff(P, got), P, TANH_F32_ULP, (0, 1),
                                        joint=joint)
    return ok_c & ok_p, int(Bc.near.sum() + Bp.near.sum()), float(max(r_c.max(), r_p.max())), rows


def _branch_spread(B: Bound, i: int) -> np.ndarray:
    """Largest |other branch - model| + that branch's extra bound, of output i
    (0 where no surface is near): added to the model's bound it covers every
    branch the float code may take."""
    spread = np.zeros_like(B.values[i])
    for alt_val, alt_err in B.alt:
        spread = np.maximum(spread, np.abs(alt_val[i] - B.values[i]) + np.maximum(alt_err[i] - B.errors[i], 0))
    return spread


def _local_errors(S: Setup, Z: np.ndarray, V: np.ndarray, refs: np.ndarray):
    """delta_k: float32 error bound of z_{k+1} = F(z_k) made in step k alone
    (plant rows, then controller rows) and of v_k, branch flips included.
    The command's own error enters the plant through |d x_plant' / d v1|."""
    npl = S.M.layouts["x_plant"].size
    n = len(refs)
    xp, xc = Z[:-1, :npl], Z[:-1, npl:]
    Bc = f32_bound(S.ctrl, [xc, xp[:, :2], refs, np.tile(S.p_ctrl, (n, 1))], TANH_F32_ULP)
    e_xc = Bc.errors[0] + _branch_spread(Bc, 0)
    e_v = (Bc.errors[1] + _branch_spread(Bc, 1)).ravel()
    v0 = xc[:, S.v_index:S.v_index + 1]
    Bp = f32_bound(S.plant, [xp, v0, V[:, None], np.full((n, 1), S.Ts), np.tile(S.p_plant, (n, 1))])
    xs, a, b = ca.SX.sym("xp", npl), ca.SX.sym("v0"), ca.SX.sym("v1")
    dp = ca.Function("dp", [xs, a, b], [ca.jacobian(S.plant(xs, a, b, S.Ts, S.p_plant), b)]).map(n)
    dxp_dv = np.abs(np.asarray(dp(xp.T, v0.T, V[None, :]))).T
    e_xp = Bp.errors[0] + _branch_spread(Bp, 0) + dxp_dv * e_v[:, None]
    return np.hstack([e_xp, e_xc]), e_v, int(Bc.near.sum() + Bp.near.sum())


def _jacobians(S: Setup, Z: np.ndarray, refs: np.ndarray, idx=None):
    """A_k = d z_{k+1}/d z_k and c_k = d v_k/d z_k of the model loop at z_k."""
    F = _loop_step_function(S)
    z, r = F.sx_in(0), F.sx_in(1)
    zn, v = F(z, r)
    idx = np.arange(len(refs)) if idx is None else idx
    J = ca.Function("J", [z, r], [ca.jacobian(zn, z), ca.jacobian(v, z)]).map(len(idx))
    A, c = J(Z[idx].T, refs[idx].T)
    nz = Z.shape[1]
    # map() concatenates horizontally: column j + nz*k of A is A_k[:, j]
    A = np.asarray(A).reshape(nz, len(idx), nz).transpose(1, 0, 2)
    c = np.asarray(c).reshape(len(idx), nz)
    return A, c


def loop_spectral_radius(S: Setup, Z, refs, every: int = 10) -> float:
    """Largest one-step spectral radius of the model's sampled loop along Z."""
    A, _ = _jacobians(S, Z, refs, np.arange(0, len(refs), every))
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def loop_bound(S: Setup, Z, V, refs, every: int = CHECK_EVERY):
    """First-order float32 bounds of y and v along the closed loop.

    The float32 loop is the model loop with a local error d_k, |d_k| <=
    delta_k, added to z_{k+1} at each step.  To first order the deviation at
    sample N is  dev(z_N) = sum_k Phi(N, k+1) d_k  with the model's signed
    state-transition matrices Phi(N, j) = A_{N-1}..A_j, so for an output row r
    |r . dev(z_N)| <= sum_k |r Phi(N, k+1)| . delta_k  (absolute values after
    the products, so contracting modes keep contracting).  y_N = z_N[0]:
    r = e_0; v_N = g(z_N): r = c_N, plus v's own local error.  One backward
    sweep carries the rows of every checkpoint N at once.

    Returns (checkpoints N, bound |dy| at z_N, bound |dv_N|, flips).
    """
    n = len(refs)
    delta, e_v, flips = _local_errors(S, Z, V, refs)
    A, c = _jacobians(S, Z, refs)
    checks = np.arange(every, n, every)
    rows = np.zeros((2 * len(checks), Z.shape[1]))
    rows[0::2, 0] = 1.0
    rows[1::2] = c[checks]
    start = np.repeat(checks, 2)          # row of checkpoint N is live for k < N
    acc = np.zeros(len(rows))
    for k in range(n - 1, -1, -1):
        live = start > k
        acc[live] += np.abs(rows[live]) @ delta[k]
        rows[live] = rows[live] @ A[k]
    return checks, acc[0::2], acc[1::2] + e_v[checks], flips


@dataclass
class LoopResult:
    n: int
    shadow_passed: int        # samples whose step matches the model's map (of n)
    shadow_flips: int         # near a switching surface (another branch accepted)
    shadow_max_ratio: float   # max strict |dev|/tol of the shadow check (<= 1)
    max_dev_y: float          # |y_target - y_model| over the whole trajectory
    max_dev_v: float
    ratio_y: float            # max over checkpoints of |dev| / propagated bound (<= 1)
    ratio_v: float
    max_bound_y: float        # largest propagated bound at a checkpoint
    max_bound_v: float
    loop_flips: int           # model-loop steps near a switching surface
    lockstep_y: float         # tests/test_sil.py criterion n * 64 u max|y|, for comparison
    lockstep_v: float
    spectral_radius: float    # of the model loop's one-step Jacobian along the trajectory
    status_ok: bool
    rms_tracking: float       # RMS of y_d - y on the target, for context
    shadow_surfaces: list = field(default_factory=list)  # controller steps per switching surface

    @property
    def ok(self) -> bool:
        return (self.status_ok and self.shadow_passed == self.n
                and self.ratio_y <= 1.0 and self.ratio_v <= 1.0)


def _ratio(dev, bound):
    with np.errstate(divide="ignore", invalid="ignore"):
        return float(np.max(np.where(bound > 0, dev / bound, np.where(dev == 0, 0.0, np.inf))))


def compare_loop(S: Setup, xp0, Z, V, rows, refs) -> LoopResult:
    """Target rows (x_plant_next, x_ctrl_next, v, status) against the model loop."""
    npl, nxc = S.M.layouts["x_plant"].size, S.M.layouts["x_ctrl"].size
    n = len(refs)
    ok, flips, ratio, shadow_surfaces = shadow_check(S, xp0, Z[0, npl:], rows, refs)
    y_t, v_t, status = rows[:, 0], rows[:, npl + nxc], rows[:, npl + nxc + 1]
    dev_y, dev_v = np.abs(y_t - Z[1:, 0]), np.abs(v_t - V)   # target row k holds z_{k+1}
    checks, b_y, b_v, loop_flips = loop_bound(S, Z, V, refs)
    budget = n * LOCKSTEP_OPS_PER_STEP * U32
    return LoopResult(
        n=n, shadow_passed=int(ok.sum()), shadow_flips=flips, shadow_max_ratio=ratio,
        max_dev_y=float(dev_y.max()), max_dev_v=float(dev_v.max()),
        ratio_y=_ratio(dev_y[checks - 1], b_y), ratio_v=_ratio(dev_v[checks], b_v),
        max_bound_y=float(b_y.max()), max_bound_v=float(b_v.max()), loop_flips=loop_flips,
        lockstep_y=budget * float(np.max(np.abs(Z[1:, 0]))), lockstep_v=budget * float(np.max(np.abs(V))),
        spectral_radius=loop_spectral_radius(S, Z, refs), status_ok=bool(np.all(status == 0)),
        rms_tracking=float(np.sqrt(np.mean((y_t - refs[:, 0]) ** 2))), shadow_surfaces=shadow_surfaces)


# ---------------------------------------------------------------- driver


@dataclass
class PilResult:
    replay: ReplayResult
    loop: LoopResult

    @property
    def ok(self) -> bool:
        return self.replay.ok and self.loop.ok

    def summary(self) -> str:
        r, lp = self.replay, self.loop
        return (f"pil: {'PASS' if self.ok else 'FAIL'}: replay {r.passed}/{r.n} vectors agree, "
                f"{r.main_branch} on the model's branch ({r.main_branch / r.n:.1%}), {r.flipped} on a flipped "
                f"one ({r.flips} near a switching surface, {r.consequential} near one whose flip moves an "
                f"output; strict max |dev|/tol {r.max_rel_of_tol:.3g}); "
                f"closed loop {lp.n} samples on target: {lp.shadow_passed}/{lp.n} steps match the model's "
                f"map ({lp.shadow_flips} flips); vs model loop max|dy| {lp.max_dev_y:.3g}, max|dv| "
                f"{lp.max_dev_v:.3g}, dev/bound y {lp.ratio_y:.3g} v {lp.ratio_v:.3g}")


def run_replay(S: Setup, elf: Path, n_vectors: int, seed: int = 0) -> ReplayResult:
    vec = replay_vectors(S, n_vectors, seed)
    rows = _qemu_rows(elf, replay_input(S, vec), len(vec.x), timeout=60 + n_vectors / 100)
    return compare_replay(S, vec, rows)


def run_loop(S: Setup, elf: Path, n_samples: int = MIN_LOOP_SAMPLES) -> LoopResult:
    refs = references(S, n_samples)
    xp0 = f32(S.M.x0("x_plant"))
    Z, V = model_loop(S, refs, xp0)
    rows = _qemu_rows(elf, loop_input(S, refs, xp0), n_samples, timeout=60 + n_samples / 500)
    return compare_loop(S, xp0, Z, V, rows, refs)


def run_pil(cfg, n_vectors: int, n_loop: int = MIN_LOOP_SAMPLES, work_dir: Path | None = None) -> PilResult:
    """Generate the float C for cfg, build the PIL firmware in a temporary
    folder (or work_dir), run replay and closed loop on QEMU."""
    S = setup(cfg)
    with tempfile.TemporaryDirectory(prefix="piezoctl-pil-") as tmp:
        base = Path(work_dir) if work_dir is not None else Path(tmp)
        elf = build_pil_firmware(render_c(cfg, base / "gen"), base / "build")
        return PilResult(run_replay(S, elf, n_vectors), run_loop(S, elf, max(n_loop, MIN_LOOP_SAMPLES)))
