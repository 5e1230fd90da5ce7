"""Identification: a real actuator's hysteresis from a measured voltage -> displacement record.

``record`` (load, validate, segment), ``models`` (the ``symbolic/`` hysteresis blocks with
forward sensitivities), ``fit`` (least squares, standard errors, leave-one-loop-out,
validation, linear baseline), ``ring`` (the first mode from a step's ring), ``to_config``
(normalization and boxes), ``pipeline`` (what ``piezoctl identify fit`` computes), ``report``
(plots), ``cli`` (the commands), ``paper_loop`` (the paper's Duhem loop as a record).
docs/identification.md is the reference.
"""
