"""Shared step of the tests that hold piezo_ctrl_init to the config's rules for one key."""
import pytest

from piezoctl.config import ConfigError, copy_config, validate


def config_rejects_and_good_set_inits(cfg, M, lib, new, key, value):
    """The config with key = value is rejected by a message naming the key, and the config's own
    parameter set passes piezo_ctrl_init; returns that initialised instance."""
    bad = copy_config(cfg)
    sec, name = key.split(".")
    bad[sec][name] = value
    with pytest.raises(ConfigError) as err:
        validate(bad)
    assert key in str(err.value)
    S = new()
    assert S.init(lib.params(M.p_ctrl, M.x0("x_ctrl"))) == lib.status["PIEZO_CTRL_OK"]
    return S
