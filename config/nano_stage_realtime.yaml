# The simulated nano stage on wall-clock time (realtime): the plant ticks at 1 kHz with the
# last command held; the controller faults to 0 N if the carriage encoder goes silent.
# stage-bringup runs plant, encoders and controller in one process: far fewer missed 1 kHz
# deadlines than one process per node (msg_docs/ros2_cli.md).
/**/plant:
  ros__parameters:
    preset: nano_stage
    mode: realtime
    command_timeout_samples: 50   # sample periods without a command before the plant applies 0 N
    realtime_priority: 40         # SCHED_FIFO for the loop's process (0 = normal scheduling; msg_docs/parameters.md)
    cpu_wakeup_latency_us: 0      # keep idle cores awake while it runs (PM QoS; -1 = leave the machine's setting)
/**/motor_encoder:
  ros__parameters:
    preset: nano_stage
    realtime_priority: 40 # a link of the loop: with one process per node it needs the loop's scheduling
    cpu_wakeup_latency_us: 0
/**/carriage_encoder:
  ros__parameters:
    preset: nano_stage
    realtime_priority: 40
    cpu_wakeup_latency_us: 0
/**/controller:
  ros__parameters:
    preset: nano_stage
    mode: realtime
    strategy: reset_pid
    alpha: 1.0
    stale_samples: 100    # sample periods (100 ms at 1 kHz) of carriage-encoder silence before a fault
    realtime_priority: 40 # the same process as the plant when composed
    cpu_wakeup_latency_us: 0
    goal_timeout: 120.0   # s
    excursion_limit: 1.0e-4             # m beyond a move's span (start to setpoint) before a FAULT; a 2 cm step overshoots 24-27 um
