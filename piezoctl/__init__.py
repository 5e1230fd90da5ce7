"""piezoctl: observer-based adaptive control of piezo actuators with Duhem hysteresis.

Python API::

    import piezoctl
    cfg = piezoctl.load_config()            # embedded default, or load_config("my.toml")
    model = piezoctl.build_model(cfg)       # symbolic model of every block
    model.functions["compensator"]          # each block as a casadi.Function
"""
__version__ = "0.1.0"


def load_config(path=None):
    """Load and validate a config (the embedded default when *path* is None)."""
    from piezoctl.config import load_config as _load
    return _load(path)


def build_model(cfg=None):
    """Build the symbolic model (every block of the paper) for a validated config."""
    from piezoctl.symbolic.model import build_model as _build
    return _build(cfg if cfg is not None else load_config())
