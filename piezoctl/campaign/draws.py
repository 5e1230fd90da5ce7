"""The campaign's cases: a typed view of the ``[campaign]`` table and the quasi-random
draws over it (``scipy.stats.qmc``).

Every case is one point u in [0, 1)^d of a scrambled Sobol sequence (or a Latin
hypercube), mapped coordinate by coordinate:

* plant m, b, k, c and each parameter of the plant's hysteresis model: the config's
  value times 1 + r (2u - 1), r the table's relative half-width;
* the plant's hysteresis model: the config's Duhem model, Bouc-Wen or
  Prandtl-Ishlinskii, in proportion to the table's shares;
* sensor noise std and quantization step: u times the table's maximum (as fractions of
  the reference amplitude A, and of its peak rate A 2 pi f for y');
* sample-time jitter: each interval is Ts (1 + j d_k), d_k uniform in [-1, 1], j = u
  times the table's maximum;
* the reference amplitude and frequency: the config's value times 1 + r (2u - 1).

Sobol points are a sequence: the first N points do not depend on N, so a larger N
extends a campaign with the same draws. A Latin hypercube depends on N, so an LHS
campaign cannot be extended (piezoctl.campaign.engine refuses).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

#: plant parameters drawn, in order
PLANT = ("m", "b", "k", "c")
#: hysteresis parameters of each plant model that the campaign can draw
HYSTERESIS = {
    "piezo": ("alpha", "a", "b_bar", "v_s"),
    "piecewise_linear": ("alpha", "a1", "a2", "a3", "v_s"),
    "bouc_wen": ("bw_d", "bw_A", "bw_beta", "bw_gamma"),
    # the play weights are scaled together (one factor, "pi_weights_scale"), the thresholds by r_max
    "prandtl_ishlinskii": ("pi_r_max", "pi_weights_scale"),
}
#: the share keys of [campaign] -> the plant model they select ("duhem": the config's own)
SHARES = (("share_duhem", "duhem"), ("share_bouc_wen", "bouc_wen"),
          ("share_prandtl_ishlinskii", "prandtl_ishlinskii"))
SENSOR = ("noise_y", "noise_y_dot", "quant_y", "quant_y_dot")
#: coordinates of a draw besides plant and hysteresis
OTHER = ("model", *SENSOR, "jitter", "amplitude", "frequency_hz")


@dataclass(frozen=True)
class CampaignSpec:
    """The [campaign] table, typed (piezoctl.config has validated every range)."""
    sampler: str
    periods: int
    plant: dict            # name -> relative half-width
    hysteresis: float      # relative half-width of every hysteresis parameter
    shares: dict           # plant model -> share of the cases
    sensor: dict           # name -> maximum (fraction of A, or of A 2 pi f for y')
    jitter: float          # maximum relative deviation of a sample interval
    amplitude: float       # relative half-width
    frequency: float       # relative half-width
    pass_rms_fraction: float
    pass_max_fraction: float
    min_pass_rate: float

    @classmethod
    def from_config(cls, cfg):
        t = cfg["campaign"]
        return cls(sampler=t["sampler"], periods=int(t["periods"]), plant={p: t[p] for p in PLANT},
                   hysteresis=t["hysteresis"], shares={m: t[k] for k, m in SHARES},
                   sensor={s: t[s] for s in SENSOR}, jitter=t["jitter"], amplitude=t["amplitude"],
                   frequency=t["frequency"], pass_rms_fraction=t["pass_rms_fraction"],
                   pass_max_fraction=t["pass_max_fraction"], min_pass_rate=t["min_pass_rate"])

    def models(self, cfg):
        """[(plant model, share)] with a positive share; "duhem" is the config's model."""
        own = cfg["hysteresis"]["model"]
        return [(own if m == "duhem" else m, s) for m, s in self.shares.items() if s > 0]


def hysteresis_names(models) -> tuple:
    """Union of the hysteresis parameters of *models*, in first-seen order."""
    out = []
    for m in models:
        out += [n for n in HYSTERESIS[m] if n not in out]
    return tuple(out)


def dimensions(spec, cfg) -> tuple:
    """Names of the coordinates of one draw (its dimension is len of this)."""
    return PLANT + hysteresis_names([m for m, _ in spec.models(cfg)]) + OTHER


def unit_points(spec, cfg, n, seed):
    """(n, d) points in [0, 1)^d; the first n Sobol points whatever the total."""
    from scipy.stats import qmc

    d = len(dimensions(spec, cfg))
    if spec.sampler == "sobol":
        eng = qmc.Sobol(d, scramble=True, seed=seed)
        with warnings.catch_warnings():  # balance wants n = 2^m; any prefix is still the sequence
            warnings.simplefilter("ignore", UserWarning)
            return eng.random(n)
    return qmc.LatinHypercube(d, seed=seed).random(n)


def _rel(x0, r, u):
    return float(float(x0) * (1.0 + r * (2.0 * float(u) - 1.0)))


def _pick(models, u):
    """The model whose share interval of [0, 1) holds u."""
    total = sum(s for _, s in models)
    acc = 0.0
    for m, s in models:
        acc += s / total
        if u < acc:
            return m
    return models[-1][0]


def cases(spec, cfg, n, seed):
    """The first n cases: a list of dicts (id, model, every drawn value in config units)."""
    names = dimensions(spec, cfg)
    models = spec.models(cfg)
    ref = cfg["reference"]
    out = []
    for i, u in enumerate(unit_points(spec, cfg, n, seed)):
        d = dict(zip(names, u))
        row = {"id": i, "model": _pick(models, d["model"])}
        row.update({p: _rel(cfg["plant"][p], spec.plant[p], d[p]) for p in PLANT})
        for h in HYSTERESIS.get(row["model"], ()):
            row[h] = _rel(1.0 if h == "pi_weights_scale" else cfg["hysteresis"][h], spec.hysteresis, d[h])
        row["amplitude"] = _rel(ref["amplitude"], spec.amplitude, d["amplitude"])
        row["frequency_hz"] = _rel(ref["frequency_hz"], spec.frequency, d["frequency_hz"])
        rate = row["amplitude"] * 2.0 * math.pi * row["frequency_hz"]
        for s in SENSOR:
            scale = rate if s.endswith("y_dot") else row["amplitude"]
            row[s] = float(d[s]) * spec.sensor[s] * scale
        row["jitter"] = float(d["jitter"]) * spec.jitter
        out.append(row)
    return out


def case_config(cfg, row):
    """A copy of *cfg* with the case's plant, hysteresis and reference (for the plant's
    parameter vector and for a re-run of the case by the simulator)."""
    import copy

    c = copy.deepcopy(cfg)
    c["plant"].update({p: row[p] for p in PLANT})
    if row["model"] in HYSTERESIS:
        h = c["hysteresis"]
        h["model"] = row["model"]
        h.update({k: row[k] for k in HYSTERESIS[row["model"]] if k != "pi_weights_scale"})
        if "pi_weights_scale" in row:
            h["pi_weights"] = [w * row["pi_weights_scale"] for w in h["pi_weights"]]
    c["reference"].update(amplitude=row["amplitude"], frequency_hz=row["frequency_hz"])
    return c


def parameter_columns(spec, cfg) -> tuple:
    """Drawn numeric columns of the case table (the plots' x axes)."""
    return PLANT + hysteresis_names([m for m, _ in spec.models(cfg)]) + SENSOR + \
        ("jitter", "amplitude", "frequency_hz")


def noise_seed(seed, case_id):
    """The case's own stream: independent of which worker runs it, and of N."""
    return np.random.SeedSequence(entropy=int(seed), spawn_key=(int(case_id),))


def noise_key(seed, case_id):
    """The 4 words the driver's generator starts from (campaign_noise.h): the case's
    SeedSequence state."""
    return noise_seed(seed, case_id).generate_state(4, np.uint64)
