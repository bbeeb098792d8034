# The nano stage behind a real-time target at 1 kHz, with the law in the servo loop: hardware_bridge
# in servo mode (msg_docs/bridge.md, "The servo loop at 1 kHz") at the rate of nano_stage_bridge.
# The loop answers every sample from its own process (median round trip half the composed topic
# loop's in bench/bridge.py --with-servo), and every sample is on the topics. What it does not
# do: excitation experiments (stage-identify needs nano_stage_bridge). Start the target
# (`stage-target-emulator`), then `stage-bringup nano_stage_servo_1khz`.
/**/hardware_bridge:
  ros__parameters:
    preset: nano_stage
    loop: servo
    sample_time: 1.0e-3          # s: 1 kHz
    decimation: 1                # every sample on the encoder, command and controller/state topics
    stale_samples: 100           # samples (100 ms) of silence, or late in a row, before 0 N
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
    sample_time: 1.0e-3   # s: the target's period
    strategy: reset_pid
    alpha: 1.0
    stale_samples: 100    # the servo loop's faults come through its reports; this sets how often
    realtime_priority: 40
    cpu_wakeup_latency_us: 0
    goal_timeout: 120.0   # s
    excursion_limit: 1.0e-4             # m beyond a move's span (start to setpoint) before a FAULT; a 2 cm step overshoots 24-27 um
