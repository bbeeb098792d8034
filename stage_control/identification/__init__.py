"""Identification of a stage from recorded experiments (thesis Ch. 2), pure numerics.

May import bags (to read the experiments), the core, controllers and stage_sim; no rclpy.

* :mod:`~stage_control.identification.excitation`: noise and multisine excitation signals;
* :mod:`~stage_control.identification.experiment`: the experiments the controller node runs;
* :mod:`~stage_control.identification.frf`: three-point (Welch) and local polynomial FRFs;
* :mod:`~stage_control.identification.fit`: 2-mass model fit with confidence intervals;
* :mod:`~stage_control.identification.friction`: breakaway forces and the friction characteristic;
* :mod:`~stage_control.identification.bags`: the samples of one goal read from a bag;
* :mod:`~stage_control.identification.plots`: Figs 2.8, 2.9, 2.12.
"""
