"""Nodes that fail on purpose, loaded into a stage container by the supervision tests.

Each is a factory a user could pass as ``--component faulty_components:<name>``.
"""
from __future__ import annotations

from stage_control.nodes.base import StageNode
from stage_control.nodes.plant_node import PlantNode

#: wall seconds after which the faulty behaviour starts
FAIL_AFTER_S = 1.0


class RaisingNode(StageNode):
    """A node named ``faulty`` whose (unguarded) timer callback raises after FAIL_AFTER_S."""

    def __init__(self) -> None:
        super().__init__("faulty")
        self._timer = self.create_timer(FAIL_AFTER_S, self._explode)

    def _explode(self) -> None:
        raise RuntimeError("a composed callback failed on purpose")


class TicksDieAfterAWhile(PlantNode):
    """The realtime plant whose tick thread dies of an exception after FAIL_AFTER_S."""

    def _run_ticks(self, tick) -> None:
        self._tick_stop.wait(FAIL_AFTER_S)
        raise RuntimeError("tick thread killed on purpose")
