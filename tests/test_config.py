"""piezoctl.config: validation rules, completeness, dump/round trip, hash, derived."""
import copy
import math
import re
import tomllib

import pytest
from hypothesis import given, strategies as st

from piezoctl import rules
from piezoctl.config import (
    SCHEMA,
    ConfigError,
    config_hash,
    derived,
    dump_toml,
    load_config,
    loads_config,
    validate,
)

NAN, INF = float("nan"), float("inf")


@pytest.fixture(scope="module")
def default():
    return load_config()


def mutated(cfg, dotted, value):
    """Deep copy of cfg with cfg[table][key] (or [key][i]) = value."""
    cfg = copy.deepcopy(cfg)
    table, key = dotted.split(".", 1)
    m = re.fullmatch(r"(\w+)\[(\d+)\]", key)
    if m:
        cfg[table][m.group(1)][int(m.group(2))] = value
    else:
        cfg[table][key] = value
    return cfg


def assert_error(cfg_or_text, key, fragment=None):
    with pytest.raises(ConfigError) as ei:
        if isinstance(cfg_or_text, str):
            loads_config(cfg_or_text)
        else:
            validate(cfg_or_text)
    msg = str(ei.value)
    assert "\n" not in msg, msg
    assert msg.startswith(key + ": "), msg
    assert ei.value.key == key
    if fragment:
        assert fragment in msg, msg
    return msg


# ---------------------------------------------------------------- the default is valid
def test_default_is_valid_and_complete(default):
    assert list(default) == list(SCHEMA)
    for table, fields in SCHEMA.items():
        assert list(default[table]) == list(fields)
    assert default["plant"]["m"] == 0.016
    assert isinstance(default["network"]["n_jump"], int)
    assert default["bounds"]["theta_p_min"] == [1e-6, 1e-4, 0.5]


def test_load_config_returns_fresh_copies(default):
    a = load_config()
    a["plant"]["m"] = 99.0
    assert load_config()["plant"]["m"] == 0.016


# ------------------------------------------------------------------ value rules
RULE_CASES = [
    # (dotted key, bad value, fragment of the rule)
    ("plant.m", -0.016, "must be >= 1e-06, got -0.016"),
    ("plant.m", 0.0, "must be >= 1e-06"),
    ("plant.m", 1e308, "must be <= 1000, got 1e+308"),
    ("plant.b", -1.0, "must be >= 0"),
    ("plant.k", 0, "must be >= 0.001"),
    ("plant.k", 1e308, "must be <= 1000000000, got 1e+308"),
    ("plant.c", -0.9, "must be >= 0.0001"),
    ("hysteresis.model", "duhem", "must be one of piezo|piecewise_linear"),
    ("hysteresis.alpha", 0.0, "must be > 0"),
    ("hysteresis.a", -6.0, "must be > 0"),
    ("hysteresis.b_bar", 0.0, "must be > 0"),
    ("hysteresis.v_s", -1.0, "must be > 0"),
    ("hysteresis.a1", 0.0, "must be > 0"),
    ("hysteresis.a2", -0.5, "must be > 0"),
    ("hysteresis.a3", 0.0, "must be > 0"),
    ("hysteresis.a3", 1.0, "must be < 1"),
    ("network.n_sigmoid", 0, "must be >= 1"),
    ("network.n_sigmoid", 100000000, "must be <= 24, got 100000000"),
    ("network.n_jump", 21, "must be <= 20"),
    ("network.n_jump", 0, "must be >= 1"),
    ("network.jump_shape", 0.0, "must be > 0"),
    ("network.seed", -1, "must be >= 0"),
    ("network.sigmoid_weight_scale", 0.0, "must be > 0"),
    ("gains.lambda_p", 0.0, "must be > 0"),
    ("gains.k_pd", -50.0, "must be > 0"),
    ("gains.k_b", 0.0, "must be > 0"),
    ("gains.eta", 0.0, "must be > 0"),
    ("gains.gamma", 0.0, "must be > 0"),
    ("gains.beta", 0.0, "must be > 0"),
    ("gains.K_pr", 0.0, "must be > 0"),
    ("gains.L1", 0.0, "must be > 0"),
    ("gains.L2", -1.0, "must be >= 0"),
    ("gains.L2", 1e308, "must be <= 1000000000, got 1e+308"),
    ("gains.Gamma", 0.0, "must be > 0"),
    ("gains.k_p1", -0.01, "must be >= 0"),
    ("bounds.a_min", 0.0, "must be > 0"),
    ("bounds.a_min", 12.0, "must be < bounds.a_max (10), got 12"),
    ("bounds.a_min", 10.0, "must be < bounds.a_max (10), got 10"),
    ("bounds.theta_p_min[0]", 0.0, "must be > 0"),
    ("bounds.theta_p_min[1]", -1e-4, "must be > 0"),
    ("bounds.theta_p_min[0]", 2e-5, "must be < bounds.theta_p_max[0]"),
    ("bounds.theta_p_min[2]", 2.0, "must be < bounds.theta_p_max[2]"),
    ("bounds.theta_p_min[2]", -1.0, "must be > 0"),
    ("bounds.theta_p_max[0]", 1e11, "must be <= 10000000000"),
    ("bounds.K_a_hat_min", 0.0, "must be > 0"),
    ("bounds.K_a_hat_min", 50.0, "must be < bounds.K_a_hat_max (40), got 50"),
    ("bounds.W_1N", 0.0, "must be > 0"),
    ("bounds.eps_1N", -1.0, "must be >= 0"),
    ("bounds.M_tau", 0.0, "must be > 0"),
    ("initial.theta_p_hat[0]", 1e-7, "must be in [bounds.theta_p_min[0], bounds.theta_p_max[0]]"),
    ("initial.theta_p_hat[1]", 1e-2, "must be in [bounds.theta_p_min[1], bounds.theta_p_max[1]]"),
    ("initial.theta_p_hat[2]", 3.0, "must be in [bounds.theta_p_min[2], bounds.theta_p_max[2]]"),
    ("initial.mu_hat", 0.1, "must be in [bounds.a_min/bounds.a_max, 1] = [0.2, 1], got 0.1"),
    ("initial.mu_hat", 1.5, "must be <= 1, got 1.5"),
    ("initial.K_a_hat", 2.0, "must be in [bounds.K_a_hat_min, bounds.K_a_hat_max] = [3, 40], got 2"),
    ("initial.K_a_hat", 41.0, "must be in [bounds.K_a_hat_min, bounds.K_a_hat_max]"),
    ("initial.tau_pr", INF, "must be finite"),
    ("reference.amplitude", 0.0, "must be > 0"),
    ("reference.frequency_hz", -0.1, "must be > 0"),
    ("initial.v", 150.0, "must be in [target.v_min, target.v_max] = [-100, 100], got 150"),
    ("simulation.duration", 0.0, "must be > 0"),
    ("simulation.duration", 1e308, "must be <= 10000, got 1e+308"),
    ("simulation.duration", 1e-9, "must be >= target.sample_period (2e-08), got 1e-09"),
    ("simulation.rtol", 0.0, "must be >= 1e-15"),
    ("simulation.rtol", 1.0, "must be < 1"),
    ("simulation.atol", 0.0, "must be >= 1e-20"),
    ("simulation.substeps", 0, "must be >= 1"),
    ("target.sample_period", 0.0, "must be >= 1e-09"),
    ("target.sample_period", 1e-9, "must be in [target.sample_period_min, target.sample_period_max] = [1e-08, 0.01], got 1e-09"),
    ("target.sample_period", 0.1, "must be in [target.sample_period_min, target.sample_period_max]"),
    ("target.precision", "half", "must be one of float|double"),
    ("target.v_min", 100.0, "must be < target.v_max (100), got 100"),
    ("target.dv_max", 0.0, "must be > 0"),
    ("target.sample_period_min", 0.0, "must be >= 1e-09"),
]


@pytest.mark.parametrize("key,value,fragment", RULE_CASES,
                         ids=[f"{k}={v!r}" for k, v, _ in RULE_CASES])
def test_rule(default, key, value, fragment):
    assert_error(mutated(default, key, value), key, fragment)


def test_reference_below_nyquist(default):
    cfg = mutated(mutated(default, "target.sample_period", 1e-3), "reference.frequency_hz", 600.0)
    msg = assert_error(cfg, "reference.frequency_hz")
    assert msg == "reference.frequency_hz: must be < 1/(2 target.sample_period) (500), got 600"


def test_rule_example_message(default):
    msg = assert_error(mutated(default, "plant.m", -0.016), "plant.m")
    assert msg == "plant.m: must be >= 1e-06, got -0.016"


def test_boundary_values_accepted(default):
    ok = [("plant.b", 0.0), ("gains.L2", 0.0), ("gains.k_p1", 0.0), ("bounds.eps_1N", 0.0),
          ("network.n_sigmoid", 1), ("network.seed", 0), ("initial.mu_hat", 0.2),
          ("initial.mu_hat", 1.0), ("initial.K_a_hat", 3.0), ("initial.K_a_hat", 40.0),
          ("initial.theta_p_hat[0]", 1e-6), ("initial.theta_p_hat[2]", 2.0),
          ("target.sample_period", 1e-8), ("target.sample_period", 1e-2),
          ("hysteresis.model", "piecewise_linear"), ("target.precision", "double"),
          ("plant.m", 1e-6), ("plant.m", 1e3), ("gains.k_pd", 1e9), ("network.n_sigmoid", 24)]
    for key, value in ok:
        validate(mutated(default, key, value))


# ------------------------------------------------------------------ types
TYPE_CASES = [
    ("plant.m", "0.016", "must be a number, got string"),
    ("plant.m", True, "must be a number, got bool"),
    ("plant.k", [1.0], "must be a number, got array"),
    ("network.n_jump", 5.0, "must be an integer, got float"),
    ("network.n_sigmoid", True, "must be an integer, got bool"),
    ("network.seed", "0", "must be an integer, got string"),
    ("simulation.substeps", 4.5, "must be an integer, got float"),
    ("hysteresis.model", 1, "must be a string, got integer"),
    ("target.precision", True, "must be a string, got bool"),
    ("bounds.theta_p_min", 1.0, "must be an array of 3 numbers"),
    ("bounds.theta_p_max", [1.0, 2.0], "must be an array of exactly 3 numbers, got 2"),
    ("initial.theta_p_hat", [1.0, 2.0, 3.0, 4.0], "must be an array of exactly 3 numbers, got 4"),
    ("bounds.theta_p_min[1]", "x", "must be a number, got string"),
    ("initial.theta_p_hat[2]", False, "must be a number, got bool"),
]


@pytest.mark.parametrize("key,value,fragment", TYPE_CASES,
                         ids=[f"{k}={v!r}" for k, v, _ in TYPE_CASES])
def test_wrong_type(default, key, value, fragment):
    assert_error(mutated(default, key, value), key, fragment)


def test_int_accepted_for_float_and_normalised(default):
    cfg = validate(mutated(default, "plant.k", 4500))
    assert cfg["plant"]["k"] == 4500.0 and isinstance(cfg["plant"]["k"], float)
    cfg = validate(mutated(default, "bounds.theta_p_max[2]", 2))
    assert isinstance(cfg["bounds"]["theta_p_max"][2], float)


# ------------------------------------------------------------------ NaN / inf everywhere
FLOAT_KEYS = [f"{t}.{k}" for t, f in SCHEMA.items() for k, kind in f.items() if kind == "float"]
ARRAY_KEYS = [f"{t}.{k}[{i}]" for t, f in SCHEMA.items() for k, kind in f.items()
              if kind in ("float3", "floats") for i in range(len(load_config()[t][k]))]


@pytest.mark.parametrize("key", FLOAT_KEYS + ARRAY_KEYS)
@pytest.mark.parametrize("value", [NAN, INF, -INF], ids=["nan", "inf", "-inf"])
def test_non_finite_rejected(default, key, value):
    assert_error(mutated(default, key, value), key, "must be finite")


def test_nan_and_inf_from_toml_text(default):
    text = dump_toml(default).replace("m = 0.016", "m = nan")
    assert_error(text, "plant.m", "must be finite, got nan")
    text = dump_toml(default).replace("duration = 20.0", "duration = inf")
    assert_error(text, "simulation.duration", "must be finite, got inf")


# ------------------------------------------------------------------ completeness
@pytest.mark.parametrize("table,key", [(t, k) for t, f in SCHEMA.items() for k in f])
def test_missing_key(default, table, key):
    cfg = copy.deepcopy(default)
    del cfg[table][key]
    assert_error(cfg, f"{table}.{key}", "missing required key")


@pytest.mark.parametrize("table", list(SCHEMA))
def test_missing_table(default, table):
    cfg = copy.deepcopy(default)
    del cfg[table]
    assert_error(cfg, table, "missing required table")


def test_unknown_key(default):
    cfg = copy.deepcopy(default)
    cfg["plant"]["mass"] = 0.016
    assert_error(cfg, "plant.mass", "unknown key")


def test_unknown_table(default):
    cfg = copy.deepcopy(default)
    cfg["controllers"] = {"x": 1.0}
    assert_error(cfg, "controllers", "unknown table")


def test_unknown_top_level_key(default):
    text = "foo = 1\n" + dump_toml(default)
    assert_error(text, "foo", "unknown key")


def test_table_not_a_table(default):
    cfg = copy.deepcopy(default)
    cfg["plant"] = 1.0
    assert_error(cfg, "plant", "must be a table")


def test_first_error_is_deterministic(default):
    # Structure/type errors come before value rules; then table order, then key order.
    cfg = mutated(default, "target.dv_max", -1.0)
    cfg = mutated(cfg, "plant.m", -1.0)
    assert_error(cfg, "plant.m")
    cfg = mutated(cfg, "gains.k_b", "x")
    assert_error(cfg, "gains.k_b", "must be a number")
    cfg = mutated(default, "plant.c", -1.0)
    cfg = mutated(cfg, "plant.k", -1.0)
    assert_error(cfg, "plant.k")


def test_toml_syntax_error_is_config_error():
    with pytest.raises(ConfigError) as ei:
        loads_config("[plant\nm = 1", source="x.toml")
    assert str(ei.value).startswith("x.toml: TOML syntax error")
    assert "\n" not in str(ei.value)


def test_missing_file_is_config_error(tmp_path):
    with pytest.raises(ConfigError) as ei:
        load_config(tmp_path / "nope.toml")
    assert "cannot read config file" in str(ei.value)
    assert "\n" not in str(ei.value)


def test_load_user_file(tmp_path, default):
    p = tmp_path / "c.toml"
    p.write_text(dump_toml(mutated(default, "plant.m", 0.02)))
    assert load_config(p)["plant"]["m"] == 0.02
    assert load_config(str(p)) == load_config(p)


def test_config_error_is_value_error():
    assert issubclass(ConfigError, ValueError)


# ------------------------------------------------------------------ dump / round trip
def test_round_trip_default(default):
    assert loads_config(dump_toml(default)) == default


def test_dump_format(default):
    text = dump_toml(default)
    seen_tables, seen_keys, current = [], set(), None
    for line in text.splitlines():
        if not line:
            continue
        if line.startswith("["):
            assert re.fullmatch(r"\[[A-Za-z_]+\]", line), line
            current = line[1:-1]
            seen_tables.append(current)
            continue
        key, sep, value = line.partition(" = ")
        assert sep, line
        assert re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key), f"dotted/quoted key: {line}"
        assert not value.startswith("{"), f"inline table: {line}"
        assert (current, key) not in seen_keys, f"duplicate {current}.{key}"
        seen_keys.add((current, key))
    assert seen_tables == list(SCHEMA)
    assert seen_keys == {(t, k) for t, f in SCHEMA.items() for k in f}
    assert 'model = "piezo"' in text
    assert "theta_p_min = [1e-06, 0.0001, 0.5]" in text
    assert tomllib.loads(text) == default


def test_dump_is_canonical(default):
    reordered = {t: dict(reversed(list(default[t].items()))) for t in reversed(list(default))}
    assert dump_toml(reordered) == dump_toml(default)
    assert config_hash(reordered) == config_hash(default)


def in_range(key):
    """Floats anywhere in the range of a config key (its rule in piezoctl.rules)."""
    r = rules.RULES[key]
    return st.floats(r.lo, r.hi, exclude_min=r.interval[0] == "(", exclude_max=r.interval[1] == ")")


@given(m=in_range("plant.m"), k=in_range("plant.k"), c=in_range("plant.c"),
       v_max=st.floats(0.0, 1e6))
def test_round_trip_exact_floats(m, k, c, v_max):
    cfg = load_config()
    cfg["plant"].update(m=m, k=k, c=c)
    cfg["target"]["v_max"] = v_max
    cfg["target"]["v_min"] = -100.0
    cfg = validate(cfg)
    back = loads_config(dump_toml(cfg))
    assert back == cfg
    assert all(math.copysign(1, a) == math.copysign(1, b)
               for a, b in [(back["plant"]["m"], m), (back["target"]["v_max"], v_max)])


# ------------------------------------------------------------------ hash and derived
def test_config_hash(default):
    h = config_hash(default)
    assert re.fullmatch(r"[0-9a-f]{16}", h)
    assert config_hash(load_config()) == h
    assert config_hash(mutated(default, "plant.m", 0.017)) != h


def test_derived(default):
    d = derived(default)
    assert d["mu_min"] == pytest.approx(0.2)
    assert d["mu_max"] == 1.0
    m, b, k, c = (default["plant"][x] for x in "mbkc")
    assert d["theta_p_true"] == pytest.approx([m / (k * c), b / (k * c), 1 / c])
    assert d["n_theta"] == 10 + 3 * 5 == 25


# ------------------------------------------------------------------ the rule table
def test_every_key_has_one_rule_of_its_kind():
    keys = {f"{t}.{k}": kind for t, f in SCHEMA.items() for k, kind in f.items()}
    assert set(rules.RULES) == set(keys)
    for key, kind in keys.items():
        r = rules.RULES[key]
        assert (("str", r.choices) if r.kind == "str" else r.kind) == kind, key


def _elements(key):
    """Element indices of an array key in the default config (None for a scalar)."""
    t, k = key.split(".")
    v = load_config()[t][k]
    return tuple(range(len(v))) if isinstance(v, list) else (None,)


NUMERIC = [(r.key, i) for r in rules.RULES.values() if r.kind != "str" for i in _elements(r.key)]


def test_every_numeric_range_is_bounded():
    for key, i in NUMERIC:
        r = rules.RULES[key]
        lo, hi = r.bound("lo", i), r.bound("hi", i)
        assert lo is not None and hi is not None and math.isfinite(lo) and math.isfinite(hi), key
        assert lo < hi, key


def _beyond(r, i, side):
    b = r.bound(side, i)
    if r.kind == "int":
        return b - 1 if side == "lo" else b + 1
    # the bound itself when the interval is open there, else the next float past it
    if (side == "lo" and r.interval[0] == "(") or (side == "hi" and r.interval[1] == ")"):
        return float(b)
    return math.nextafter(b, -math.inf if side == "lo" else math.inf)


@pytest.mark.parametrize("side", ["lo", "hi"])
@pytest.mark.parametrize("key,i", NUMERIC, ids=[f"{k}[{i}]" if i is not None else k for k, i in NUMERIC])
def test_just_outside_the_range_is_rejected(default, key, i, side):
    r = rules.RULES[key]
    x = _beyond(r, i, side)
    dotted = key if i is None else f"{key}[{i}]"
    msg = assert_error(mutated(default, dotted, x), dotted)
    assert (" > " in msg or " >= " in msg) if side == "lo" else (" < " in msg or " <= " in msg), msg


def test_init_checks_cover_the_parameter_struct():
    """Every member of the C parameter struct and of its init sub-struct has a rule,
    and every bound names a member or a config key."""
    from piezoctl.symbolic.model import controller_param_layout
    params = {f for f, _ in controller_param_layout(10, "sampled", "plant-model").fields} - {"V_2"}
    init = {"init." + f for f in ("y_hat", "tau_hat", "theta_p_hat", "W_hat", "mu_hat", "K_a_hat", "v",
                                  "kappa_ff", "kappa_ffd")}  # the last two: the sampled formulation's
    rows = rules.init_checks()
    assert {r.field for r in rows} == params | init
    for r in rows:
        assert r.kind in ("()", "(]", "[)", "[]") and r.group in ("GAIN", "BOUNDS", "LIMITS", "TS", "INIT")
        for b in (r.lo, r.hi):
            assert (b is None or isinstance(b, (int, float, tuple)) or b in params
                    or b in rules.RULES), (r, b)
    # the orderings the config enforces are in init too
    ordered = {(r.field, r.hi) for r in rows if isinstance(r.hi, str)}
    assert {("theta_p_min", "theta_p_max"), ("K_a_hat_min", "K_a_hat_max"), ("v_min", "v_max"),
            ("mu_min", "mu_max"), ("init.v", "v_max"), ("init.mu_hat", "mu_max"),
            ("kappa_ff_min", "kappa_ff_max"), ("kappa_ffd_min", "kappa_ffd_max"),
            ("init.kappa_ff", "kappa_ff_max"), ("init.kappa_ffd", "kappa_ffd_max")} <= ordered
    assert [r.group for r in rows] == sorted((r.group for r in rows),
                                             key=("GAIN", "BOUNDS", "LIMITS", "TS", "INIT").index)


def test_init_check_ranges_are_the_config_ranges():
    rows = {(r.field, r.kind, r.lo, r.hi) for r in rules.init_checks()}
    for r in rules.RULES.values():
        if r.field:
            assert (r.field, r.interval, r.lo, r.hi) in rows, r.key


def test_docs_state_every_rule_of_the_table():
    """docs/config.md's rule column is the table's rule text, key by key."""
    from pathlib import Path
    text = (Path(__file__).resolve().parents[1] / "docs" / "config.md").read_text(encoding="utf-8")
    table, found = None, {}
    for line in text.splitlines():
        m = re.match(r"## `\[(\w+)\]`", line)
        if m:
            table = m.group(1)
        m = re.match(r"\| `(\w+)` \|", line)
        if m and table:
            found[f"{table}.{m.group(1)}"] = line.split(" | ")[4]
    for key in rules.RULES:
        assert found.get(key) == rules.rule_text(key), key
