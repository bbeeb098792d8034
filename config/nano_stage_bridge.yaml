# The nano stage behind a real-time target: hardware_bridge instead of the plant and the two
# encoder nodes, the controller in realtime mode, both in one process (the bridge's receive
# thread runs the controller: msg_docs/bridge.md). Start the target (or stage-target-emulator),
# then `stage-bringup nano_stage_bridge` or `ros2 launch stage_control stage.launch.py
# config:=nano_stage_bridge`.
/**/hardware_bridge:
  ros__parameters:
    preset: nano_stage
    bind_address: 127.0.0.1      # a network address also needs allow_non_loopback: true
    bind_port: 47810
    motor_resolution: 1.0e-7     # m per count (motor encoder in carriage travel)
    carriage_resolution: 1.0e-9  # m per count
    spindle_ratio: 7.957747154594768e-05   # m/rad: 0.5 mm per spindle turn
    amplifier_gain: 1.0          # A/V
    torque_constant: 0.0235      # N m/A
    voltage_limit: 10.0          # V
    realtime_priority: 40        # SCHED_FIFO for the bridge's threads (0 = normal scheduling)
    cpu_wakeup_latency_us: 0     # keep idle cores awake (PM QoS; -1 = leave the machine's setting)
/**/controller:
  ros__parameters:
    preset: nano_stage
    mode: realtime
    use_sim_time: false
    strategy: reset_pid
    alpha: 1.0
    stale_samples: 100    # sample periods (100 ms at 1 kHz) of carriage silence before a fault
    realtime_priority: 40 # SCHED_FIFO (0 = normal scheduling)
    cpu_wakeup_latency_us: 0
    goal_timeout: 120.0   # s
    excursion_limit: 1.0e-4             # m beyond a move's span (start to setpoint) before a FAULT; a 2 cm step overshoots 24-27 um
