"""Identification of a stage from recorded experiments (thesis Ch. 2), pure numerics (no ROS).

* :mod:`~stage_control.identification.excitation`: noise and multisine excitation signals;
* :mod:`~stage_control.identification.frf`: three-point (Welch) and local polynomial FRFs;
* :mod:`~stage_control.identification.fit`: 2-mass model fit with confidence intervals;
* :mod:`~stage_control.identification.friction`: breakaway forces and the friction characteristic.
"""
