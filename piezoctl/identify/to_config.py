"""From an identified model to a complete piezoctl config (data units: V, µm).

Normalization (the scale is not identifiable: (c, a, b_bar) -> (c*s, a/s, b_bar/s)
gives the same displacement, and (18) sees only m/k and b/k):

* c = 1, so tau_pr is in µm of static displacement;
* k = K_CONVENTION (1000, no physical meaning), m = k/omega_n^2, b = 2*zeta*sqrt(k*m),
  so theta_p = [m/(kc), b/(kc), 1/c] = [1/omega_n^2, 2*zeta/omega_n, 1].

The gain conditions of Theorem 1 hold pure constants (the 1 of C3, the 3/2 of C2), so
their verdict depends on this choice of c: the report says so.

Boxes (projection and the uncertainty box of check-gains): an identified parameter x
with Jacobian standard error se and leave-one-loop-out spread sd gets
x +- max(3*sd, 3*se, REL_BOX*|x|). An assumed one gets a factor: the resonance
omega_n in [omega_n/2, 2*omega_n] (aliasing at 5 kHz leaves the true frequency
open), the damping ratio in [zeta/3, 3*zeta].
"""
from __future__ import annotations

import math

from piezoctl.config import copy_config, default_config, validate

from . import models

K_CONVENTION = 1000.0
REL_BOX = 0.2
OMEGA_FACTOR = 2.0
ZETA_FACTOR = 3.0

#: an assumed amplifier slew limit, V/s (docs/identification.md)
DV_MAX_ASSUMED = 2.0e5
#: an assumed firmware rate: 20 kHz, the Cortex-M4F loop of configs/mcu-20khz.toml
TS_ASSUMED = 5.0e-5
#: the reference amplitude, as a fraction of the record's half-span
REF_FRACTION = 0.75
V_S_FACTOR = models.V_S_MAX
#: the plant-only hysteresis models whose keys every config carries (the campaign's other
#: plants); a fitted config takes each from a fit to the same record (pipeline.other_fits)
OTHER_PLANT_MODELS = ("bouc_wen", "prandtl_ishlinskii")


def half_width(x, se, sd):
    """The box half-width rule of the module docstring."""
    return max(3.0 * sd, 3.0 * se, REL_BOX * abs(x))


def plant_from_dynamics(f_n, zeta):
    """(m, b, k, c) of the normalization for a resonance f_n (Hz) and damping ratio."""
    w = 2 * math.pi * f_n
    m = K_CONVENTION / w ** 2
    return dict(m=m, b=2 * zeta * math.sqrt(K_CONVENTION * m), k=K_CONVENTION, c=1.0)


def theta_box(f_n, zeta):
    """[theta_min], [theta_max] for the assumed dynamics and c = 1 (+- REL_BOX on 1/c)."""
    w = 2 * math.pi * f_n
    wl, wh = w / OMEGA_FACTOR, w * OMEGA_FACTOR
    zl, zh = zeta / ZETA_FACTOR, zeta * ZETA_FACTOR
    return ([1 / wh ** 2, 2 * zl / wh, 1 / (1 + REL_BOX)],
            [1 / wl ** 2, 2 * zh / wl, 1 / (1 - REL_BOX)])


def _round2(x):
    """x to 2 significant digits (a tidy reference)."""
    return float(f"{x:.2g}")


def _pi_weights(p):
    return [p[k] for k in sorted((k for k in p if k[0] == "w" and k[1:].isdigit()), key=lambda k: int(k[1:]))]


def _shape_keys(model, p, v_lim, r_max):
    """The [hysteresis] keys. A plant-only model (bouc_wen, prandtl_ishlinskii) also gets
    the Duhem keys the controller reads (v_s, and a, b_bar, alpha for the boxes): the
    piezo Duhem inside its band is the Bouc-Wen with d = a, A = a - b_bar, beta = alpha,
    gamma = 0 (docs/identification.md); a play sum moves with slope w_0 right after a
    reversal and sum(w) once every play moves."""
    v_s = dict(v_s=p.get("v_s", v_lim * V_S_FACTOR))
    if model == "piezo":
        return dict(alpha=p["alpha"], a=p["a"], b_bar=p["b_bar"], **v_s)
    if model == "piecewise_linear":
        return dict(alpha=p["alpha"], a1=p["a1"], a2=p["a2"], a3=p["a3"], **v_s)
    if model == "bouc_wen":
        return dict(alpha=max(p["beta"], 1e-3 / v_lim), a=p["d"], b_bar=max(p["d"] - p["A"], 1e-3 * p["d"]),
                    bw_d=p["d"], bw_A=p["A"], bw_beta=p["beta"], bw_gamma=p["gamma"], **v_s)
    w = _pi_weights(p)
    return dict(alpha=1.0 / r_max, a=sum(w), b_bar=max(w[0], 1e-3 * sum(w)), pi_r_max=r_max, pi_weights=w, **v_s)


def _plant_model_keys(model, p, r_max):
    """The [hysteresis] keys of a plant-only model's fit (data units, c = 1)."""
    if model == "bouc_wen":
        return dict(bw_d=p["d"], bw_A=p["A"], bw_beta=p["beta"], bw_gamma=p["gamma"])
    return dict(pi_r_max=r_max, pi_weights=_pi_weights(p))


def other_model_keys(model, others):
    """The keys of OTHER_PLANT_MODELS besides *model*, from *others* ({model: dict(params,
    r_max)}: their fits to the same record). A missing one is an error: the base config's
    values are another plant's (the embedded default's are the paper's, in its units)."""
    out = {}
    for m in OTHER_PLANT_MODELS:
        if m == model:
            continue
        if m not in (others or {}):
            raise ValueError(f"config_for: no fit of {m} to the record (its keys would be the base config's)")
        out.update(_plant_model_keys(m, others[m]["params"], others[m].get("r_max")))
    return out


def band_gain(model, p, se, sd):
    """(K_a, se, sd): the gain of (16) the controller's boxes are built around."""
    key = {"piezo": "a", "piecewise_linear": "a1", "bouc_wen": "d"}.get(model)
    if key:
        return p[key], se[key], sd[key]
    # the sum of the weights: se of a sum of correlated estimates is not the root sum of
    # squares; sd (from the refits' sums, given in sd["sum_w"]) is the honest one
    return sum(_pi_weights(p)), sd.get("sum_w", 0.0), sd.get("sum_w", 0.0)


def config_for(model, p, se, sd, f_n, zeta, v_lim, span, period, r_max=None, base=None, others=None):
    """A complete config for an identified Duhem model (dicts keyed by parameter).

    Set from the record: amplifier limits +-v_lim (its largest |v|), reference
    amplitude REF_FRACTION of the half-span at the excitation period (2 digits), the keys
    of the other plant models from *others* (other_model_keys).
    Assumed: target.dv_max (DV_MAX_ASSUMED), target.sample_period (TS_ASSUMED).
    """
    cfg = copy_config(base or default_config())
    cfg["plant"].update(plant_from_dynamics(f_n, zeta))
    h = cfg["hysteresis"]
    h.update(model=model, **_shape_keys(model, p, v_lim, r_max), **other_model_keys(model, others))
    a, a_se, a_sd = band_gain(model, p, se, sd)
    wa = half_width(a, a_se, a_sd)
    b = cfg["bounds"]
    b["a_min"], b["a_max"] = a - wa, a + wa
    b["K_a_hat_min"], b["K_a_hat_max"] = a - wa, a + wa
    b["theta_p_min"], b["theta_p_max"] = theta_box(f_n, zeta)
    g = h["a3"] if model == "piecewise_linear" else h["b_bar"]
    # |tau| <= a|v| + |g - a|/alpha on the amplifier range (the relaxation lines of (2))
    b["M_tau"] = a * min(v_lim, h["v_s"]) + abs(g - a) / h["alpha"]
    ini = cfg["initial"]
    ini["theta_p_hat"] = [math.sqrt(lo * hi) for lo, hi in zip(b["theta_p_min"], b["theta_p_max"])]
    ini["theta_p_hat"][2] = 1.0
    tau0 = _remanent_tau(model, p)
    ini.update(K_a_hat=a, mu_hat=b["a_min"] / a, tau_pr=tau0, y=tau0, y_hat=tau0,
               v=0.0, y_dot=0.0, tau_hat=0.0)
    cfg["measurement"]["offset_y"] = p["offset"]
    cfg["reference"].update(amplitude=_round2(REF_FRACTION * span / 2), frequency_hz=_round2(1 / period))
    cfg["target"].update(v_min=-v_lim, v_max=v_lim, dv_max=DV_MAX_ASSUMED, sample_period=TS_ASSUMED)
    cfg["simulation"]["duration"] = 5 * _round2(period)
    return validate(cfg)


def _remanent_tau(model, p):
    """initial.tau_pr, the hysteresis output at rest (v = 0): tau0 (Duhem), -h0 (Bouc-Wen:
    tau = d v - h), 0 (demagnetized plays)."""
    return {"bouc_wen": -p.get("h0", 0.0), "prandtl_ishlinskii": 0.0}.get(model, p.get("tau0", 0.0))


def model_from_config(cfg):
    """(Spec, x) of the config's plant hysteresis for identify predict: y = c*tau + offset,
    exact because (1) is homogeneous in (tau, f, g): scaling a, b_bar, tau0 by c scales tau."""
    h, c = cfg["hysteresis"], cfg["plant"]["c"]
    z0, off = cfg["initial"]["tau_pr"], cfg["measurement"]["offset_y"]
    m = h["model"]
    if m == "prandtl_ishlinskii":
        spec = models.PISpec(len(h["pi_weights"]), h["pi_r_max"])
        return spec, [c * w for w in h["pi_weights"]] + [off]
    spec = models.SPECS[m]()
    if m == "piezo":
        x = [h["alpha"], c * h["a"], c * h["b_bar"], h["v_s"], c * z0]
    elif m == "piecewise_linear":
        x = [h["alpha"], c * h["a1"], c * h["a2"], c * h["a3"], h["v_s"], c * z0]
    else:  # (BW2) is homogeneous in (h, A) as (1) is in (tau, f, g)
        x = [c * h["bw_d"], c * h["bw_A"], h["bw_beta"], h["bw_gamma"], -c * z0]  # h0 = -tau at v = 0
    return spec, x + [off]
