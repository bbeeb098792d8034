"""Two simulated stages in one domain: each plant warns about the other's /clock, unless remapped."""
from __future__ import annotations

from ros_helpers import RosProbe, bin_path, fresh_domain, start, stop_all


def _plants(domain, remap_clock: bool = False):
    return [start([bin_path("plant_node"), "--ros-args", "-r", f"__ns:={ns}",
                   *(["-r", f"/clock:={ns}/clock"] if remap_clock else [])], domain)
            for ns in ("/stageA", "/stageB")]


def _statuses(domain, done, seconds=30.0):
    """The latest /diagnostics status of each plant, once ``done(statuses)`` holds (or time is up)."""
    from diagnostic_msgs.msg import DiagnosticArray
    probe = RosProbe(domain, "clock_probe")
    seen = {}
    probe.node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: seen.update(
        {s.name: s for s in m.status if s.name in ("/stageA/plant", "/stageB/plant")}), 10)
    try:
        probe.spin_until(lambda: len(seen) == 2 and done(seen), seconds)
        return seen
    finally:
        probe.close()


def _clock_publishers(status) -> str:
    return {v.key: v.value for v in status.values}.get("clock_publishers")


def test_a_second_clock_publisher_is_reported_by_both_plants():
    domain = fresh_domain()
    plants = _plants(domain)
    try:
        seen = _statuses(domain, lambda seen: all(_clock_publishers(s) == "2" for s in seen.values()))
    finally:
        stop_all(dict(enumerate(plants)))
    assert set(seen) == {"/stageA/plant", "/stageB/plant"}
    for status in seen.values():
        assert "2 publishers on /clock" in status.message, status.message


def test_a_clock_remapped_per_stage_is_not_reported():
    domain = fresh_domain()
    plants = _plants(domain, remap_clock=True)
    try:
        # both plants have seen each other's (remapped) clock topic once the other is discovered
        seen = _statuses(domain, lambda seen: all(s.values for s in seen.values()), seconds=30.0)
    finally:
        stop_all(dict(enumerate(plants)))
    assert set(seen) == {"/stageA/plant", "/stageB/plant"}
    for status in seen.values():
        assert _clock_publishers(status) == "1" and "publishers" not in status.message, status
