"""Who else is on the stage's names and topics: checks on the ROS graph (msg_docs/security.md).

* :class:`TrustedSources`: the plant and the hardware bridge take ``move/goal``,
  ``move/result`` and ``command`` from the stage's own controller only.  rclpy 7.1
  (Jazzy) does not tell a subscription which publisher wrote a message (its
  ``MessageInfo`` has time stamps and sequence numbers; the publisher's GID came to
  rclpy after Jazzy), so a message cannot be traced to its writer.  What is known
  is who *could* have written it: the writers matched with the subscription (its
  matched events count them, and a new writer is matched before any of its data
  arrives) and the graph's endpoints (node name and GID).  A topic is taken while
  every matched writer is an endpoint of the controller node in the stage's
  namespace, and that node has one writer on it.  While a writer of any other node
  is there, everything on the topic is dropped and counted; while a matched writer
  is not identified yet (the graph learns a writer's node a moment after the
  writer), a goal or result waits (at most ``HOLD_S``) and is taken only if that
  writer turns out to be the controller's.
* :class:`StageWatch`: the controller refuses moves while a node name of the stage
  is carried by two nodes, or while the recorder reports that it cannot write
  (with ``require_recording``).
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

from stage_control import interface

#: node names of one stage (in its namespace)
STAGE_NODE_NAMES = (interface.PLANT_NODE, interface.MOTOR_ENCODER_NODE,
                    interface.CARRIAGE_ENCODER_NODE, interface.CONTROLLER_NODE,
                    interface.RECORDER_NODE, interface.BRIDGE_NODE)
#: wall s a goal or result waits for its possible writers to be identified
HOLD_S = 2.0
#: wall s between graph checks while a writer is not identified (else once a second)
UNRESOLVED_CHECK_S = 0.1
TAKE, WAIT, DROP = "take", "wait", "drop"


def full_name(namespace: str, name: str) -> str:
    return f"{namespace.rstrip('/')}/{name}"


def duplicate_nodes(node) -> list[str]:
    """``"<full name> (n nodes)"`` for each of the stage's node names that more than one node
    of ``node``'s namespace carries."""
    namespace = node.get_namespace()
    counts = Counter(name for name, space in node.get_node_names_and_namespaces()
                     if space == namespace and name in STAGE_NODE_NAMES)
    return [f"{full_name(namespace, name)} ({count} nodes)" for name, count in sorted(counts.items())
            if count > 1]


def _identified(endpoint) -> bool:
    # rmw_fastrtps names a writer whose node it does not know yet _NODE_NAME_UNKNOWN_
    return bool(endpoint.node_name) and not endpoint.node_name.startswith("_")


@dataclass
class _Source:
    """What the graph says about the writers of one topic."""
    topic: str
    matched: int = 0                         # writers matched with our subscription
    trusted: frozenset = frozenset()         # GIDs of the controller's writers
    unknown: frozenset = frozenset()         # GIDs whose node is not known yet
    foreign: tuple = ()                      # full names of the other nodes' writers
    listed: int = 0                          # writers the graph lists
    dropped: int = 0
    # (arrival wall s, unknown GIDs, matched writers the graph did not list, matched, callback)
    held: list = field(default_factory=list)

    def verdict(self) -> str:
        if self.foreign or len(self.trusted) > 1:
            return DROP
        if self.unknown or self.matched > len(self.trusted):
            return WAIT
        return TAKE if self.trusted else WAIT

    def problem(self) -> str:
        if self.foreign:
            return f"{self.topic}: publishers of other nodes ({', '.join(self.foreign)})"
        if len(self.trusted) > 1:
            return f"{self.topic}: {len(self.trusted)} publishers of the controller"
        return ""


class TrustedSources:
    """Takes messages of some topics only from the controller of ``node``'s namespace."""

    def __init__(self, node, topics: dict[str, str]) -> None:
        """``topics``: topic name -> the key its drops are counted under (``untrusted_<key>``)."""
        self.node = node
        self.controller = full_name(node.get_namespace(), interface.CONTROLLER_NODE)
        self.keys = dict(topics)
        self.sources = {topic: _Source(node.resolve_topic_name(topic)) for topic in topics}
        #: topic -> predicate: true while the topic comes in process only (its DDS
        #: subscription is gone, nodes/in_process.py): nothing from outside reaches it then
        self.local: dict[str, object] = {}
        self._next_check = 0.0
        self._timer = node.create_timer(UNRESOLVED_CHECK_S, node.guard(self._tick, "trusted_sources"),
                                        clock=_wall_clock())

    def event_callbacks(self, topic: str):
        """Subscription event callbacks that keep ``topic``'s matched count."""
        from rclpy.event_handler import SubscriptionEventCallbacks

        def on_matched(status) -> None:
            self.sources[topic].matched = status.current_count
            self._refresh(self.sources[topic])
        return SubscriptionEventCallbacks(matched=self.node.guard(on_matched, "matched_event"))

    def _refresh(self, source: _Source) -> None:
        trusted, unknown, foreign = set(), set(), set()
        for endpoint in self.node.get_publishers_info_by_topic(source.topic):
            gid = bytes(endpoint.endpoint_gid)
            if not _identified(endpoint):
                unknown.add(gid)
            elif full_name(endpoint.node_namespace, endpoint.node_name) == self.controller:
                trusted.add(gid)
            else:
                foreign.add(full_name(endpoint.node_namespace, endpoint.node_name))
        source.trusted, source.unknown, source.foreign = frozenset(trusted), frozenset(unknown), \
            tuple(sorted(foreign))
        source.listed = len(trusted) + len(unknown) + len(foreign)

    def take(self, topic: str) -> bool:
        """A message of ``topic`` (commands: no waiting) may be used now; else it is counted."""
        source = self.sources[topic]
        if source.verdict() == TAKE:
            return True
        source.dropped += 1
        return False

    def take_or_hold(self, topic: str, callback) -> None:
        """Run ``callback()`` now if ``topic`` is taken, later if its writers are identified
        in time as the controller's, never (counted) if another node's writer could have sent it."""
        source = self.sources[topic]
        self._refresh(source)
        verdict = source.verdict()
        if verdict == DROP:
            source.dropped += 1
        elif verdict == TAKE and not source.held:
            callback()
        else:
            source.held.append((time.monotonic(), source.unknown,
                                max(0, source.matched - source.listed), source.matched, callback))
            self._release(source, time.monotonic())

    def _tick(self) -> None:
        now = time.monotonic()
        unresolved = [s for s in self.sources.values() if s.held or s.verdict() == WAIT]
        if not unresolved and now < self._next_check:
            return
        self._next_check = now + 1.0
        for source in self.sources.values():
            self._refresh(source)
            self._release(source, now)

    def _release(self, source: _Source, now: float) -> None:
        """Held messages in arrival order: taken once each writer unknown at their arrival is
        the controller's; dropped if one turned out another node's or left unnamed (a writer
        the graph did not list yet counts as left when the matched count fell), or after HOLD_S."""
        while source.held:
            arrival, unknown, unlisted, matched, callback = source.held[0]
            if source.verdict() == DROP or (unlisted and source.matched < matched) \
                    or now - arrival > HOLD_S \
                    or any(gid not in source.trusted and gid not in source.unknown for gid in unknown):
                source.held.pop(0)
                source.dropped += 1
            elif source.verdict() == TAKE and unknown <= source.trusted:
                source.held.pop(0)
                callback()
            else:
                return

    def values(self) -> list[tuple[str, object]]:
        """``(key, value)`` per topic for ``/diagnostics``: messages dropped as not the controller's."""
        states = {TAKE: "controller", WAIT: "not identified yet", DROP: "not only the controller"}
        return [item for topic, source in self.sources.items() for item in (
            (f"untrusted_{self.keys[topic]}", source.dropped),
            (f"source_{self.keys[topic]}",
             "in process" if self._local(topic) else states[source.verdict()]))]

    def _local(self, topic: str) -> bool:
        return topic in self.local and self.local[topic]()

    def problem(self) -> str:
        """Why messages are dropped now (another node writes a topic), or an empty string."""
        return "; ".join(p for p in (s.problem() for topic, s in self.sources.items()
                                     if not self._local(topic)) if p)


class StageWatch:
    """Controller side: reasons to refuse a new move that come from outside the controller."""

    def __init__(self, node, require_recording: bool) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        self.node = node
        self.require_recording = require_recording
        self.recorder = full_name(node.get_namespace(), interface.RECORDER_NODE)
        self.recorder_problem = ""    # the recorder's own words when it cannot write
        if require_recording:
            node.create_subscription(DiagnosticArray, interface.DIAGNOSTICS,
                                     node.guard(self._on_diagnostics, "recorder_status"), 10)

    def _on_diagnostics(self, message) -> None:
        for status in message.status:
            if status.name == self.recorder:
                values = {kv.key: kv.value for kv in status.values}
                self.recorder_problem = values.get("write_error", "")

    def refusal(self) -> str:
        """Why no move may start now, or an empty string."""
        duplicates = duplicate_nodes(self.node)
        if duplicates:
            return (f"two nodes carry one name of the stage: {', '.join(duplicates)}; moves are "
                    "refused until one of them is gone")
        if self.recorder_problem:
            return (f"the recorder cannot write ({self.recorder_problem}); moves are refused "
                    "while require_recording is true")
        return ""


def _wall_clock():
    from rclpy.clock import Clock, ClockType
    return Clock(clock_type=ClockType.STEADY_TIME)
