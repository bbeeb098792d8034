"""stage_control: setpoint control of high-precision stages with friction."""

__version__ = "0.1.0"
