"""Configuration: load, validate, dump and hash a piezoctl config.

A config is a nested plain dict, ``cfg["plant"]["m"]``, with exactly the tables and
keys of the embedded default ``piezoctl/default.toml``.

Rules (docs/config.md is the reference):

* ``load_config()`` returns the embedded default; ``load_config(path)`` reads a user
  file, which must be **complete**: every table and every key of the default must be
  present (``plant.m: missing required key``) and nothing else may be
  (``plant.mass: unknown key``).  Nothing is silently taken from the default.
* Float fields accept TOML integers (normalised to ``float``) but not booleans or
  strings; integer fields require integers.  NaN and infinities are rejected.
* Any violation raises :class:`ConfigError`, whose message is one line naming the
  dotted key and the rule, e.g. ``plant.m: must be >= 1e-06, got -0.016``.  Only the
  first error is reported, in a deterministic order: structure and types first
  (table order, then key order), then each key's range (the same order), then the
  orderings between keys (``rules.CROSS`` order).
* The ranges and orderings are data, in :mod:`piezoctl.rules`; the C generator
  emits the same checks into ``piezo_ctrl_init``.
"""
from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import tomllib
from importlib import resources

from . import rules

__all__ = [
    "ConfigError",
    "SCHEMA",
    "TABLES",
    "load_config",
    "loads_config",
    "default_config",
    "validate",
    "check_flag",
    "dump_toml",
    "config_hash",
    "derived",
]


class ConfigError(ValueError):
    """Invalid configuration. ``str(err)`` is one line: ``<dotted.key>: <rule>``."""

    def __init__(self, key: str, rule: str):
        self.key = key
        self.rule = rule
        msg = f"{key}: {rule}" if key else rule
        super().__init__(" ".join(str(msg).split()))  # guarantee a single line


# --------------------------------------------------------------------------- schema
# Field kinds: "float" (int accepted, normalised), "int", "float3" (array of 3 floats),
# "floats" (array of 1..N_FLOATS_MAX floats), ("str", allowed values).
F, I, F3, FN = "float", "int", "float3", "floats"
#: longest "floats" array (the Prandtl-Ishlinskii weights)
N_FLOATS_MAX = 64

SCHEMA: dict[str, dict[str, object]] = {
    "plant": {"m": F, "b": F, "k": F, "c": F},
    "hysteresis": {
        "model": ("str", ("piezo", "piecewise_linear", "bouc_wen", "prandtl_ishlinskii")),
        "alpha": F, "a": F, "b_bar": F, "v_s": F, "a1": F, "a2": F, "a3": F,
        "bw_d": F, "bw_A": F, "bw_beta": F, "bw_gamma": F, "pi_r_max": F, "pi_weights": FN,
    },
    "network": {
        "n_sigmoid": I, "n_jump": I, "jump_shape": F, "seed": I,
        "sigmoid_weight_scale": F,
    },
    "gains": {
        "lambda_p": F, "k_pd": F, "k_b": F, "eta": F, "gamma": F, "beta": F,
        "K_pr": F, "L1": F, "L2": F, "Gamma": F, "k_p1": F, "young_weight": F, "gamma_ff": F, "gamma_ffd": F,
        "sigma_theta": F,
    },
    "controller": {"formulation": ("str", ("paper", "sampled")), "velocity_bandwidth": F},
    "observer": {"kind": ("str", ("paper", "plant-model")), "bandwidth": F},
    "bounds": {
        "a_min": F, "a_max": F, "theta_p_min": F3, "theta_p_max": F3,
        "K_a_hat_min": F, "K_a_hat_max": F, "W_1N": F, "eps_1N": F, "M_tau": F,
        "kappa_ff_min": F, "kappa_ff_max": F, "kappa_ffd_min": F, "kappa_ffd_max": F,
    },
    "initial": {
        "y_hat": F, "tau_hat": F, "theta_p_hat": F3, "mu_hat": F, "K_a_hat": F,
        "W_hat": F, "v": F, "y": F, "y_dot": F, "tau_pr": F, "kappa_ff": F, "kappa_ffd": F,
    },
    "reference": {"amplitude": F, "frequency_hz": F},
    "simulation": {"duration": F, "rtol": F, "atol": F, "substeps": I},
    "target": {
        "sample_period": F, "precision": ("str", ("float", "double")),
        "v_min": F, "v_max": F, "dv_max": F,
        "sample_period_min": F, "sample_period_max": F,
        "min_gain_margin": F, "min_phase_margin_deg": F,
    },
    "measurement": {
        "noise_y": F, "noise_y_dot": F, "quant_y": F, "quant_y_dot": F,
        "y_dot_source": ("str", ("measured", "differenced")), "seed": I, "offset_y": F,
    },
    "campaign": {
        "sampler": ("str", ("sobol", "lhs")), "periods": I, "substeps": I,
        "m": F, "b": F, "k": F, "c": F, "hysteresis": F,
        "share_duhem": F, "share_bouc_wen": F, "share_prandtl_ishlinskii": F,
        "noise_y": F, "noise_y_dot": F, "quant_y": F, "quant_y_dot": F, "jitter": F,
        "amplitude": F, "frequency": F,
        "pass_rms_fraction": F, "pass_max_fraction": F, "min_pass_rate": F,
    },
}
TABLES = tuple(SCHEMA)


def _fmt(x) -> str:
    """Short, exact-enough rendering of a value for error messages."""
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, float):
        if math.isfinite(x) and x.is_integer() and abs(x) < 1e16:
            return str(int(x))
        return repr(x)
    if isinstance(x, str):
        return json.dumps(x)
    if isinstance(x, list):
        return "[" + ", ".join(_fmt(v) for v in x) + "]"
    if isinstance(x, dict):
        return "a table"
    return repr(x)


def _tname(x) -> str:
    return {bool: "bool", int: "integer", float: "float", str: "string",
            list: "array", dict: "table"}.get(type(x), type(x).__name__)


# ------------------------------------------------------------ structure and types
def _check_float(key: str, x) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise ConfigError(key, f"must be a number, got {_tname(x)} {_fmt(x)}")
    x = float(x)
    if not math.isfinite(x):
        raise ConfigError(key, f"must be finite, got {_fmt(x)}")
    return x


def _check_value(key: str, kind, x):
    if kind == F:
        return _check_float(key, x)
    if kind == I:
        if isinstance(x, bool) or not isinstance(x, int):
            raise ConfigError(key, f"must be an integer, got {_tname(x)} {_fmt(x)}")
        return int(x)
    if kind == F3:
        if not isinstance(x, list):
            raise ConfigError(key, f"must be an array of 3 numbers, got {_tname(x)} {_fmt(x)}")
        if len(x) != 3:
            raise ConfigError(key, f"must be an array of exactly 3 numbers, got {len(x)}")
        return [_check_float(f"{key}[{i}]", v) for i, v in enumerate(x)]
    if kind == FN:
        if not isinstance(x, list):
            raise ConfigError(key, f"must be an array of numbers, got {_tname(x)} {_fmt(x)}")
        if not 1 <= len(x) <= N_FLOATS_MAX:
            raise ConfigError(key, f"must hold 1 to {N_FLOATS_MAX} numbers, got {len(x)}")
        return [_check_float(f"{key}[{i}]", v) for i, v in enumerate(x)]
    if isinstance(kind, tuple) and kind[0] == "str":
        allowed = kind[1]
        if not isinstance(x, str):
            raise ConfigError(key, f"must be a string, got {_tname(x)} {_fmt(x)}")
        if x not in allowed:
            raise ConfigError(key, f"must be one of {'|'.join(allowed)}, got {_fmt(x)}")
        return x
    raise AssertionError(f"bad schema kind {kind!r}")  # pragma: no cover


def _check_structure(raw) -> dict:
    if not isinstance(raw, dict):
        raise ConfigError("", f"config must be a table, got {_tname(raw)}")
    for name, val in raw.items():
        if name not in SCHEMA:
            if isinstance(val, dict):
                raise ConfigError(name, "unknown table")
            raise ConfigError(name, "unknown key (top-level keys are not allowed; expected a [table])")
    out: dict = {}
    for table, fields in SCHEMA.items():
        if table not in raw:
            raise ConfigError(table, "missing required table")
        tab = raw[table]
        if not isinstance(tab, dict):
            raise ConfigError(table, f"must be a table, got {_tname(tab)}")
        for key in tab:
            if key not in fields:
                raise ConfigError(f"{table}.{key}", "unknown key")
        out[table] = {}
        for key, kind in fields.items():
            dotted = f"{table}.{key}"
            if key not in tab:
                raise ConfigError(dotted, "missing required key")
            out[table][key] = _check_value(dotted, kind, tab[key])
    return out


# ------------------------------------------------------------------- value rules
# The rules are data (piezoctl.rules); the C generator emits the same table into init.
def _range_msg(interval: str, lo, hi, x, lo_text=None, hi_text=None):
    """None if x lies in the interval (rules module docstring), else the rule it breaks.
    lo_text/hi_text name a bound that is another key; its value follows in brackets."""
    lo_ok = lo is None or (x > lo if interval[0] == "(" else x >= lo)
    hi_ok = hi is None or (x < hi if interval[1] == ")" else x <= hi)
    if lo_ok and hi_ok:
        return None
    if lo is not None and hi is not None and (lo_text or hi_text):
        return (f"must be in {interval[0]}{lo_text or _fmt(lo)}, {hi_text or _fmt(hi)}{interval[1]} = "
                f"{interval[0]}{_fmt(lo)}, {_fmt(hi)}{interval[1]}, got {_fmt(x)}")
    if not lo_ok:
        op, b, text = (">" if interval[0] == "(" else ">="), lo, lo_text
    else:
        op, b, text = ("<" if interval[1] == ")" else "<="), hi, hi_text
    return f"must be {op} {text} ({_fmt(b)}), got {_fmt(x)}" if text else f"must be {op} {_fmt(b)}, got {_fmt(x)}"


def _cross_bound(name, cfg, i):
    """(value, text) of a bound of a rules.Cross: a dotted key, mu_min or nyquist."""
    if name is None or isinstance(name, float):
        return name, None
    if name == "mu_min":
        return cfg["bounds"]["a_min"] / cfg["bounds"]["a_max"], "bounds.a_min/bounds.a_max"
    if name == "nyquist":
        return 0.5 / cfg["target"]["sample_period"], "1/(2 target.sample_period)"
    t, k = name.split(".")
    v = cfg[t][k]
    return (v[i], f"{name}[{i}]") if i is not None else (v, name)


def _elems(dotted: str, x):
    """(key of the element, value) pairs: one per element of an array."""
    if isinstance(x, list):
        return [(f"{dotted}[{i}]", i, xi) for i, xi in enumerate(x)]
    return [(dotted, None, x)]


def _check_rules(cfg: dict) -> None:
    """Every key's own range (table order, key order), then the orderings (rules.CROSS
    order): an ordering compares only values already within their ranges."""
    for table, fields in SCHEMA.items():
        for key in fields:
            r = rules.RULES.get(f"{table}.{key}")
            if r is None:  # a schema key must come with its rule
                raise AssertionError(f"{table}.{key}: no rule in piezoctl/rules.py RULES")
            if r.kind == "str":
                continue
            for name, i, xi in _elems(r.key, cfg[table][key]):
                msg = _range_msg(r.interval, r.bound("lo", i), r.bound("hi", i), xi)
                if msg:
                    raise ConfigError(name, msg)
    for c in rules.CROSS:
        t, k = c.key.split(".")
        for name, i, xi in _elems(c.key, cfg[t][k]):
            (lo, lt), (hi, ht) = _cross_bound(c.lo, cfg, i), _cross_bound(c.hi, cfg, i)
            msg = _range_msg(c.interval, lo, hi, xi, lt, ht)
            if msg:
                raise ConfigError(name, msg)


def check_flag(flag: str, key: str, x):
    """A command-line value that stands in for config *key*: the key's type, finiteness
    and range (not its orderings), with errors named by *flag*, e.g.
    ``--duration: must be finite, got inf``. Returns the normalised value."""
    r = rules.RULES[key]
    x = _check_value(flag, SCHEMA[key.split(".")[0]][key.split(".")[1]], x)
    msg = _range_msg(r.interval, r.lo, r.hi, x)
    if msg:
        raise ConfigError(flag, msg)
    return x


def validate(raw: dict) -> dict:
    """Validate a raw (parsed) config; return a normalised deep copy or raise ConfigError."""
    cfg = _check_structure(raw)
    _check_rules(cfg)
    return cfg


# ------------------------------------------------------------------ load and dump
def loads_config(text: str, source: str = "<string>") -> dict:
    """Parse and validate TOML text (must be a complete config)."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(source, f"TOML syntax error: {e}") from None
    return validate(raw)


def default_config() -> dict:
    """The embedded default config (validated, a fresh copy)."""
    text = resources.files("piezoctl").joinpath("default.toml").read_text(encoding="utf-8")
    return loads_config(text, source="piezoctl/default.toml")


def load_config(path: str | os.PathLike | None = None) -> dict:
    """Load and validate a config file; ``None`` gives the embedded default.

    Raises ConfigError for a missing or unreadable file, a TOML syntax error, and
    every validation rule.
    """
    if path is None:
        return default_config()
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            data = f.read()
        text = data.decode("utf-8")
    except (OSError, UnicodeDecodeError) as e:
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        raise ConfigError(path, f"cannot read config file: {reason}") from None
    return loads_config(text, source=path)


def _toml_value(x) -> str:
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        r = repr(x)  # exact round trip; 'inf'/'nan' are valid TOML too
        return r
    if isinstance(x, str):
        return json.dumps(x, ensure_ascii=False)  # a valid TOML basic string
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in x) + "]"
    raise TypeError(f"cannot dump {type(x).__name__} to TOML")


def dump_toml(cfg: dict) -> str:
    """Render a config as TOML: ``[table]`` headers, one ``key = value`` per line.

    Tables and keys come in schema order (then any extra ones in dict order), so the
    text is canonical: ``loads_config(dump_toml(cfg)) == cfg`` for a valid cfg.
    """
    lines: list[str] = []
    tables = [t for t in SCHEMA if t in cfg] + [t for t in cfg if t not in SCHEMA]
    for table in tables:
        tab = cfg[table]
        fields = SCHEMA.get(table, {})
        keys = [k for k in fields if k in tab] + [k for k in tab if k not in fields]
        if lines:
            lines.append("")
        lines.append(f"[{table}]")
        for key in keys:
            lines.append(f"{key} = {_toml_value(tab[key])}")
    return "\n".join(lines) + "\n"


def config_hash(cfg: dict) -> str:
    """First 16 hex digits of sha256(dump_toml(cfg))."""
    return hashlib.sha256(dump_toml(cfg).encode("utf-8")).hexdigest()[:16]


def derived(cfg: dict) -> dict:
    """Small dict of quantities derived from a validated config."""
    p, b, n = cfg["plant"], cfg["bounds"], cfg["network"]
    kc = p["k"] * p["c"]
    return {
        "mu_min": b["a_min"] / b["a_max"],
        "mu_max": 1.0,
        "theta_p_true": [p["m"] / kc, p["b"] / kc, 1.0 / p["c"]],
        "n_theta": n["n_sigmoid"] + 3 * n["n_jump"],
    }


def copy_config(cfg: dict) -> dict:
    """Deep copy (configs are plain nested dicts)."""
    return copy.deepcopy(cfg)
