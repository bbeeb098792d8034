# The nano stage behind a real-time target at the thesis' 10 kHz (Table 2.2): hardware_bridge in
# servo mode (msg_docs/bridge.md, "Rates above 1 kHz: the servo loop"): the controller's law runs
# in the servo loop's own process on every sample, the controller node keeps setpoint service,
# goals, feedback and results. Start the target (`stage-target-emulator --rate 10000`), then
# `stage-bringup nano_stage_servo`.
/**/hardware_bridge:
  ros__parameters:
    preset: nano_stage
    loop: servo
    sample_time: 1.0e-4          # s: 10 kHz
    decimation: 10               # encoder, command and controller/state topics at 1 kHz
    stale_samples: 1000          # samples (100 ms) of silence, or late in a row, before 0 N
    servo_priority: 50           # SCHED_FIFO of the loop, above the nodes' 40
    bind_address: 127.0.0.1
    bind_port: 47810
    motor_resolution: 1.0e-7     # m per count (motor encoder in carriage travel)
    carriage_resolution: 1.0e-9  # m per count
    spindle_ratio: 7.957747154594768e-05   # m/rad: 0.5 mm per spindle turn
    amplifier_gain: 1.0          # A/V
    torque_constant: 0.0235      # N m/A
    voltage_limit: 10.0          # V
    realtime_priority: 40        # SCHED_FIFO for the nodes' threads (0 = normal scheduling)
    cpu_wakeup_latency_us: 0
/**/controller:
  ros__parameters:
    preset: nano_stage
    mode: realtime
    use_sim_time: false
    sample_time: 1.0e-4   # s: the target's period
    strategy: reset_pid
    alpha: 1.0
    stale_samples: 1000   # the servo loop's faults come through its reports; this sets how often
    realtime_priority: 40
    cpu_wakeup_latency_us: 0
    goal_timeout: 120.0   # s
    excursion_limit: 1.0e-4             # m beyond a move's span (start to setpoint) before a FAULT; a 2 cm step overshoots 24-27 um
