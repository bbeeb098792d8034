"""Which move inputs the plant takes (stage_control.nodes.stage_graph.TrustedSources), in process:
the graph and the matched counts are given, the decisions checked."""
from __future__ import annotations

from types import SimpleNamespace

import pytest

from stage_control.nodes import stage_graph
from stage_control.nodes.stage_graph import TrustedSources

TOPIC = "/stage/move/goal"


class FakeNode:
    """What TrustedSources asks of a node: namespace, names, timers, guards, the graph."""

    def __init__(self) -> None:
        self.endpoints: list = []

    def get_namespace(self) -> str:
        return "/stage"

    def resolve_topic_name(self, topic: str) -> str:
        return topic

    def create_timer(self, *_args, **_kwargs):
        return None

    def guard(self, callback, _kind):
        return callback

    def get_publishers_info_by_topic(self, _topic):
        return list(self.endpoints)


def _endpoint(node: str, gid: int, namespace: str = "/stage"):
    return SimpleNamespace(node_name=node, node_namespace=namespace, endpoint_gid=[gid] * 16)


@pytest.fixture
def graph(monkeypatch):
    clock = {"now": 100.0}
    monkeypatch.setattr(stage_graph.time, "monotonic", lambda: clock["now"])
    node = FakeNode()
    sources = TrustedSources(node, {TOPIC: "goal"})
    source = sources.sources[TOPIC]

    def matched(count: int) -> None:
        source.matched = count
        sources._refresh(source)
    return SimpleNamespace(node=node, sources=sources, source=source, matched=matched, clock=clock)


def _offer(graph, taken: list, label: str) -> None:
    graph.sources.take_or_hold(TOPIC, lambda: taken.append(label))


def test_the_controllers_messages_are_taken_and_a_strangers_presence_drops_everything(graph):
    taken: list = []
    graph.node.endpoints = [_endpoint("controller", 1)]
    graph.matched(1)
    _offer(graph, taken, "a")
    assert taken == ["a"]
    graph.node.endpoints.append(_endpoint("forger", 2, "/"))
    graph.matched(2)
    _offer(graph, taken, "b")
    assert taken == ["a"] and graph.source.dropped == 1
    assert "/forger" in graph.sources.problem()
    graph.node.endpoints.pop()
    graph.matched(1)
    _offer(graph, taken, "c")
    assert taken == ["a", "c"] and not graph.sources.problem()


def test_a_message_from_an_unidentified_writer_waits_for_its_name(graph):
    taken: list = []
    graph.node.endpoints = [_endpoint("controller", 1), _endpoint("_NODE_NAME_UNKNOWN_", 2)]
    graph.matched(2)
    _offer(graph, taken, "held")
    assert taken == [] and graph.source.held
    # it is the controller's restarted writer: taken once the old one is gone and it is named
    graph.node.endpoints = [_endpoint("controller", 2)]
    graph.matched(1)
    graph.sources._tick()
    assert taken == ["held"] and graph.source.dropped == 0


@pytest.mark.parametrize("outcome", ["foreign", "gone", "too_late", "unlisted_gone"])
def test_a_held_message_is_dropped_unless_its_writer_turns_out_the_controllers(graph, outcome):
    taken: list = []
    graph.node.endpoints = [_endpoint("controller", 1), _endpoint("_NODE_NAME_UNKNOWN_", 2)]
    if outcome == "unlisted_gone":   # matched before the graph lists it at all
        graph.node.endpoints.pop()
    graph.matched(2)
    _offer(graph, taken, "held")
    if outcome == "unlisted_gone":   # ... and leaves before it is listed
        graph.matched(1)
    if outcome == "foreign":
        graph.node.endpoints[1] = _endpoint("forger", 2, "/")
    elif outcome == "gone":         # a writer that published once and left before it was named
        graph.node.endpoints.pop()
        graph.matched(1)
    elif outcome == "too_late":
        graph.clock["now"] += stage_graph.HOLD_S + 0.1
    graph.sources._tick()
    assert taken == [] and graph.source.dropped == 1 and not graph.source.held


def test_two_writers_of_the_controller_are_not_trusted(graph):
    taken: list = []
    graph.node.endpoints = [_endpoint("controller", 1), _endpoint("controller", 3)]
    graph.matched(2)
    _offer(graph, taken, "x")
    assert taken == [] and "2 publishers of the controller" in graph.sources.problem()


def test_commands_are_never_held(graph):
    graph.node.endpoints = [_endpoint("_NODE_NAME_UNKNOWN_", 1)]
    graph.matched(1)
    assert not graph.sources.take(TOPIC) and graph.source.dropped == 1
    graph.node.endpoints = [_endpoint("controller", 1)]
    graph.sources._refresh(graph.source)
    assert graph.sources.take(TOPIC)
