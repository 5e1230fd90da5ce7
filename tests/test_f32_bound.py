"""codegen.f32_bound's rule for sign(): exact where the argument's error keeps its sign,
every float result (-1, 0 or 1) covered where the error interval reaches 0."""
from __future__ import annotations

import casadi as ca
import numpy as np

from piezoctl.codegen import f32_bound


def _fn():
    x = ca.SX.sym("x")
    return ca.Function("f", [x], [3 * ca.sign(x - 0.1)])


def test_sign_is_exact_away_from_its_surface_and_covered_on_it():
    fn = _fn()
    x = np.array([-2.0, 0.05, 0.0999999, 0.1, 0.1000001, 0.2, 5.0])
    b = f32_bound.f32_bound(fn, [f32_bound.f32(x)[:, None]])
    v, e = b.values[0].ravel(), b.errors[0].ravel()
    got = (3 * np.sign(np.float32(x) - np.float32(0.1))).astype(np.float64)
    assert f32_bound.within(got[:, None], v[:, None], e[:, None]).all()
    far = np.abs(x - 0.1) > 1e-3
    on = x == 0.1  # f32(0.1) - 0.1 is within the constant's own rounding of 0
    assert np.all(e[far] <= 2 * f32_bound.U32 * 3)  # the product's rounding only: sign() exact
    # 0.1 is not a float32: x - 0.1 carries its rounding, so sign() may land on any side
    assert np.all(e[on] >= 3.0) and np.all(e[on] <= 6.0 * (1 + 4 * f32_bound.U32))
    # each float result a near point could take lies within the bound
    for s in (-1.0, 0.0, 1.0):
        assert np.all(np.abs(3 * s - v[on]) <= e[on])
