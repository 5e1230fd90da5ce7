"""The rule table: every config key's type and physically meaningful range, and the
orderings between keys, as data.

One table serves two checkers, so they cannot drift apart:

* :mod:`piezoctl.config` validates a config against :data:`RULES` and
  :data:`CROSS` (``validate`` raises ``ConfigError("<key>: <rule>")``);
* the C generator emits the same checks into ``piezo_ctrl_init`` from
  :func:`init_checks`, the rows for the fields of the parameter struct and of its
  ``init`` sub-struct.

A row of either table means ``lo ⋖ x ⋖ hi`` where the two comparisons are given by
``kind`` in interval notation:

* ``"()"``: lo < x < hi, ``"(]"``: lo < x <= hi, ``"[)"``: lo <= x < hi,
  ``"[]"``: lo <= x <= hi;
* a bound of ``None`` is no bound on that side;
* a float bound is a literal;
* a bound that is a plain name (``"theta_p_max"``) is another field of the same
  struct, compared element by element for arrays;
* a bound that is a dotted config key (``"target.sample_period_min"``) is that
  key's value, baked in at generation (the C header's ``PIEZO_CTRL_TS_MIN``).

Every number must also be finite; that is checked first, for every key and every
field, and is not repeated in the rows.

Ranges are in the units of docs/config.md (the paper's numbers as printed: µm, V, s,
and m in kg, k in N/µm). Each range is wide enough for any piezo stage and amplifier
and narrow enough that the pipeline's arithmetic (double on the host, float32 on
the MCU) stays finite over it; docs/config.md gives the reason of each.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Union

__all__ = ["Rule", "Cross", "InitCheck", "RULES", "CROSS", "rule", "init_checks",
           "N_SIGMOID_MAX", "N_JUMP_MAX", "N_THETA_MAX", "SEED_MAX", "rule_text"]

Bound = Union[float, str, None]

#: Largest seed: numpy's generators take any non-negative integer; TOML integers are int64.
SEED_MAX = 2 ** 63 - 1
#: Largest network: piezo_ctrl_init's check tables index the parameter struct (as reals:
#: 28 + 5 n_sigmoid parameters, then n_theta + 8 initial values) and a pool of constants;
#: 24 sigmoids with 20 jump units per point is the largest whose tables index with unsigned
#: char in the paper formulation (the sampled one's larger set switches them to unsigned
#: short; tests/test_cli.py generates it in both). N_THETA_MAX = 24 + 3*20.
N_SIGMOID_MAX, N_JUMP_MAX = 24, 20
N_THETA_MAX = N_SIGMOID_MAX + 3 * N_JUMP_MAX

GAIN_MAX = 1e9     # gains: 9 decades above the paper's; float32 products of two stay < 1e38
STATE_MAX = 1e6    # µm (1 m) or V: beyond any piezo stroke or amplifier
RATE_MAX = 1e12    # µm/s, V/s


@dataclass(frozen=True)
class Rule:
    """Type and range of one config key.

    kind: ``"float"``, ``"int"``, ``"float3"`` (array of 3 floats), ``"floats"`` (array of
    1 to 64 floats) or ``"str"``.
    interval, lo, hi: the range (see the module docstring); for ``float3`` lo and hi
    may be 3-tuples, one bound per element. choices: allowed strings. unit and why:
    for docs/config.md. field: the parameter-struct field of ``piezo_ctrl_params``
    this key feeds (``"init.<name>"`` for the init sub-struct), or None.
    """
    key: str
    kind: str
    interval: str = "[]"
    lo: object = None
    hi: object = None
    choices: tuple = ()
    unit: str = "-"
    why: str = ""
    field: str | None = None

    def bound(self, which: str, i: int | None = None):
        b = self.lo if which == "lo" else self.hi
        return b[i] if isinstance(b, tuple) else b


@dataclass(frozen=True)
class Cross:
    """An ordering between keys: ``lo ⋖ key ⋖ hi`` with bounds naming other keys
    (dotted), element by element for arrays. ``derived`` bounds are written as
    an expression name handled by piezoctl.config (``"mu_min"`` = a_min/a_max)."""
    key: str
    interval: str
    lo: Bound
    hi: Bound
    why: str = ""


def _f(key, interval, lo, hi, unit="-", why="", field=None):
    return Rule(key, "float", interval, lo, hi, unit=unit, why=why, field=field)


def _gain(name, lo_open=True, unit="-", why="a gain; positive, as the stability proof needs"):
    return _f(f"gains.{name}", "(]" if lo_open else "[]", 0.0, GAIN_MAX, unit, why, field=name)


def _state(key, unit, why, field=None, hi=STATE_MAX):
    return _f(key, "[]", -hi, hi, unit, why, field)


_M, _B, _K, _C = (1e-6, 1e3), (0.0, 1e6), (1e-3, 1e9), (1e-4, 1e4)  # plant ranges (as printed)
#: the largest theta_p = [m/(kc), b/(kc), 1/c] over the plant ranges
_THETA_HI = (_M[1] / (_K[0] * _C[0]), _B[1] / (_K[0] * _C[0]), 1.0 / _C[0])

#: the reference feedforward's gains (V per µm of y_d, V s per µm/s of y_d'): at most the inverse
#: of the smallest piezo gain plant.c (for kappa_ffd: a lead of at most 1 s on it); either sign
#: (they supply what the loop's own feedforward leaves, or remove an excess)
_KAPPA_MAX = 1.0 / _C[0]
_KAPPA_WHY = "a feedforward gain in V/µm, |kappa| <= 1/min plant.c"
_KAPPAD_WHY = "a feedforward gain in V s/µm, |kappa_d| <= 1 s/min plant.c"

RULES: dict[str, Rule] = {r.key: r for r in [
    # plant (18), units as printed
    _f("plant.m", "[]", *_M, "kg", "a moving mass from 1 mg to 1 t"),
    _f("plant.b", "[]", *_B, "N s/µm", "damping; 0 = undamped"),
    _f("plant.k", "[]", *_K, "N/µm", "k/m <= 1e15: omega_n below 3e7 rad/s"),
    _f("plant.c", "[]", *_C, "µm/V", "piezo gain from 0.1 nm/V to 1 cm/V"),
    # hysteresis (1)-(16)
    Rule("hysteresis.model", "str", choices=("piezo", "piecewise_linear", "bouc_wen", "prandtl_ishlinskii")),
    _f("hysteresis.alpha", "(]", 0.0, 1e3, "1/V", "Duhem rate; 1e3/V is a jump within 1 mV"),
    _f("hysteresis.a", "(]", 0.0, 1e3),
    _f("hysteresis.b_bar", "(]", 0.0, 1e3),
    _f("hysteresis.v_s", "(]", 0.0, STATE_MAX, "V", "within the amplifier range", field="v_s"),
    _f("hysteresis.a1", "(]", 0.0, 1e3),
    _f("hysteresis.a2", "(]", 0.0, 1e3),
    _f("hysteresis.a3", "()", 0.0, 1.0),
    # plant-side alternatives (symbolic/bouc_wen.py, symbolic/prandtl_ishlinskii.py), gains as a
    _f("hysteresis.bw_d", "(]", 0.0, 1e3, why="Bouc-Wen d: tau per volt"),
    _f("hysteresis.bw_A", "[]", 0.0, 1e3, why="Bouc-Wen A: tau per volt; 0 = no hysteresis"),
    _f("hysteresis.bw_beta", "[]", 0.0, 1e3, "1/V", "Bouc-Wen beta; 1e3/V saturates h within 1 mV"),
    _f("hysteresis.bw_gamma", "[]", -1e3, 1e3, "1/V", "Bouc-Wen gamma, as beta"),
    _f("hysteresis.pi_r_max", "(]", 0.0, STATE_MAX, "V", "widest play threshold, within the amplifier range"),
    Rule("hysteresis.pi_weights", "floats", "[]", 0.0, 1e3, unit="tau per volt",
         why="play weights, non-negative (a monotone loop), 1 to 64 of them"),
    # network (17), (26), (27)
    Rule("network.n_sigmoid", "int", "[]", 1, N_SIGMOID_MAX,
         why="the init check tables (N_SIGMOID_MAX); >= 1: C has no zero-length V_2 array"),
    Rule("network.n_jump", "int", "[]", 1, N_JUMP_MAX, why="the init check tables (N_JUMP_MAX)"),
    _f("network.jump_shape", "(]", 0.0, 1e3, field="jump_shape"),
    Rule("network.seed", "int", "[]", 0, SEED_MAX),
    _f("network.sigmoid_weight_scale", "(]", 0.0, 1e3, why="std of the first-layer weights"),
    # gains
    _gain("lambda_p", unit="1/s"), _gain("k_pd"), _gain("k_b"), _gain("eta"), _gain("gamma"),
    _gain("beta"), _gain("K_pr", unit="1/s"), _gain("L1", unit="1/s"),
    _gain("L2", lo_open=False, why="a gain; 0 switches the term off"),
    _gain("Gamma"), _gain("k_p1", lo_open=False, why="leakage; 0 switches it off"),
    _f("gains.young_weight", "(]", 0.0, GAIN_MAX, why="Young's weight eps; positive"),
    _gain("gamma_ff", lo_open=False, unit="V/µm^3",
          why="gain of the sampled formulation's feedforward law (FF) on y_d'; 0 switches it off"),
    _gain("gamma_ffd", lo_open=False, unit="V s^2/µm^3",
          why="gain of the sampled formulation's feedforward law (FF) on y_d''; 0 switches it off"),
    _gain("sigma_theta", lo_open=False, unit="1/s",
          why="leakage rate of the sampled formulation's (45) toward theta_p_hat(0); 0 = (45) as printed; "
              "the projection box bounds theta_p_hat at any rate, GAIN_MAX keeps sigma*Ts*theta finite "
              "in float32; sigma*Ts <= 1 for a step that does not overshoot theta_p_hat(0)"),
    # controller: the paper's formulation or the sampled-data one (symbolic/sampled.py)
    Rule("controller.formulation", "str", choices=("paper", "sampled")),
    _f("controller.velocity_bandwidth", "(]", 0.0, GAIN_MAX, "rad/s",
       "omega_v of the sampled formulation's velocity estimator; any omega_v*Ts > 0 is stable "
       "(poles exp(-omega_v*Ts))", field="omega_v"),
    # observer: (33)-(35) or the plant-model observer (symbolic/plant_observer.py)
    Rule("observer.kind", "str", choices=("paper", "plant-model")),
    _f("observer.bandwidth", "(]", 0.0, GAIN_MAX, "rad/s",
       "K_o of the plant-model observer's low-pass; any K_o*Ts > 0 is stable (exact step)",
       field="K_o"),
    # bounds
    _f("bounds.a_min", "(]", 0.0, GAIN_MAX),
    _f("bounds.a_max", "(]", 0.0, GAIN_MAX),
    Rule("bounds.theta_p_min", "float3", "(]", 0.0, _THETA_HI, unit="as theta_p",
         why="theta_p = [m/(kc), b/(kc), 1/c] > 0 over the plant ranges", field="theta_p_min"),
    Rule("bounds.theta_p_max", "float3", "(]", 0.0, _THETA_HI, unit="as theta_p",
         why="as theta_p_min", field="theta_p_max"),
    _f("bounds.K_a_hat_min", "(]", 0.0, GAIN_MAX, field="K_a_hat_min"),
    _f("bounds.K_a_hat_max", "(]", 0.0, GAIN_MAX, field="K_a_hat_max"),
    _f("bounds.W_1N", "(]", 0.0, GAIN_MAX),
    _f("bounds.eps_1N", "[]", 0.0, GAIN_MAX),
    _f("bounds.M_tau", "(]", 0.0, STATE_MAX, "V"),
    _f("bounds.kappa_ff_min", "[]", -_KAPPA_MAX, _KAPPA_MAX, "V/µm", _KAPPA_WHY, field="kappa_ff_min"),
    _f("bounds.kappa_ff_max", "[]", -_KAPPA_MAX, _KAPPA_MAX, "V/µm", _KAPPA_WHY, field="kappa_ff_max"),
    _f("bounds.kappa_ffd_min", "[]", -_KAPPA_MAX, _KAPPA_MAX, "V s/µm", _KAPPAD_WHY, field="kappa_ffd_min"),
    _f("bounds.kappa_ffd_max", "[]", -_KAPPA_MAX, _KAPPA_MAX, "V s/µm", _KAPPAD_WHY, field="kappa_ffd_max"),
    # initial
    _state("initial.y_hat", "µm", "a position", "init.y_hat"),
    _state("initial.tau_hat", "V", "a hysteresis state, in units of v", "init.tau_hat"),
    Rule("initial.theta_p_hat", "float3", "[]", 0.0, _THETA_HI, unit="as theta_p",
         field="init.theta_p_hat"),
    _f("initial.mu_hat", "(]", 0.0, 1.0, field="init.mu_hat"),
    _f("initial.K_a_hat", "(]", 0.0, GAIN_MAX, field="init.K_a_hat"),
    _state("initial.W_hat", "-", "an output weight", "init.W_hat"),
    _state("initial.v", "V", "a command", "init.v"),
    _state("initial.y", "µm", "a position"),
    _state("initial.y_dot", "µm/s", "a velocity", hi=RATE_MAX),
    _state("initial.tau_pr", "V", "a hysteresis state, in units of v"),
    _f("initial.kappa_ff", "[]", -_KAPPA_MAX, _KAPPA_MAX, "V/µm", _KAPPA_WHY, field="init.kappa_ff"),
    _f("initial.kappa_ffd", "[]", -_KAPPA_MAX, _KAPPA_MAX, "V s/µm", _KAPPAD_WHY, field="init.kappa_ffd"),
    # reference
    _f("reference.amplitude", "(]", 0.0, STATE_MAX, "µm"),
    _f("reference.frequency_hz", "(]", 0.0, 1e6, "Hz"),
    # simulation
    _f("simulation.duration", "(]", 0.0, 1e4, "s", "up to about 3 h of simulated time"),
    _f("simulation.rtol", "[)", 1e-15, 1.0, why="not below double precision"),
    _f("simulation.atol", "[]", 1e-20, 1e3),
    Rule("simulation.substeps", "int", "[]", 1, 100, why="the plant step is unrolled: 100 builds in about 4 s"),
    # target
    _f("target.sample_period", "[]", 1e-9, 1.0, "s", "1 ns to 1 s", field="Ts"),
    Rule("target.precision", "str", choices=("float", "double")),
    _f("target.v_min", "[]", -STATE_MAX, STATE_MAX, "V", field="v_min"),
    _f("target.v_max", "[]", -STATE_MAX, STATE_MAX, "V", field="v_max"),
    _f("target.dv_max", "(]", 0.0, RATE_MAX, "V/s", field="dv_max"),
    _f("target.sample_period_min", "[]", 1e-9, 1.0, "s"),
    _f("target.sample_period_max", "[]", 1e-9, 1.0, "s"),
    _f("target.min_gain_margin", "[]", 1.0, 100.0, "-",
       "1 demands stability only; a gain margin above 100 (40 dB) is no design requirement"),
    _f("target.min_phase_margin_deg", "[]", 0.0, 90.0, "deg",
       "0 demands stability only; 90 deg is the most a loop with an integrator reaches"),
    # measurement
    _f("measurement.noise_y", "[]", 0.0, STATE_MAX, "µm"),
    _f("measurement.noise_y_dot", "[]", 0.0, RATE_MAX, "µm/s"),
    _f("measurement.quant_y", "[]", 0.0, STATE_MAX, "µm"),
    _f("measurement.quant_y_dot", "[]", 0.0, RATE_MAX, "µm/s"),
    Rule("measurement.y_dot_source", "str", choices=("measured", "differenced")),
    Rule("measurement.seed", "int", "[]", 0, SEED_MAX),
    _state("measurement.offset_y", "µm", "the sensor's zero offset: identify predict adds it"),
    # campaign (piezoctl.campaign): a drawn value is x0 (1 + r (2u - 1)), u in [0, 1), for a
    # relative half-width r < 1 (the value keeps its sign); a maximum is u times it
    Rule("campaign.sampler", "str", choices=("sobol", "lhs")),
    Rule("campaign.periods", "int", "[]", 2, 1000, why="reference periods per case; the last is judged, "
         "so at least one follows the first"),
    Rule("campaign.substeps", "int", "[]", 1, 100, why="plant RK4 substeps per sample in the campaign's plant "
         "step (unrolled, as simulation.substeps)"),
    *[_f(f"campaign.{p}", "[)", 0.0, 1.0, why=f"relative half-width of plant.{p}") for p in "mbkc"],
    _f("campaign.hysteresis", "[)", 0.0, 1.0, why="relative half-width of each hysteresis parameter"),
    *[_f(f"campaign.share_{m}", "[]", 0.0, 1.0, why="share of the cases with this plant hysteresis")
      for m in ("duhem", "bouc_wen", "prandtl_ishlinskii")],
    _f("campaign.noise_y", "[]", 0.0, 1.0, "A", "largest noise std on y, a fraction of the amplitude"),
    _f("campaign.noise_y_dot", "[]", 0.0, 1.0, "A 2 pi f", "largest noise std on y', a fraction of the peak rate"),
    _f("campaign.quant_y", "[]", 0.0, 1.0, "A", "largest quantization step of y"),
    _f("campaign.quant_y_dot", "[]", 0.0, 1.0, "A 2 pi f", "largest quantization step of y'"),
    _f("campaign.jitter", "[]", 0.0, 0.5, "Ts", "largest relative deviation of one sample interval; "
       "<= 0.5 keeps every interval >= Ts/2"),
    _f("campaign.amplitude", "[)", 0.0, 1.0, why="relative half-width of reference.amplitude"),
    _f("campaign.frequency", "[)", 0.0, 1.0, why="relative half-width of reference.frequency_hz"),
    _f("campaign.pass_rms_fraction", "(]", 0.0, 1.0, "A", "RMS |e_p| over the last period, at most"),
    _f("campaign.pass_max_fraction", "(]", 0.0, 1.0, "A", "max |e_p| over the last period, at most"),
    _f("campaign.min_pass_rate", "[]", 0.0, 1.0, why="exit 0 at or above this pass rate"),
]}
# the gains feed the struct field of the same name
for _k in [k for k in RULES if k.startswith("gains.") and k != "gains.young_weight"]:
    assert RULES[_k].field == _k.split(".")[1]

#: Orderings, checked after every key's own range, in this order.
CROSS: tuple[Cross, ...] = (
    # the boxes and limits first, then what must lie inside them
    Cross("bounds.a_min", "()", None, "bounds.a_max", "mu_min = a_min/a_max < 1"),
    Cross("bounds.theta_p_min", "()", None, "bounds.theta_p_max", "a box with room inside"),
    Cross("bounds.K_a_hat_min", "()", None, "bounds.K_a_hat_max", "a box with room inside"),
    Cross("bounds.kappa_ff_min", "()", None, "bounds.kappa_ff_max", "a box with room inside"),
    Cross("bounds.kappa_ffd_min", "()", None, "bounds.kappa_ffd_max", "a box with room inside"),
    Cross("target.v_min", "()", None, "target.v_max", "a non-empty amplifier range"),
    Cross("target.sample_period", "[]", "target.sample_period_min", "target.sample_period_max",
          "within the range init accepts"),
    Cross("initial.theta_p_hat", "[]", "bounds.theta_p_min", "bounds.theta_p_max", "start in the box"),
    Cross("initial.mu_hat", "[]", "mu_min", 1.0, "mu_hat in [a_min/a_max, 1]"),
    Cross("initial.K_a_hat", "[]", "bounds.K_a_hat_min", "bounds.K_a_hat_max", "start in the box"),
    Cross("initial.kappa_ff", "[]", "bounds.kappa_ff_min", "bounds.kappa_ff_max", "start in the box"),
    Cross("initial.kappa_ffd", "[]", "bounds.kappa_ffd_min", "bounds.kappa_ffd_max", "start in the box"),
    Cross("initial.v", "[]", "target.v_min", "target.v_max", "start within the amplifier"),
    Cross("reference.frequency_hz", "()", None, "nyquist", "below the Nyquist rate 1/(2 Ts)"),
    Cross("simulation.duration", "[]", "target.sample_period", None, "at least one sample of the loop"),
)


def rule(key: str) -> Rule:
    """The rule of a dotted config key (``KeyError`` if there is none)."""
    return RULES[key]


class InitCheck(NamedTuple):
    """One check of piezo_ctrl_init: ``lo ⋖ field ⋖ hi`` per *kind*.

    field: a member of ``piezo_ctrl_params`` (``"init.<name>"``: of its init
    sub-struct); lo/hi: None, a literal, a plain member name (same struct) or a
    dotted config key baked in at generation. group: the error code's suffix,
    ``PIEZO_CTRL_ERR_PARAM_<group>``. key: the config key the rule comes from.
    """
    field: str
    kind: str
    lo: Bound
    hi: Bound
    group: str
    key: str


_GROUP = {"gains": "GAIN", "hysteresis": "GAIN", "network": "GAIN", "controller": "GAIN",
          "observer": "GAIN", "bounds": "BOUNDS", "initial": "INIT"}


def _group(key: str, field: str) -> str:
    if field in ("v_min", "v_max", "dv_max"):
        return "LIMITS"
    if field == "Ts":
        return "TS"
    return _GROUP[key.split(".")[0]]


_GROUP_ORDER = ("GAIN", "BOUNDS", "LIMITS", "TS", "INIT")


def init_checks() -> list[InitCheck]:
    """Rows ``InitCheck(field, kind, lo, hi, group, key)`` that piezo_ctrl_init enforces.

    Generated from :data:`RULES` (the range of each key that has a ``field``) and
    :data:`CROSS` (the orderings between those keys), plus the members derived
    from several keys: ``mu_min = a_min/a_max`` in (0, 1), ``mu_max = 1`` in (0, 1]
    with mu_min < mu_max, ``tau_p0`` (= initial.tau_hat) in its range, ``theta_p_0``
    (= initial.theta_p_hat, the sampled formulation's) in its range and its box, and for
    the init struct ``mu_hat`` in [mu_min, mu_max]. ``V_2`` (the fixed first-layer
    weights) has only the finiteness check, which precedes every row. ``omega_v`` (the
    sampled formulation) and ``K_o`` (the plant-model observer) are members only in those
    configurations; the C generator skips a row whose member its struct lacks.

    Rows come grouped by error code, in the order GAIN, BOUNDS, LIMITS, TS, INIT;
    within a group, ranges before orderings, in table order. Example rows::

        InitCheck("k_pd", "(]", 0.0, 1e9, "GAIN", "gains.k_pd")
        InitCheck("theta_p_min", "()", None, "theta_p_max", "BOUNDS", "bounds.theta_p_min")
        InitCheck("Ts", "[]", "target.sample_period_min", "target.sample_period_max", "TS", ...)
        InitCheck("init.v", "[]", "v_min", "v_max", "INIT", "initial.v")
    """
    field_of = {r.key: r.field for r in RULES.values() if r.field}
    tau, th = RULES["initial.tau_hat"], RULES["initial.theta_p_hat"]
    rows = [InitCheck(r.field, r.interval, r.lo, r.hi, _group(r.key, r.field), r.key)
            for r in RULES.values() if r.field]
    rows += [InitCheck("mu_min", "()", 0.0, 1.0, "BOUNDS", "bounds.a_min"),
             InitCheck("mu_max", "(]", 0.0, 1.0, "BOUNDS", "bounds.a_max"),
             InitCheck("tau_p0", tau.interval, tau.lo, tau.hi, "INIT", tau.key),
             # theta_p_0 (= initial.theta_p_hat, the leakage's anchor of the sampled formulation)
             InitCheck("theta_p_0", th.interval, th.lo, th.hi, "INIT", th.key),
             InitCheck("theta_p_0", "[]", "theta_p_min", "theta_p_max", "INIT", th.key)]
    for c in CROSS:
        f = field_of.get(c.key)
        if f is None:
            continue
        if c.key == "target.sample_period":  # the verified Ts range: config values, baked in
            lo, hi = c.lo, c.hi
        elif c.key == "initial.mu_hat":
            lo, hi = "mu_min", "mu_max"
        else:
            lo, hi = (field_of[b].removeprefix("init.") if b else None for b in (c.lo, c.hi))
        rows.append(InitCheck(f, c.interval, lo, hi, _group(c.key, f), c.key))
    rows.append(InitCheck("mu_min", "()", None, "mu_max", "BOUNDS", "bounds.a_min"))
    return sorted(rows, key=lambda r: _GROUP_ORDER.index(r.group))


def _num(x) -> str:
    """Short form of a bound: 0, 1, 0.5, 1e9, 1e-6, 2^63-1."""
    if x == SEED_MAX:
        return "2^63-1"
    if isinstance(x, int):
        return str(x)
    t = f"{x:.6g}"
    return t.replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")


def _side(interval, lo, hi, lo_text, hi_text):
    parts = []
    if lo is not None:
        parts.append(f"{lo_text or _num(lo)} {'<' if interval[0] == '(' else '<='} ")
    parts.append("·")
    if hi is not None:
        parts.append(f" {'<' if interval[1] == ')' else '<='} {hi_text or _num(hi)}")
    return "".join(parts)


_NAMED = {"mu_min": "bounds.a_min/bounds.a_max", "nyquist": "1/(2 target.sample_period)"}


def rule_text(key: str) -> str:
    """The rule of a key as docs/config.md states it, e.g. ``0 < · <= 1e9; · < a_max``
    (element-wise for arrays; orderings name the other key without its table when
    it is in the same table)."""
    r = RULES[key]
    if r.kind == "str":
        return "one of " + ", ".join(f"`{c}`" for c in r.choices)
    table = key.split(".")[0]

    def name(b):
        if not isinstance(b, str):
            return None
        b = _NAMED.get(b, b)
        return b.split(".", 1)[1] if b.startswith(table + ".") else b

    if isinstance(r.lo, tuple) or isinstance(r.hi, tuple):
        lo = r.lo if isinstance(r.lo, tuple) else (r.lo,) * 3
        hi = r.hi if isinstance(r.hi, tuple) else (r.hi,) * 3
        own = ", ".join(f"[{i}]: " + _side(r.interval, lo[i], hi[i], None, None) for i in range(3))
    else:
        own = _side(r.interval, r.lo, r.hi, None, None)
    if r.kind == "int":
        own = "integer, " + own
    cross = [_side(c.interval, c.lo, c.hi, name(c.lo), name(c.hi)) for c in CROSS if c.key == key]
    return "; ".join([own] + cross)
