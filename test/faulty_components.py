"""Nodes that fail on purpose, loaded into a stage container by the supervision tests.

Each is a factory a user could pass as ``--component faulty_components:<name>``.
"""
from __future__ import annotations

from stage_control.nodes.base import StageNode

#: wall seconds after which the faulty behaviour starts
FAIL_AFTER_S = 1.0


class RaisingNode(StageNode):
    """A node named ``faulty`` whose (unguarded) timer callback raises after FAIL_AFTER_S."""

    def __init__(self) -> None:
        super().__init__("faulty")
        self._timer = self.create_timer(FAIL_AFTER_S, self._explode)

    def _explode(self) -> None:
        raise RuntimeError("a composed callback failed on purpose")
