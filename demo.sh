#!/usr/bin/env bash
# The README's main job: set everything up (.venv/), then run stage-demo: the simulated
# nano stage settling under PID and reset PID, every run recorded to a bag, the bags
# analysed, the table printed and the plots written to demo_output/.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
bash "$root/scripts/bootstrap.sh"
cd "$root"
exec "$root/.venv/bin/stage-demo" "$@"
