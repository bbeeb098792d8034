"""Long run of the controller's property test: many more random requests than CI runs.

    .venv/bin/python bench/fuzz_controller.py [--examples 5000]

Runs test/test_controller_fuzz.py against a live controller node with
``STAGE_FUZZ_EXAMPLES`` examples and prints, last line,
``examples= requests_accepted= requests_refused= wall_s= requests_per_s= passed=``.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=5000)
    args = parser.parse_args()
    env = dict(os.environ, STAGE_FUZZ_EXAMPLES=str(args.examples))
    started = time.monotonic()
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider",
                          str(ROOT / "test" / "test_controller_fuzz.py")],
                         cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.monotonic() - started
    found = re.search(r"fuzz outcomes: \{'accepted': (\d+), 'refused': (\d+)\}", run.stdout)
    accepted, refused = (int(found.group(1)), int(found.group(2))) if found else (0, 0)
    if run.returncode != 0:
        print(run.stdout[-4000:], run.stderr[-2000:], sep="\n")
    print(f"examples={args.examples} requests_accepted={accepted} requests_refused={refused} "
          f"wall_s={wall:.1f} requests_per_s={(accepted + refused) / wall:.1f} "
          f"passed={run.returncode == 0}")
    return run.returncode


if __name__ == "__main__":
    sys.exit(main())
