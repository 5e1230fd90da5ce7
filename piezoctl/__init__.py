"""piezoctl: observer-based adaptive control of piezo actuators with Duhem hysteresis.

Python API::

    import piezoctl
    cfg = piezoctl.load_config()            # embedded default, or load_config("my.toml")
    model = piezoctl.build_model(cfg)       # symbolic model of every block
    model.functions["compensator"]          # each block as a casadi.Function
"""
__version__ = "0.1.0"

# Run from a source checkout (``python -m piezoctl`` in the repo root, without an
# install), piezoctl.symbolic/.codegen/.verify live beside this folder, not in it:
# the installed layout maps them through setuptools package-dir. Extend the package
# path to the checkout root then, and only then.
import os as _os

_root = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
if (not _os.path.isdir(_os.path.join(_os.path.dirname(_os.path.abspath(__file__)), "symbolic"))
        and _os.path.isfile(_os.path.join(_root, "symbolic", "model.py"))
        and _os.path.isfile(_os.path.join(_root, "pyproject.toml"))):
    __path__.append(_root)
del _os, _root


def load_config(path=None):
    """Load and validate a config (the embedded default when *path* is None)."""
    from piezoctl.config import load_config as _load
    return _load(path)


def build_model(cfg=None):
    """Build the symbolic model (every block of the paper) for a validated config."""
    from piezoctl.symbolic.model import build_model as _build
    return _build(cfg if cfg is not None else load_config())
