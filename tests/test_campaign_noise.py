"""The campaign's random draws (piezoctl/campaign/campaign_noise.h): the sensor noise's
standard normals and the jitter's uniforms, drawn in the compiled driver.

Every statistic is checked against what a correct generator gives at this n, at Z
standard errors (a two-sided normal tail of 5.7e-7 per check); the streams are fixed by
their keys, so each check is deterministic and Z says how far it sits from chance.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

import piezoctl
from piezoctl.campaign import draws, engine, native
from piezoctl.codegen import host

ROOT = Path(__file__).resolve().parents[1]
MCU = ROOT / "configs" / "mcu-20khz.toml"
pytestmark = pytest.mark.skipif(not host.have("gcc"), reason="the campaign compiles its driver with gcc")

Z = 5.0
P_CHANCE = 2 * stats.norm.sf(Z)
#: samples drawn (two normals each: the y and y' channels)
N = 1_000_000
#: where the ziggurat's tail starts (campaign_noise.h, ZIG_R)
ZIG_R = 3.6541528853610088


def _config(**changes):
    cfg = piezoctl.load_config(MCU)
    cfg["reference"]["frequency_hz"] = 4.0
    cfg["campaign"].update(share_duhem=1.0, share_bouc_wen=0.0)
    for k, v in changes.items():
        sect, key = k.split("__")
        cfg[sect][key] = v
    return piezoctl.config.validate(cfg)


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    """(plan, build spec) of a config whose y' is measured: two normals per sample."""
    cfg = _config()
    assert cfg["measurement"]["y_dot_source"] == "measured"
    p = engine.plan(cfg, 2, 7, tmp_path_factory.mktemp("noise") / "c")
    return p, p.builds["piezo"][0]


@pytest.fixture(scope="module")
def stream(measured):
    """N samples of case 0's stream: w (N, 2), u (N,)."""
    p, spec = measured
    return native.draws(spec, draws.noise_key(7, 0), 0.01, N)


def _xoshiro256pp(state, n):
    """xoshiro256++ as Blackman & Vigna publish it (xoshiro256plusplus.c), on Python ints."""
    M = (1 << 64) - 1
    s = [int(x) for x in state]

    def rotl(x, k):
        return ((x << k) | (x >> (64 - k))) & M

    out = []
    for _ in range(n):
        out.append((rotl((s[0] + s[3]) & M, 23) + s[0]) & M)
        t = (s[1] << 17) & M
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = rotl(s[3], 45)
    return out


def test_the_generator_is_xoshiro256plusplus(measured):
    spec = measured[1]
    for key in ([1, 2, 3, 4], draws.noise_key(7, 0), draws.noise_key(0, 12345)):
        words, _ = native.noise_internals(spec, key, 1000)
        assert [int(x) for x in words] == _xoshiro256pp(key, 1000)
    words, _ = native.noise_internals(spec, [1, 2, 3, 4], 1)
    assert int(words[0]) == (5 << 23) + 1    # rotl(s0 + s3, 23) + s0 by hand


def test_the_ziggurat_layers_have_the_same_area(measured):
    """Marsaglia & Tsang's condition: the base layer (rectangle to r and the tail beyond) and
    each of the 255 layers above it have the same area, the top one closing at f = 1. The
    tolerance: an area off by 1e-6 moves a layer's probability by 1e-6, which no campaign
    of fewer than 1e12 draws (1/1e-6 squared) can resolve."""
    _, (k, w, f) = native.noise_internals(measured[1], [1, 2, 3, 4], 1)
    x = w * 2.0 ** 52                      # x[i]: the outer edge of layer i; x[255] = r
    r = x[255]
    assert r == ZIG_R
    base = r * math.exp(-r * r / 2) + math.sqrt(math.pi / 2) * math.erfc(r / math.sqrt(2))
    edge = np.exp(-0.5 * x[1:] ** 2)       # f at the edges of layers 1..255
    assert np.array_equal(f[1:], edge) and f[0] == 1.0
    areas = x[1:] * (np.r_[1.0, edge[:-1]] - edge)
    assert np.max(np.abs(areas / base - 1)) <= 1e-6
    assert abs(x[0] * math.exp(-r * r / 2) / base - 1) <= 1e-6   # layer 0's width carries the tail
    # the fast-path bounds: inside layer i's rectangle is x < x[i - 1]
    assert k[1] == 0 and np.all(np.abs(k[2:] / 2.0 ** 52 - x[1:-1] / x[2:]) <= 2.0 ** -52)
    assert abs(k[0] / 2.0 ** 52 - r / x[0]) <= 2.0 ** -52


def _z_of_mean(x, mean, var):
    return abs(float(np.mean(x)) - mean) / math.sqrt(var / len(x))


def test_the_normals_have_mean_0_variance_1_and_the_normal_moments(stream):
    w = stream[0].ravel()
    n = len(w)
    assert _z_of_mean(w, 0.0, 1.0) <= Z
    s2 = float(np.var(w))
    assert abs(s2 - 1.0) <= Z * math.sqrt(2.0 / (n - 1))        # var of a normal sample variance
    assert abs(stats.skew(w)) <= Z * math.sqrt(6.0 / n)
    assert abs(stats.kurtosis(w)) <= Z * math.sqrt(24.0 / n)


def test_the_normals_follow_the_normal_distribution_and_its_tail(stream):
    w = stream[0].ravel()
    assert stats.kstest(w, "norm").pvalue >= P_CHANCE
    # the ziggurat's tail (beyond ZIG_R, drawn by Marsaglia's method): its frequency, and
    # its shape, a normal truncated at ZIG_R
    tail = np.abs(w[np.abs(w) > ZIG_R])
    p = 2 * stats.norm.sf(ZIG_R)
    assert abs(len(tail) - p * len(w)) <= Z * math.sqrt(len(w) * p * (1 - p))
    # each half: the sign bit is independent of the magnitude
    assert abs(np.count_nonzero(w > 0) - len(w) / 2) <= Z * math.sqrt(len(w) / 4)


def test_the_tail_is_the_normal_truncated_at_r(measured):
    """Beyond ZIG_R: 2.6e-4 of the draws, so 4e7 of them (from 10 streams) give ~1e4 tail
    values for the shape of the tail."""
    tail = []
    for case in range(10):
        w, _ = native.draws(measured[1], draws.noise_key(11, case), 0.0, 2_000_000)
        tail.append(np.abs(w[np.abs(w) > ZIG_R]))
    tail = np.concatenate(tail)
    assert len(tail) > 8000
    assert stats.kstest(tail, stats.truncnorm(ZIG_R, np.inf).cdf).pvalue >= P_CHANCE


def _corr_z(a, b):
    """|Pearson r| of two independent series, in standard errors (1/sqrt(n))."""
    return abs(float(np.corrcoef(a, b)[0, 1])) * math.sqrt(len(a))


def test_the_draws_are_independent(stream):
    w, u = stream
    flat = w.ravel()                       # in draw order: y, y' of sample 0, y, y' of sample 1, ...
    assert _corr_z(flat[:-1], flat[1:]) <= Z                 # successive normals
    assert _corr_z(flat[:-1] ** 2, flat[1:] ** 2) <= Z       # and their sizes
    assert _corr_z(w[:, 0], w[:, 1]) <= Z                    # the two channels of a sample
    assert _corr_z(w[:, 1], u) <= Z                          # a normal and the uniform after it
    assert _corr_z(u[:-1], u[1:]) <= Z
    for lag in (2, 3, 256):
        assert _corr_z(flat[:-lag], flat[lag:]) <= Z


def test_the_jitter_uniforms_are_uniform_on_0_1(stream):
    u = stream[1]
    assert np.all((u >= 0) & (u < 1))
    assert _z_of_mean(u, 0.5, 1 / 12) <= Z
    d2 = (u - 0.5) ** 2                    # E = 1/12, var = 1/80 - 1/144
    assert _z_of_mean(d2, 1 / 12, 1 / 80 - 1 / 144) <= Z
    assert stats.kstest(u, "uniform").pvalue >= P_CHANCE


def test_each_case_has_its_own_stream(measured):
    _, spec = measured
    a, _ = native.draws(spec, draws.noise_key(7, 0), 0.0, 200_000)
    b, _ = native.draws(spec, draws.noise_key(7, 1), 0.0, 200_000)
    c, _ = native.draws(spec, draws.noise_key(8, 0), 0.0, 200_000)
    assert _corr_z(a.ravel(), b.ravel()) <= Z and _corr_z(a.ravel(), c.ravel()) <= Z
    again, _ = native.draws(spec, draws.noise_key(7, 0), 0.0, 200_000)
    assert np.array_equal(a, again)
    # a case without jitter draws no uniforms: its normals are the first ones of a stream with none
    wj, _ = native.draws(spec, draws.noise_key(7, 0), 0.01, 10)
    assert np.array_equal(a[:1], wj[:1]) and not np.array_equal(a[1:10], wj[1:10])


def _noisy_row(p, **over):
    row = dict(p.rows[0], quant_y=0.0, quant_y_dot=0.0, noise_y=1e-3 * p.rows[0]["amplitude"], jitter=0.01)
    row.update(over)
    return dict(row, period_start=[0, 20_000])


def test_the_loop_applies_the_cases_stream(measured, monkeypatch):
    """The driver's measured y is the true y plus noise_y times the stream's normal of the
    sample, and its intervals Ts (1 + jitter (2u - 1)), at every sample, within rounding;
    the trace does not depend on the chunk size."""
    p, spec = measured
    params = p.builds["piezo"][1]
    row = _noisy_row(p)
    _, tr = native.run_case(spec, params, row, p.criteria, trace=True)
    n = len(tr)
    assert n == 20_000
    w, u = native.draws(spec, draws.noise_key(row["seed"], row["id"]), row["jitter"], n)
    col = {c: tr[:, i] for i, c in enumerate(native.TRACE)}
    eps = np.finfo(float).eps
    s_w = row["noise_y"] * w[:, 0]
    # y_m = fl(y + fl(s w)): two roundings, and one more in the difference taken here
    assert np.all(np.abs((col["y_m"] - col["y"]) - s_w) <= 2 * eps * (np.abs(col["y"]) + np.abs(s_w)))
    h = row["Ts"] * (1 + row["jitter"] * (2 * u - 1))
    t_exact = np.concatenate([[0.0], np.cumsum(h[:-1])])
    assert np.max(np.abs(col["t"] - t_exact)) <= 4 * eps * n * row["Ts"]   # summation of n intervals
    monkeypatch.setattr(native, "CHUNK", 777)
    _, tr2 = native.run_case(spec, params, row, p.criteria, trace=True)
    assert np.array_equal(tr, tr2)


def test_a_differenced_rate_takes_one_normal_per_sample(measured, tmp_path):
    """y' differenced from y has no noise of its own: one normal per sample, the same
    sequence of normals as the two-channel stream (which takes two per sample)."""
    cfg = _config(measurement__y_dot_source="differenced")
    p = engine.plan(cfg, 1, 7, tmp_path / "c")
    spec, params = p.builds["piezo"]
    w, _ = native.draws(spec, draws.noise_key(7, 0), 0.0, 2000)
    w2, _ = native.draws(measured[1], draws.noise_key(7, 0), 0.0, 1000)
    assert w.shape == (2000, 1) and w2.shape == (1000, 2)
    assert np.array_equal(w.ravel(), w2.ravel())
    row = _noisy_row(p)
    _, tr = native.run_case(spec, params, row, p.criteria, trace=True)
    ww, _ = native.draws(spec, draws.noise_key(row["seed"], row["id"]), row["jitter"], len(tr))
    y, y_m, s_w = tr[:, 1], tr[:, 4], row["noise_y"] * ww[:, 0]
    eps = np.finfo(float).eps
    assert np.all(np.abs((y_m - y) - s_w) <= 2 * eps * (np.abs(y) + np.abs(s_w)))
