"""The generated float32 expm1 (codegen/cgen_f32.py EXPM1F_C): its error bound
(codegen/f32_bound.py EXPM1_F32_ULP, EXPM1_F32_U), its special values, monotonicity, and
that the float kernel calls it for every tape expm1.

Measured against glibc's double expm1 (<= 1 double ulp, ~2^-29 of a float32 ulp): every
float32 of the computed range in the slow profile (2^-25 <= |x| < 88.7228394,
x > -17.32868), dense ranges over each branch plus random bit patterns in the default one.
Outside that range the function returns x, -1 or +Inf, which the special-value test checks.
"""
from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

import piezoctl
from piezoctl.codegen import cgen_f32, f32_bound, host
from piezoctl.codegen import generate as g

import _fp_harness

REPO = Path(__file__).resolve().parents[1]

HARNESS = r"""
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
@EXPM1F@
static float f_of(uint32_t b) { float x; memcpy(&x, &b, 4); return x; }
static double maxulp, maxu; static float wulp, wu; static long bad_mono, bad_special;
static void one(float x) {
    float t = piezo_ctrl_expm1f(x), rf;
    double r = expm1((double)x), e, s;
    rf = (float)fabs(r);
    if (isinf(rf)) { if (!(isinf(t) && t > 0)) bad_special++; return; }
    if (!isfinite(t)) { bad_special++; return; }
    e = fabs((double)t - r);
    s = (double)nextafterf(rf, INFINITY) - (double)rf; /* np.spacing(float32(|r|)) */
    if (e / s > maxulp) { maxulp = e / s; wulp = x; }
    if (r != 0 && e / (fabs(r) * 0x1p-24) > maxu) { maxu = e / (fabs(r) * 0x1p-24); wu = x; }
}
int main(int argc, char **argv) {
    uint32_t lo, hi, b, s = 12345u; long n, i; float prev = 0.0f;
    if (argc == 4 && argv[1][0] == 'r') {          /* r LO HI: every bit pattern in [LO, HI) */
        sscanf(argv[2], "%x", &lo); sscanf(argv[3], "%x", &hi);
        for (b = lo; b < hi; ++b) {
            float x = f_of(b), t = piezo_ctrl_expm1f(x);
            one(x);
            /* bit patterns ascending: x ascends for x >= 0, descends for x < 0 */
            if (b > lo && ((b & 0x80000000u) ? t > prev : t < prev)) bad_mono++;
            prev = t;
        }
    } else if (argc == 3 && argv[1][0] == 's') {   /* s N: N random finite floats */
        sscanf(argv[2], "%ld", &n);
        for (i = 0; i < n; ++i) {
            s ^= s << 13; s ^= s >> 17; s ^= s << 5;
            if ((s & 0x7fffffffu) < 0x7f800000u) one(f_of(s));
        }
    } else return 2;
    printf("%.6f %a %.6f %a %ld %ld\n", maxulp, (double)wulp, maxu, (double)wu, bad_mono, bad_special);
    return 0;
}
"""


def need_cc():
    if not host.have(host.CC):
        pytest.skip(f"{host.CC} not on PATH (Debian package: gcc)")


@pytest.fixture(scope="module")
def exe(tmp_path_factory):
    need_cc()
    return _fp_harness.build(HARNESS.replace("@EXPM1F@", cgen_f32.EXPM1F_C), tmp_path_factory.mktemp("expm1"),
                             "expm1_check")


def _runs(exe, argsets):
    return _fp_harness.runs(exe, argsets)


def _assert_within_bound(rows):
    ulp, u = max(r[0] for r in rows), max(r[2] for r in rows)
    print(f"\npiezo_ctrl_expm1f: max {ulp:.4f} ulp, {u:.4f} u "
          f"(bounds {f32_bound.EXPM1_F32_ULP}, {f32_bound.EXPM1_F32_U})")
    assert ulp <= f32_bound.EXPM1_F32_ULP and u <= f32_bound.EXPM1_F32_U
    assert all(r[4:] == (0, 0) for r in rows), rows  # monotone; overflow to +Inf only where expm1 does
    return ulp, u


def test_special_values(exe, tmp_path):
    src = tmp_path / "sp.c"
    src.write_text("#include <math.h>\n#include <float.h>\n#include <stdio.h>\n" + cgen_f32.EXPM1F_C + r"""
int main(void) {
    const float xs[] = {0.0f, -0.0f, 1e-45f, -1e-45f, 1e-38f, 2.9802322e-08f, -2.9802322e-08f,
                        -17.3286781f, -17.3286800f, -20.0f, -FLT_MAX, -INFINITY,
                        88.7228317f, 88.7228394f, FLT_MAX, INFINITY};
    unsigned i;
    for (i = 0; i < sizeof xs / sizeof xs[0]; ++i)
        printf("%a %a\n", (double)xs[i], (double)piezo_ctrl_expm1f(xs[i]));
    printf("nan %d %d\n", isnan(piezo_ctrl_expm1f(NAN)) ? 1 : 0, isnan(piezo_ctrl_expm1f(-NAN)) ? 1 : 0);
    return 0;
}
""")
    out_exe = tmp_path / "sp"
    host.run([host.CC, "-std=c99", "-O2", "-Wall", "-Werror", src, "-o", out_exe, "-lm"], "expm1 specials")
    out = subprocess.run([str(out_exe)], capture_output=True, text=True, check=True).stdout.splitlines()
    got = [tuple(float.fromhex(v) for v in ln.split()) for ln in out[:-1]]
    for x, t in got:
        if abs(x) < 2.0 ** -25:
            assert t == x and np.signbit(t) == np.signbit(x)  # +-0 keep their sign, tiny x -> x
        elif x <= -17.32868:
            assert t == -1.0  # e^x <= 2^-25: rounds to -1 (-Inf included)
        elif x >= 88.7228394:
            assert t == np.inf  # expm1 overflows (+Inf included)
    assert got[7][1] > -1.0 and np.isfinite(got[12][1]) and got[12][1] > 3e38  # the two edges
    assert out[-1] == "nan 1 1"


def test_error_bound_dense(exe):
    """Default profile: every float32 of the polynomial range and the first reductions
    (2^-3 <= |x| < 2: k = -3..2), of 16 <= x < 18 (k = 23..25, where the sum forms switch),
    and 4e6 random bit patterns; 3 processes."""
    _assert_within_bound(_runs(exe, [("r", "3e000000", "40000000"), ("r", "be000000", "c0000000"),
                                     ("r", "41800000", "41900000"), ("s", "4000000")]))


@pytest.mark.slow  # ~35 s of CPU: every float32 of the computed range
def test_error_bound_exhaustive(exe):
    """The measurement behind f32_bound.EXPM1_F32_ULP / EXPM1_F32_U."""
    ulp, u = _assert_within_bound(_runs(exe, [("r", "33000000", "42b17218"), ("r", "b3000000", "c18aa123")]))
    assert ulp > 1.1 and u > 1.5  # the constants are this measurement, rounded up: not loose


def test_sampled_kernel_calls_it_for_every_expm1():
    """Every expm1 of the tape (in the step, or in init when it depends on parameters only)
    is a call of the generated function in the float build, of libm's in the double one."""
    import casadi as ca

    from piezoctl.codegen import tape

    cfg = piezoctl.load_config(REPO / "configs" / "paper-20khz.toml")
    nodes, outs = tape._prepared(g.kernel_function(piezoctl.build_model(cfg), "controller_step", "k"))
    n = sum(1 for k in tape._live(nodes, outs) if nodes[k][0] == ca.OP_EXPM1)
    assert n >= 1  # the sampled formulation's phi_1 of the state at least
    files = g.render(cfg)
    f32 = files["c/piezo_ctrl_f32.c"].decode()
    assert cgen_f32.EXPM1F_C in f32  # the function measured above, verbatim
    assert f32.count(f"={cgen_f32.EXPM1F_NAME}(") == n
    assert "expm1f(" not in f32.replace(f"{cgen_f32.EXPM1F_NAME}(", "")
    f64 = files["c/piezo_ctrl_f64.c"].decode()
    assert f"{cgen_f32.EXPM1F_NAME}(" not in f64 and f64.count("=expm1(") == n  # f64 keeps libm
    # the paper formulation has no expm1: the function is not emitted (it would be unused)
    assert f"{cgen_f32.EXPM1F_NAME}(" not in g.render(piezoctl.load_config())["c/piezo_ctrl_f32.c"].decode()
