"""Same-process delivery of the loop's per-sample topics, and publishing from other threads.

rclpy has no intra-process communication: between two nodes of one process a
message still goes through the middleware, a wake-up of the executor and a
Python callback, 50-100 us per hop on this machine, and a realtime loop has
three or four hops per sample (state, readings, command).  So a
:class:`LoopPublisher` hands its serialized bytes straight to every
:class:`LoopSubscription` of the same resolved topic in this process, in the
publishing thread, and publishes them through DDS for everyone else (the
recorder, ``ros2 topic echo``, nodes of other processes).

**A topic published in this process is taken only from this process.**  A loop
subscription whose topic has a loop publisher in the same process has no DDS
subscription: its messages come in process, once each, and a publisher in another
process (a second controller, a forged command) is not heard.  Without a local
publisher (one node per process) it is an ordinary DDS subscription of raw bytes.
The nodes create their publishers and subscriptions before the executor spins,
so the choice is made at start-up, whatever the order the nodes are created in.

A subscription runs in whichever thread published: the hardware bridge's receive
thread runs the controller and sends its command in one go.  The nodes'
callbacks are serialised by :attr:`StageNode.callback_lock`
(:meth:`~stage_control.nodes.base.StageNode.guard`).

**Only the executor's thread publishes through DDS** (:func:`publish`): rclpy's
events executor deadlocks when another thread publishes (or wakes it with
``create_task``) while it spins: the other thread holds the GIL inside Fast DDS and
waits for the executor's lock, which the executor's thread holds while it waits
for the GIL (seen within seconds at 1 kHz).  What another thread publishes waits in
a queue that the node owning that thread flushes from a timer every
:data:`FLUSH_PERIOD_S`; same-process deliveries are not delayed.

The lockstep plant takes its commands through DDS: it answers a command with its
next state, so a same-thread delivery would recurse instead of loop.

**A silent stream is subscribed anew** (``revive_after``): a DDS subscription of a
stream that never pauses while its publisher runs (the plant's state, the
readings; lockstep re-sends them every 0.2 s while it waits) that has heard
nothing for ``revive_after`` s after its first message while the topic has a
publisher is replaced by a new one, a new reader that the publishers match
afresh (the old one serves until the new one has heard a message, so that
nothing is lost meanwhile).  Under random freezes of the plant, one subscription
now and then stopped hearing one publisher for good while that publisher's other
subscribers went on receiving, so the lockstep re-sends could not get through
either (test/test_link_revival.py).  The wait doubles after each revival that
heard nothing (a paused plant), up to :data:`REVIVE_MAX_S`.  A topic that pauses
between bursts is watched only while a message is ``due`` (the lockstep plant's
commands, while a move waits for one).  A process that was stopped itself counts
the silence from when it runs again (:meth:`LoopSubscription.excuse`).
"""
from __future__ import annotations

import threading
import time
from collections import deque

#: a stream subscription silent this long (wall s; ten lockstep re-sends) is created anew
REVIVE_AFTER_S = 2.0
#: longest wait (wall s) between two revivals of a subscription that hears nothing
REVIVE_MAX_S = 32.0

#: a node whose own thread publishes (the hardware bridge's receive thread) flushes the queue
#: of those messages this often (wall s), on the executor
FLUSH_PERIOD_S = 1.0e-3

_executor_thread: int | None = None     # the thread that spins the executor of spin_nodes
_queued: deque = deque()


def bind_executor() -> None:
    """From now on the calling thread, which spins the executor, is the one that publishes."""
    global _executor_thread
    _executor_thread = threading.get_ident()


def publish(publisher, message) -> None:
    """``publisher.publish(message)`` in the executor's thread: now if this is it, else queued
    for :func:`flush`."""
    if _executor_thread is None or threading.get_ident() == _executor_thread:
        publisher.publish(message)
    else:
        _queued.append((publisher, message))


def flush() -> int:
    """Publish what other threads queued, in order (on the executor); returns how many."""
    count = 0
    while _queued:
        publisher, message = _queued.popleft()
        count += 1
        try:
            publisher.publish(message)
        except Exception:  # noqa: BLE001 - a publisher destroyed meanwhile (shutdown): dropped
            pass
    return count


class ThreadSafePublisher:
    """An rclpy publisher whose :meth:`publish` may be called from any thread (see :func:`publish`)."""

    def __init__(self, publisher) -> None:
        self.publisher = publisher

    def publish(self, message) -> None:
        publish(self.publisher, message)

    def __getattr__(self, name):
        return getattr(self.publisher, name)


def _no_event_callbacks():
    """Event callbacks of a revived subscription: none, and none of rclpy's defaults."""
    from rclpy.event_handler import SubscriptionEventCallbacks
    return SubscriptionEventCallbacks(use_default_callbacks=False)


class LoopSubscription:
    """Raw (bytes) messages of a loop topic: from this process if it publishes the topic, else
    through DDS (see the module docstring); ``callback(data)``."""

    def __init__(self, node, message_type, topic: str, callback, qos, admit=None,
                 event_callbacks=None, revive_after: float | None = None, due=None,
                 dds_only: bool = False) -> None:
        """``admit()`` (if given) decides whether a message that came through DDS is taken (a
        stranger may publish there, stage_control.nodes.stage_graph); ``event_callbacks`` go to
        the first DDS subscription; ``revive_after`` (wall s, None: never) and ``due`` see
        :meth:`watch`; ``dds_only``: always through DDS, never from a publisher in this process
        (the lockstep plant's commands, which it answers with its next state)."""
        self._node, self._message_type, self._qos = node, message_type, qos
        self.callback = callback
        self._admit, self._event_callbacks = admit, event_callbacks
        self.topic_name = node.resolve_topic_name(topic)
        self.subscription = None
        self.revive_after = revive_after
        self._due = due
        self.revivals = 0   # DDS subscriptions created anew by watch()
        self._heard = None   # wall s of the last message (None: none yet)
        self._revived = 0.0  # wall s of the last revival
        self._excused = 0.0  # wall s from which a silence counts (this process was stopped)
        self._wait = revive_after
        self._generation = 0        # of the newest DDS subscription
        self._newest_heard = False  # whether the newest one has had a message
        self._replaced = 0          # generation of the one that serves until the newest hears
        self._retired = None  # the subscription a revival replaced, until the new one hears
        self._kept = None     # the one with the event callbacks: never destroyed by a revival
        if dds_only:
            self.subscription = self._create()
        else:
            _REGISTRY.add_subscription(self)
        self._registered = not dds_only

    def take_from_dds(self, wanted: bool) -> None:
        """Create (or destroy) the DDS subscription; called by the registry."""
        if wanted and self.subscription is None:
            self.subscription = self._create()
        elif not wanted and self.subscription is not None:
            self._node.destroy_subscription(self.subscription)
            self.subscription = None

    def _create(self, revived: bool = False):
        """A DDS subscription of raw bytes to the topic (a new generation, if watched).  A
        revived one has no event handlers, not even rclpy's defaults: rclpy's events executor
        can crash when a subscription with event callbacks is destroyed while it spins
        (ros2/rclpy#1644), so the one that has them is kept, not destroyed, when a revival
        replaces it."""
        callback = self.callback if self._admit is None else (
            lambda data: self._admit() and self.callback(data))
        if self.revive_after is not None:
            self._generation += 1
            self._newest_heard = False
            take, generation = callback, self._generation

            def callback(data):
                newest = generation == self._generation
                # the one a revival replaced serves until the new one hears; older ones never
                if newest or (generation == self._replaced and not self._newest_heard):
                    self._heard = time.monotonic()
                    self._newest_heard = self._newest_heard or newest
                    take(data)
        events = _no_event_callbacks() if revived else self._event_callbacks
        subscription = self._node.create_subscription(
            self._message_type, self.topic_name, callback, self._qos, raw=True,
            event_callbacks=events)
        if not revived and events is not None:
            self._kept = subscription
        return subscription

    def _destroy(self, subscription) -> None:
        """Destroy a replaced DDS subscription, unless it is the one kept (:meth:`_create`)."""
        if subscription is not self._kept:
            self._node.destroy_subscription(subscription)

    def watch(self, now: float, publishers) -> bool:
        """Create the DDS subscription anew if, since its first message, it has heard nothing
        for the current wait while ``publishers()`` (a count) is not 0 and a message is due
        (``due()``, if given; else always: a silence counts only while it is); True if it did
        (module docstring).  The wait is ``revive_after``, doubled after each revival up to
        :data:`REVIVE_MAX_S`, and ``revive_after`` again once a message has come.  The replaced
        subscription goes on taking messages until the new one has heard one (then it is
        destroyed here, or once the topic has no publisher; the kept one is left unheard): a
        subscription that was only waiting loses nothing to its revival, and takes no message
        twice but the one that reached both at the change."""
        if self.subscription is None or self.revive_after is None or self._heard is None:
            return False   # a stream that has not started (a publisher still starting up)
        if self._retired is not None and (self._newest_heard or not publishers()):
            self._destroy(self._retired)
            self._retired = None
        if self._heard > self._revived:
            self._wait = self.revive_after
        if self._due is not None and not self._due():
            self.excuse(now)   # a silence counts only while a message is due
            return False
        if now - max(self._heard, self._revived, self._excused) <= self._wait or not publishers():
            return False
        if self._retired is not None:   # the last new one never heard: it goes, not the older
            self._destroy(self.subscription)
        else:
            self._retired, self._replaced = self.subscription, self._generation
        self.subscription = self._create(revived=True)
        self._revived = now
        self._wait = min(2.0 * self._wait, REVIVE_MAX_S)
        self.revivals += 1
        return True

    def excuse(self, now: float) -> None:
        """Count a silence from ``now`` on: until then this process did not run."""
        self._excused = now

    def deliver(self, data: bytes) -> None:
        """A message published in this process."""
        self.callback(data)

    def close(self) -> None:
        """No more same-process deliveries (before the node is destroyed)."""
        if self._registered:
            _REGISTRY.remove_subscription(self)


class LoopPublisher:
    """A publisher of serialized messages that delivers to this process's subscribers first."""

    def __init__(self, node, message_type, topic: str, qos) -> None:
        self.publisher = node.create_publisher(message_type, topic, qos)
        if isinstance(self.publisher, ThreadSafePublisher):
            self.publisher = self.publisher.publisher
        self.topic_name = self.publisher.topic_name
        _REGISTRY.add_publisher(self)

    def publish(self, data: bytes) -> None:
        """Deliver ``data`` (CDR bytes) in this thread to the local subscribers, then to DDS."""
        for subscription in _REGISTRY.subscribers(self.topic_name):
            subscription.deliver(data)
        publish(self.publisher, data)

    def get_subscription_count(self) -> int:
        """Subscribers matched through DDS (those of other processes)."""
        return self.publisher.get_subscription_count()

    def close(self) -> None:
        """No more same-process deliveries from this publisher (before its node is destroyed)."""
        _REGISTRY.remove_publisher(self)


class _Registry:
    """The process's loop publishers and subscriptions by resolved topic name."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subscriptions: dict[str, tuple[LoopSubscription, ...]] = {}
        self._publishers: dict[str, int] = {}

    def add_subscription(self, subscription: LoopSubscription) -> None:
        with self._lock:
            topic = subscription.topic_name
            self._subscriptions[topic] = self._subscriptions.get(topic, ()) + (subscription,)
            subscription.take_from_dds(not self._publishers.get(topic))

    def remove_subscription(self, subscription: LoopSubscription) -> None:
        with self._lock:
            topic = subscription.topic_name
            rest = tuple(s for s in self._subscriptions.get(topic, ()) if s is not subscription)
            if rest:
                self._subscriptions[topic] = rest
            else:
                self._subscriptions.pop(topic, None)

    def add_publisher(self, publisher: LoopPublisher) -> None:
        with self._lock:
            topic = publisher.topic_name
            self._publishers[topic] = self._publishers.get(topic, 0) + 1
            for subscription in self._subscriptions.get(topic, ()):
                subscription.take_from_dds(False)

    def remove_publisher(self, publisher: LoopPublisher) -> None:
        with self._lock:
            topic = publisher.topic_name
            self._publishers[topic] = self._publishers.get(topic, 1) - 1
            if not self._publishers[topic]:
                del self._publishers[topic]

    def subscribers(self, topic: str) -> tuple[LoopSubscription, ...]:
        return self._subscriptions.get(topic, ())   # a tuple replaced whole: no lock to read it


_REGISTRY = _Registry()


class ServoPort:
    """A servo loop beside this process (the hardware bridge's, ``loop: servo``), as the composed
    controller sees it.  ``start(law, program)`` starts the loop with the controller's law and
    reference program and returns it (``set_law``, ``set_program``, ``trip``, ``clear``,
    ``status``); every record drained from it then goes, in order and on the executor, to each
    of ``readers`` (``reader(rows)``, rows of ``interface.SERVO_RECORD_FIELDS``); the topics
    carry the samples whose index is a multiple of ``decimation``."""

    def __init__(self, start, decimation: int) -> None:
        self.start = start
        self.decimation = decimation
        self.readers: list = []


_servo_port: ServoPort | None = None
_servo_waiting: list = []


def offer_servo(port: ServoPort) -> None:
    """The servo loop of this process: handed to every node that asked with :func:`when_servo`."""
    global _servo_port
    _servo_port = port
    while _servo_waiting:
        _servo_waiting.pop(0)(port)


def withdraw_servo(port: ServoPort) -> None:
    """``port``'s loop is gone (its bridge destroyed): no later node gets it."""
    global _servo_port
    if _servo_port is port:
        _servo_port = None


def when_servo(callback) -> None:
    """``callback(port)`` once a servo loop is offered in this process (now if it was)."""
    if _servo_port is not None:
        callback(_servo_port)
    else:
        _servo_waiting.append(callback)


def forget_servo(callback) -> None:
    """``callback`` no longer waits for a servo loop (its node is destroyed)."""
    if callback in _servo_waiting:
        _servo_waiting.remove(callback)
