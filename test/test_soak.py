"""A short soak through ``bench/soak.py``: two random moves with bags, as a user runs it.

The record folder is called ``123`` on purpose: a numeric name once reached the
recorder as an integer parameter and ended the bring-up in a traceback.  The
bags are read back here with the mcap library, independently of the soak's own
rosbags check.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from ros_helpers import fresh_domain, ros_env

ROOT = Path(__file__).resolve().parents[1]


def _last_line_fields(text: str) -> dict[str, str]:
    last = [line for line in text.splitlines() if line.startswith("moves=")][-1]
    return dict(item.split("=", 1) for item in last.split())


def _mcap_messages(bag: Path) -> int:
    from mcap.reader import make_reader
    count = 0
    for segment in sorted(bag.glob("*.mcap")):
        with segment.open("rb") as stream:
            count += sum(1 for _ in make_reader(stream).iter_messages())
    return count


def test_two_random_moves_all_succeed_with_readable_bags(tmp_path):
    domain = fresh_domain()
    run = subprocess.run([sys.executable, str(ROOT / "bench" / "soak.py"), "--moves", "2",
                          "--record-dir", "123", "--domain", str(domain)],
                         cwd=tmp_path, env=ros_env(domain), capture_output=True, text=True,
                         timeout=240)
    assert run.returncode == 0, run.stderr[-3000:]
    fields = _last_line_fields(run.stdout)
    assert fields["moves"] == "2"
    # every move ends as a move may (a hunting controller times out); none faults or is lost
    codes = [line.split("-> ")[1].split(";")[0] for line in run.stdout.splitlines() if "-> " in line]
    assert len(codes) == 2 and set(codes) <= {"SUCCEEDED", "TIMEOUT"}, run.stdout
    assert fields["bags_readable"] == "2", run.stdout
    bags = sorted(p for p in (tmp_path / "123").iterdir() if not p.name.startswith("."))
    assert len(bags) == 2 and all(_mcap_messages(bag) > 0 for bag in bags)
    assert "Traceback" not in run.stderr


def test_a_mixed_soak_of_long_moves_ends_with_every_move_succeeded(tmp_path):
    """``--mix``: its first two moves (seed 1: reset_pid, then switched, steps of millimetres);
    the 20-move run is in docs/reliability.md, each of its moves in process in
    test_switched_nano.py."""
    domain = fresh_domain()
    run = subprocess.run([sys.executable, str(ROOT / "bench" / "soak.py"), "--mix", "--moves", "2",
                          "--record-dir", "bags", "--domain", str(domain)],
                         cwd=tmp_path, env=ros_env(domain), capture_output=True, text=True,
                         timeout=400)
    assert run.returncode == 0, run.stderr[-3000:]
    moves = [line for line in run.stdout.splitlines() if "-> " in line]
    assert len(moves) == 2 and all("-> SUCCEEDED;" in line for line in moves), run.stdout
    assert {line.split()[2] for line in moves} == {"reset_pid", "switched"}, run.stdout
    assert _last_line_fields(run.stdout)["succeeded"] == "2"
