"""Bags: recording, CDR reading, the MCAP scan, the analysis of settling runs and their plots.

May import rosbags, numpy, matplotlib (optional), the core and stage_sim; importable without rclpy.

rclpy serves here only as the reference decoder of messages that are not plain CDR, imported
where it is needed.  The settling metrics are core (:mod:`stage_control.metrics`), since the
controller decides a goal's result with the rule the analysis applies to the bag.
"""
