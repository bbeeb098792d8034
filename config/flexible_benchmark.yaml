# The 2-mass benchmark of Ch. 4 (Tables 4.1/4.2) in lockstep, 10 kHz, PID at Kc = 2500.
# Gains in the 1-DOF form: kp = Kc, kd = Kc Td, ki = Kc / Ti (Td = 0.02 s, Ti = 1/15 s).
/**/plant:
  ros__parameters:
    preset: flexible_benchmark
    mode: lockstep
/**/motor_encoder:
  ros__parameters:
    preset: flexible_benchmark
/**/carriage_encoder:
  ros__parameters:
    preset: flexible_benchmark
/**/controller:
  ros__parameters:
    preset: flexible_benchmark
    mode: lockstep
    strategy: pid
    kp: 2500.0          # N/m   (Kc)
    ki: 37500.0         # N/(m s) (Kc / Ti)
    kd: 50.0            # N s/m (Kc Td)
    kd_motor: 50.0      # N s/m (Td1 Kc, damped reset)
    pd_kp: 5000.0       # N/m, PD phase of the switched strategy (Sec. 4.6.1)
    pd_kd: 100.0        # N s/m
    alpha: 0.0
    output_limit: 100.0 # N, chosen far above every strategy's peak (presets.py)
    antiwindup: conditional_integration
    band: 1.0e-6        # m
    dwell: 0.5          # s
    goal_timeout: 20.0  # s
/**/recorder:
  ros__parameters:
    use_sim_time: true
