"""piezoctl.symbolic: every block of the paper, once, as CasADi SX expressions.

One module per block (plant, hysteresis, network, projection, tracking,
controller, compensator, observer, adaptive_laws) and one that assembles the
closed loops (closed_loop). ``model.build_model(cfg)`` returns all of them as
named ``casadi.Function`` objects. Nothing outside this package restates an
equation (bench/ baselines excepted).
"""
