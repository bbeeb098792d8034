"""Analysis time of a 120 s, 1 kHz run with every recorded topic, and bag size per second.

The bag is synthesised with the messages of ``test/fake_stage.py`` (the recorder's
topics, stamps and QoS; rclpy-serialised, trimmed to the exact CDR length) and
written with rosbags as one MCAP bag.  Timed: ``stage-analyze BAG --json`` in
process (what a user runs: controller state, events, goal, result, run_config;
the plant state is read only for plots), and, for reference, ``load_runs`` with
the plant state.  Last line: ``analyze_s=<float> bag_bytes_per_s=<float>``.
"""
from __future__ import annotations

import contextlib
import io
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "test")]

DURATION_S = 120.0


def main() -> int:
    import fake_stage

    from stage_control.bags import analysis
    from stage_control.cli import analyze

    samples = int(DURATION_S / fake_stage.SAMPLE_TIME)
    with tempfile.TemporaryDirectory() as folder:
        bag = Path(folder) / "run"
        start = time.perf_counter()
        count = fake_stage.write_bag(bag, goals=1, samples=samples)
        written = time.perf_counter() - start
        size = sum(p.stat().st_size for p in bag.iterdir())
        print(f"synthesised {count} messages ({samples} samples) in {written:.1f} s, "
              f"{size / 1e6:.1f} MB")
        start = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            status = analyze.main([str(bag), "--json"])
        analyze_s = time.perf_counter() - start
        if status != 0:
            print(f"stage-analyze failed with status {status}")
            return 1
        start = time.perf_counter()
        runs = analysis.load_runs([bag], true_state=True)
        with_plant_s = time.perf_counter() - start
        print(f"stage-analyze --json: {analyze_s:.3f} s; load_runs with true_state: "
              f"{with_plant_s:.3f} s ({len(runs[0].state['time'])} controller samples, "
              f"{len(runs[0].true_state.time)} plant states)")
    print(f"analyze_s={analyze_s:.4f} bag_bytes_per_s={size / DURATION_S:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
