"""Hardware bridge: the stage's ROS topics served by a real-time target over UDP.

May import nodes (the node base and health checks) and every layer below; only bridge_node imports ROS.

Layers, from the wire up (only the last one imports ROS):

* :mod:`.protocol`: the packet layouts of ``msg_docs/bridge_protocol.md``, encode and
  a decode that reports what is wrong instead of raising;
* :mod:`.amplifier`: force <-> amplifier command voltage (Sec. 2.2.1);
* :mod:`.link`: sequence accounting (lost, late, duplicated, out-of-order) and
  round-trip statistics of the host side;
* :mod:`.target`: the target side as an emulator (a preset plant in real time),
  run by the console script ``stage-target-emulator``;
* :mod:`.bridge_node`: the ``hardware_bridge`` node, wiring the above to topics.
"""
