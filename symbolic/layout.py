"""Named, ordered slices of a flat vector: state and parameter layouts.

The generated C and the Python model share these layouts, so a vector means
the same thing everywhere (field order = vector order).
"""
from dataclasses import dataclass, field

import casadi as ca
import numpy as np


@dataclass
class Layout:
    name: str
    fields: list = field(default_factory=list)  # [(name, size)]

    def add(self, name, size=1):
        self.fields.append((name, int(size)))
        return self

    @property
    def size(self):
        return sum(n for _, n in self.fields)

    def slices(self):
        out, i = {}, 0
        for name, n in self.fields:
            out[name] = slice(i, i + n)
            i += n
        return out

    def index(self, name):
        return self.slices()[name]

    def sym(self):
        """(flat SX symbol, dict name -> SX part)."""
        x = ca.SX.sym(self.name, self.size)
        return x, self.split(x)

    def split(self, x):
        return {k: x[s] for k, s in self.slices().items()}

    def pack(self, values):
        """Flat numpy vector from a dict name -> scalar/array (every field required)."""
        out = np.zeros(self.size)
        for k, s in self.slices().items():
            out[s] = np.asarray(values[k], dtype=float).ravel()
        return out

    def unpack(self, vec):
        vec = np.asarray(vec, dtype=float).ravel()
        return {k: (vec[s] if s.stop - s.start > 1 else float(vec[s][0]))
                for k, s in self.slices().items()}

    def labels(self):
        """One label per element, e.g. theta_p_hat[1]."""
        out = []
        for name, n in self.fields:
            out += [name] if n == 1 else [f"{name}[{i}]" for i in range(n)]
        return out
