"""The fast MCAP scan of the analysis against rosbags' reader, on the same bags."""
from __future__ import annotations

import pytest
from rosbags.highlevel import AnyReader

import fake_stage
from stage_control.bags import mcap_scan


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("scan") / "bag"
    fake_stage.write_bag(path, goals=2, samples=300)
    return path


def test_scan_returns_exactly_what_rosbags_reads(bag):
    expected: dict[str, list[bytes]] = {}
    with AnyReader([bag]) as reader:
        for connection, _, raw in reader.messages():
            expected.setdefault(connection.topic, []).append(bytes(raw))
    scanned = mcap_scan.scan(sorted(bag.glob("*.mcap")), lambda topic: True)
    assert set(scanned) == set(expected)
    for topic, payloads in expected.items():
        assert scanned[topic] == payloads, topic


def test_scan_keeps_only_the_wanted_topics(bag):
    scanned = mcap_scan.scan(sorted(bag.glob("*.mcap")), lambda topic: topic.endswith("/move/goal"))
    assert list(scanned) == ["/stage/move/goal"] and len(scanned["/stage/move/goal"]) == 2


def test_a_file_that_is_not_mcap_is_refused(tmp_path):
    bogus = tmp_path / "x.mcap"
    bogus.write_bytes(b"not an mcap file")
    with pytest.raises(ValueError, match="not an MCAP file"):
        mcap_scan.scan([bogus], lambda topic: True)
