# The nano stage of Ch. 2 (Table 2.3) with the identified presliding friction model (preset nano_stage_presliding:
# 7 Maxwell-slip elements, Fig. 2.11, that stage-identify presliding fitted to nano_stage_presliding_reference;
# stage_sim/nano_stage_presliding.json) in lockstep, controlled by reset PID with the gains of Sec. 3.5.1.
# One file for the whole setup; node keys match any namespace (/**). Units: SI (m, s, N, kg).
# Encoders and controller take their time stamps from the messages (k * Ts); only the
# recorder follows /clock, to stamp the messages that have no header.
/**/plant:
  ros__parameters:
    preset: nano_stage_presliding
    mode: lockstep
/**/motor_encoder:
  ros__parameters:
    preset: nano_stage_presliding
/**/carriage_encoder:
  ros__parameters:
    preset: nano_stage_presliding
/**/controller:
  ros__parameters:
    preset: nano_stage_presliding
    mode: lockstep
    strategy: reset_pid
    kp: 1.0e+7          # N/m, Sec. 3.5.1
    ki: 1.0e+8          # N/(m s)
    kd: 2.0e+3          # N s/m
    alpha: 1.0
    eta1: 1.0           # N/s  (= ki * 10 nm)
    eta2: 1.0           # N
    friction_level: 57.15  # N: the preset's static level towards +x, as identified (used by the switched strategy)
    output_limit: 188.49555921538757   # N: 15 mN m of motor torque through the 0.5 mm spindle (estimate, presets.py)
    antiwindup: conditional_integration
    saturation_timeout: 10.0            # s of stage time at the limit before a FAULT
    travel_margin: 1.0e-3               # m beyond the travel [-0.02, 0.02] before a FAULT
    excursion_limit: 1.0e-4             # m beyond a move's span (start to setpoint) before a FAULT; a 2 cm step overshoots 24-27 um
    band: 1.0e-8        # m, 10 nm in-position band
    dwell: 0.5          # s
    goal_timeout: 120.0 # s of stage time
/**/recorder:
  ros__parameters:
    use_sim_time: true
