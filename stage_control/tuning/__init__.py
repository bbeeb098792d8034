"""Self-tuning of the reset controllers on repeated moves, and Monte Carlo design charts (Sec. 5.2).

May import design, the core, controllers and stage_sim; no ROS.

* :mod:`~stage_control.tuning.safe_set`: the parameters that may be tuned, their
  bounds, and the safety test every commanded set passes (box bounds, the
  linear stability range of App. F, Assumption 1).
* :mod:`~stage_control.tuning.extremum_seeking`: the update law, a sinusoidal
  perturbation of the parameters, demodulation of the sampled cost and a
  projected gradient step.
* :mod:`~stage_control.tuning.cost`: the robust settling cost of a batch of moves.
* :mod:`~stage_control.tuning.moves`: repeated moves on the compiled kernel with
  seeded starts and a seeded drift of the friction level.
* :mod:`~stage_control.tuning.session`: the tuning loop, and the best fixed set
  chosen in hindsight on the same moves.
* :mod:`~stage_control.tuning.montecarlo`: settling-time distributions over
  friction uncertainty and starts, per alpha/eta, in deterministic chunks.
"""
